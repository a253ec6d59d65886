"""The compiled tactile kernels against the NumPy reference path (same state, sample by sample)."""
from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pybullet as p
import pytest

from twin.tactile import kernels
from twin.tactile.field import ContactField
from twin.tactile.scenes import make_box, make_sphere, module_frame, only_collide_with
from twin.tactile.transducer import Transducer, load_transducer

from _tactile_helpers import pressed_sponge, ref

pytestmark = pytest.mark.skipif(not kernels.enabled(), reason="numba is not installed")
MODULE = "10"


def _pair(scene, hand):
    a = ContactField(scene.client_id, scene.hand_id, scene.link_index, hand)
    b = ContactField(scene.client_id, scene.hand_id, scene.link_index, hand, compiled=False)
    assert a.compiled and not b.compiled
    return a, b


def _assert_same_state(a: ContactField, b: ContactField) -> None:
    for body, st in b._stick.items():
        np.testing.assert_array_equal(a._stick[body].active, st.active)
        on = st.active
        np.testing.assert_allclose(a._stick[body].anchor[on], st.anchor[on], atol=1e-12)


def _shape(cid: int, geom: int, pos, **kw) -> int:
    col = p.createCollisionShape(geom, physicsClientId=cid, **kw)
    body = p.createMultiBody(baseMass=0.03, baseCollisionShapeIndex=col, basePosition=list(map(float, pos)),
                             physicsClientId=cid)
    p.changeDynamics(body, -1, lateralFriction=0.7, physicsClientId=cid)
    return body


@pytest.mark.parametrize("kind,module,link", [("sphere", MODULE, "link_1.0"), ("box", MODULE, "link_1.0"),
                                               ("cylinder", MODULE, "link_1.0"), ("capsule", MODULE, "link_1.0"),
                                               ("box", "52", "palm_link")])
def test_compiled_field_equals_reference_pressing_and_sliding(rigid_scene, hand, kind, module, link):
    """Each analytic shape pressed, slid (slip and re-anchoring) and lifted on a module (a finger's, and
    the palm's, whose frame the kernel composes from the base pose): the compiled field and its
    stick-slip state equal the NumPy reference's to 1e-9 N / 1e-12 m on every sample."""
    sc, cid = rigid_scene, rigid_scene.client_id
    c, n, sx, sy = module_frame(sc, module)
    if kind == "sphere":
        body = make_sphere(cid, 0.005, c + n * 0.005, mass_kg=0.02, friction=0.7)
    elif kind == "box":
        body = make_box(cid, (0.002, 0.005, 0.005), c + n * 0.002, mass_kg=0.03, friction=0.7)
    elif kind == "cylinder":
        body = _shape(cid, p.GEOM_CYLINDER, c + n * 0.004, radius=0.004, height=0.012)
    else:
        body = _shape(cid, p.GEOM_CAPSULE, c + n * 0.004, radius=0.004, height=0.01)
    only_collide_with(sc, body, [link])
    slide, creep = (1.2, 0.1) if kind == "box" else (0.0, 0.0)  # the round shapes would roll away
    p.changeDynamics(body, -1, rollingFriction=0.05, spinningFriction=0.05, physicsClientId=cid)
    fast, slow = _pair(sc, hand)
    bodies = [ref(body, 0.7)]
    loaded = 0
    for i in range(120):
        lift = 90 <= i < 94  # leaves the skin for a while: the springs release
        f = n * 0.3 if lift else -n * (2.5 + 0.5 * np.sin(i / 7.0)) + sy * (slide if 30 <= i < 36 else creep)
        pos = p.getBasePositionAndOrientation(body, physicsClientId=cid)[0]
        p.applyExternalForce(body, -1, list(map(float, f)), list(pos), p.WORLD_FRAME, physicsClientId=cid)
        p.stepSimulation(physicsClientId=cid)
        got, want = fast.compute(bodies), slow.compute(bodies)
        np.testing.assert_allclose(got, want, atol=1e-9, rtol=0)
        _assert_same_state(fast, slow)
        loaded += int(want[:, 2].sum() > 0.5)
    assert loaded > 80


