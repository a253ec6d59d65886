import subprocess
import sys

import numpy as np

from twin.backends.base import HandBackend, Observation
from twin.control.base import Controller
from twin.core.trial import read_trial
from twin.learn.policy import PolicyController, load_policy


class ReplayHand(HandBackend):
    """A minimal HandBackend that replays a recorded trial (for the controller loop, no physics)."""

    def __init__(self, spec, trial):
        self.spec, self.trial, self.k, self.commands = spec, trial, 0, []

    def _obs(self) -> Observation:
        t, k = self.trial, min(self.k, self.trial.n_ticks - 1)
        return Observation.build(self.spec, t.time_s[k], t.joint_pos_rad[k], t.joint_vel_rad_s[k], t.tactile_counts[k])

    def reset(self, *, seed=None, scene=None):
        self.k = 0
        return self._obs()

    def observe(self):
        return self._obs()

    def command(self, leader_targets_rad):
        self.commands.append(np.asarray(leader_targets_rad).copy())

    def step(self):
        self.k += 1
        return self._obs()


def _loop(pol, hand, n):
    obs = hand.reset(seed=0)
    pol.reset(hand.metadata())
    for _ in range(n):
        hand.command(pol.act(obs))
        obs = hand.step()
    return np.array(hand.commands)


def test_policy_runs_through_a_hand_backend(trained_run, trial_dirs, hand):
    trial = read_trial(sorted(trial_dirs["sim"].glob("*.h5"))[0])
    pol = load_policy(trained_run.best, closed_loop_ratio=0.5)
    assert isinstance(pol, Controller) and pol.name == "policy"
    cmds = _loop(pol, ReplayHand(hand, trial), 30)
    assert cmds.shape == (30, 16) and np.isfinite(cmds).all()
    assert np.all(cmds >= hand.lower_rad - 1e-9) and np.all(cmds <= hand.upper_rad + 1e-9)
    assert np.ptp(cmds, axis=0).max() > 0  # it reacts over time
    # reset -> the same episode again
    assert np.allclose(_loop(pol, ReplayHand(hand, trial), 30), cmds)
    # the first tick is fully observed (any ratio); later ticks mix prediction and observation
    open_loop = _loop(PolicyController(trained_run.best, closed_loop_ratio=0.0), ReplayHand(hand, trial), 30)
    assert np.allclose(open_loop[0], cmds[0], atol=1e-6)
    assert not np.allclose(open_loop[5:], cmds[5:], atol=1e-6)


def test_policy_equals_teacher_forced_model_at_ratio_zero(trained_run, trial_dirs, hand):
    import torch

    from twin.learn.checkpoint import load_trained
    from twin.learn.data import collate, sequence_from_trial

    trial = read_trial(sorted(trial_dirs["real"].glob("*.h5"))[0])
    cmds = _loop(PolicyController(trained_run.best, closed_loop_ratio=0.0, clip_to_limits=False),
                 ReplayHand(hand, trial), 20)
    model, norm, _ = load_trained(trained_run.best)
    b = collate([sequence_from_trial(trial, hand)], norm)
    with torch.no_grad():
        out = model.forward_sequence(torch.from_numpy(b.tactile), torch.from_numpy(b.joint))
    ref = norm.inverse("leader", out.leader[0, :20].double().numpy())
    assert np.allclose(cmds, ref, atol=1e-4)


def test_policy_module_does_not_import_pybullet():
    code = "import sys, twin.learn.policy, twin.learn.train; sys.exit(int('pybullet' in sys.modules))"
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


def test_exported_policy_is_small_fp16_and_acts_like_its_checkpoint(trained_run, trial_dirs, hand, tmp_path):
    import json

    import torch

    from twin.learn.checkpoint import export_policy, read_checkpoint

    path = export_policy(trained_run.best, tmp_path / "pol", {"data": "synthetic"})
    blob = read_checkpoint(path)
    assert all(v.dtype == torch.float16 for v in blob["model"].values() if v.is_floating_point())
    assert blob["optimizer"] == {} and path.stat().st_size < 0.6 * trained_run.best.stat().st_size
    card = json.loads((path.parent / "card.json").read_text())
    assert card["data"] == "synthetic" and card["step"] == blob["step"] and "[optim]" in card["training_config_toml"]
    trial = read_trial(sorted(trial_dirs["sim"].glob("*.h5"))[0])
    full = _loop(load_policy(trained_run.best), ReplayHand(hand, trial), 20)
    half = _loop(load_policy(path), ReplayHand(hand, trial), 20)
    assert np.abs(full - half).max() < 0.02  # rad: fp16 weights, fp32 arithmetic


def test_export_policy_names_a_bad_checkpoint(tmp_path):
    bad = tmp_path / "best.pt"
    bad.write_bytes(b"not a checkpoint")
    r = subprocess.run([sys.executable, "-m", "twin", "export-policy", str(bad), "--out", str(tmp_path / "o")],
                       capture_output=True, text=True)
    assert r.returncode == 2 and str(bad) in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "o" / "policy.pt").exists()


def test_the_shipped_policy_runs_without_a_checkpoint_argument(tmp_path):
    """`twin run --backend sim --controller policy` on a fresh clone: the shipped ViT-LSTM is used."""
    import json

    from twin.assets import shipped_policy
    from twin.learn.checkpoint import load_trained

    path = shipped_policy()
    model, _, blob = load_trained(path)
    card = json.loads((path.parent / "card.json").read_text())
    assert model.cfg.kind == "vit_lstm" and blob["step"] == card["step"] > 0
    assert path.stat().st_size < 5e6  # bytes: fp16, no optimiser state
    out = tmp_path / "p.h5"
    r = subprocess.run([sys.executable, "-m", "twin", "run", "--backend", "sim", "--controller", "policy",
                        "--ticks", "15", "--no-eval", "--out", str(out)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    meta = read_trial(out).meta
    assert meta.controller == "policy" and read_trial(out).n_ticks == 15
