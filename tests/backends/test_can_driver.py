"""AllegroCAN against the emulated firmware on a real python-can virtual bus (no mocks).

A third bus on the same channel (`BusRecorder`) sees every frame, as a CAN sniffer would; the
test decodes those frames itself (struct, the Allegro v4 CAN protocol of the SDK's
AllegroHandDrv.cpp) and compares them with what the driver says it computed.
"""
from __future__ import annotations

import math
import struct
import threading
import time
import uuid
from contextlib import contextmanager

import can
import numpy as np
import pytest

from twin.backends.allegro_can import AllegroCAN, HardwareFault
from _peers import BusRecorder, wait_until
from twin.backends.emulators import AllegroEmulator

COUNT = 333.3 / 65536 * math.pi / 180  # rad per count (Allegro SDK, AllegroHandDrv.cpp)
# Tests that are not about the watchdog's timing run with a load-tolerant one: a process starved on a
# busy machine can miss the 3 ms position stream for more than the default 0.1 s (see tests/conftest.py).
TOLERANT_WATCHDOG_S = 0.5


@contextmanager
def _rig(hand, lockstep: bool, watchdog_s: float = 0.1):
    """(emulated hand, driver, sniffer) on a fresh virtual channel; closed afterwards."""
    ch = f"can-{uuid.uuid4().hex[:8]}"
    rec = BusRecorder(ch)
    emu = AllegroEmulator(ch, spec=hand, lockstep=lockstep).start()
    drv = AllegroCAN(hand, interface="virtual", channel=ch, watchdog_s=watchdog_s).open()
    try:
        yield emu, drv, rec
    finally:
        drv.close()
        emu.stop()
        rec.close()


@pytest.fixture
def rig(hand):
    """Driver, emulated hand in lockstep (its motion does not depend on the load) and a sniffer."""
    with _rig(hand, lockstep=True, watchdog_s=TOLERANT_WATCHDOG_S) as r:
        yield r


@pytest.fixture
def wall_rig(hand):
    """Driver with the default 0.1 s watchdog and the emulated hand on the wall clock, for the watchdog's
    timing (``wallclock`` tests)."""
    with _rig(hand, lockstep=False) as r:
        yield r


@pytest.fixture
def pd_rig(hand):
    """As ``rig``, PD holding the pose it found (scheduled late hosts do not trip its watchdog)."""
    with _rig(hand, lockstep=True, watchdog_s=TOLERANT_WATCHDOG_S) as (emu, drv, rec):
        drv.servo_on()
        drv.set_periodic_read(3)
        st = drv.wait_for_state(2.0)
        drv.enable_pd(st.q_rad)
        yield emu, drv, st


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
    t0 = emu.time_s
    assert wait_until(lambda: emu.time_s > t0 + 0.6, 30.0)  # 0.6 s on the hand's clock
    drv.disable_pd()
    drv.servo_off()
    time.sleep(0.05)
    cycles = drv.cycles()
    stats = drv.stats()
    # one PD cycle for every position set of the 3 ms stream: ~200 in the hand's 0.6 s
    assert np.all(np.diff([c.seq for c in cycles]) == 1) and stats.fault is None
    assert len(cycles) >= 0.6 / 0.003 - 2, len(cycles)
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
    assert stats.pd_rate_hz > 0  # on our clock: its value depends on the load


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


@pytest.mark.wallclock
def test_vanished_hand_trips_watchdog_zero_torque_then_servo_off(wall_rig, hand):
    emu, drv, rec = wall_rig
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
    # never before watchdog_s; at most 2 x watchdog_s (relaxed right after the PD thread itself was
    # starved, AllegroCAN.STARVED_S) + a PD period + 50 ms of scheduling on a busy machine
    assert 0.09 <= latency <= 2 * 0.1 + 0.003 + 0.05, latency
    after = [m for m in rec.msgs if m.timestamp > last_pos and (m.arbitration_id >> 2) in range(0x60, 0x64)]
    assert after and all(bytes(m.data) == b"\x00" * 8 for m in after[-4:])
    assert all(m.timestamp <= off for m in after)  # nothing torques the hand after servo off


