"""Expert-labelled rollouts of a learner (DAgger): the learner drives, the expert says what it would do.

Imitation from demonstrations alone trains on the states the expert visits. A learned policy's small
errors take it to states no demonstration shows, where it has never been told what to do, and its
errors compound (Ross, Gordon & Bagnell 2011, DAgger). The cure is to label the learner's own states:
run the learner, ask the expert at every tick what it would command there, and train on those labels.

Each tick, with ``b = expert_share``::

    expert_cmd = expert.act(obs)              (16,) rad; its unperturbed command if it adds noise
    learner_cmd = learner.act(obs)            (16,) rad
    sent  = b * expert_cmd + (1 - b) * learner_cmd
    label = expert_cmd                        (``label_rad``: the trial's imitation target)

``b = 0`` is the learner's own rollout; ``b = 1`` is the expert alone. A blend, not a per-tick coin:
a coin would switch between two commands up to a radian apart from one tick to the next, which no
hand in a glove does. The expert's command moves at a person's speed (the demonstrator's
``LeaderMotion``). With ``label_from_sent`` (default), each tick's command moves on from the command
that went out, not from the expert's own last one, so the label is a step a person could take from
where the hand's leader is. Without it, the label follows the demonstrator's own trajectory, up to a
radian from the hand's, a target the learner cannot infer from what it sees.

What the labels are worth depends on the expert. The scripted demonstrator plans each phase from the
state at the phase's start and then follows a schedule, so its labels pull a learner back onto that
schedule; fine-tuning the shipped policy on them did not help (docs/results/policy.md, "DAgger").
Never imports PyBullet (nor torch: the learner is any ``Controller``).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from twin.control.base import Controller
from twin.core.observation import Observation


@dataclass
class DAggerConfig:
    """What a labelled rollout ran: the expert's share of the sent command and the learner it labelled."""

    expert_share: float = 0.0  # b in [0, 1]: sent = b * expert + (1 - b) * learner
    learner: str = ""  # e.g. the policy checkpoint's path
    expert: Any = None  # the expert's own settings (e.g. the demonstrator's DemoConfig)
    # the expert's command moves on from the command sent (an expert with a ``sent`` method: the
    # demonstrator), not from its own last one
    label_from_sent: bool = True

    def validate(self) -> None:
        if not 0.0 <= self.expert_share <= 1.0:
            raise ValueError(f"field 'expert_share' must be in [0, 1], got {self.expert_share}")


class DAggerController:
    """``learner`` drives (blended with ``expert`` by ``expert_share``); ``label_rad`` is the expert's command.

    ``log`` is the expert's decision log (the trial file keeps it); ``config`` a ``DAggerConfig``.
    """

    name = "dagger"

    def __init__(self, learner: Controller, expert: Controller, expert_share: float = 0.0,
                 learner_name: str = "", label_from_sent: bool = True) -> None:
        self.learner = learner
        self.expert = expert
        self.config = DAggerConfig(float(expert_share), str(learner_name), getattr(expert, "config", None),
                                   bool(label_from_sent))
        self.config.validate()
        self.label_rad: np.ndarray | None = None

    @property
    def log(self) -> list:
        return getattr(self.expert, "log", [])

    def reset(self, info: dict[str, Any] | None = None) -> None:
        self.expert.reset(info)
        self.learner.reset(info)
        self.label_rad = None

    def act(self, obs: Observation) -> np.ndarray:
        """(16,) rad: the blend sent; ``label_rad`` (16,) rad: the expert's command for ``obs``."""
        sent_by_expert = np.asarray(self.expert.act(obs), dtype=np.float64).reshape(16)
        meant = getattr(self.expert, "label_rad", None)  # an expert that adds noise: what it meant
        expert_cmd = sent_by_expert if meant is None else np.asarray(meant, dtype=np.float64).reshape(16)
        learner_cmd = np.asarray(self.learner.act(obs), dtype=np.float64).reshape(16)
        b = self.config.expert_share
        self.label_rad = expert_cmd.copy()
        sent = b * expert_cmd + (1.0 - b) * learner_cmd
        if self.config.label_from_sent and hasattr(self.expert, "sent"):
            self.expert.sent(sent)  # its next command starts from the one that went out
        return sent