def test_compiled_field_equals_reference_in_a_box_trial():
    """The sim backend's box scene (object box and the table's lawn box on several links at once)
    under a press-and-sweep motion: compiled and reference fields agree sample by sample."""
    from twin.backends import make_backend
    from twin.sim.motions import press_and_sweep

    with make_backend("sim") as b:
        b.reset(seed=2, scene="corrugated_box")
        w = b.world
        assert b.sensor.field.compiled
        slow = ContactField(w.client_id, w.hand_id, w.link_index, b.spec, b.sensor.field.params, compiled=False)
        bodies = b.sensor._bodies()
        touched = 0
        for q in press_and_sweep(b.spec, duration_s=3.0):
            b.command(q)
            for _ in range(w.substeps_per_tick):
                w.step_physics()
            got, want = b.sensor.field.compute(bodies), slow.compute(bodies)
            np.testing.assert_allclose(got, want, atol=1e-9, rtol=0)
            touched += int((want[:, 2] > 0).sum() > 0)
        _assert_same_state(b.sensor.field, slow)
        assert touched > 5


def test_fused_sample_equals_the_field_then_the_transducer():
    """``ContactField.sample`` (field and transducer in one compiled call) gives exactly the field and
    the readings of ``compute()`` then ``Transducer.sample()``, and the NumPy reference's readings, sample
    by sample, in the sim backend's box scene under a press-and-sweep motion."""
    from twin.backends import make_backend
    from twin.sim.motions import press_and_sweep

    with make_backend("sim") as b:
        b.reset(seed=2, scene="corrugated_box")
        w, sensor = b.world, b.sensor
        fused, tr = sensor.field, sensor.transducer
        twin_field = ContactField(w.client_id, w.hand_id, w.link_index, b.spec, fused.params)
        ref_field = ContactField(w.client_id, w.hand_id, w.link_index, b.spec, fused.params, compiled=False)
        twin_tr, ref_tr = (Transducer.from_params(tr.params, spec=b.spec, baseline=tr.baseline, seed=3)
                           for _ in range(2))
        ref_tr.compiled = False
        tr.reset(seed=3)
        bodies = sensor._bodies()
        loaded = 0
        for q in press_and_sweep(b.spec, duration_s=3.0):
            b.command(q)
            for _ in range(w.substeps_per_tick):
                w.step_physics()
            f1, c1, n1 = fused.sample(bodies, tr, w.time_s)
            f2 = twin_field.compute(bodies)
            c2, n2 = twin_tr.sample(f2, w.time_s)
            f3 = ref_field.compute(bodies)
            c3, n3 = ref_tr.sample(f3, w.time_s)
            np.testing.assert_array_equal(f1, f2)
            np.testing.assert_array_equal(c1, c2)
            np.testing.assert_array_equal(n1, n2)
            np.testing.assert_allclose(f1, f3, atol=1e-9, rtol=0)
            np.testing.assert_array_equal(c1, c3)
            np.testing.assert_array_equal(n1, n3)
            loaded += int(f1[:, 2].sum() > 0)
        np.testing.assert_array_equal(tr.state.hyst, twin_tr.state.hyst)
        assert loaded > 5


def test_kernel_rotations_and_frames_are_the_fields():
    """The kernel's quaternion -> rotation is PyBullet's ``getMatrixFromQuaternion`` to the bit, and its
    frame composition is the field's double-precision ``_compose``."""
    from twin.tactile.field import _compose

    rng = np.random.default_rng(5)
    for q in rng.normal(size=(300, 4)):
        q = q / np.linalg.norm(q) * rng.uniform(0.999, 1.001)  # engine quaternions are unit to rounding
        assert kernels._rot9(*q) == p.getMatrixFromQuaternion(q.tolist())
    poses = rng.normal(size=(6, 7))
    frames = np.zeros((6, 8))
    frames[2:5, 0] = 1.0
    frames[2:5, 1:] = rng.normal(size=(3, 7))
    pos, rot = kernels._frames(poses, frames, 1)
    for r in range(1, 6):
        want_p, want_q = poses[r, :3].tolist(), poses[r, 3:].tolist()
        if frames[r, 0]:
            want_p, want_q = _compose(want_p, want_q, frames[r, 1:4].tolist(), frames[r, 4:].tolist())
        assert tuple(pos[r]) == tuple(want_p)
        assert tuple(rot[r]) == p.getMatrixFromQuaternion(want_q)


