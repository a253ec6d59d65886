"""Allegro v4 CAN protocol: pure encode/decode, PD law and joint filter (Allegro SDK:
AllegroHandDrv.cpp, allegro_node.cpp)."""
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


# ----------------------------------------------------------------------------- one clear error per bad frame
def _pwm(*v: int) -> bytes:
    return struct.pack("<4h", *v)


# (id, decode_frame kwargs, error class, message)
BAD_CAN = [
    ("position DLC 0", dict(arbitration_id=0x20 << 2, data=b""), ac.MalformedFrameError,
     r"CAN position frame \(msg id 0x20\): field 'DLC' is 0, expected 8"),
    ("position DLC 7", dict(arbitration_id=(0x23 << 2) | 1, data=b"\0" * 7), ac.MalformedFrameError,
     r"msg id 0x23\): field 'DLC' is 7, expected 8"),
    ("torque DLC 4", dict(arbitration_id=0x60 << 2, data=b"\0" * 4), ac.MalformedFrameError,
     r"CAN torque frame \(msg id 0x60\): field 'DLC' is 4"),
    ("servo off DLC 2", dict(arbitration_id=0x41 << 2, data=b"\0\0"), ac.MalformedFrameError,
     r"CAN servo frame \(msg id 0x41\): field 'DLC' is 2, expected 0"),
    ("periodic read DLC 8", dict(arbitration_id=0x81 << 2, data=b"\3" * 8), ac.MalformedFrameError,
     r"periodic-read frame \(msg id 0x81\): field 'DLC' is 8, expected 6"),
    ("9 data bytes", dict(arbitration_id=0x20 << 2, data=b"\0" * 9), ac.MalformedFrameError,
     r"CAN id 0x80 \(msg id 0x20\): field 'DLC' is 9, a classic CAN frame carries at most 8"),
    ("64 data bytes (FD size)", dict(arbitration_id=0x88 << 2, data=b"\0" * 64), ac.MalformedFrameError,
     r"field 'DLC' is 64"),
    ("torque PWM +1201", dict(arbitration_id=0x62 << 2, data=_pwm(0, 0, 1201, 0)), ac.MalformedFrameError,
     r"CAN torque frame \(msg id 0x62, ring\): field 'pwm\[2\]' = 1201 outside \+-1200"),
    ("torque PWM -32768", dict(arbitration_id=0x63 << 2, data=_pwm(-32768, 0, 0, 0)), ac.MalformedFrameError,
     r"msg id 0x63, thumb\): field 'pwm\[0\]' = -32768 outside"),
    ("remote frame with data", dict(arbitration_id=0x80 << 2, data=b"\1", is_remote=True), ac.MalformedFrameError,
     r"CAN remote frame id 0x200 \(msg id 0x80\): field 'data' has 1 bytes, a remote frame carries none"),
    ("data not bytes", dict(arbitration_id=0x20 << 2, data=8), ac.MalformedFrameError,
     r"CAN id 0x80: field 'data' must be bytes, got int"),
    ("data a string", dict(arbitration_id=0x20 << 2, data="\0" * 8), ac.MalformedFrameError,
     r"field 'data' must be bytes, got str"),
    ("unknown msg id", dict(arbitration_id=0x1F0 << 2, data=b""), ac.UnknownFrameError,
     r"CAN id 0x7c0 \(msg id 0x1f0\) is not an Allegro v4 message"),
    ("unknown id 0x7FF", dict(arbitration_id=0x7FF, data=b"\0" * 8), ac.UnknownFrameError,
     r"CAN id 0x7ff \(msg id 0x1ff\) is not an Allegro v4 message"),
    ("uSPa46 taxel frame on the bus", dict(arbitration_id=0x351, data=b"\0" * 8), ac.UnknownFrameError,
     r"CAN id 0x351 \(msg id 0xd4\) is not an Allegro v4 message"),
    ("id above 11 bits", dict(arbitration_id=0x800, data=b""), ac.UnknownFrameError,
     r"CAN id 0x800: not an 11-bit standard id"),
    ("negative id", dict(arbitration_id=-1, data=b""), ac.UnknownFrameError, r"CAN id -0x1: not an 11-bit"),
    ("extended id", dict(arbitration_id=0x80, data=b"\0" * 8, is_extended=True), ac.UnknownFrameError,
     r"extended ids are not used"),
    ("float id", dict(arbitration_id=128.0, data=b""), ac.UnknownFrameError,
     r"CAN id 128\.0: field 'arbitration_id' is not an integer"),
    ("bool id", dict(arbitration_id=True, data=b""), ac.UnknownFrameError, r"field 'arbitration_id' is not an integer"),
    ("remote unknown", dict(arbitration_id=0x60 << 2, is_remote=True), ac.UnknownFrameError,
     r"CAN remote frame id 0x180 \(msg id 0x60\) is not an Allegro request"),
]


@pytest.mark.parametrize("case", BAD_CAN, ids=[c[0] for c in BAD_CAN])
def test_each_bad_can_frame_gives_one_protocol_error(case):
    _, kw, exc, want = case
    with pytest.raises(exc, match=want) as ei:
        ac.decode_frame(**kw)
    assert isinstance(ei.value, ac.CanProtocolError) and isinstance(ei.value, ValueError)


def test_edge_values_decode():
    """The range ends are valid: PWM +-1200, every int16 position, a DLC-0 remote info request."""
    rec = ac.decode_frame(0x61 << 2, _pwm(1200, -1200, 0, 1))
    assert rec == ac.TorqueCommand(1, (1200, -1200, 0, 1), 0)
    pos = ac.decode_frame((0x20 << 2) | 3, _pwm(-32768, 32767, 0, -1))
    assert pos.counts == (-32768, 32767, 0, -1) and pos.device_id == 3
    assert abs(pos.q_rad).max() < 3.0
    assert ac.decode_frame(0x80 << 2, b"", is_remote=True) == ac.OtherFrame(0x80, b"", 0, True)


@pytest.mark.parametrize("kw, exc, want", [
    (dict(arbitration_id=0x80, data=b"\0" * 8, is_fd=True), ac.UnknownFrameError, r"field 'is_fd': CAN FD"),
    (dict(arbitration_id=0x80, data=b"\0" * 6, dlc=6), ac.MalformedFrameError, r"field 'DLC' is 6, expected 8"),
    (dict(arbitration_id=0x80, data=b"\0" * 8, is_extended_id=True), ac.UnknownFrameError, r"extended ids"),
    (dict(arbitration_id=0x188, data=_pwm(5000, 0, 0, 0)), ac.MalformedFrameError, r"field 'pwm\[0\]' = 5000"),
])
def test_decode_message_of_real_can_messages(kw, exc, want):
    import can

    msg = can.Message(is_extended_id=kw.pop("is_extended_id", False), **kw)
    with pytest.raises(exc, match=want):
        ac.decode_message(msg)


def test_decode_message_refuses_what_is_not_a_message():
    with pytest.raises(ac.MalformedFrameError, match=r"not a CAN message \(bytes\)"):
        ac.decode_message(b"\x00" * 8)
