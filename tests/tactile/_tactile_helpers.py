"""Helpers for the tactile tests (raw PyBullet)."""
from __future__ import annotations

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
