"""Each shipped soft object pressed onto the hand with 1/3/5/10 N (``twin.tactile.scenes.soft_press_rig``),
read through the contact field: a Markdown table of the summed taxel normal against the applied load.

    python tools/soft_press.py [--refine 1 2] [--objects NAME ...] [--samples 60]

Per load: 240 engine steps to settle, then ``--samples`` field samples 5 steps apart; the table gives
their mean and standard deviation, the force the hand receives along the press (from the mesh), the lit
taxels (> 0.01 N) and the peak taxel.
"""
from __future__ import annotations

import argparse
import tempfile

import numpy as np
import pybullet as p

from twin.hand import load_hand
from twin.sim.objects import list_objects, load_object_spec
from twin.tactile.field import ContactField
from twin.tactile.scenes import soft_press_rig

LOADS_N = (1.0, 3.0, 5.0, 10.0)


def press(hand, name: str, refine: int, samples: int, vtk_dir: str) -> list[tuple]:
    rig = soft_press_rig(hand, load_object_spec(name), vtk_dir, refine=refine)
    sc = rig.scene
    field = ContactField(sc.client_id, sc.hand_id, sc.link_index, hand)
    rig.step(120)
    rows = []
    for load in LOADS_N:
        rig.set_load(load)
        rig.step(240)
        s, h, lit, peak = [], [], [], []
        for _ in range(samples):
            rig.step(5)
            f = field.compute([rig.ref])
            s.append(f[:, 2].sum())
            h.append(sum(c[4] @ rig.normal for c in field.soft_contact_forces(rig.ref) if c[0] == sc.hand_id))
            lit.append((f[:, 2] > 0.01).sum())
            peak.append(f[:, 2].max())
        rows.append((name, refine, load, np.mean(s), np.std(s), np.mean(h), np.mean(lit), np.mean(peak)))
    p.disconnect(physicsClientId=sc.client_id)
    return rows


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
                for n, rf, load, s, sd, h, lit, peak in press(hand, name, r, a.samples, d):
                    mesh = "shipped" if rf == 1 else f"{rf}x cells"
                    print(f"| {n} | {mesh} | {load:g} | {s:.2f} ({sd:.2f}) | {100 * (s / load - 1):+.0f} % | {h:.2f} "
                          f"| {lit:.0f} | {peak:.2f} |", flush=True)


if __name__ == "__main__":
    main()
