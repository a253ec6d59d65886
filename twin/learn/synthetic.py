"""Synthetic trial sets on disk for the smoke training config, the tests and the bench (no physics).

The trials are ``twin.data.synthetic.synthetic_trial``'s: structured, so a model has something to learn
(tactile correlated with the joints, a sim-to-real gap between the domains).

``python -m twin.learn.synthetic OUT_DIR [--n 8] [--ticks 40]`` writes ``OUT_DIR/{sim,real}/*.h5``.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from twin.core.trial import write_trial
from twin.data.synthetic import synthetic_trial
from twin.hand import load_hand

OBJECTS = ("box", "petbottle_bag", "apple", "sponge")


def write_synthetic_set(spec, out_dir: str | Path, *, n: int = 8, n_ticks: int = 40, domain: str = "sim",
                        seed: int = 0, objects=OBJECTS, orientations=(45.0, 90.0, 135.0)) -> list[Path]:
    """Write ``n`` synthetic trials (objects and orientations cycled) to ``out_dir``; returns the paths."""
    out = Path(out_dir)
    paths = []
    for i in range(n):
        obj = objects[i % len(objects)]
        ori = orientations[(i // len(objects)) % len(orientations)]
        tr = synthetic_trial(n_ticks, spec=spec, object=obj, orientation_deg=ori, domain=domain, seed=seed + i)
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
