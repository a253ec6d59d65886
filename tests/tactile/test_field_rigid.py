"""Rigid contacts: force conservation, spatial response, shear direction and friction cone."""
from __future__ import annotations

import numpy as np
import pybullet as p
import pytest

from twin.tactile.field import ContactField
from twin.tactile.scenes import link_pose, make_box, make_sphere, module_frame, only_collide_with
from twin.tactile.transducer import Transducer

from _tactile_helpers import push, ref, winkler_loads

MODULE = "10"  # index proximal, link_1.0, 4x4


def _grid(hand, vals):
    lay = hand.layout
    idx = lay.module_indices[MODULE]
    g = np.zeros((4, 4))
    g[lay.row[idx], lay.col[idx]] = vals
    return g


@pytest.mark.parametrize("force_N", [1.0, 3.0, 5.0])
def test_plate_force_is_conserved_and_lights_all_16(rigid_scene, field, hand, force_N):
    sc, cid = rigid_scene, rigid_scene.client_id
    c, n, sx, sy = module_frame(sc, MODULE)
    plate = make_box(cid, (0.002, 0.015, 0.015), c + n * 0.002, mass_kg=0.01)
    only_collide_with(sc, plate, ["link_1.0"])
    push(sc, plate, lambda i: -n * force_N, 120)
    out = field.compute([ref(plate)])
    idx = hand.layout.module_indices[MODULE]
    total = out[idx, 2].sum()
    assert abs(total - force_N) <= 0.15 * force_N
    assert (out[idx, 2] > 0.02 * force_N / 16).all()  # every taxel of the module responds
    assert abs(out[:, 2].sum() - total) < 1e-9  # nothing outside the module
    # evenly: a flat plate loads the 16 taxels within a factor 2 of each other
    assert out[idx, 2].max() < 2 * out[idx, 2].min()
    # end to end through the transducer (counts -> N): still within 15 %
    tr = Transducer.from_params(spec=hand, seed=0)
    est = tr.to_newtons(tr.forward(out, 0.0))
    assert abs(est[idx, 2].sum() - force_N) <= 0.15 * force_N
    assert (est[idx, 2] > 0).all()


def _sphere_press(sc, field, hand, row, col, force_N=2.0):
    cid = sc.client_id
    lay = hand.layout
    idx = lay.module_indices[MODULE]
    k = idx[(lay.row[idx] == row) & (lay.col[idx] == col)][0]
    pos, rot = link_pose(cid, sc.hand_id, sc.link_index["link_1.0"])
    tp, tn = rot @ lay.pos_m[k] + pos, rot @ lay.normal[k]
    s = make_sphere(cid, 0.004, tp + tn * 0.004, mass_kg=0.01)
    only_collide_with(sc, s, ["link_1.0"])
    push(sc, s, lambda i: -tn * force_N, 100)
    out = field.compute([ref(s)])
    p.removeBody(s, physicsClientId=cid)
    field.reset()
    return out, k


@pytest.mark.parametrize("row,col", [(1, 1), (2, 3)])
def test_sphere_peaks_under_it_and_decays(rigid_scene, field, hand, row, col):
    out, k = _sphere_press(rigid_scene, field, hand, row, col)
    idx = hand.layout.module_indices[MODULE]
    fz = out[idx, 2]
    assert idx[np.argmax(fz)] == k
    assert abs(fz.sum() - 2.0) < 0.3
    d = np.linalg.norm(hand.layout.pos_m[idx] - hand.layout.pos_m[k], axis=1)
    order = np.argsort(d, kind="stable")
    for a, b in zip(order[:-1], order[1:]):  # non-increasing with distance (equal distances may tie)
        if d[b] > d[a] + 1e-6:
            assert fz[b] <= fz[a] + 1e-9
    ring1 = (d > 1e-3) & (d < 5e-3)
    assert (fz[ring1] > 0).all() and fz[ring1].max() < 0.5 * fz.max()  # neighbours respond, less


def test_moving_the_sphere_moves_the_peak(rigid_scene, field, hand):
    a, ka = _sphere_press(rigid_scene, field, hand, 1, 1)
    b, kb = _sphere_press(rigid_scene, field, hand, 2, 2)
    assert ka != kb
    assert np.argmax(a[:, 2]) == ka and np.argmax(b[:, 2]) == kb


