"""Short scripted finger motions (test and benchmark drivers; not a policy)."""
from __future__ import annotations

import numpy as np

from twin.hand import HandSpec


def press_and_sweep(spec: HandSpec, duration_s: float = 10.0, control_hz: float = 20.0, phase: float = 0.0) -> np.ndarray:
    """(K, 16) rad: fingers lift, press down onto the object and sweep sideways/inward, repeatedly.

    Flexion oscillates between straight (start pose) and fingertips pressing on the table/object
    (j1 1.0, j2 0.9, j3 0.7 rad) at 0.5 Hz while the abduction joints sweep ±0.35 rad at 0.25 Hz; the thumb closes
    and opens slowly.
    """
    t = np.arange(int(round(duration_s * control_hz))) / control_hz
    q = np.tile(spec.home_rad, (len(t), 1))
    s = 0.5 - 0.5 * np.cos(2 * np.pi * 0.5 * t + phase)
    sweep = 0.35 * np.sin(2 * np.pi * 0.25 * t + phase)
    for base in (0, 4, 8):
        q[:, base] = sweep
        q[:, base + 1] = -0.1 + 1.1 * s
        q[:, base + 2] = 0.9 * s
        q[:, base + 3] = 0.7 * s
    q[:, 12] = 0.3 + 0.5 * s
    q[:, 13] = 0.3 * s
    q[:, 14] = 0.4 * s
    q[:, 15] = 0.4 * s
    return spec.clip_joints(q)


def close_grasp(spec: HandSpec, duration_s: float = 2.0, control_hz: float = 20.0,
                start_rad: np.ndarray | None = None) -> np.ndarray:
    """(K, 16) rad: a ramp from ``start_rad`` (default home) to a power-grasp closure (fingers + thumb)."""
    start = spec.home_rad if start_rad is None else np.asarray(start_rad, dtype=float)
    k = int(round(duration_s * control_hz))
    a = np.linspace(0.0, 1.0, k)[:, None]
    closed = start.copy()
    for base in (0, 4, 8):
        closed[base:base + 4] = [0.0, 1.2, 1.2, 1.0]
    closed[12:16] = [1.3, 1.0, 1.2, 1.2]
    return spec.clip_joints(start + a * (closed - start))
