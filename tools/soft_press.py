"""Each shipped soft object pressed onto the hand with 1/3/5/10 N (``twin.tactile.scenes.measure_soft_press``),
read through the contact field: a Markdown table of the summed taxel normal against the applied load.

    python tools/soft_press.py [--refine 1 2] [--objects NAME ...] [--samples 60]

Per load: 240 engine steps to settle, then ``--samples`` field samples 5 steps apart; the table gives
their mean and standard deviation, the force the hand receives along the press (from the mesh), the lit
taxels (> 0.01 N) and the peak taxel.
"""
from __future__ import annotations

import argparse
import tempfile

from twin.hand import load_hand
from twin.sim.objects import list_objects, load_object_spec
from twin.tactile.scenes import measure_soft_press

LOADS_N = (1.0, 3.0, 5.0, 10.0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--refine", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--objects", nargs="+", default=[o for o in list_objects() if load_object_spec(o).soft])
    ap.add_argument("--samples", type=int, default=60)
    a = ap.parse_args()
    hand = load_hand()
    print("| object | mesh | load N | taxel sum N (sd) | error | hand N | lit | peak N |")
    print("|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as d:
        for name in a.objects:
            for r in a.refine:
                m = measure_soft_press(hand, load_object_spec(name), d, LOADS_N, refine=r, samples=a.samples)
                mesh = "shipped" if r == 1 else f"{r}x cells"
                for k, load in enumerate(LOADS_N):
                    s = m["taxels_N"][k]
                    print(f"| {name} | {mesh} | {load:g} | {s:.2f} ({m['taxels_sd_N'][k]:.2f}) | {100 * (s / load - 1):+.0f} % "
                          f"| {m['hand_N'][k]:.2f} | {m['lit'][k]:.0f} | {m['peak_N'][k]:.2f} |", flush=True)


if __name__ == "__main__":
    main()
