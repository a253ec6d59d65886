"""`twin bench` section ``sim``: ms per control tick and real-time factor, rigid vs soft scene,
with the physics-only cost (bare ``stepSimulation``) measured in the same run."""
from __future__ import annotations

import time

import numpy as np
import pybullet as p

from twin.sim.config import SceneConfig
from twin.sim.motions import press_and_sweep
from twin.sim.world import World


def _measure(world: World, scene: SceneConfig, ticks: int) -> dict:
    cmds = press_and_sweep(world.spec, ticks / world.control_hz)
    world.reset(seed=0, scene=scene)
    t0 = time.perf_counter()
    for q in cmds:
        world.set_leader_targets(q)
        world.step_control()
    full = (time.perf_counter() - t0) / len(cmds)
    # physics only: the same number of bare engine steps (torques held from the last tick)
    world.reset(seed=0, scene=scene)
    n = len(cmds) * world.substeps_per_tick
    t0 = time.perf_counter()
    for _ in range(n):
        p.stepSimulation(physicsClientId=world.client_id)
    phys = (time.perf_counter() - t0) / len(cmds)
    t0 = time.perf_counter()
    for _ in range(20):
        world.privileged_state()
    priv = (time.perf_counter() - t0) / 20
    nodes = world.soft_nodes()
    return {"ms_per_tick": round(full * 1e3, 3), "physics_only_ms_per_tick": round(phys * 1e3, 3),
            "pd_overhead_ratio": round(full / phys, 3), "real_time_factor": round((1 / world.control_hz) / full, 2),
            "ms_per_physics_step": round(full / world.substeps_per_tick * 1e3, 3),
            "privileged_state_ms": round(priv * 1e3, 3), "soft_nodes": 0 if nodes is None else int(len(nodes))}


def bench(quick: bool = False) -> dict:
    ticks = 40 if quick else 200
    out: dict = {}
    with World() as w:
        for label, obj in (("rigid", "corrugated_box"), ("soft", "sponge")):
            for k, v in _measure(w, SceneConfig(object=obj), ticks).items():
                out[f"{label}_{k}"] = v
        out["physics_hz"], out["control_hz"] = w.physics_hz, w.control_hz
        out["soft_engine_substeps"] = w.config.soft_substeps  # numSubSteps per physics step, soft scenes only
    out["soft_vs_rigid_tick_ratio"] = round(out["soft_ms_per_tick"] / out["rigid_ms_per_tick"], 2)
    out["ticks"] = ticks
    return out