@pytest.mark.parametrize("axis", ["x", "-y"])
def test_slide_shear_follows_direction_within_cone(rigid_scene, field, hand, axis):
    sc, cid = rigid_scene, rigid_scene.client_id
    c, n, sx, sy = module_frame(sc, MODULE)
    direction = {"x": sx, "-y": -sy}[axis]
    mu_obj = 0.6
    blk = make_box(cid, (0.002, 0.004, 0.004), c + n * 0.002 - direction * 0.004, mass_kg=0.2, friction=mu_obj)
    only_collide_with(sc, blk, ["link_1.0"])
    fN, ft = 2.0, 0.8  # mu = 0.6 * 0.5 (skin) = 0.3 -> 0.6 N friction < 0.8 N: it slides
    push(sc, blk, lambda i: -n * fN, 40)
    field.compute([ref(blk, mu_obj)])
    x0 = np.array(p.getBasePositionAndOrientation(blk, physicsClientId=cid)[0])
    outs = []
    push(sc, blk, lambda i: -n * fN + direction * ft, 30, every=lambda i: outs.append(field.compute([ref(blk, mu_obj)])))
    x1 = np.array(p.getBasePositionAndOrientation(blk, physicsClientId=cid)[0])
    assert (x1 - x0) @ direction > 1e-3  # it did slide
    idx = hand.layout.module_indices[MODULE]
    mu = mu_obj * field.taxel_friction
    want = {"x": np.array([1.0, 0.0]), "-y": np.array([0.0, -1.0])}[axis]
    for out in outs[5:]:
        shear = out[:, :2]
        mag = np.linalg.norm(shear, axis=1)
        assert (mag <= mu * out[:, 2] + 1e-9).all()  # friction cone at every taxel
        loaded = idx[out[idx, 2] > 0.05]
        assert len(loaded) > 0
        assert (shear[loaded] @ want > 0.7 * mag[loaded]).all()  # along the slide direction
        assert shear[loaded].sum(axis=0) @ want > 0.5 * mu_obj * 0.5 * out[idx, 2].sum()


def test_stick_spring_reanchors_and_releases(rigid_scene, field, hand):
    """Sticking under a small tangential load: shear follows the load; lifting releases the spring."""
    sc, cid = rigid_scene, rigid_scene.client_id
    c, n, sx, sy = module_frame(sc, MODULE)
    blk = make_box(cid, (0.002, 0.005, 0.005), c + n * 0.002, mass_kg=0.01, friction=1.0)
    only_collide_with(sc, blk, ["link_1.0"])
    push(sc, blk, lambda i: -n * 2.0 + sx * 0.3, 80)
    out = field.compute([ref(blk, 1.0)])
    assert out[:, 0].sum() == pytest.approx(0.3, rel=0.3)
    p.resetBasePositionAndOrientation(blk, list(c + n * 0.02), [0, 0, 0, 1], physicsClientId=cid)
    p.stepSimulation(physicsClientId=cid)
    out = field.compute([ref(blk, 1.0)])
    assert not out.any()
    assert not field._stick[blk].active.any()


def test_winkler_conserves_and_matches_bruteforce():
    rng = np.random.default_rng(0)
    for _ in range(20):
        g = rng.uniform(0, 2e-3, size=12)
        F = rng.uniform(0.1, 5)
        loads = winkler_loads(g, F, 5000.0)
        assert loads.sum() == pytest.approx(F)
        # brute force: bisection on the depth
        lo, hi = 0.0, 1.0
        for _ in range(200):
            mid = (lo + hi) / 2
            if (5000.0 * np.maximum(0, mid - (g - g.min()))).sum() > F:
                hi = mid
            else:
                lo = mid
        np.testing.assert_allclose(loads, 5000.0 * np.maximum(0, lo - (g - g.min())), atol=1e-6)


