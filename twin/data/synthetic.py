"""Small synthetic trials for tests, benchmarks and examples (no physics, deterministic).

``synthetic_trial(n_ticks=40, seed=0)`` -> a ``Trial`` with plausible shapes and units:
joints (T, 16) float32 rad, tactile (T, 368, 3) uint16 counts around a 1000-count baseline.
"""
from __future__ import annotations

import numpy as np

from twin.core.trial import N_JOINTS, N_TAXELS, ContactLog, SimState, Trial, TrialMeta


def synthetic_trial(n_ticks: int = 40, *, seed: int = 0, object: str = "sponge", orientation_deg: float = 90.0,
                    domain: str = "sim", controller: str = "demo", control_hz: float = 20.0,
                    with_sim: bool = True, success: bool | None = None) -> Trial:
    """A deterministic trial (same arguments -> same arrays)."""
    rng = np.random.default_rng(seed)
    T = int(n_ticks)
    t = np.arange(T, dtype=np.float64) / control_hz
    phase = rng.uniform(0, 2 * np.pi, N_JOINTS)
    leader = (0.4 + 0.3 * np.sin(t[:, None] * 0.8 + phase[None, :])).astype(np.float32)
    pos = (leader - 0.02 + 0.005 * rng.standard_normal((T, N_JOINTS))).astype(np.float32)
    vel = np.gradient(pos, axis=0).astype(np.float32) * control_hz if T > 1 else np.zeros((T, N_JOINTS), np.float32)
    tac = (1000 + rng.integers(-30, 30, size=(T, N_TAXELS, 3))).astype(np.uint16)
    sim = None
    if with_sim and domain == "sim":
        pose = np.zeros((T, 7))
        pose[:, 0] = 0.25 - 0.1 * t / max(t[-1] if T else 1.0, 1e-9)
        pose[:, 6] = 1.0
        M = min(T, 5)
        contacts = ContactLog(tick=np.arange(M, dtype=np.int32), link=np.zeros(M, np.int16),
                              position_m=np.zeros((M, 3), np.float32), normal=np.tile([1, 0, 0], (M, 1)).astype(np.float32),
                              normal_force_N=np.ones(M, np.float32), link_names=("link_3.0_tip",))
        sim = SimState(object_pose=pose, table_pos_m=np.zeros((T, 3), np.float32), contacts=contacts)
    ok = bool(rng.random() < 0.7) if success is None else bool(success)
    meta = TrialMeta(domain=domain, object=object, orientation_deg=float(orientation_deg), seed=int(seed),
                     controller=controller, control_hz=control_hz, params={"synthetic": True},
                     success={"success": ok})
    return Trial(time_s=t, joint_pos_rad=pos, joint_vel_rad_s=vel, leader_rad=leader, tactile_counts=tac,
                 meta=meta, sim=sim, wall_time_s=t.copy())
