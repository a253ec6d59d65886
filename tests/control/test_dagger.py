"""Expert-labelled rollouts (DAgger): what is sent, what is kept as the label, and the trial file."""
from __future__ import annotations

import numpy as np
import pytest

from twin.assets import shipped_policy
from twin.control.dagger import DAggerController
from twin.control.demo import TICK_S, DemoConfig, LeaderMotion
from twin.core.trial import read_trial
from twin.orchestrate.plan import TrialTask
from twin.orchestrate.tasks import run_sim_trial, run_trial_task


class _Constant:
    """A controller peer that sends one command; ``meant`` set: it reports that as its intended command."""

    def __init__(self, cmd: float, meant: float | None = None) -> None:
        self.cmd, self.meant = cmd, meant
        self.label_rad = None
        self.resets = 0

    def reset(self, info=None) -> None:
        self.resets += 1

    def act(self, obs) -> np.ndarray:
        if self.meant is not None:
            self.label_rad = np.full(16, self.meant)
        return np.full(16, self.cmd)


@pytest.mark.parametrize("share", [0.0, 0.25, 1.0])
def test_the_blend_is_sent_and_the_expert_command_is_the_label(share):
    learner, expert = _Constant(1.0), _Constant(-1.0)
    ctrl = DAggerController(learner, expert, share)
    ctrl.reset({"seed": 0})
    assert learner.resets == expert.resets == 1
    sent = ctrl.act(None)
    np.testing.assert_allclose(sent, share * -1.0 + (1 - share) * 1.0)
    np.testing.assert_array_equal(ctrl.label_rad, np.full(16, -1.0))


def test_an_expert_that_adds_noise_labels_with_what_it_meant():
    ctrl = DAggerController(_Constant(1.0), _Constant(0.3, meant=0.2), 0.5)
    sent = ctrl.act(None)
    np.testing.assert_array_equal(ctrl.label_rad, np.full(16, 0.2))
    np.testing.assert_allclose(sent, 0.5 * 0.2 + 0.5 * 1.0)  # the blend uses the expert's unperturbed command


def test_the_expert_share_is_checked():
    with pytest.raises(ValueError, match="expert_share"):
        DAggerController(_Constant(0.0), _Constant(0.0), 1.5)


@pytest.mark.slow
def test_labelled_rollouts_of_the_shipped_policy_in_the_sim(tmp_path):
    """Share 0 sends exactly what the policy alone sends on that scene; share 1 exactly what the demonstrator
    alone sends; the trial file keeps the demonstrator's commands as the label, and its settings and log."""
    ckpt = str(shipped_policy())
    scene = ("corrugated_box", 45.0, 3)
    ticks = 60  # past the touch: the demonstrator has logged its first decisions
    policy = run_sim_trial(*scene, "policy", ticks=ticks, evaluate=False, options={"checkpoint": ckpt})
    demo = run_sim_trial(*scene, "demo", ticks=ticks, evaluate=False)
    out = tmp_path / "dagger0.h5"
    run_trial_task(TrialTask(*scene, controller="dagger",
                             options={"checkpoint": ckpt, "expert_share": 0.0, "ticks": ticks, "evaluate": False}),
                   out)
    learner_only = read_trial(out)
    np.testing.assert_array_equal(learner_only.leader_rad, policy.leader_rad)
    assert learner_only.meta.controller == "dagger"
    assert learner_only.meta.extra["controller_config"]["expert_share"] == 0.0
    assert learner_only.meta.extra["controller_config"]["learner"] == ckpt
    assert learner_only.meta.extra["controller_log"]  # the demonstrator's decisions
    label = learner_only.leader_target_rad
    assert label is learner_only.leader_label_rad and np.abs(label - learner_only.leader_rad).max() > 0.05
    # each label is a step a person could take from the command sent the tick before (LeaderConfig's bound)
    vmax = DemoConfig().leader.max_vel_rad_s * TICK_S
    assert np.abs(label[1:] - learner_only.leader_rad[:-1]).max() <= vmax + 1e-6
    own = run_sim_trial(*scene, "dagger", ticks=ticks, evaluate=False,
                        options={"checkpoint": ckpt, "expert_share": 0.0, "label_from_sent": False})
    np.testing.assert_array_equal(own.leader_rad, policy.leader_rad)
    # without it, the demonstrator's own trajectory: labels a step no person could take from the hand's leader
    assert np.abs(own.leader_label_rad[1:] - own.leader_rad[:-1]).max() > vmax + 0.05
    expert_only = run_sim_trial(*scene, "dagger", ticks=ticks, evaluate=False,
                                options={"checkpoint": ckpt, "expert_share": 1.0})
    np.testing.assert_allclose(expert_only.leader_rad, demo.leader_rad, atol=1e-6)  # float32 in both files
    np.testing.assert_array_equal(expert_only.leader_label_rad, expert_only.leader_rad)


def test_dagger_needs_a_checkpoint():
    with pytest.raises(ValueError, match="checkpoint"):
        run_sim_trial("corrugated_box", 90.0, 0, "dagger", ticks=2, evaluate=False)


def test_the_leader_motion_moves_on_from_the_command_sent(hand):
    cfg = DemoConfig().leader
    vmax, amax = cfg.max_vel_rad_s * TICK_S, cfg.max_acc_rad_s2 * TICK_S ** 2
    m = LeaderMotion(cfg, hand)
    q0 = hand.home_rad.copy()
    first = m.step(q0 + 1.0, q0)
    sent = first + 0.05  # another controller sent this instead
    m.moved_to(sent)
    nxt = m.step(q0 + 1.0, q0)
    step_in, step_out = sent - q0, nxt - sent
    assert np.abs(step_out).max() <= vmax + 1e-12
    assert (np.abs(step_out - step_in) <= amax + 1e-12).all()  # its speed changes from the step into ``sent``
    assert (step_out > vmax / 2).all()  # and goes on toward the plan: it does not start again from rest
    m.moved_to(nxt)  # its own command: nothing changes
    again = LeaderMotion(cfg, hand)
    again.step(q0 + 1.0, q0), again.moved_to(sent), again.step(q0 + 1.0, q0)
    np.testing.assert_array_equal(m.step(q0 + 1.0, q0), again.step(q0 + 1.0, q0))
