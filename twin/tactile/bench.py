"""``twin bench`` section ``tactile``: emulation cost per sensor sample vs physics cost per control tick.

Both are measured in the same run on the same scene. The physics tick is ``SUBSTEPS`` physics
steps (here 240 Hz physics and a 20 Hz control tick, one sensor sample per tick, as in the paper logs; the
World sets its own ``substeps_per_tick``). The emulation is everything a sample costs: link
poses, contact query, field, transducer (all 368 taxels).

The demonstrator trials run twice with the same seed: the control loop as it is (the compiled
kernels of :mod:`twin.tactile.kernels` where available), then with the NumPy reference computing
every sample as well, right after the physics, and compared with the compiled sample.
"""
from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import os

import numpy as np
import pybullet as p

from twin.hand import load_hand
from twin.stdio import redirect_fd
from twin.tactile import kernels
from twin.tactile.field import BodyRef, ContactField
from twin.tactile.scenes import make_hand_scene, make_sphere, make_sponge, module_frame, only_collide_with, \
    write_box_vtk
from twin.tactile.transducer import Transducer, load_transducer

SUBSTEPS = 12  # 240 Hz physics, 20 Hz control tick = one 20 Hz sensor sample per tick


def _time(fn, n: int) -> float:
    fn()
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t0) / n


def _measure(cid: int, tick, warmup: int, n_phys: int, field: ContactField, tr, bodies, n_emu: int) -> dict:
    """Warm up, then time a physics tick and one emulated sample in the same scene; closes the client."""
    for _ in range(warmup):
        tick()
    phys = _time(tick, n_phys)
    emu = _time(lambda: tr.forward(field.compute(bodies), 0.0), n_emu)
    lit = int((field.compute(bodies)[:, 2] > 0).sum())
    p.disconnect(physicsClientId=cid)
    return {"physics_ms_per_tick": phys * 1e3, "emulation_ms_per_sample": emu * 1e3, "taxels_lit": lit}


def _rigid(spec, n_phys: int, n_emu: int) -> dict:
    sc = make_hand_scene(spec, q_rad=spec.home_rad)
    cid = sc.client_id
    c, nrm, _, _ = module_frame(sc, "10")
    s = make_sphere(cid, 0.006, c + nrm * 0.006, mass_kg=0.02)
    only_collide_with(sc, s, ["link_1.0"])
    field = ContactField(cid, sc.hand_id, sc.link_index, spec)
    tr = load_transducer(spec=spec, seed=0)
    bodies = [BodyRef(s, False, 0.8)]

    def tick():
        for _ in range(SUBSTEPS):
            pos = p.getBasePositionAndOrientation(s, physicsClientId=cid)[0]
            p.applyExternalForce(s, -1, list(-nrm * 2.0), list(pos), p.WORLD_FRAME, physicsClientId=cid)
            p.stepSimulation(physicsClientId=cid)

    return _measure(cid, tick, 30, n_phys, field, tr, bodies, n_emu)


def _soft(spec, n_phys: int, n_emu: int) -> dict:
    sc = make_hand_scene(spec, deformable=True, timestep_s=0.004)
    cid = sc.client_id
    c, nrm, _, _ = module_frame(sc, "10")
    with tempfile.TemporaryDirectory() as d:
        vtk = write_box_vtk(Path(d) / "sponge.vtk", (0.012, 0.025, 0.025), (3, 5, 5))
        with redirect_fd(1, os.devnull):  # loadSoftBody prints mesh statistics from C
            sp, model = make_sponge(cid, vtk, c + nrm * 0.0058, young_Pa=1000.0)
    nodes = np.array(p.getMeshData(sp, -1, flags=p.MESH_DATA_SIMULATION_MESH, physicsClientId=cid)[1])
    far = np.flatnonzero((nodes - c) @ nrm > ((nodes - c) @ nrm).max() - 1e-4)
    for k in far:
        p.createSoftBodyAnchor(sp, int(k), -1, -1, physicsClientId=cid)
    field = ContactField(cid, sc.hand_id, sc.link_index, spec)
    tr = load_transducer(spec=spec, seed=0)
    bodies = [BodyRef(sp, True, 0.8, model)]

    def tick():
        for _ in range(SUBSTEPS):
            p.stepSimulation(physicsClientId=cid)

    return _measure(cid, tick, 5, n_phys, field, tr, bodies, n_emu)


