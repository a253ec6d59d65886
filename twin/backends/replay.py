"""`replay` backend: plays a recorded trial file tick by tick (commands are recorded, not applied)."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from twin.backends.base import HandBackend
from twin.core.observation import Contact, Observation, PrivilegedState
from twin.core.trial import Trial, read_trial
from twin.hand import HandSpec, load_hand


class ReplayBackend(HandBackend):
    """Observations come from ``trial`` (a Trial or a trial-file path); ``episode_ticks`` = its length.

    ``commands`` (list of (16,) arrays) holds what the controller sent, for comparison with the
    recorded leader joints.
    """

    def __init__(self, trial: Trial | str | os.PathLike, spec: HandSpec | None = None):
        self.trial = trial if isinstance(trial, Trial) else read_trial(Path(trial))
        self.spec = spec or load_hand(variant=self.trial.meta.hand_variant or "uskin_4mm")
        self.domain = self.trial.meta.domain
        self.control_hz = self.trial.meta.control_hz
        self.episode_ticks = self.trial.n_ticks
        self.commands: list[np.ndarray] = []
        self._tick = 0

    def _obs(self, k: int) -> Observation:
        tr = self.trial
        priv = None
        if tr.sim is not None:
            contacts: tuple[Contact, ...] = ()
            c = tr.sim.contacts
            if c is not None and len(c.tick):
                sel = np.flatnonzero(c.tick == k)
                contacts = tuple(Contact(c.link_names[c.link[i]] if c.link_names else str(c.link[i]),
                                         c.position_m[i], c.normal[i], float(c.normal_force_N[i])) for i in sel)
            priv = PrivilegedState(
                object_name=tr.meta.object, object_pose=tr.sim.object_pose[k], table_pos_m=tr.sim.table_pos_m[k],
                object_nodes_m=None if tr.sim.object_nodes_m is None else tr.sim.object_nodes_m[k], contacts=contacts)
        return Observation.build(self.spec, tr.time_s[k], tr.joint_pos_rad[k], tr.joint_vel_rad_s[k],
                                 tr.tactile_counts[k], priv)

    def reset(self, *, seed: int | None = None, scene: Any = None) -> Observation:
        self._tick = 0
        self.commands = []
        return self._obs(0)

    def observe(self) -> Observation:
        return self._obs(self._tick)

    def command(self, leader_targets_rad: np.ndarray) -> None:
        self.commands.append(np.asarray(leader_targets_rad, dtype=np.float64).reshape(16))

    def step(self) -> Observation:
        if self._tick + 1 >= self.episode_ticks:
            raise EOFError(f"{self.trial.path or 'trial'}: replay past its last tick ({self.episode_ticks})")
        self._tick += 1
        return self._obs(self._tick)

    def metadata(self) -> dict[str, Any]:
        m = self.trial.meta
        return {"domain": m.domain, "control_hz": m.control_hz, "object": m.object,
                "orientation_deg": m.orientation_deg, "seed": m.seed, "transducer_id": m.transducer_id,
                "params": dict(m.params), "replay_of": str(self.trial.path or "")}