def test_vectorised_taxel_world_matches_per_taxel(rigid_scene, field, hand):
    """The batched gather of link poses equals a per-taxel computation, for all 368 taxels."""
    q = np.linspace(0.1, 0.6, 16)
    from twin.tactile.scenes import set_hand_pose

    set_hand_pose(rigid_scene, q)
    P, Fr = field.taxel_world()
    assert P.shape == (368, 3) and Fr.shape == (368, 3, 3)
    lay = hand.layout
    for i in range(0, 368, 7):
        pos, rot = link_pose(rigid_scene.client_id, rigid_scene.hand_id, rigid_scene.link_index[str(lay.link[i])])
        np.testing.assert_allclose(P[i], rot @ lay.pos_m[i] + pos, atol=1e-6)  # float32 quaternions
        np.testing.assert_allclose(Fr[i][:, 2], rot @ lay.normal[i], atol=1e-6)
    # pre-gathered indices cover every taxel exactly once
    allidx = np.sort(np.concatenate(list(field.link_taxels.values())))
    np.testing.assert_array_equal(allidx, np.arange(368))


def test_two_bodies_sum(rigid_scene, field, hand):
    """compute over several bodies = the sum of separate computations (batched equivalence)."""
    sc, cid = rigid_scene, rigid_scene.client_id
    bodies = []
    for m, link in (("10", "link_1.0"), ("12", "link_2.0")):
        c, n, _, _ = module_frame(sc, m)
        b = make_box(cid, (0.002, 0.01, 0.01), c + n * 0.002, mass_kg=0.01)
        only_collide_with(sc, b, [link])
        bodies.append((b, n))
    for _ in range(80):
        for b, n in bodies:
            pos = p.getBasePositionAndOrientation(b, physicsClientId=cid)[0]
            p.applyExternalForce(b, -1, list(-n * 1.5), list(pos), p.WORLD_FRAME, physicsClientId=cid)
        p.stepSimulation(physicsClientId=cid)
    both = field.compute([ref(b) for b, _ in bodies])
    f2 = ContactField(cid, sc.hand_id, sc.link_index, hand)
    sep = f2.compute([ref(bodies[0][0])]) + f2.compute([ref(bodies[1][0])])
    np.testing.assert_allclose(both, sep, atol=1e-12)
    assert both[hand.layout.module_indices["10"], 2].sum() == pytest.approx(1.5, rel=0.15)
    assert both[hand.layout.module_indices["12"], 2].sum() == pytest.approx(1.5, rel=0.15)


def test_batched_rigid_field_equals_per_link_reference():
    """The vectorised rigid field (all touched links at once) equals the per-link reference loop."""
    from twin.backends import make_backend
    from twin.sim.motions import press_and_sweep
    from twin.tactile.sensor import world_bodies

    with make_backend("sim") as b:
        b.reset(seed=1, scene="corrugated_box")
        f = b.sensor.field
        cmds = press_and_sweep(b.spec, duration_s=4.0)
        checked = touched = 0
        for k, q in enumerate(cmds):
            b.command(q)
            b.step()
            if k % 4:
                continue
            P, Fr = f.taxel_world()
            for br in world_bodies(b.world):
                a_fn, a_ft = f._rigid_normal(br)
                r_fn, r_ft = rigid_normal_reference(f, br, P, Fr)
                np.testing.assert_allclose(a_fn, r_fn, atol=1e-12)
                np.testing.assert_allclose(a_ft, r_ft, atol=1e-12)
                checked += 1
                touched += int(r_fn.sum() > 0)
        assert checked > 20 and touched > 5


