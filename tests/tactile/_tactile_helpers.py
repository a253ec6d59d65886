"""Helpers for the tactile tests (raw PyBullet)."""
from __future__ import annotations

import numpy as np
import pybullet as p

from twin.tactile.field import BodyRef


def push(scene, body: int, force_fn, steps: int, every=None) -> None:
    """Step ``steps`` times applying ``force_fn(i) -> (3,)`` world N at the body's COM."""
    cid = scene.client_id
    for i in range(steps):
        pos = p.getBasePositionAndOrientation(body, physicsClientId=cid)[0]
        p.applyExternalForce(body, -1, list(map(float, force_fn(i))), list(pos), p.WORLD_FRAME, physicsClientId=cid)
        p.stepSimulation(physicsClientId=cid)
        if every is not None:
            every(i)


def ref(body: int, friction: float = 0.8, soft: bool = False, k: float = float("inf")) -> BodyRef:
    return BodyRef(body, soft, k, friction)


# Reference Winkler skin (scalar; the field solves all segments at once and is checked against it)
def winkler_depth(gaps: np.ndarray, force: float, k: float) -> float:
    """Depth d0 with sum(k * max(0, d0 - gaps)) = force (gaps (n,) m, shifted so min = 0)."""
    g = np.sort(gaps)
    m = np.arange(1, len(g) + 1)
    d0 = (force / k + np.cumsum(g)) / m  # depth if the m smallest gaps are loaded
    nxt = np.append(g[1:], np.inf)
    ok = (d0 > g) & (d0 <= nxt)
    return float(d0[np.argmax(ok)] if ok.any() else d0[-1])


def winkler_loads(gaps: np.ndarray, force: float, k: float) -> np.ndarray:
    """Per-taxel loads (n,) N of a Winkler skin pressed by ``force`` N with surface gaps (n,) m."""
    if force <= 0 or len(gaps) == 0:
        return np.zeros_like(gaps)
    g = gaps - gaps.min()
    d0 = winkler_depth(g, force, k)
    load = k * np.maximum(0.0, d0 - g)
    s = load.sum()
    return load * (force / s) if s > 0 else load