def _world_trial(object_name: str, n_ticks: int) -> dict:
    """The real trial scene: the sim backend driven by the scripted demonstrator; per tick, the
    physics (substeps_per_tick engine steps incl. the PD law) and one full sensor sample, timed apart.

    Two passes over the same trial (same seed): the control loop as it runs (the sample alone), then
    the same loop with the NumPy reference (field and transducer) computing each sample too, timed
    where it runs right after the physics, and compared with the compiled sample. The reference's
    array work evicts the caches the compiled sample uses, so timing both in one pass would charge
    the compiled path for the reference's traffic."""
    from twin.backends import make_backend
    from twin.orchestrate.tasks import make_controller

    out: dict = {}
    for with_ref in (False, True):
        with make_backend("sim") as b:
            obs = b.reset(seed=0, scene=object_name)
            ctrl = make_controller("demo", b.spec)
            ctrl.reset(b.metadata())
            w, sensor = b.world, b.sensor
            if with_ref:
                ref_field = ContactField(w.client_id, w.hand_id, w.link_index, b.spec, sensor.field.params,
                                         compiled=False)
                tr = sensor.transducer
                ref_tr = Transducer.from_params(tr.params, spec=b.spec, baseline=tr.baseline, seed=0)
                ref_tr.compiled = False
            phys = spent = 0.0
            worst = 0.0
            lit = 0
            for k in range(n_ticks):
                b.command(ctrl.act(obs))
                t0 = time.perf_counter()
                for _ in range(w.substeps_per_tick):
                    w.step_physics()
                t1 = time.perf_counter()
                phys += t1 - t0
                if with_ref:
                    ref_f = ref_field.compute(sensor._bodies())
                    ref_tr.sample(ref_f, w.time_s)
                    spent += time.perf_counter() - t1
                    sample = sensor.sample_now(w.time_s)
                    worst = max(worst, float(np.abs(sample.true_forces_N - ref_f).max()))
                else:
                    sample = sensor.sample_now(w.time_s)
                    spent += time.perf_counter() - t1
                    lit = max(lit, int((sample.forces_N[:, 2] > 0.01).sum()))
                obs = b.observe()
        name = "reference" if with_ref else "emulation"
        out[f"{name}_ms_per_sample"] = 1e3 * spent / n_ticks
        out[f"{name}_physics_ms_per_tick"] = 1e3 * phys / n_ticks
        if with_ref:
            out["max_field_diff_N"] = worst
        else:
            out["taxels_lit"] = lit
    out["physics_ms_per_tick"] = out.pop("emulation_physics_ms_per_tick")
    return out


def bench(quick: bool = False) -> dict:
    """Emulation ms per sample, physics ms per tick, and their ratio, for a rigid and a soft scene."""
    spec = load_hand()
    n_phys, n_emu = (20, 20) if quick else (100, 100)
    out: dict = {"substeps_per_tick": SUBSTEPS, "kernel": "numba" if kernels.enabled() else "numpy",
                 "kernel_warm_up_s": round(kernels.warm_up(), 3)}  # compile, or load from the disk cache
    for name, fn in (("rigid", _rigid), ("soft", _soft)):
        print(f"[bench] tactile {name} ...", file=sys.stderr, flush=True)
        r = fn(spec, n_phys if name == "rigid" else max(5, n_phys // 4), n_emu)
        out[f"{name}_physics_ms_per_tick"] = round(r["physics_ms_per_tick"], 3)
        out[f"{name}_emulation_ms_per_sample"] = round(r["emulation_ms_per_sample"], 3)
        out[f"{name}_ratio_emulation_per_physics_tick"] = round(r["emulation_ms_per_sample"] / r["physics_ms_per_tick"],
                                                                3)
        out[f"{name}_taxels_lit"] = r["taxels_lit"]
    for name, obj in (("trial_rigid", "corrugated_box"), ("trial_soft", "sponge")):
        print(f"[bench] tactile {name} ({obj}, demonstrator) ...", file=sys.stderr, flush=True)
        r = _world_trial(obj, 60 if quick else 300)
        out[f"{name}_physics_ms_per_tick"] = round(r["physics_ms_per_tick"], 3)
        out[f"{name}_emulation_ms_per_sample"] = round(r["emulation_ms_per_sample"], 3)
        out[f"{name}_ratio_emulation_per_physics_tick"] = round(r["emulation_ms_per_sample"] / r["physics_ms_per_tick"], 3)
        out[f"{name}_reference_ms_per_sample"] = round(r["reference_ms_per_sample"], 3)
        ref_ratio = r["reference_ms_per_sample"] / r["reference_physics_ms_per_tick"]
        out[f"{name}_ratio_reference_per_physics_tick"] = round(ref_ratio, 3)
        # per physics tick of each pass: the two passes ran apart
        out[f"{name}_speedup_vs_reference"] = round(ref_ratio / (r["emulation_ms_per_sample"]
                                                                 / r["physics_ms_per_tick"]), 2)
        out[f"{name}_max_field_diff_N"] = float(f"{r['max_field_diff_N']:.3g}")
        out[f"{name}_taxels_lit_max"] = r["taxels_lit"]
    out["target_ratio"] = 0.15
    out["goal_ratio"] = 0.05
    return out


if __name__ == "__main__":  # pragma: no cover
    print(bench(quick="--quick" in sys.argv))