def rigid_normal_reference(self, b, P, Fr, cps=None):
    """Per-link reference loop of ContactField._rigid_normal (``self`` is the field)."""
    fn = np.zeros(self.n)
    ft = np.zeros((self.n, 3))
    if cps is None:
        cps = p.getContactPoints(self.hand, b.body_id, physicsClientId=self.cid)
    if not cps:
        return fn, ft
    arr = np.array([(cp[3], *cp[5], *cp[7], cp[9], cp[10], *cp[11], cp[12], *cp[13]) for cp in cps])
    link, pa, nb = arr[:, 0].astype(int), arr[:, 1:4], arr[:, 4:7]
    force = arr[:, 7:8] * nb + arr[:, 8:9] * arr[:, 9:12] + arr[:, 12:13] * arr[:, 13:16]  # on the hand
    prm = self.params
    touched = [int(l) for l in np.unique(link) if int(l) in self.link_taxels]
    if not touched:
        return fn, ft
    # each taxel's cell points (FieldParams.cell_samples): P + c (ox sx + oy sy), (368, Q, 3)
    off = self._cell_off
    Q = len(off)
    Pq = P[:, None, :] + self.cell_m[:, None, None] * (off[None, :, 0, None] * Fr[:, None, :, 0]
                                                        + off[None, :, 1, None] * Fr[:, None, :, 1])
    # signed distances of every touched link's cell points to the body in one vectorised call
    idx_all = np.concatenate([self.link_taxels[l] for l in touched])
    gaps_all = self._sdf(b.body_id, Pq[idx_all].reshape(-1, 3))
    offsets = Q * np.cumsum([0] + [len(self.link_taxels[l]) for l in touched])
    for k, l in enumerate(touched):
        idx = self.link_taxels[l]
        sel = link == l
        Fl = force[sel].sum(axis=0)
        Fn = float(arr[sel, 7].sum())
        if Fn <= 0 and not np.any(Fl):
            continue
        n_c = -nb[sel].mean(axis=0)  # outward from the hand into the object
        n_c /= max(np.linalg.norm(n_c), 1e-12)
        gaps = None if gaps_all is None else gaps_all[offsets[k]:offsets[k + 1]]
        if gaps is None:  # paraboloid around the nearest contact point
            rel = Pq[idx].reshape(-1, 3)[:, None, :] - pa[sel][None, :, :]
            along = rel @ n_c
            lat2 = (rel ** 2).sum(-1) - along ** 2
            gaps = (-along + lat2 / (2 * prm.fallback_radius_m)).min(axis=1)
        normals = Fr[idx, :, 2]
        facing = np.repeat(normals @ n_c, Q)
        gaps = np.where(facing > 0.2, gaps, np.inf)
        near = gaps - gaps.min() <= prm.contact_range_m
        if not near.any():
            continue
        loads = np.zeros(len(idx) * Q)  # each cell point a spring of k / Q
        loads[near] = winkler_loads(gaps[near], max(Fn, 0.0), prm.skin_stiffness_N_per_m / Q)
        loads = self.spread[l] @ loads.reshape(len(idx), Q).sum(axis=1)
        fn[idx] += loads
        if prm.engine_shear and Fn > 0:
            w = loads / loads.sum() if loads.sum() > 0 else loads
            ft[idx] += w[:, None] * Fl[None, :]
    return fn, ft



def _shear_reference(field, stick, b, P, Fr, fn, ft):
    """Per-body reference of the rigid stick-slip shear (``stick``: dict with 'active', 'anchor')."""
    prm = field.params
    touch_all = fn > prm.min_normal_N
    sub = np.flatnonzero(touch_all | stick["active"])
    out = np.zeros((field.n, 3))
    out[:, 2] = fn
    if len(sub) == 0:
        stick["active"] = touch_all
        return out
    touch = touch_all[sub]
    new = touch & ~stick["active"][sub]
    Ps, Frs, fts = P[sub], Fr[sub], ft[sub]
    anchor = stick["anchor"][sub]
    bp, R = field._body_pose(b.body_id)
    anchor[new] = (Ps[new] - bp) @ R
    normals = Frs[:, :, 2]
    d = anchor @ R.T + bp - Ps
    d -= (d * normals).sum(1, keepdims=True) * normals
    d[~touch] = 0.0
    et = fts - (fts * normals).sum(1, keepdims=True) * normals
    total = prm.shear_stiffness_N_per_m * d + et
    lim = b.friction * field.taxel_friction[sub] * fn[sub]
    mag = np.linalg.norm(total, axis=1)
    slip = touch & (mag > lim)
    total = total * np.where(slip, lim / np.maximum(mag, 1e-15), 1.0)[:, None]
    anchor[slip] = (Ps[slip] + (total - et)[slip] / prm.shear_stiffness_N_per_m - bp) @ R
    stick["anchor"][sub] = anchor
    stick["active"] = touch_all
    total[~touch] = 0.0
    comp = np.stack([(total * Frs[:, :, 0]).sum(1), (total * Frs[:, :, 1]).sum(1)], axis=1)
    if prm.engine_shear and prm.springs_redistribute:  # per link: the reading's net = the engine's force
        slot = field.taxel_slot[sub]
        for s_ in np.unique(slot):
            on = (slot == s_) & touch
            if not on.any():
                continue
            net = (total[on] - et[on]).sum(axis=0)  # world N
            w = fn[sub][on] / fn[sub][on].sum()
            comp[on] -= w[:, None] * np.stack([Frs[on, :, 0] @ net, Frs[on, :, 1] @ net], axis=1)
        mag = np.linalg.norm(comp, axis=1)
        comp *= np.where(mag > lim, lim / np.maximum(mag, 1e-300), 1.0)[:, None]
    out[sub, 0], out[sub, 1] = comp[:, 0], comp[:, 1]
    return out, int(slip.sum())


