import numpy as np
import pybullet as pb

from twin.hand.kinematics import TIP_LINKS, kinematics


def test_numpy_fk_matches_pybullet_and_ik_converges(hand):
    K = kinematics(hand)
    cid = pb.connect(pb.DIRECT)
    try:
        body = pb.loadURDF(str(hand.urdf_path), useFixedBase=True, physicsClientId=cid)
        n = pb.getNumJoints(body, physicsClientId=cid)
        names = [pb.getJointInfo(body, i, physicsClientId=cid)[1].decode() for i in range(n)]
        links = [pb.getJointInfo(body, i, physicsClientId=cid)[12].decode() for i in range(n)]
        rng = np.random.default_rng(3)
        for _ in range(20):
            q = rng.uniform(hand.lower_rad, hand.upper_rad)
            for j in range(16):
                pb.resetJointState(body, names.index(f"joint_{j}.0"), q[j], physicsClientId=cid)
            T = K.fk(q)
            for i in range(n):
                st = pb.getLinkState(body, i, computeForwardKinematics=True, physicsClientId=cid)
                np.testing.assert_allclose(st[4], T[links[i]][1], atol=1e-7)
    finally:
        pb.disconnect(cid)
    q0 = hand.home_rad
    for finger, link in TIP_LINKS.items():
        target = K.point(q0, link) + np.array([0.008, 0.0, -0.006])
        q = K.finger_ik(finger, target, q0, hand)
        assert np.linalg.norm(K.point(q, link) - target) < 1e-4, finger
        assert np.all(q >= hand.lower_rad - 1e-12) and np.all(q <= hand.upper_rad + 1e-12)
