"""Soft sponge: indentation from the deformed mesh, series skin/object springs."""
from __future__ import annotations

import numpy as np
import pybullet as p
import pytest

from twin.tactile.field import BodyRef, ContactField, FieldParams
from twin.tactile.scenes import make_hand_scene

from _tactile_helpers import pressed_sponge

MODULE = "10"


@pytest.fixture(scope="module")
def sponge_run(hand, tmp_path_factory):
    """Press a 12 mm sponge onto module 10 in 0.2 mm steps; record forces of soft and rigid models."""
    sc = make_hand_scene(hand, deformable=True, timestep_s=0.004)
    cid = sc.client_id
    sp, cst, start, n = pressed_sponge(sc, tmp_path_factory.mktemp("sponge"), MODULE)
    soft = ContactField(cid, sc.hand_id, sc.link_index, hand)
    rigid = ContactField(cid, sc.hand_id, sc.link_index, hand)
    soft.capture_soft_rest(sp)
    rigid.capture_soft_rest(sp)
    idx = hand.layout.module_indices[MODULE]
    travel, f_soft, f_rigid, lit = [], [], [], []
    for k in range(16):
        p.changeConstraint(cst, list(start - n * k * 0.0002), maxForce=100, physicsClientId=cid)
        for _ in range(10):
            p.stepSimulation(physicsClientId=cid)
        a = soft.compute([BodyRef(sp, True, 300.0, 0.8)])
        b = rigid.compute([BodyRef(sp, True, float("inf"), 0.8)])  # same geometry, infinitely stiff object
        travel.append(k * 0.2e-3)
        f_soft.append(a[idx, 2].sum())
        f_rigid.append(b[idx, 2].sum())
        lit.append(int((a[idx, 2] > 0).sum()))
        outside = np.setdiff1d(np.arange(368), soft.link_taxels[sc.link_index["link_1.0"]])
        assert not a[outside].any()
    p.disconnect(physicsClientId=cid)
    return np.array(travel), np.array(f_soft), np.array(f_rigid), np.array(lit)


def test_soft_force_rises_monotonically(sponge_run):
    travel, f_soft, _, lit = sponge_run
    assert f_soft[0] == 0.0  # not yet touching (1 mm gap)
    pressed = f_soft > 0
    assert pressed.sum() >= 6
    fs = f_soft[pressed]
    assert (np.diff(fs) >= -0.02 * fs.max()).all()  # monotone up to solver jitter
    assert fs[-1] > 3 * fs[0]
    assert lit.max() == 16  # the sponge covers the whole module


def test_soft_below_rigid_at_same_indentation(sponge_run):
    _, f_soft, f_rigid, _ = sponge_run
    pressed = f_rigid > 0
    assert (f_soft[pressed] < f_rigid[pressed]).all()
    # series springs: k_eff / k_skin = 300 / (k_skin + 300)
    ks = FieldParams().skin_stiffness_N_per_m
    np.testing.assert_allclose(f_soft[pressed] / f_rigid[pressed], 300 / (ks + 300), rtol=1e-6)