def test_open_failure_is_a_clear_hardware_fault(hand):
    drv = AllegroCAN(hand, interface="no-such-interface", channel="x")
    with pytest.raises(HardwareFault, match="no-such-interface"):
        drv.open()


@pytest.mark.parametrize("limit", ["upper", "lower"])
def test_a_target_on_a_joint_limit_holds_the_hand_within_it(pd_rig, hand, limit):
    """The PD loop holds each joint at its target, not 1 % beyond it: with the SDK filter's DC gain
    of 0.99 the hand rested at q_des / 0.99, 17 mrad past a 1.72 rad limit. Then a late host PD loop,
    scheduled on the emulated hand's clock (three 20 Hz ticks in which the hand keeps its last
    torque), does not move a settled joint. Lockstep: the result does not depend on the load."""
    emu, drv, _ = pd_rig
    q_lim = hand.upper_rad if limit == "upper" else hand.lower_rad
    sign = 1.0 if limit == "upper" else -1.0
    drv.set_target(q_lim)
    t0 = emu.time_s
    assert wait_until(lambda: emu.time_s > t0 + 1.5, 60.0)  # 1.5 s on the hand's clock
    # at rest within 0.5 mrad of the limit (PWM dead band 0.5 / kp = 0.13 mrad, a count 0.09 mrad)
    assert np.abs(emu.q_rad - q_lim).max() < 5e-4, emu.q_rad - q_lim
    assert np.abs(emu.dq_rad_s).max() < 0.01
    # on its way there (a step of the target, torques saturated) no joint went past the limit by
    # more than the filtered PD's overshoot (2.4 mrad)
    q_sent = np.array([q for _, q, _ in list(emu.sent_sets)])
    assert (sign * (q_sent - q_lim)).max() < 0.004
    n0 = len(emu.sent_sets)
    t1 = emu.time_s
    emu.hold_torque(3 * 20)  # 60 stream periods = 0.18 s without a PD cycle reaching the hand
    assert wait_until(lambda: emu.time_s > t1 + 0.5, 60.0)
    q_after = np.array([q for _, q, _ in list(emu.sent_sets)[n0:]])
    assert len(q_after) > 100 and drv.fault is None
    # the held torque is the dead band's one PWM count (0.8 mNm) at most: on the frictionless
    # emulated joint that drifts 2.4 mrad in 0.18 s, and the PD loop brings it back
    assert (sign * (q_after - q_lim)).max() < 0.004
    assert np.abs(q_after[-1] - q_lim).max() < 5e-4


@pytest.mark.parametrize("late_periods", [0, 40])
def test_a_late_host_keeps_the_last_torque_on_the_emulated_hand(pd_rig, late_periods):
    """The scheduled late host of the test above does reach the hand: a step of 0.3 rad on the index
    flexion, on time, settles without overshoot; with the torque of the accelerating joint held for
    40 stream periods (0.12 s, the PD loop not there to brake it) the joint swings far past the target
    (0.95 rad seen), and the PD loop brings it back once it runs again."""
    emu, drv, st = pd_rig
    target = st.q_rad.copy()
    target[1] = st.q_rad[1] + 0.3
    drv.set_target(target)
    t0 = emu.time_s
    assert wait_until(lambda: emu.time_s > t0 + 0.02, 30.0)  # accelerating toward the target
    assert emu.torque_Nm[1] > 0
    emu.hold_torque(late_periods)
    assert wait_until(lambda: emu.time_s > t0 + 1.0, 60.0)
    overshoot = max(q[1] for _, q, _ in list(emu.sent_sets)) - target[1]
    if late_periods:
        assert overshoot > 0.1, overshoot
    else:
        assert overshoot < 0.001, overshoot
    assert abs(emu.q_rad[1] - target[1]) < 0.005
