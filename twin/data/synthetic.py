"""Small synthetic trials for tests, benchmarks and the smoke training config (no physics, deterministic).

``synthetic_trial(n_ticks=40, seed=0)`` -> a ``Trial`` with the shapes and units of a recorded one and
some structure to learn: the leader joints (T, 16) rad are sinusoids around the home pose whose phase and
amplitude depend on the object and the orientation; the follower joints track the leader with a
first-order lag; the tactile counts (T, 368, 3) uint16 are a fixed per-taxel baseline (8000-12000 counts,
the same for every trial) plus a pressure that grows with the flexion of the taxel's finger (palm: all
fingers), so tactile is correlated with the joints. ``domain="real"`` adds a baseline offset and more
noise (a crude sim-to-real gap). A sim trial also has a sim state: a box dragged toward the hand on the
table and a few fingertip contacts.
"""
from __future__ import annotations

import zlib

import numpy as np

from twin.core.trial import N_JOINTS, N_TAXELS, ContactLog, SimState, Trial, TrialMeta
from twin.hand import HandSpec, load_hand
from twin.hand.spec import FINGER_JOINTS


def _stable(s: str) -> int:
    """A hash of ``s`` that is the same in every process (``hash`` of a str is salted)."""
    return zlib.crc32(s.encode())


def synthetic_trial(n_ticks: int = 40, *, seed: int = 0, object: str = "sponge", orientation_deg: float = 90.0,
                    domain: str = "sim", controller: str = "synthetic", control_hz: float = 20.0,
                    with_sim: bool = True, success: bool | None = None, spec: HandSpec | None = None) -> Trial:
    """A deterministic trial (same arguments -> same arrays) of ``n_ticks`` ticks at ``control_hz``.

    ``spec``: the hand (default ``load_hand()``); ``with_sim``: a sim trial gets a ``SimState`` (object pose
    (T, 7), table (T, 3), contacts on ``link_3.0_tip`` in the first 5 ticks); ``success``: the evaluator's
    verdict to record (``meta.success["success"]``), None for none. ``meta.params`` is ``{"synthetic": True}``.
    """
    spec = spec or load_hand()
    rng = np.random.default_rng(seed)
    T = int(n_ticks)
    t = np.arange(T) / control_hz
    ok = _stable(object) % 1000 / 1000.0
    phase = 2 * np.pi * (ok + orientation_deg / 360.0) + np.arange(N_JOINTS) * 0.4  # (16,)
    amp = 0.25 + 0.25 * ok
    freq = 0.4 + 0.2 * (orientation_deg / 180.0)
    span = spec.upper_rad - spec.lower_rad
    leader = spec.home_rad + amp * 0.5 * span * np.sin(2 * np.pi * freq * t[:, None] + phase)  # (T, 16)
    leader = spec.clip_joints(leader)
    joint = np.empty_like(leader)
    joint[0] = leader[0]
    for k in range(1, T):
        joint[k] = joint[k - 1] + 0.5 * (leader[k - 1] - joint[k - 1])
    joint += rng.normal(0, 0.002, joint.shape)

    base_rng = np.random.default_rng(12345)  # the same sensor baseline for every trial
    baseline = base_rng.uniform(8000, 12000, (N_TAXELS, 3))
    if domain == "real":
        baseline = baseline + 300.0
    flex = {f: np.clip(joint[:, list(j)][:, 1:].mean(1) - spec.home_rad[list(j)][1:].mean(), 0, None)
            for f, j in FINGER_JOINTS.items()}
    flex["palm"] = np.mean([flex[f] for f in FINGER_JOINTS], axis=0)
    fingers = np.asarray(spec.layout.finger).astype(str)
    press = np.zeros((T, N_TAXELS))
    for f, v in flex.items():
        press[:, fingers == f] = v[:, None]
    gain = base_rng.uniform(0.5, 1.5, (N_TAXELS,))
    counts = np.repeat(baseline[None], T, 0)
    counts[..., 2] += 4000.0 * press * gain
    counts[..., 0] += 600.0 * press * np.sin(phase[0]) * gain
    counts[..., 1] += 600.0 * press * np.cos(phase[0]) * gain
    counts += rng.normal(0, 8.0 if domain == "sim" else 25.0, counts.shape)
    counts = np.clip(np.rint(counts), 0, 65535).astype(np.uint16)
    vel = np.gradient(joint, 1.0 / control_hz, axis=0) if T > 1 else np.zeros_like(joint)

    sim = None
    if with_sim and domain == "sim":
        s = t / max(float(t[-1]) if T else 1.0, 1e-9)  # 0 -> 1 over the trial
        pose = np.zeros((T, 7))
        pose[:, 0] = 0.10 - 0.06 * s  # dragged from 10 cm to 4 cm (world x) toward the hand
        pose[:, 2] = 0.025  # a 5 cm box resting on the table top
        pose[:, 6] = 1.0
        M = min(T, 5)
        contacts = ContactLog(tick=np.arange(M, dtype=np.int32), link=np.zeros(M, np.int16),
                              position_m=np.zeros((M, 3), np.float32), normal=np.tile([1, 0, 0], (M, 1)).astype(np.float32),
                              normal_force_N=np.ones(M, np.float32), link_names=("link_3.0_tip",))
        sim = SimState(object_pose=pose, table_pos_m=np.zeros((T, 3), np.float32), contacts=contacts)
    meta = TrialMeta(domain=domain, object=object, orientation_deg=float(orientation_deg), seed=int(seed),
                     controller=controller, control_hz=control_hz, params={"synthetic": True},
                     success={} if success is None else {"success": bool(success)})
    return Trial(time_s=t, joint_pos_rad=joint.astype(np.float32), joint_vel_rad_s=vel.astype(np.float32),
                 leader_rad=leader.astype(np.float32), tactile_counts=counts, meta=meta, sim=sim,
                 wall_time_s=t.copy())
