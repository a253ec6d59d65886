"""Synthetic-but-structured trials for tests, the bench and the smoke config (no physics).

Leader joints are sinusoids around the home pose whose phase and amplitude depend on the object and
the orientation; follower joints track the leader with a first-order lag; tactile counts are a fixed
per-taxel baseline plus a pressure that grows with the flexion of the taxel's finger (palm: all
fingers), so tactile is correlated with the joints. ``domain="real"`` adds a baseline offset and more
noise (a crude sim-to-real gap).

``python -m twin.learn.synthetic OUT_DIR [--n 8] [--ticks 40]`` writes ``OUT_DIR/{sim,real}/*.h5``.
"""
from __future__ import annotations

import argparse
import zlib
from pathlib import Path

import numpy as np

from twin.core.trial import Trial, TrialMeta, write_trial
from twin.hand import load_hand

OBJECTS = ("box", "petbottle_bag", "apple", "sponge")
FINGER_JOINTS = {"index": slice(0, 4), "middle": slice(4, 8), "ring": slice(8, 12), "thumb": slice(12, 16)}


def _stable(s: str) -> int:
    return zlib.crc32(s.encode())


def synthetic_trial(spec, *, n_ticks: int = 40, object: str = "box", orientation_deg: float = 90.0,
                    domain: str = "sim", seed: int = 0, control_hz: float = 20.0) -> Trial:
    """A structured Trial: joint_pos_rad/leader_rad (T, 16) rad, tactile_counts (T, 368, 3) uint16."""
    rng = np.random.default_rng(seed)
    T = int(n_ticks)
    t = np.arange(T) / control_hz
    ok = _stable(object) % 1000 / 1000.0
    phase = 2 * np.pi * (ok + orientation_deg / 360.0) + np.arange(16) * 0.4  # (16,)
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
    baseline = base_rng.uniform(8000, 12000, (368, 3))
    if domain == "real":
        baseline = baseline + 300.0
    flex = {f: np.clip(joint[:, sl][:, 1:].mean(1) - spec.home_rad[sl][1:].mean(), 0, None) for f, sl in FINGER_JOINTS.items()}
    flex["palm"] = np.mean([flex[f] for f in FINGER_JOINTS], axis=0)
    fingers = np.asarray(spec.layout.finger).astype(str)
    press = np.zeros((T, 368))
    for f, v in flex.items():
        press[:, fingers == f] = v[:, None]
    gain = base_rng.uniform(0.5, 1.5, (368,))
    counts = np.repeat(baseline[None], T, 0)
    counts[..., 2] += 4000.0 * press * gain
    counts[..., 0] += 600.0 * press * np.sin(phase[0]) * gain
    counts[..., 1] += 600.0 * press * np.cos(phase[0]) * gain
    counts += rng.normal(0, 8.0 if domain == "sim" else 25.0, counts.shape)
    counts = np.clip(np.rint(counts), 0, 65535).astype(np.uint16)
    vel = np.gradient(joint, 1.0 / control_hz, axis=0)
    meta = TrialMeta(domain=domain, object=object, orientation_deg=float(orientation_deg), seed=int(seed),
                     controller="synthetic", control_hz=control_hz)
    return Trial(time_s=t, joint_pos_rad=joint.astype(np.float32), joint_vel_rad_s=vel.astype(np.float32),
                 leader_rad=leader.astype(np.float32), tactile_counts=counts, meta=meta)


def write_synthetic_set(spec, out_dir: str | Path, *, n: int = 8, n_ticks: int = 40, domain: str = "sim",
                        seed: int = 0, objects=OBJECTS, orientations=(45.0, 90.0, 135.0)) -> list[Path]:
    """Write ``n`` synthetic trials (objects and orientations cycled) to ``out_dir``; returns the paths."""
    out = Path(out_dir)
    paths = []
    for i in range(n):
        obj = objects[i % len(objects)]
        ori = orientations[(i // len(objects)) % len(orientations)]
        tr = synthetic_trial(spec, n_ticks=n_ticks, object=obj, orientation_deg=ori, domain=domain, seed=seed + i)
        paths.append(write_trial(tr, out / f"{domain}_{i:03d}_{obj}_{int(ori)}.h5"))
    return paths


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m twin.learn.synthetic", description=__doc__.splitlines()[0])
    ap.add_argument("out_dir")
    ap.add_argument("--n", type=int, default=8, help="trials per domain")
    ap.add_argument("--ticks", type=int, default=40)
    args = ap.parse_args(argv)
    spec = load_hand()
    for k, dom in enumerate(("sim", "real")):
        ps = write_synthetic_set(spec, Path(args.out_dir) / dom, n=args.n, n_ticks=args.ticks, domain=dom, seed=1000 * k)
        print(f"{len(ps)} {dom} trials -> {Path(args.out_dir) / dom}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
