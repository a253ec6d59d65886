"""The URDF against the published Allegro v4 joint table (allegro_hand_ros_v4 URDF), computed here independently."""
from __future__ import annotations

import numpy as np
import pybullet as pb
import pytest

# Published table (simlabrobotics/allegro_hand_ros_v4): parent, xyz, rpy, axis, with the uSkin 4 mm
# finger lift (joint_1/5/9 z = 0.0164 + 0.004) of xela.xacro HEAD, which the shipped URDF uses.
D2R = np.pi / 180
TABLE = {}
for base, y, z, roll in ((0, 0.0435, -0.001542, -5 * D2R), (4, 0.0, 0.0007, 0.0), (8, -0.0435, -0.001542, 5 * D2R)):
    TABLE[base] = ("palm", (0, y, z), (roll, 0, 0), (0, 0, 1))
    TABLE[base + 1] = (base, (0, 0, 0.0204), (0, 0, 0), (0, 1, 0))
    TABLE[base + 2] = (base + 1, (0, 0, 0.054), (0, 0, 0), (0, 1, 0))
    TABLE[base + 3] = (base + 2, (0, 0, 0.0384), (0, 0, 0), (0, 1, 0))
    TABLE[f"tip{base + 3}"] = (base + 3, (0, 0, 0.0267), (0, 0, 0), None)
TABLE[12] = ("palm", (-0.0182, 0.019333, -0.045987), (0, -95 * D2R, -90 * D2R), (-1, 0, 0))
TABLE[13] = (12, (-0.027, 0.005, 0.0399), (0, 0, 0), (0, 0, 1))
TABLE[14] = (13, (0, 0, 0.0177), (0, 0, 0), (0, 1, 0))
TABLE[15] = (14, (0, 0, 0.0514), (0, 0, 0), (0, 1, 0))
TABLE["tip15"] = (15, (0, 0, 0.0423), (0, 0, 0), None)
FULL = {0: (-0.57, 0.57), 1: (-0.296, 1.71), 2: (-0.274, 1.809), 3: (-0.327, 1.718), 12: (0.363, 1.496),
        13: (-0.205, 1.263), 14: (-0.289, 1.744), 15: (-0.262, 1.819)}


def _rot(rpy):
    r, p, y = rpy
    rx = np.array([[1, 0, 0], [0, np.cos(r), -np.sin(r)], [0, np.sin(r), np.cos(r)]])
    ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
    rz = np.array([[np.cos(y), -np.sin(y), 0], [np.sin(y), np.cos(y), 0], [0, 0, 1]])
    return rz @ ry @ rx


def _axis_angle(axis, a):
    k = np.asarray(axis, float)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K


def reference_fk(q):
    """Frame positions (palm frame) of link_0..15 and the 4 tips."""
    T = {"palm": (np.eye(3), np.zeros(3))}

    def get(key):
        if key in T:
            return T[key]
        parent, xyz, rpy, axis = TABLE[key]
        Rp, pp = get(parent)
        R = Rp @ _rot(rpy)
        p = pp + Rp @ np.asarray(xyz)
        if axis is not None:
            R = R @ _axis_angle(axis, q[key])
        T[key] = (R, p)
        return T[key]

    return {k: get(k)[1] for k in TABLE}


def test_published_limits_minus_margin(hand):
    for j in range(16):
        lo, hi = FULL[j % 4 if j < 12 else j]
        assert hand.lower_rad[j] == pytest.approx(lo + 0.1, abs=1e-9)
        assert hand.upper_rad[j] == pytest.approx(hi - 0.1, abs=1e-9)
    np.testing.assert_allclose(hand.torque_limit_Nm[:4], [0.3125, 0.5625, 0.375, 0.2375])
    np.testing.assert_allclose(hand.torque_limit_Nm[12:], [0.4375, 0.3375, 0.225, 0.225])


