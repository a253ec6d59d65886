"""One controller object runs unchanged on `sim`, `replay` and `real` (emulated peers), and the three
recordings share one schema."""
from __future__ import annotations

import uuid

import h5py
import numpy as np

from twin.backends import make_backend
from twin.backends.emulators import AllegroEmulator, XelaServerEmulator
from twin.backends.real import CanConfig, RealConfig, XelaConfig
from twin.control.loop import run_episode
from twin.core.trial import read_trial, write_trial


class TouchReflex:
    """A backend-agnostic controller: slowly flex the fingers from the first observed pose and back off
    any finger whose taxels read more than 300 counts above their first sample (pure numpy)."""

    name = "touch_reflex"

    def __init__(self, spec):
        self.spec = spec
        self.base = None
        self.q0 = None
        self.t = 0

    def reset(self, info=None):
        self.base, self.q0, self.t = None, None, 0

    def act(self, obs):
        if self.base is None:
            self.base = obs.tactile_counts.astype(np.int32)
            self.q0 = obs.joint_pos_rad.copy()
        self.t += 1
        q = self.q0.copy()
        q[[1, 2, 5, 6, 9, 10]] += min(0.01 * self.t, 0.3)
        dz = obs.tactile_counts[:, 2].astype(np.int32) - self.base[:, 2]
        for finger, joints in self.spec.finger_joints.items():
            if finger != "thumb" and dz[self.spec.taxels_of_finger(finger)].max() > 300:
                q[list(joints)] = obs.joint_pos_rad[list(joints)]
        return self.spec.clip_joints(q)


def _schema(path):
    out = {}
    with h5py.File(path, "r") as f:
        def visit(name, obj):
            if isinstance(obj, h5py.Dataset) and not name.startswith("sim"):
                out[name] = (obj.dtype.str, obj.shape[1:])
        f.visititems(visit)
        attrs = set(f.attrs)
    return out, attrs


def test_one_controller_three_backends(tmp_path, hand, real_dir):
    ctrl = TouchReflex(hand)
    ticks = 30
    with make_backend("sim") as sim:
        sim_trial = run_episode(sim, ctrl, ticks, seed=0).trial
    p_sim = write_trial(sim_trial, tmp_path / "sim.h5")

    replay = make_backend("replay", trial=p_sim)
    rep_trial = run_episode(replay, ctrl).trial
    p_rep = write_trial(rep_trial, tmp_path / "replay.h5")

    ch = f"xb-{uuid.uuid4().hex[:8]}"
    emu = AllegroEmulator(ch, spec=hand, lockstep=True).start()  # its motion independent of the load
    xela = XelaServerEmulator(frame_paths=[real_dir / "XR23AHRCPP_frame.json"]).start()
    try:
        # a generous watchdog: this test is about one controller on three backends, and on a loaded 2-core CI
        # machine the in-process emulators were once starved past the 0.2 s limit (the watchdog has its own tests)
        cfg = RealConfig(can=CanConfig(interface="virtual", channel=ch), xela=XelaConfig(port=xela.port),
                         watchdog_s=0.5)
        with make_backend("real", config=cfg, spec=hand) as real:
            real_trial = run_episode(real, ctrl, ticks).trial
    finally:
        xela.stop()
        emu.stop()
    p_real = write_trial(real_trial, tmp_path / "real.h5")

    schemas = [_schema(p) for p in (p_sim, p_rep, p_real)]
    assert schemas[0] == schemas[1] == schemas[2]
    for p, n, domain in ((p_sim, ticks, "sim"), (p_rep, ticks, "sim"), (p_real, ticks, "real")):
        tr = read_trial(p)
        assert tr.n_ticks == n and tr.meta.domain == domain and tr.meta.controller == "touch_reflex"
    assert read_trial(p_sim).sim is not None and read_trial(p_real).sim is None
    # replay feeds the recorded observations, so the same controller reproduces the sim commands
    np.testing.assert_allclose(read_trial(p_rep).leader_rad, read_trial(p_sim).leader_rad, atol=1e-6)
    # on the real backend the emulated hand followed the flexion
    q = read_trial(p_real).joint_pos_rad
    assert q[-1, 1] - q[0, 1] > 0.05
