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


def ref(body: int, friction: float = 0.8) -> BodyRef:
    """A rigid body's BodyRef."""
    return BodyRef(body, False, friction)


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


def pressed_sponge(scene, vtk_dir, module: str = "10", young_Pa: float = 1000.0, start_m: float = 0.015):
    """A 12 x 25 x 25 mm sponge above ``module`` whose far face is anchored to a pusher held by a fixed
    constraint at ``start_m`` along the module normal (move it with ``p.changeConstraint``).
    Returns (the sponge's BodyRef, constraint, start (3,) m, module normal (3,))."""
    from twin.tactile.scenes import make_sponge, module_frame, write_box_vtk

    cid = scene.client_id
    c, n, _, _ = module_frame(scene, module)
    vtk = write_box_vtk(vtk_dir / "sponge.vtk", (0.012, 0.025, 0.025), (3, 5, 5))
    sp, model = make_sponge(cid, vtk, c + n * 0.007, young_Pa=young_Pa)
    nodes = np.array(p.getMeshData(sp, -1, flags=p.MESH_DATA_SIMULATION_MESH, physicsClientId=cid)[1])
    far = np.flatnonzero((nodes - c) @ n > ((nodes - c) @ n).max() - 1e-4)
    col = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.001, 0.013, 0.013], physicsClientId=cid)
    start = c + n * start_m
    pusher = p.createMultiBody(0.1, col, basePosition=list(start), physicsClientId=cid)
    cst = p.createConstraint(pusher, -1, -1, -1, p.JOINT_FIXED, [0, 0, 0], [0, 0, 0], list(start), physicsClientId=cid)
    for k in far:
        p.createSoftBodyAnchor(sp, int(k), pusher, -1, physicsClientId=cid)
    return BodyRef(sp, True, 0.8, model), cst, start, n