def test_fk_matches_published_table_1000_configs(hand):
    cid = pb.connect(pb.DIRECT)
    try:
        body = pb.loadURDF(str(hand.urdf_path), useFixedBase=True, physicsClientId=cid)
        n = pb.getNumJoints(body, physicsClientId=cid)
        names = [pb.getJointInfo(body, i, physicsClientId=cid)[12].decode() for i in range(n)]
        jidx = [[pb.getJointInfo(body, i, physicsClientId=cid)[1].decode() for i in range(n)].index(f"joint_{j}.0")
                for j in range(16)]
        keys = {f"link_{j}.0": j for j in range(16)} | {f"link_{j}.0_tip": f"tip{j}" for j in (3, 7, 11, 15)}
        rng = np.random.default_rng(0)
        worst = 0.0
        for _ in range(1000):
            q = rng.uniform(hand.lower_rad, hand.upper_rad)
            for j in range(16):
                pb.resetJointState(body, jidx[j], q[j], physicsClientId=cid)
            ref = reference_fk(q)
            states = pb.getLinkStates(body, list(range(n)), computeForwardKinematics=True, physicsClientId=cid)
            for i, st in enumerate(states):
                worst = max(worst, float(np.linalg.norm(np.asarray(st[4]) - ref[keys[names[i]]])))
        assert worst < 5e-4, f"worst FK error {worst * 1000:.3f} mm"
    finally:
        pb.disconnect(cid)


def test_urdf_loads_in_yourdfpy_with_validation(hand):
    yourdfpy = pytest.importorskip("yourdfpy")
    robot = yourdfpy.URDF.load(str(hand.urdf_path), build_scene_graph=True, load_meshes=True,
                               build_collision_scene_graph=True, load_collision_meshes=True)
    assert robot.validate()
    assert len(robot.actuated_joint_names) == 16


def test_inertias_physical(hand):
    import xml.etree.ElementTree as ET

    for link in ET.parse(hand.urdf_path).getroot().findall("link"):
        i = link.find("inertial/inertia").attrib
        I = np.array([[float(i["ixx"]), float(i["ixy"]), float(i["ixz"])],
                      [float(i["ixy"]), float(i["iyy"]), float(i["iyz"])],
                      [float(i["ixz"]), float(i["iyz"]), float(i["izz"])]])
        ev = np.linalg.eigvalsh(I)
        assert ev.min() > 0, link.get("name")
        assert ev[0] + ev[1] >= ev[2] * (1 - 1e-6), f"{link.get('name')}: triangle inequality"


def test_loads_in_pybullet_without_self_collision_at_rest(hand):
    cid = pb.connect(pb.DIRECT)
    try:
        flags = pb.URDF_USE_SELF_COLLISION | pb.URDF_USE_SELF_COLLISION_EXCLUDE_ALL_PARENTS
        body = pb.loadURDF(str(hand.urdf_path), useFixedBase=True, flags=flags, physicsClientId=cid)
        n = pb.getNumJoints(body, physicsClientId=cid)
        names = [pb.getJointInfo(body, i, physicsClientId=cid)[1].decode() for i in range(n)]
        for pose in (np.zeros(16), hand.home_rad):
            for j in range(16):
                pb.resetJointState(body, names.index(f"joint_{j}.0"), pose[j], physicsClientId=cid)
            pb.performCollisionDetection(physicsClientId=cid)
            assert pb.getContactPoints(body, body, physicsClientId=cid) == ()
        # adjacent links are never reported in contact (parent/child filtering), even fully flexed
        for j in range(16):
            pb.resetJointState(body, names.index(f"joint_{j}.0"), hand.upper_rad[j], physicsClientId=cid)
        pb.performCollisionDetection(physicsClientId=cid)
        for c in pb.getContactPoints(body, body, physicsClientId=cid):
            a, b = c[3], c[4]
            assert pb.getJointInfo(body, a, physicsClientId=cid)[16] != b
            assert pb.getJointInfo(body, b, physicsClientId=cid)[16] != a
    finally:
        pb.disconnect(cid)


def test_lift_variant_selectable():
    from twin.hand import load_hand

    h = load_hand(variant="uskin_2p5mm")
    assert h.variant == "uskin_2p5mm"
    assert 'xyz="0 0 0.0189"' in h.urdf_path.read_text()