def test_batched_field_with_stick_slip_equals_per_body_reference(rigid_scene, field, hand):
    """compute() (all bodies in one pass, stacked stick state) = a per-body loop of the reference normal
    and stick-slip models, sample by sample, with two bodies on one link, sliding, sticking and lifting."""
    sc, cid = rigid_scene, rigid_scene.client_id
    c, n, sx, sy = module_frame(sc, MODULE)
    blk = make_box(cid, (0.002, 0.004, 0.004), c + n * 0.002 + sx * 0.003, mass_kg=0.05, friction=0.6)
    ball = make_sphere(cid, 0.004, c + n * 0.004 - sx * 0.006, mass_kg=0.01, friction=0.9)
    for body in (blk, ball):
        only_collide_with(sc, body, ["link_1.0"])
    bodies = [ref(blk, 0.6), ref(ball, 0.9)]
    sticks = {b.body_id: {"active": np.zeros(field.n, bool), "anchor": np.zeros((field.n, 3))} for b in bodies}
    slips = loaded = released = 0
    for i in range(140):
        lift = 100 <= i < 104  # the block leaves the skin for a while: its springs release
        fb = n * 1.0 if lift else -n * 2.0 + sy * (0.8 if 30 <= i < 42 else 0.1)  # stick, slide, stick
        for body, f in ((blk, fb), (ball, -n * (1.0 + 0.5 * np.sin(i / 6.0)))):
            pos = p.getBasePositionAndOrientation(body, physicsClientId=cid)[0]
            p.applyExternalForce(body, -1, list(map(float, f)), list(pos), p.WORLD_FRAME, physicsClientId=cid)
        p.stepSimulation(physicsClientId=cid)
        got = field.compute(bodies)
        want = np.zeros((field.n, 3))
        P, Fr = field.taxel_world()
        for b in bodies:
            fn, ft = rigid_normal_reference(field, b, P, Fr)
            res = _shear_reference(field, sticks[b.body_id], b, P, Fr, fn, ft)
            if isinstance(res, tuple):
                res, k = res
                slips += k
            want += res
        np.testing.assert_allclose(got, want, atol=1e-9)
        loaded += int((want[:, 2] > 0).sum() > 0)
        released += int(not sticks[blk]['active'].any())
        for b in bodies:
            np.testing.assert_array_equal(field._stick[b.body_id].active, sticks[b.body_id]["active"])
    assert loaded > 130 and slips > 20 and released > 0


def _table_like(sc, gap_m: float = 0.0005, half=(0.001, 0.015, 0.015)):
    """A World-style table in front of module 10: a fixed base without collision shape and a box on link 0,
    on a prismatic joint along the module normal (its face ``gap_m`` from the skin). Returns (body, n)."""
    from twin.tactile.scenes import quat_from_axes

    cid = sc.client_id
    c, n, sx, sy = module_frame(sc, MODULE)
    col = p.createCollisionShape(p.GEOM_BOX, halfExtents=list(half), physicsClientId=cid)
    body = p.createMultiBody(baseMass=0, basePosition=list(c + n * 0.02), baseOrientation=quat_from_axes(n, sx, sy),
                             linkMasses=[0.05], linkCollisionShapeIndices=[col], linkVisualShapeIndices=[-1],
                             linkPositions=[[-0.02 + half[0] + gap_m, 0, 0]], linkOrientations=[[0, 0, 0, 1]],
                             linkInertialFramePositions=[[0, 0, 0]], linkInertialFrameOrientations=[[0, 0, 0, 1]],
                             linkParentIndices=[0], linkJointTypes=[p.JOINT_PRISMATIC], linkJointAxis=[[1, 0, 0]],
                             physicsClientId=cid)
    p.setJointMotorControl2(body, 0, p.VELOCITY_CONTROL, force=0, physicsClientId=cid)
    p.changeDynamics(body, 0, lateralFriction=0.8, physicsClientId=cid)
    for link in set(sc.link_index.values()):
        for own in (-1, 0):
            p.setCollisionFilterPair(sc.hand_id, body, link, own, int(link == sc.link_index["link_1.0"] and own == 0),
                                     physicsClientId=cid)
    return body, n


