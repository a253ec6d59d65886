"""The optional left hand: the right hand mirrored through the palm's x-z plane."""
from __future__ import annotations

import json

import numpy as np
import pybullet as pb
import pytest

from twin.hand import load_hand
from twin.hand.kinematics import kinematics

M = np.diag([1.0, -1.0, 1.0])


@pytest.fixture(scope="module")
def left():
    return load_hand(variant="uskin_4mm_left")


def test_left_fk_mirrors_right(hand, left):
    kr, kl = kinematics(hand), kinematics(left)
    rng = np.random.default_rng(0)
    for _ in range(200):
        q = rng.uniform(hand.lower_rad, hand.upper_rad)
        tr, tl = kr.fk(q), kl.fk(q)
        for link, (R, p) in tr.items():
            np.testing.assert_allclose(tl[link][1], M @ p, atol=1e-9)
            np.testing.assert_allclose(tl[link][0], M @ R @ M, atol=1e-9)


def test_left_taxels_mirror_right_and_lie_on_the_left_links(hand, left):
    from test_layout import _collision_meshes  # same surface check as the right hand

    np.testing.assert_allclose(left.layout.pos_m, hand.layout.pos_m @ M)
    np.testing.assert_allclose(left.layout.normal, hand.layout.normal @ M)
    assert np.all(np.linalg.det(left.layout.frames) > 0)
    meshes = _collision_meshes(left.urdf_path)
    import trimesh

    for i in range(0, 368, 7):
        ms = meshes[left.layout.link[i]]
        p, n = left.layout.pos_m[i], left.layout.normal[i]
        d = min(abs(float(trimesh.proximity.signed_distance(m, [p])[0])) for m in ms)
        assert d <= 5e-4 and not any(m.contains([p + 1e-3 * n])[0] for m in ms)


def test_left_urdf_loads_and_real_left_frame_round_trips(left, real_dir):
    cid = pb.connect(pb.DIRECT)
    try:
        body = pb.loadURDF(str(left.urdf_path), useFixedBase=True, physicsClientId=cid)
        assert pb.getNumJoints(body, physicsClientId=cid) == 20
    finally:
        pb.disconnect(cid)
    doc = json.loads((real_dir / "XR23AHLCPP_frame.json").read_text(), strict=False)
    ints = np.array(doc["1"]["integer"], dtype=np.uint16)
    tax = left.taxels_from_flat(ints)
    np.testing.assert_array_equal(left.flat_from_taxels(tax), ints)
    assert left.token_view(tax).shape == (19, 48)
    assert left.summary()["variant"] == "uskin_4mm_left"