def test_winkler_depth_is_the_minimum_over_every_sorted_prefix():
    """The heap solve of the Winkler depth equals the reference's: (fq + cumsum(sorted gaps)) / m,
    minimised over every m, to the bit (ties, negative gaps, one gap, none)."""
    rng = np.random.default_rng(8)
    for trial in range(400):
        n = int(rng.integers(0, 300)) if trial > 3 else trial
        g = rng.normal(size=n) * 2e-3
        if trial % 3 == 0:
            g = np.round(g, 4)  # many ties
        fq = float(rng.uniform(0.0, 6e-3))
        csum, want = 0.0, 1e300
        for m, gm in enumerate(np.sort(g)):
            csum += gm
            want = min(want, (csum + fq) * (1.0 / (m + 1)))
        assert kernels._winkler_depth(g.copy(), n, fq) == want


def test_compiled_transducer_gives_the_reference_counts():
    """Loaded and unloaded samples, steady and irregular time steps, hysteresis: the compiled sample
    gives the same counts and newtons as the NumPy reference, and the same drift and play state."""
    fast, slow = load_transducer(seed=7), load_transducer(seed=7)
    slow.compiled = False
    rng = np.random.default_rng(3)
    t = 0.0
    for i in range(200):
        t += (0.05, 0.05, 0.013, 0.05, 0.0)[i % 5] if i > 80 else 0.05
        f = np.zeros((368, 3))
        if i % 4:
            idx = rng.choice(368, 30, replace=False)
            f[idx] = rng.normal(size=(30, 3)) * [0.3, 0.3, 2.0]
            f[idx, 2] = np.abs(f[idx, 2])
        c1, n1 = fast.sample(f, t)
        c2, n2 = slow.sample(f, t)
        np.testing.assert_array_equal(c1, c2)
        np.testing.assert_array_equal(n1, n2)
        np.testing.assert_array_equal(fast.state.drift, slow.state.drift)
        np.testing.assert_allclose(fast.state.hyst, slow.state.hyst, atol=1e-9, rtol=0)


@pytest.mark.parametrize("compiled", [True, False])
def test_an_unloaded_sample_is_a_sample_of_zero_forces(compiled):
    """``sample_unloaded`` (the field's path when nothing touches the skin) gives the readings and the
    play state of ``sample`` with an all-zero field, after loaded samples too (hysteresis released)."""
    fast, slow = load_transducer(seed=5), load_transducer(seed=5)
    fast.compiled = slow.compiled = compiled
    f = np.zeros((368, 3))
    f[100:130, 2] = 2.0
    f[100:130, 0] = 0.4
    t = 0.0
    for i in range(80):
        t += 0.05 if i % 7 else 0.031
        if i % 3 == 0:
            a, b = fast.sample(f * (1 + i % 5), t), slow.sample(f * (1 + i % 5), t)
        else:
            a, b = fast.sample_unloaded(t), slow.sample(np.zeros((368, 3)), t)
        np.testing.assert_array_equal(a[0], b[0])
        np.testing.assert_array_equal(a[1], b[1])
        np.testing.assert_array_equal(fast.state.hyst, slow.state.hyst)


@pytest.mark.parametrize("compiled", [True, False])
def test_readings_handed_out_are_never_overwritten(compiled):
    """The readings of a sample (rows of the transducer's block drawn ahead) keep their values through
    later samples: new blocks, a new steady step (the block predicted again) and irregular steps."""
    t_ = load_transducer(seed=2)
    t_.compiled = compiled
    f = np.zeros((368, 3))
    f[:16, 2] = 1.0
    kept, copies, t = [], [], 0.0
    for i in range(100):
        t += 0.05 if i < 40 else (0.02 if i % 9 else 0.007)
        c, n = t_.sample(f * (i % 2), t)
        kept.append((c, n))
        copies.append((c.copy(), n.copy()))
    for (c, n), (c0, n0) in zip(kept, copies):
        np.testing.assert_array_equal(c, c0)
        np.testing.assert_array_equal(n, n0)


