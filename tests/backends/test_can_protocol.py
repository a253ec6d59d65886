"""Allegro v4 CAN protocol: pure encode/decode, PD law and joint filter (facts §2)."""
from __future__ import annotations

import math
import struct

import numpy as np
import pytest

from twin.backends import allegro_can as ac

FACT_RAD_PER_COUNT = 333.3 / 65536 * math.pi / 180


def test_wire_ids_follow_msg_id_shift_device_id():
    assert ac.wire_id(0x40, 0) == 0x100 and ac.wire_id(0x41, 0) == 0x104
    assert ac.wire_id(0x60 + 3, 2) == (0x63 << 2) | 2
    for msg in (0x20, 0x23, 0x60, 0x81):
        for dev in range(4):
            assert ac.split_wire_id(ac.wire_id(msg, dev)) == ac.CanId(msg, dev)
    with pytest.raises(ValueError):
        ac.wire_id(0x40, 4)


def test_servo_and_periodic_read_payloads():
    on, off = ac.encode_servo(True), ac.encode_servo(False, device_id=1)
    assert on == ac.CanFrame(0x100, b"") and off.arbitration_id == 0x105 and off.data == b""
    pr = ac.encode_periodic_read(3)
    assert pr.arbitration_id == 0x81 << 2 and pr.data == bytes([3, 0, 0, 0, 0, 0])
    assert ac.decode_frame(*pr[:2]) == ac.PeriodicRead(3, 0, 0, 0)
    assert ac.decode_frame(0x100, b"") == ac.ServoCommand(True, 0)
    msg = pr.to_message()
    assert msg.arbitration_id == pr.arbitration_id and not msg.is_extended_id and bytes(msg.data) == pr.data


def test_position_scaling_and_byte_order():
    assert ac.RAD_PER_COUNT == pytest.approx(FACT_RAD_PER_COUNT, rel=1e-12)
    data = struct.pack("<4h", 1, -1, 1000, -32767)
    rec = ac.decode_frame(ac.wire_id(0x22), data)
    assert isinstance(rec, ac.FingerPosition) and rec.finger == 2 and rec.counts == (1, -1, 1000, -32767)
    np.testing.assert_allclose(rec.q_rad, np.array([1, -1, 1000, -32767]) * FACT_RAD_PER_COUNT)
    rng = np.random.default_rng(0)
    q = rng.uniform(-2.5, 2.5, 4)
    back = ac.decode_frame(*ac.encode_position(1, q)[:2])
    assert back.finger == 1
    assert np.abs(back.q_rad - q).max() <= 0.5 * FACT_RAD_PER_COUNT + 1e-15


def test_torque_frames_pwm_is_tau_times_1200_little_endian():
    tau = np.linspace(-0.3, 0.3, 16)
    frames = ac.encode_torques(tau)
    assert [f.arbitration_id for f in frames] == [(0x60 + f) << 2 for f in range(4)]
    pwm = np.concatenate([struct.unpack("<4h", f.data) for f in frames])
    np.testing.assert_array_equal(pwm, np.rint(tau * 1200))
    rec = ac.decode_frame(*frames[3][:2])
    assert isinstance(rec, ac.TorqueCommand) and rec.finger == 3
    np.testing.assert_allclose(rec.torque_Nm, np.rint(tau[12:] * 1200) / 1200)
    assert ac.encode_torque(0, [-1 / 1200, 0, 0, 0]).data[:2] == b"\xff\xff"
    # clipping to a per-joint PWM max and to the global 1200
    np.testing.assert_array_equal(ac.pwm_from_torque([5.0, -5.0, 0.1], pwm_max=[375, 285, 1e9]), [375, -285, 120])
    with pytest.raises(ValueError):
        ac.encode_torque_pwm(0, [1201, 0, 0, 0])


@pytest.mark.parametrize("arb,data,exc", [
    (0x20 << 2, b"\x00" * 6, ac.MalformedFrameError),  # position, DLC 6
    (0x61 << 2, b"\x00" * 7, ac.MalformedFrameError),  # torque, DLC 7
    (0x81 << 2, b"\x03\x00", ac.MalformedFrameError),  # periodic read, DLC 2
    (0x40 << 2, b"\x01", ac.MalformedFrameError),  # servo with payload
    (0x1F0 << 2, b"", ac.UnknownFrameError),
    (0x7FF, b"\x00" * 8, ac.UnknownFrameError),
])
def test_malformed_and_unknown_frames_raise_protocol_errors(arb, data, exc):
    with pytest.raises(exc, match=r"0x"):
        ac.decode_frame(arb, data)


def test_extended_id_is_unknown():
    with pytest.raises(ac.UnknownFrameError):
        ac.decode_frame(0x80, b"\x00" * 8, is_extended=True)


def test_pd_law_and_torque_limits(hand):
    q_des = hand.home_rad + 0.01
    q_f = hand.home_rad.copy()
    dq_f = np.full(16, 0.2)
    tau = ac.pd_torque(q_des, q_f, dq_f, hand.kp, hand.kd, hand.torque_limit_Nm)
    np.testing.assert_allclose(tau, (4000 * 0.01 - hand.kd * 0.2) / 1200, atol=1e-12)
    big = ac.pd_torque(q_des + 1.0, q_f, 0 * dq_f, hand.kp, hand.kd, hand.torque_limit_Nm)
    np.testing.assert_allclose(big, hand.torque_limit_Nm)
    pwm_max = np.rint(hand.torque_limit_Nm * 1200)
    np.testing.assert_array_equal(pwm_max, [375, 675, 450, 285] * 3 + [525, 405, 270, 270])


def test_joint_filter_matches_sdk_recurrence():
    f = ac.JointFilter(n=1)
    dt = 0.003
    f.update([0.0], dt)
    qs = [1.0] * 60
    qf = dqf = vraw_prev = 0.0
    q_prev = 0.0
    for q in qs:
        out = f.update([q], dt)
        qf_new = 0.6 * qf + 0.198 * q_prev + 0.198 * q
        v = (qf_new - qf) / dt
        dqf = 0.6 * dqf + 0.198 * vraw_prev + 0.198 * v
        vraw_prev = (q - q_prev) / dt
        qf, q_prev = qf_new, q
        assert out.q_filt_rad[0] == pytest.approx(qf) and out.dq_filt_rad_s[0] == pytest.approx(dqf)
    assert qf == pytest.approx(0.99, abs=1e-6)  # the SDK filter's DC gain
