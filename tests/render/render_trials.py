"""Small synthetic trials for the render tests (built here, written with the real writer)."""
from __future__ import annotations

import numpy as np

from twin.core.trial import SimState, Trial, TrialMeta

T_TICKS = 12
PRESSED = 100  # a server index on the index finger (display-grid cell known from the layout)
IDLE = 300     # a ring-finger taxel that stays at rest
MOVE_FROM = 6  # joints are constant for ticks < MOVE_FROM, then flex


def make_trial(hand, *, sim: bool = True, soft: bool = False, T: int = T_TICKS, seed: int = 0) -> Trial:
    rng = np.random.default_rng(seed)
    t = np.arange(T) / 20.0
    q = np.tile(hand.home_rad.astype(np.float32), (T, 1))
    ramp = np.clip(np.arange(T) - (MOVE_FROM - 1), 0, None).astype(np.float32) * 0.12
    for j in (1, 2, 5, 6, 9, 10, 13):
        q[:, j] = np.clip(q[:, j] + ramp, hand.lower_rad[j], hand.upper_rad[j])
    leader = q + 0.05
    counts = np.empty((T, 368, 3), np.uint16)
    counts[..., 0] = 32725
    counts[..., 1] = 32787
    counts[..., 2] = 36535
    counts += rng.integers(0, 3, size=counts.shape, dtype=np.uint16)  # a little sensor noise
    counts[3:, PRESSED, 2] += 2000   # ~1.46 N normal
    counts[3:, PRESSED, 0] += 300    # some shear
    meta = TrialMeta(domain="sim" if sim else "real", object="no_such_object_xyz", orientation_deg=30.0,
                     seed=seed, controller="test", control_hz=20.0, success={"dragged": True, "dropped": False})
    state = None
    if sim:
        pose = np.zeros((T, 7))
        pose[:, 0] = np.linspace(0.0, 0.03, T)
        pose[:, 2] = 0.025
        pose[:, 6] = 1.0
        table = np.zeros((T, 3), np.float32)
        nodes = None
        if soft:
            g = np.stack(np.meshgrid(*[np.linspace(-0.02, 0.02, 3)] * 3, indexing="ij"), -1).reshape(-1, 3)
            nodes = np.repeat(g[None], T, 0).astype(np.float32) + pose[:, None, :3].astype(np.float32)
            nodes[:, :, 2] *= np.linspace(1.0, 0.7, T, dtype=np.float32)[:, None]
        state = SimState(object_pose=pose, table_pos_m=table, object_nodes_m=nodes)
    return Trial(time_s=t, joint_pos_rad=q, joint_vel_rad_s=np.zeros_like(q), leader_rad=leader,
                 tactile_counts=counts, meta=meta, sim=state)