def test_compiled_sample_is_deterministic_per_seed():
    a, b = load_transducer(seed=11), load_transducer(seed=11)
    f = np.zeros((368, 3))
    f[40:60, 2] = 1.5
    for k in range(40):
        np.testing.assert_array_equal(a.sample(f * (k % 3), 0.05 * k)[0], b.sample(f * (k % 3), 0.05 * k)[0])


def test_the_reference_path_can_be_selected():
    """``TWIN_TACTILE_KERNEL=numpy`` runs everything through the NumPy reference."""
    code = ("from twin.tactile import kernels; from twin.tactile.transducer import load_transducer; "
            "t = load_transducer(seed=0); print(kernels.enabled(), t._use_kernels())")
    env = dict(os.environ, TWIN_TACTILE_KERNEL="numpy")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]


def test_warm_up_compiles_every_kernel():
    assert kernels.warm_up() >= 0.0
    for fn in (kernels.rigid_field, kernels.transduce_sample, kernels.rigid_sample, kernels.predict_block,
               kernels.taxel_poses):
        assert fn.signatures, fn


def test_with_calibration_rebuilds_the_kernel_maps():
    t = load_transducer(seed=0)
    f = np.zeros((368, 3))
    f[:16, 2] = 1.0
    t.sample(f, 0.0)
    sens = np.full((368, 3), np.nan)
    sens[:16, 2] = 2.0 * t.nominal_sensitivity[:16, 2]
    t2 = t.with_calibration(sensitivity=sens)
    assert isinstance(t2, Transducer)
    ref_t = t.with_calibration(sensitivity=sens)
    ref_t.compiled = False
    t2.reset(seed=4)
    ref_t.reset(seed=4)
    np.testing.assert_array_equal(t2.sample(f, 0.05)[0], ref_t.sample(f, 0.05)[0])


def test_compiled_soft_field_equals_reference(hand, tmp_path):
    """A sponge pressed onto a module (compiled taxel poses, the soft contact forces and their patches):
    compiled and reference fields agree sample by sample."""
    from twin.tactile.scenes import make_hand_scene

    sc = make_hand_scene(hand, deformable=True, timestep_s=0.004)
    cid = sc.client_id
    sp, cst, start, n = pressed_sponge(sc, tmp_path, MODULE, start_m=0.0145)
    fast, slow = _pair(sc, hand)
    for a, b in zip(fast.taxel_world(), slow.taxel_world()):
        np.testing.assert_allclose(a, b, atol=1e-12)
    bodies = [sp]
    loaded = 0
    for k in range(14):
        p.changeConstraint(cst, list(start - n * k * 0.0002), maxForce=100, physicsClientId=cid)
        for _ in range(10):
            p.stepSimulation(physicsClientId=cid)
        got, want = fast.compute(bodies), slow.compute(bodies)
        np.testing.assert_allclose(got, want, atol=1e-9, rtol=0)
        loaded += int(want[:, 2].sum() > 1e-3)
    p.disconnect(physicsClientId=cid)
    assert loaded > 6


def test_compiled_soft_field_equals_reference_in_a_grasp():
    """The sponge trial: the demonstrator drags and pinches the FEM sponge, several links and contacts at
    once, the table under it; the compiled field equals the NumPy reference's on every tick to 1e-9 N,
    and it is zero while the sponge touches only the table."""
    from twin.backends import make_backend
    from twin.orchestrate.tasks import make_controller

    with make_backend("sim") as b:
        obs = b.reset(seed=3, scene="sponge")
        ctrl = make_controller("demo", b.spec)
        ctrl.reset(b.metadata())
        w, fast = b.world, b.sensor.field
        slow = ContactField(w.client_id, w.hand_id, w.link_index, b.spec, fast.params, compiled=False)
        assert fast.compiled
        bodies = b.sensor._bodies()
        assert sum(r.is_soft for r in bodies) == 1  # the sponge (and the rigid table)
        idle = links = 0
        for _ in range(260):
            b.command(ctrl.act(obs))
            for _ in range(w.substeps_per_tick):
                w.step_physics()
            got, want = fast.compute(bodies), slow.compute(bodies)
            np.testing.assert_allclose(got, want, atol=1e-9, rtol=0)
            if not want.any():
                idle += 1
            links = max(links, len({int(s) for s in fast.taxel_slot[want[:, 2] > 1e-3]}))
            obs = b.observe()
    assert idle > 20 and links >= 3