def test_table_box_on_link_0_gives_the_exact_distance(rigid_scene, field, hand):
    """The table's collision box lives on link 0 (its base has none): the field uses that box (exact signed
    distance, following the link when it moves along its joint) instead of the paraboloid fallback."""
    sc, cid = rigid_scene, rigid_scene.client_id
    body, n = _table_like(sc)
    shapes = field._shapes_of(body)
    assert len(shapes) == 1 and shapes[0].geom == p.GEOM_BOX
    idx = hand.layout.module_indices[MODULE]
    P, Fr = field.taxel_world()
    face = np.array(p.getLinkState(body, 0, computeForwardKinematics=1, physicsClientId=cid)[0]) - n * 0.001
    gaps = field._sdf(body, P[idx])
    np.testing.assert_allclose(gaps, (P[idx] - face) @ -n, atol=2e-5)  # plane of the face (module ~ flat)
    p.resetJointState(body, 0, 0.004, physicsClientId=cid)  # retract by 4 mm
    np.testing.assert_allclose(field._sdf(body, P[idx]), gaps + 0.004, atol=1e-9)
    p.resetJointState(body, 0, 0.0, physicsClientId=cid)
    # pressed onto the skin: a flat plate on link 0 loads the module evenly and conserves the force
    for _ in range(100):
        pos = p.getLinkState(body, 0, computeForwardKinematics=1, physicsClientId=cid)[0]
        p.applyExternalForce(body, 0, list(-n * 2.0), list(pos), p.WORLD_FRAME, physicsClientId=cid)
        p.stepSimulation(physicsClientId=cid)
    out = field.compute([ref(body)])
    assert out[idx, 2].sum() == pytest.approx(2.0, rel=0.15)
    assert (out[idx, 2] > 0).all() and out[idx, 2].max() < 2 * out[idx, 2].min()
    # the batched path equals the per-link reference with the same (exact) distance
    P, Fr = field.taxel_world()
    fn, ft = field._rigid_normal(ref(body))
    r_fn, r_ft = rigid_normal_reference(field, ref(body), P, Fr)
    np.testing.assert_allclose(fn, r_fn, atol=1e-12)
    np.testing.assert_allclose(ft, r_ft, atol=1e-12)
    np.testing.assert_allclose(out[:, 2], fn, atol=1e-12)


def test_mesh_body_uses_the_paraboloid_fallback_like_the_reference(rigid_scene, field, hand):
    """A mesh (no exact distance): the batched field's paraboloid fallback equals the per-link reference,
    two bodies (a mesh and a sphere) at once."""
    sc, cid = rigid_scene, rigid_scene.client_id
    c, n, sx, sy = module_frame(sc, MODULE)
    v = np.array([[x, y, z] for x in (-2e-3, 2e-3) for y in (-4e-3, 4e-3) for z in (-4e-3, 4e-3)])
    col = p.createCollisionShape(p.GEOM_MESH, vertices=v.tolist(), physicsClientId=cid)
    from twin.tactile.scenes import quat_from_axes

    mesh = p.createMultiBody(0.02, col, basePosition=list(c + n * 0.0021 + sx * 0.002),
                             baseOrientation=quat_from_axes(n, sx, sy), physicsClientId=cid)
    ball = make_sphere(cid, 0.004, c + n * 0.004 - sx * 0.006, mass_kg=0.01, friction=0.9)
    for body in (mesh, ball):
        only_collide_with(sc, body, ["link_1.0"])
    bodies = [ref(mesh, 0.7), ref(ball, 0.9)]
    assert field._sdf(mesh, np.zeros((1, 3))) is None
    checked = 0
    for i in range(60):
        for body in (mesh, ball):
            pos = p.getBasePositionAndOrientation(body, physicsClientId=cid)[0]
            p.applyExternalForce(body, -1, list(-n * 1.5), list(pos), p.WORLD_FRAME, physicsClientId=cid)
        p.stepSimulation(physicsClientId=cid)
        out = field.compute(bodies)
        P, Fr = field.taxel_world()
        want = np.zeros(field.n)
        for b in bodies:
            fn, ft = field._rigid_normal(b)
            r_fn, r_ft = rigid_normal_reference(field, b, P, Fr)
            np.testing.assert_allclose(fn, r_fn, atol=1e-12)
            np.testing.assert_allclose(ft, r_ft, atol=1e-12)
            want += fn
        np.testing.assert_allclose(out[:, 2], want, atol=1e-12)
        checked += int(want.sum() > 0.5)
    assert checked > 30


