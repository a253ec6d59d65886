"""Soft (FEM) objects: contact forces from the deformed mesh, and their Hertz patch on the skin."""
from __future__ import annotations

import numpy as np
import pybullet as p
import pytest

from twin.sim.objects import load_object_spec
from twin.tactile.field import BodyRef, ContactField, FieldParams
from twin.tactile.scenes import measure_soft_press, soft_press_rig, write_box_vtk
from twin.tactile.soft import SoftBodyModel, hertz_radius_m, object_model, read_vtk_tets, share_nodes

LOADS_N = (1.0, 3.0, 5.0)


def _perturbed(model_nodes: np.ndarray, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    rot = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    if np.linalg.det(rot) < 0:
        rot[:, 0] *= -1
    return model_nodes @ rot.T + rng.normal(size=3) + rng.normal(size=model_nodes.shape) * 0.003


def test_node_forces_are_minus_the_gradient_of_the_engine_energy():
    spec = load_object_spec("sponge")
    m = object_model(spec)
    X = spec.tet_mesh().nodes
    assert np.abs(m.node_forces(X)).max() < 1e-12  # no force at rest
    x = _perturbed(X, 0)
    f = m.node_forces(x)
    assert np.abs(f.sum(axis=0)).max() < 1e-12  # internal forces
    grad = np.zeros_like(x)
    h = 1e-7
    for i in range(len(x)):
        for k in range(3):
            xp, xm = x.copy(), x.copy()
            xp[i, k] += h
            xm[i, k] -= h
            grad[i, k] = (m.energy_J(xp) - m.energy_J(xm)) / (2 * h)
    np.testing.assert_allclose(f, -grad, atol=1e-6 * np.abs(f).max())


def test_forces_rotate_with_the_body():
    spec = load_object_spec("pet_bottle_bag")
    m = object_model(spec)
    x = _perturbed(spec.tet_mesh().nodes, 1)
    rot = np.linalg.qr(np.random.default_rng(2).normal(size=(3, 3)))[0]
    if np.linalg.det(rot) < 0:
        rot[:, 0] *= -1
    np.testing.assert_allclose(m.node_forces(x @ rot.T), m.node_forces(x) @ rot.T, atol=1e-12)


def test_model_from_the_vtk_file_matches_the_mesh(tmp_path):
    vtk = write_box_vtk(tmp_path / "b.vtk", (0.02, 0.03, 0.01), (2, 3, 1))
    nodes, tets = read_vtk_tets(vtk)
    a = SoftBodyModel.from_vtk(vtk, 1000.0, 2000.0, 0.01)
    b = SoftBodyModel.from_mesh(nodes, tets, 1000.0, 2000.0, 0.01)
    np.testing.assert_array_equal(a.dm_inv, b.dm_inv)
    assert a.n_nodes == len(nodes) == 4 * 3 * 2
    (tmp_path / "bad.vtk").write_text("not a mesh")
    with pytest.raises(ValueError, match="bad.vtk"):
        SoftBodyModel.from_vtk(tmp_path / "bad.vtk", 1000.0, 2000.0, 0.01)
    with pytest.raises(ValueError, match="mu_Pa"):
        SoftBodyModel.from_mesh(nodes, tets, 0.0, 2000.0, 0.01)


def test_nodes_go_to_their_nearest_contact():
    x = np.array([[0.0, 0, 0], [0.0, 0, 0.04], [0.1, 0, 0]])
    cps = np.array([[0.0, 0, -0.003], [0.0, 0, 0.043]])
    w = share_nodes(x, cps, reach_m=0.03)
    np.testing.assert_array_equal(w, [[1, 0, 0], [0, 1, 0]])  # the far node belongs to no contact


def test_hertz_patch_grows_with_load_and_softness():
    a1, a10 = hertz_radius_m(1.0, 0.01, 8000.0, 0.33), hertz_radius_m(10.0, 0.01, 8000.0, 0.33)
    assert a10 / a1 == pytest.approx(10 ** (1 / 3))
    assert hertz_radius_m(1.0, 0.01, 8e5, 0.33) < a1 / 4


def _press(hand, obj_name: str, tmp_path, refine: int = 1, loads=LOADS_N, samples: int = 60) -> dict:
    """``measure_soft_press`` of the shipped object: means over ``samples`` sensor samples per load."""
    return measure_soft_press(hand, load_object_spec(obj_name), tmp_path, loads, refine=refine, samples=samples)


@pytest.fixture(scope="module")
def sponge_press(hand, tmp_path_factory):
    return _press(hand, "sponge", tmp_path_factory.mktemp("sponge"))


@pytest.mark.parametrize("name", ["sponge", "pet_bottle_bag"])
def test_soft_press_reads_the_applied_load(hand, tmp_path, sponge_press, name):
    """The shipped mesh pressed onto the hand (the sponge lies on the palm, the long bag across the
    fingers) with 1/3/5 N: the force the hand receives and the summed taxel normal (means over 60
    samples), both within 15 % of the applied load, and the taxels carry their links' load."""
    r = sponge_press if name == "sponge" else _press(hand, name, tmp_path)
    loads = np.array(LOADS_N)
    np.testing.assert_allclose(r["hand_N"], loads, rtol=0.15)
    np.testing.assert_allclose(r["taxels_N"], loads, rtol=0.15)
    np.testing.assert_allclose(r["taxels_N"], r["sensored_N"], rtol=0.1)


def test_soft_patch_grows_with_the_load(sponge_press):
    lit, peak = sponge_press["lit"], sponge_press["peak_N"]
    assert lit[0] < lit[-1]
    assert (np.diff(peak) > 0).all()


def test_soft_reading_is_stable_under_mesh_refinement(hand, tmp_path, sponge_press):
    fine = _press(hand, "sponge", tmp_path, refine=2, samples=100)
    np.testing.assert_allclose(fine["hand_N"], sponge_press["hand_N"], rtol=0.2)


def test_soft_patch_is_wider_and_lower_than_a_rigid_one(hand, tmp_path):
    """The large soft ball against a rigid ball of its size pressed on the same palm with the same 3 N:
    the soft one lights more taxels with a lower peak."""
    soft = _press(hand, "large_ball", tmp_path, loads=(3.0,), samples=30)
    from twin.tactile.scenes import make_hand_scene, make_sphere

    sc = make_hand_scene(hand, q_rad=np.r_[np.zeros(12), 0.263, np.zeros(3)])
    cid = sc.client_id
    field = ContactField(cid, sc.hand_id, sc.link_index, hand)
    palm = field.link_taxels[-1]
    P, Fr = field.taxel_world()
    c, n = P[palm].mean(axis=0), Fr[palm, :, 2].mean(axis=0)
    n /= np.linalg.norm(n)
    r = load_object_spec("large_ball").size_m[0] / 2
    ball = make_sphere(cid, r, c + n * (r + 1e-4), mass_kg=0.05)
    for _ in range(240):
        pos = p.getBasePositionAndOrientation(ball, physicsClientId=cid)[0]
        p.applyExternalForce(ball, -1, list(-n * 3.0), list(pos), p.WORLD_FRAME, physicsClientId=cid)
        p.stepSimulation(physicsClientId=cid)
    f = field.compute([BodyRef(ball, False, 0.8)])
    p.disconnect(physicsClientId=cid)
    assert soft["lit"][0] > (f[palm, 2] > 0.01).sum()
    assert soft["peak_N"][0] < f[palm, 2].max()


def test_a_soft_body_without_its_model_is_an_error(hand, tmp_path):
    rig = soft_press_rig(hand, load_object_spec("sponge"), tmp_path)
    sc = rig.scene
    field = ContactField(sc.client_id, sc.hand_id, sc.link_index, hand)
    rig.set_load(1.0)
    rig.step(60)
    with pytest.raises(ValueError, match="SoftBodyModel"):
        field.compute([BodyRef(rig.ref.body_id, True, 0.8)])
    p.disconnect(physicsClientId=sc.client_id)


def test_field_params_validate_the_soft_fields():
    with pytest.raises(ValueError, match="soft_reach_edges"):
        FieldParams(soft_reach_edges=0.0).validate()
    with pytest.raises(ValueError, match="soft_min_facing"):
        FieldParams(soft_min_facing=2.0).validate()
