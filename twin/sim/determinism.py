"""Determinism check as library code: run the same scene/seed/commands twice, compare trajectories."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from twin.sim.config import SceneConfig, WorldConfig
from twin.sim.world import World


@dataclass(frozen=True)
class DeterminismReport:
    """Result of :func:`check_determinism`: ``identical`` = bitwise equal; ``max_abs_diff`` over all
    (K, D) state samples; ``first_diverging_tick`` (-1 if none); ``n_ticks`` K; ``state_dim`` D."""

    identical: bool
    max_abs_diff: float
    first_diverging_tick: int
    n_ticks: int
    state_dim: int

    def ok(self, atol: float = 0.0) -> bool:
        return self.identical or self.max_abs_diff <= atol


def rollout(scene: SceneConfig, seed: int, commands: np.ndarray, config: WorldConfig | None = None,
            world=None) -> np.ndarray:
    """(K, D) float64 state trajectory (``World.state_vector`` after each control tick) for commands (K, 16) rad."""
    own = world is None
    w = world or World(config)
    try:
        w.reset(seed=seed, scene=scene)
        out = []
        for q in np.asarray(commands, dtype=float):
            w.set_leader_targets(q)
            w.step_control()
            out.append(w.state_vector())
        return np.stack(out)
    finally:
        if own:
            w.close()


def check_determinism(scene: SceneConfig, seed: int, commands: np.ndarray, config: WorldConfig | None = None,
                      fresh_worlds: bool = True) -> DeterminismReport:
    """Run ``commands`` (K, 16) twice from ``reset(seed=seed, scene=scene)`` and compare the full states.

    fresh_worlds: True = two separate World instances (new pybullet clients); False = one World reset twice.
    """
    commands = np.asarray(commands, dtype=float)
    if commands.ndim != 2 or commands.shape[1] != 16:
        raise ValueError(f"commands must be (K, 16), got {commands.shape}")
    if fresh_worlds:
        a = rollout(scene, seed, commands, config)
        b = rollout(scene, seed, commands, config)
    else:
        with World(config) as w:
            a = rollout(scene, seed, commands, world=w)
            b = rollout(scene, seed, commands, world=w)
    diff = np.abs(a - b)
    per_tick = diff.max(axis=1) if diff.size else np.zeros(0)
    bad = np.flatnonzero(~(a == b).all(axis=1))
    return DeterminismReport(identical=bool(np.array_equal(a, b)), max_abs_diff=float(diff.max()) if diff.size else 0.0,
                             first_diverging_tick=int(bad[0]) if bad.size else -1, n_ticks=len(commands),
                             state_dim=a.shape[1])