@pytest.mark.parametrize("redistribute", [True, False])
def test_no_net_shear_without_tangential_load(rigid_scene, hand, redistribute):
    """A plate pressed with 3 N and creeping at 0.76 mm/s with no tangential force (the engine reports
    none) reads no net shear: the stick springs only redistribute the engine's tangential force. With
    the springs adding to it, the creep winds them up to the friction cone."""
    from twin.tactile.field import FieldParams

    sc, cid = rigid_scene, rigid_scene.client_id
    c, n, sx, sy = module_frame(sc, MODULE)
    plate = make_box(cid, (0.002, 0.015, 0.015), c + n * 0.0025, mass_kg=0.05, friction=0.8)
    only_collide_with(sc, plate, ["link_1.0"])
    field = ContactField(cid, sc.hand_id, sc.link_index, hand, FieldParams(springs_redistribute=redistribute))
    idx = hand.layout.module_indices[MODULE]
    step = 0.76e-3 / 240  # m per physics step
    net, worst = [], []
    for i in range(240 * 3):
        pos, orn = p.getBasePositionAndOrientation(plate, physicsClientId=cid)
        if i > 120:
            p.resetBasePositionAndOrientation(plate, list(np.array(pos) + sx * step), orn, physicsClientId=cid)
            pos = p.getBasePositionAndOrientation(plate, physicsClientId=cid)[0]
        p.applyExternalForce(plate, -1, list(map(float, -n * 3.0)), list(pos), p.WORLD_FRAME, physicsClientId=cid)
        p.stepSimulation(physicsClientId=cid)
        if i % 12 == 0:
            out = field.compute([ref(plate, 0.8)])
            if i > 240:
                assert out[idx, 2].sum() == pytest.approx(3.0, rel=0.05)
                net.append(np.linalg.norm(out[idx, :2].sum(axis=0)))
                worst.append(np.linalg.norm(out[idx, :2], axis=1).max())
    if redistribute:
        assert max(net) < 0.01 and max(worst) < 0.01
    else:  # the springs' wound-up force: the friction cone (0.8 x 0.5 x 3 N)
        assert max(net) > 1.0


def test_the_pressed_patch_grows_with_the_load(hand):
    """A finger-sized sphere (8 mm radius) pressed on the middle of a 4 x 4 module: at 3 N it loads the
    four centre taxels, at 10 N the ring around them too (the skin's cells are loaded where the contact
    patch reaches into them); the force is conserved."""
    from twin.tactile.scenes import make_hand_scene

    lay = hand.layout
    idx = lay.module_indices[MODULE]
    lit = {}
    for force_N in (3.0, 10.0):
        sc = make_hand_scene(hand)
        cid = sc.client_id
        pos, rot = link_pose(cid, sc.hand_id, sc.link_index["link_1.0"])
        P = lay.pos_m[idx] @ rot.T + pos
        n = (lay.normal[idx] @ rot.T).mean(axis=0)
        n /= np.linalg.norm(n)
        s = make_sphere(cid, 0.008, P.mean(axis=0) + n * 0.008, mass_kg=0.05)
        only_collide_with(sc, s, ["link_1.0"])
        push(sc, s, lambda i: -n * force_N, 150)
        out = ContactField(cid, sc.hand_id, sc.link_index, hand).compute([ref(s)])
        p.disconnect(physicsClientId=cid)
        fz = out[idx, 2]
        assert fz.sum() == pytest.approx(force_N, rel=0.05)
        lit[force_N] = int((fz > 0.02 * fz.max()).sum())
    assert lit[3.0] == 4 and lit[10.0] > lit[3.0]
