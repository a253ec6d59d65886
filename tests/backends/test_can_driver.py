"""AllegroCAN against the emulated firmware on a real python-can virtual bus (no mocks).

A third bus on the same channel (`BusRecorder`) sees every frame, as a CAN sniffer would; the
test decodes those frames itself (struct, facts §2) and compares them with what the driver says
it computed.
"""
from __future__ import annotations

import math
import struct
import threading
import time
import uuid

import can
import numpy as np
import pytest

from twin.backends.allegro_can import AllegroCAN, HardwareFault
from _peers import BusRecorder, wait_until
from twin.backends.emulators import AllegroEmulator

pytestmark = pytest.mark.xdist_group("realtime")  # wall-clock checks: see tests/conftest.py

COUNT = 333.3 / 65536 * math.pi / 180  # rad per count (facts)


@pytest.fixture
def rig(hand):
    ch = f"can-{uuid.uuid4().hex[:8]}"
    rec = BusRecorder(ch)
    emu = AllegroEmulator(ch, spec=hand).start()
    drv = AllegroCAN(hand, interface="virtual", channel=ch, watchdog_s=0.1).open()
    yield emu, drv, rec
    drv.close()
    emu.stop()
    rec.close()


def test_servo_periodic_read_and_positions_decode_to_emulated_angles(rig, hand):
    emu, drv, _ = rig
    rng = np.random.default_rng(1)
    q_true = rng.uniform(hand.lower_rad, hand.upper_rad)
    emu.set_q(q_true)
    assert drv.servo_on() and drv.set_periodic_read(3)
    assert wait_until(lambda: emu.servo_on and emu.period_ms == 3)
    st = drv.wait_for_state(2.0)
    st = drv.wait_for_state(2.0, after_seq=st.seq)
    # no torque was sent, so the joints rest where they were put
    assert np.abs(st.q_rad - emu.q_rad).max() <= COUNT
    assert np.abs(st.q_rad - q_true).max() <= COUNT
    assert st.q_filt_rad.shape == (16,) and st.dq_filt_rad_s.shape == (16,)
    drv.servo_off()
    assert wait_until(lambda: not emu.servo_on)


def test_pd_torque_frames_on_the_wire_are_the_pd_law(rig, hand):
    emu, drv, rec = rig
    drv.servo_on()
    drv.set_periodic_read(3)
    st = drv.wait_for_state(2.0)
    target = np.clip(st.q_rad + 0.2, hand.lower_rad, hand.upper_rad)
    drv.enable_pd(target)
    time.sleep(0.6)
    drv.disable_pd()
    drv.servo_off()
    time.sleep(0.05)
    cycles = drv.cycles()
    stats = drv.stats()
    # the 3 ms PD clock gives ~200 cycles in 0.6 s here; a busy machine halves that now and then, so only
    # "several per 20 Hz tick" is checked (speed belongs in benchmarks)
    assert len(cycles) > 0.6 / 0.05 * 3 and stats.fault is None, len(cycles)
    # 1) the PD law, recomputed here from the logged inputs
    for c in cycles:
        tau = (hand.kp * (c.q_des_rad - c.q_filt_rad) - hand.kd * c.dq_filt_rad_s) / 1200
        tau = np.clip(tau, -hand.torque_limit_Nm, hand.torque_limit_Nm)
        np.testing.assert_allclose(c.torque_Nm, tau, atol=1e-12)
        np.testing.assert_array_equal(c.pwm, np.rint(tau * 1200))
    # 2) the torque frames seen by the sniffer decode (struct, LE int16 / 1200) to those torques
    per_finger = []
    for f in range(4):
        frames = rec.by_msg_id(0x60 + f)
        assert all(m.dlc == 8 and (m.arbitration_id & 3) == 0 for m in frames)
        per_finger.append([struct.unpack("<4h", bytes(m.data)) for m in frames])
    n = len(cycles)
    for f in range(4):
        wire = np.array(per_finger[f][:n], dtype=float) / 1200
        logged = np.array([c.torque_Nm[4 * f:4 * f + 4] for c in cycles])
        assert np.abs(wire - logged).max() <= 0.5 / 1200 + 1e-12
        assert np.all(np.array(per_finger[f][n:]) == 0)  # afterwards only zero torque
    # 3) the positions the PD used are the emulated angles (within one count)
    sent = {tuple(counts): q for _, q, counts in list(emu.sent_sets)}
    for c in cycles:
        key = tuple(np.rint(c.q_rad / COUNT).astype(int))
        assert key in sent
        assert np.abs(c.q_rad - sent[key]).max() <= COUNT
    # 4) the joints moved toward the target and the torques respected the limits
    assert np.abs(emu.q_rad - target).max() < np.abs(st.q_rad - target).max()
    all_pwm = np.array([c.pwm for c in cycles])
    assert np.all(np.abs(all_pwm) <= np.rint(hand.torque_limit_Nm * 1200))
    assert 150 < stats.pd_rate_hz < 400  # paced by the 3 ms stream (loose: shared CPUs)


def test_malformed_can_frames_are_counted_and_ignored(rig, hand):
    emu, drv, _ = rig
    drv.servo_on()
    drv.set_periodic_read(3)
    st = drv.wait_for_state(2.0)
    drv.enable_pd(st.q_rad)
    emu.inject(0x20 << 2, b"\x01\x02\x03")  # position frame, DLC 3
    emu.inject(0x62 << 2, b"\x00" * 5)  # torque id, DLC 5
    emu.inject(0x1F0 << 2, b"\x00" * 8)  # unknown id
    emu.inject(0x21 << 2 | 1, struct.pack("<4h", 30000, 30000, 30000, 30000))  # another device id
    emu.inject(0x7FF, b"")
    assert wait_until(lambda: drv.stats().bad_frames >= 2 and drv.stats().unknown_frames >= 2)
    seq = drv.latest().seq
    assert drv.wait_for_state(1.0, after_seq=seq + 20).seq > seq + 20  # still streaming
    s = drv.stats()
    assert s.foreign_frames >= 1 and s.fault is None and drv.thread_alive and drv.pd_enabled
    assert "DLC" in "".join(drv.errors)
    assert np.abs(drv.latest().q_rad).max() < 3.0  # the foreign 30000-count frame was not used


def test_vanished_hand_trips_watchdog_zero_torque_then_servo_off(rig, hand):
    emu, drv, rec = rig
    drv.servo_on()
    drv.set_periodic_read(3)
    st = drv.wait_for_state(2.0)
    drv.enable_pd(st.q_rad)
    time.sleep(0.1)
    emu.set_streaming(False)  # the hand stops talking
    assert drv.fault_event.wait(1.0)
    assert "joint data stale" in drv.fault and not drv.pd_enabled
    last_pos = max(m.timestamp for m in rec.by_msg_id(0x20 + 3))
    assert wait_until(lambda: rec.by_msg_id(0x41))
    off = rec.by_msg_id(0x41)[-1].timestamp
    latency = off - last_pos
    assert 0.09 <= latency <= 0.1 + 0.003 + 0.1, latency
    after = [m for m in rec.msgs if m.timestamp > last_pos and (m.arbitration_id >> 2) in range(0x60, 0x64)]
    assert after and all(bytes(m.data) == b"\x00" * 8 for m in after[-4:])
    assert all(m.timestamp <= off for m in after)  # nothing torques the hand after servo off


def test_open_failure_is_a_clear_hardware_fault(hand):
    drv = AllegroCAN(hand, interface="no-such-interface", channel="x")
    with pytest.raises(HardwareFault, match="no-such-interface"):
        drv.open()
