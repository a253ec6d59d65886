"""RealBackend end to end: real transports (python-can virtual bus, loopback WebSocket) and
emulated peers (AllegroEmulator, XelaServerEmulator). A sniffer bus records every CAN frame."""
from __future__ import annotations

import math
import os
import signal
import struct
import threading
import time
import uuid

import can
import numpy as np
import pytest

from twin.backends.base import HandBackend, Observation
from _peers import BusRecorder, wait_until
from twin.backends.emulators import AllegroEmulator, XelaServerEmulator
from twin.backends.real import CanConfig, HardwareFault, RealBackend, RealConfig, XelaConfig
from twin.config import ConfigError, load_config, save_config
from twin.tactile.xela import parse_frame

COUNT = 333.3 / 65536 * math.pi / 180
SERVO_OFF, SERVO_ON = 0x41, 0x40
PD_PERIOD = 0.003
# Watchdog latency on a busy machine: when the PD thread itself was not scheduled it relaxes its limit
# to 2 x watchdog_s for a moment (AllegroCAN.STARVED_S), so the hand stops at most 2 x watchdog_s plus a
# PD period plus this scheduling slack after the last good data; never before watchdog_s. The slack
# covers the other worker of `pytest -n 2` holding both cores of a 2-core machine for a moment.
SLACK = 0.15
# Tests that are not about the watchdog's timing run with a load-tolerant one: on a shared 2-core CI
# machine a starved process can miss the 83 Hz tactile stream for > 100 ms and trip the default 0.1 s.
TOLERANT_WATCHDOG_S = 0.5


class Rig:
    """The real backend on a virtual CAN bus and a loopback xela_server. ``lockstep``: the emulated
    hand runs on its own clock and waits for each PD reply (see AllegroEmulator), so what the tests
    check of the joints' motion does not depend on how busy the machine is."""

    def __init__(self, hand, real_dir, lockstep: bool = False, **cfg):
        self.ch = f"real-{uuid.uuid4().hex[:8]}"
        self.rec = BusRecorder(self.ch)
        self.emu = AllegroEmulator(self.ch, spec=hand, lockstep=lockstep).start()
        self.xela = XelaServerEmulator(frame_paths=[real_dir / "XR23AHRCPP_frame.json"]).start()
        self.cfg = RealConfig(can=CanConfig(interface="virtual", channel=self.ch),
                              xela=XelaConfig(port=self.xela.port, reconnect_min_s=0.02), **cfg)
        self.hand = RealBackend(self.cfg, spec=hand)

    def close(self):
        self.hand.close()
        self.xela.stop()
        self.emu.stop()
        self.rec.close()


@pytest.fixture
def rig(hand, real_dir):
    r = Rig(hand, real_dir, lockstep=True, watchdog_s=TOLERANT_WATCHDOG_S)
    yield r
    r.close()


@pytest.fixture
def watchdog_rig(hand, real_dir):
    """A rig with the default 0.1 s watchdog, for the tests that time it (``wallclock`` tests)."""
    r = Rig(hand, real_dir)
    assert r.cfg.watchdog_s == 0.1
    yield r
    r.close()


def warm_up(h: RealBackend, ticks: int) -> None:
    """reset() and ``ticks`` steps holding the home pose. On a loaded machine the 83 Hz tactile stream
    of the in-process server can itself pause past the 0.1 s watchdog, which then rightly trips before
    the test has begun: start again then (5 tries)."""
    for attempt in range(5):
        try:
            h.reset()
            for _ in range(ticks):
                h.command(h.spec.home_rad)
                h.step()
            return
        except HardwareFault:
            if attempt == 4:
                raise


def assert_torque_off_after(rec: BusRecorder, t_wall: float):
    """Zero torque on all 4 fingers, then servo off, after ``t_wall``; no torque afterwards."""
    assert wait_until(lambda: [m for m in rec.of(SERVO_OFF) if m.timestamp >= t_wall]), "no servo-off on the bus"
    time.sleep(0.03)  # let the sniffer catch up with anything sent after it
    offs = [m for m in rec.of(SERVO_OFF) if m.timestamp >= t_wall]
    t_off = offs[0].timestamp
    zeros = {(m.arbitration_id >> 2) - 0x60 for m in rec.torques()
             if t_wall <= m.timestamp <= t_off and bytes(m.data) == b"\x00" * 8}
    assert zeros == {0, 1, 2, 3}
    assert not [m for m in rec.torques() if m.timestamp > t_off and bytes(m.data) != b"\x00" * 8]
    return t_off


def test_full_episode_40_ticks(rig, hand, real_dir):
    ref = parse_frame((real_dir / "XR23AHRCPP_frame.json").read_text(), source="ref").counts
    h = rig.hand
    assert isinstance(h, HandBackend) and h.domain == "real" and h.control_hz == 20.0
    with h:
        obs = h.reset(seed=3, scene="bench")
        assert rig.emu.servo_on and rig.emu.period_ms == 3
        assert np.abs(obs.joint_pos_rad - rig.emu.q_rad).max() <= COUNT + 1e-9
        start = obs.joint_pos_rad.copy()
        goal = start.copy()
        goal[[1, 5, 9]] += 0.4
        times, obs_list, q_emu, t_emu = [], [], [], []
        for k in range(40):
            h.command(goal)
            obs = h.step()
            q_emu.append(rig.emu.q_rad)  # where the emulated hand is right after the observation
            t_emu.append(rig.emu.time_s)
            times.append(obs.time_s)
            obs_list.append(obs)
        # the hand's clock runs slower than ours when this process is starved (lockstep): give it
        # 1 s past the tick where the rate-limited target reached the goal, however many ticks
        t_goal = t_emu[3]
        while rig.emu.time_s < t_goal + 1.0 and len(obs_list) < 400:
            h.command(goal)
            obs_list.append(h.step())
            q_emu.append(rig.emu.q_rad)
        cycles = h.can.cycles()
        meta = h.metadata()
    assert isinstance(obs, Observation)
    assert obs.tactile_counts.shape == (368, 3) and obs.tactile_counts.dtype == np.uint16
    assert obs.tactile_tokens.shape == (19, 48) and obs.tactile_tokens.dtype == np.float32
    np.testing.assert_array_equal(obs.tactile_counts, ref)
    np.testing.assert_array_equal(obs.tactile_tokens, hand.token_view(ref).astype(np.float32))
    assert np.all(np.diff(times) > 0)  # the pacing itself: test_steps_are_paced_by_the_20_hz_clock
    # the hand follows the rate-limited command (0.1 rad/tick -> 0.4 rad after 4 ticks) and the
    # observation reports where it is. On the hand's clock the PD loop is always on time (lockstep),
    # so the bounds are tight whatever the load: over the last 0.5 s of the hand's time the mean
    # position is within 0.01 rad of the goal (a wrong sign, scale or joint order is off by >= 0.3 rad;
    # the SDK filter's 1 % offset alone is 0.016 rad here), and the last observations within 0.02 rad
    # of where the hand was right after them
    t_set = np.array([t for t, _, _ in list(rig.emu.sent_sets)])
    q_set = np.array([q for _, q, _ in list(rig.emu.sent_sets)])
    q_mean = q_set[t_set >= t_set[-1] - 0.5].mean(axis=0)
    assert np.abs(q_mean - goal).max() < 0.01, q_mean - goal
    obs_q = np.array([o.joint_pos_rad for o in obs_list[-10:]])
    assert np.abs(obs_q - np.array(q_emu[-10:])).max() < 0.02
    # every observation is a decoded position set the PD loop used
    readings = {c.q_rad.tobytes() for c in cycles}
    assert all(o.joint_pos_rad.tobytes() in readings for o in obs_list)
    # all PD targets within the joint limits
    q_des = np.array([c.q_des_rad for c in cycles])
    assert np.all(q_des >= hand.lower_rad) and np.all(q_des <= hand.upper_rad)
    # wire torques == the PD law of the logged inputs (decoded here with struct)
    n = len(cycles)
    # the PD loop runs on the hand's 3 ms stream, not the 20 Hz tick: one cycle for every position set
    # (consecutive set numbers), and at least the 333 of the hand's last second
    assert np.all(np.diff([c.seq for c in cycles]) == 1)
    assert n >= 333, n
    for f in range(4):
        wire = np.array([struct.unpack("<4h", bytes(m.data)) for m in rig.rec.of(0x60 + f)], dtype=float)
        tau = np.array([np.clip((hand.kp * (c.q_des_rad - c.q_filt_rad) - hand.kd * c.dq_filt_rad_s) / 1200,
                                -hand.torque_limit_Nm, hand.torque_limit_Nm)[4 * f:4 * f + 4] for c in cycles])
        # one zero-torque set from reset(), one frame per PD cycle, then zeros from close()
        assert np.all(wire[0] == 0) and len(wire) >= n + 2
        assert np.abs(wire[1:1 + n] / 1200 - tau).max() <= 0.5 / 1200 + 1e-12
        assert np.all(wire[1 + n:] == 0)
    # close(): zero torque then servo off
    assert_torque_off_after(rig.rec, rig.rec.of(SERVO_ON)[-1].timestamp)
    assert not rig.emu.servo_on
    assert meta["domain"] == "real" and meta["seed"] == 3 and meta["object"] == "bench"
    assert meta["params"]["real"]["can"]["interface"] == "virtual" and meta["transducer_id"] == "xela:XR23AHRCPP"
    assert meta["pd_hz_measured"] > 0  # measured on our clock: its value depends on the load


@pytest.mark.wallclock
def test_steps_are_paced_by_the_20_hz_clock(rig):
    """Never faster than 20 Hz; a late tick resynchronises rather than bursting, so even a starved caller
    stays within one period per tick of its own delay."""
    with rig.hand as h:
        h.reset()
        t0 = time.monotonic()
        for _ in range(40):
            h.command(h.spec.home_rad)
            h.step()
        elapsed = time.monotonic() - t0
        # each step waits for its tick (less the up to 60 ms the first one may have been due already);
        # above: a busy machine may delay every tick, by up to two periods each here
        assert 40 * 0.05 - 0.06 <= elapsed <= 3 * 40 * 0.05, elapsed
        late = h.overruns
        time.sleep(0.3)  # the caller is 6 ticks late
        t_late = time.monotonic()
        h.step()  # due long ago: returns at once, and the ticks count again from then
        h.step()  # the next tick one period later, not a burst of the missed ones
        assert h.overruns == late + 1
        assert time.monotonic() - t_late >= 0.05 - 0.002


def test_commands_outside_limits_are_clamped_and_rate_limited(rig, hand):
    with rig.hand as h:
        h.reset()
        hold = h.can.target_rad.copy()  # the pose reset() holds (sampled before the first observation)
        h.command(hand.upper_rad + 5.0)
        np.testing.assert_allclose(h.can.target_rad, np.minimum(hold + 0.1, hand.upper_rad))
        prev = h.can.target_rad
        for _ in range(25):
            h.command(hand.upper_rad + 5.0)
            h.command(hand.upper_rad + 5.0)  # repeating within a tick must not add steps
            tgt = h.can.target_rad
            assert np.all(tgt <= hand.upper_rad) and np.all(np.abs(tgt - prev) <= 0.1 + 1e-12)
            h.step()
            prev = tgt
        np.testing.assert_allclose(h.can.target_rad, hand.upper_rad)
        for _ in range(3):
            h.command(hand.lower_rad - 5.0)
            h.step()
        assert np.all(h.can.target_rad >= hand.lower_rad)
        with pytest.raises(ValueError, match="NaN"):
            h.command(np.full(16, np.nan))
        with pytest.raises(ValueError, match=r"\(16,\)"):
            h.command(np.zeros(15))
        assert h.clamped_commands > 0
        q_des = np.array([c.q_des_rad for c in h.can.cycles()])
        assert np.all(q_des >= hand.lower_rad) and np.all(q_des <= hand.upper_rad)
        # the hand never left the (margined) limits: every position the emulated hand sent (3 ms apart
        # on its clock). The PD loop holds a joint at its target (no 1 % filter offset) and, on the
        # hand's clock always on time (lockstep), does not overshoot the rate-limited target (0.1 mrad
        # seen). What a late host does is checked on a schedule in test_can_driver.py.
        q_sent = np.array([q for _, q, _ in list(rig.emu.sent_sets)])
        assert (q_sent - hand.upper_rad).max() <= 0.001, (q_sent - hand.upper_rad).max()
        assert np.all(rig.emu.q_rad <= hand.upper_rad + 0.01)  # moving down for 3 ticks


@pytest.mark.wallclock
def test_websocket_server_stops_mid_episode_torque_off_within_100ms(watchdog_rig, hand):
    rig = watchdog_rig
    h = rig.hand
    warm_up(h, 5)
    rig.xela.stop()
    with pytest.raises(HardwareFault, match="tactile data stale"):
        for _ in range(20):
            h.command(h.spec.home_rad)
            h.step()
    last_good = h.xela.latest().rx_wall_s
    t_off = assert_torque_off_after(rig.rec, last_good)
    latency = t_off - last_good
    assert 0.1 - 0.005 <= latency <= 2 * 0.1 + PD_PERIOD + SLACK, latency
    assert not rig.emu.servo_on
    # the backend stays stopped until reset()
    with pytest.raises(HardwareFault):
        h.command(h.spec.home_rad)
    with pytest.raises(HardwareFault):
        h.step()
    # recover: the server comes back on the same port, reset() servos on again
    rig.xela.start()
    warm_up(h, 1)
    assert rig.emu.servo_on


def test_malformed_websocket_frames_do_not_stop_the_hand(rig):
    with rig.hand as h:
        h.reset()
        for k in range(10):
            if k % 3 == 0:
                rig.xela.inject_malformed(("json", "count", "hex")[k // 3 % 3])
            h.command(h.spec.home_rad)
            h.step()
        st = h.xela.stats()
        assert st.bad_frames >= 3 and h.fault is None and rig.emu.servo_on


@pytest.mark.wallclock
def test_stale_websocket_frames_trip_the_watchdog(watchdog_rig):
    rig = watchdog_rig
    h = rig.hand
    warm_up(h, 1)
    rig.xela.go_stale()  # still sending, but the same frame again and again
    with pytest.raises(HardwareFault, match="tactile data stale"):
        for _ in range(20):
            h.step()
    assert h.xela.stats().stale_frames > 0
    assert_torque_off_after(rig.rec, h.xela.latest().rx_wall_s)


@pytest.mark.wallclock
def test_vanished_hand_is_a_safe_stop(watchdog_rig):
    rig = watchdog_rig
    h = rig.hand
    warm_up(h, 1)
    rig.emu.stop()  # CAN peer gone
    with pytest.raises(HardwareFault, match="joint data stale"):
        for _ in range(20):
            h.step()
    assert_torque_off_after(rig.rec, rig.rec.of(SERVO_ON)[-1].timestamp)


@pytest.mark.wallclock
def test_startup_without_tactile_fails_fast_and_safely(hand, real_dir):
    r = Rig(hand, real_dir, startup_timeout_s=0.3)
    try:
        r.xela.stop()
        t0 = time.monotonic()
        with pytest.raises(HardwareFault, match="xela"):
            r.hand.reset()
        assert time.monotonic() - t0 < 3.0  # the 0.3 s startup timeout, with seconds spare (not a hang)
        assert wait_until(lambda: not r.emu.servo_on)
        assert not [m for m in r.rec.torques() if bytes(m.data) != b"\x00" * 8]
    finally:
        r.close()


def test_exception_and_ctrl_c_turn_the_hand_off(rig):
    with pytest.raises(KeyboardInterrupt):
        with rig.hand as h:
            h.reset()
            h.step()
            raise KeyboardInterrupt
    assert wait_until(lambda: not rig.emu.servo_on)
    assert_torque_off_after(rig.rec, rig.rec.of(SERVO_ON)[-1].timestamp)


def test_sigint_during_step_stops_the_hand(hand, real_dir):
    if threading.current_thread() is not threading.main_thread() or \
            signal.getsignal(signal.SIGINT) is not signal.default_int_handler:
        pytest.skip("needs the default SIGINT handler in the main thread")
    r = Rig(hand, real_dir, watchdog_s=TOLERANT_WATCHDOG_S)
    try:
        h = r.hand
        h.reset()
        timer = threading.Timer(0.12, os.kill, (os.getpid(), signal.SIGINT))
        with pytest.raises(KeyboardInterrupt):
            timer.start()
            for _ in range(40):
                h.step()
        timer.join()
        assert "KeyboardInterrupt" in (h.fault or "")
        assert wait_until(lambda: not r.emu.servo_on)
        assert_torque_off_after(r.rec, r.rec.of(SERVO_ON)[-1].timestamp)
    finally:
        r.close()


def test_config_toml_roundtrip_and_errors(tmp_path):
    cfg = RealConfig(can=CanConfig(interface="socketcan", channel="can0"), xela=XelaConfig(host="10.0.0.2"))
    save_config(cfg, tmp_path / "real.toml")
    back = load_config(RealConfig, tmp_path / "real.toml")
    assert back == cfg and back.position_period_ms == 3
    (tmp_path / "bad.toml").write_text("watchdog_s = 0.001\n")
    with pytest.raises(ConfigError, match="bad.toml.*watchdog_s"):
        load_config(RealConfig, tmp_path / "bad.toml")
    (tmp_path / "typo.toml").write_text("[can]\nchanel = 'can0'\n")
    with pytest.raises(ConfigError, match="chanel"):
        load_config(RealConfig, tmp_path / "typo.toml")
    (tmp_path / "dev.toml").write_text("[can]\ndevice_id = 7\n")
    with pytest.raises(ConfigError, match="device_id"):
        load_config(RealConfig, tmp_path / "dev.toml")


class _Wiggle:
    """A tiny controller: home pose plus a slow sine on the index flexion joint."""

    name = "wiggle"

    def __init__(self, spec):
        self.spec = spec
        self.k = 0

    def reset(self, info=None):
        self.k = 0

    def act(self, obs):
        self.k += 1
        q = self.spec.home_rad.copy()
        q[1] += 0.2 * math.sin(self.k / 5)
        return q


def test_make_backend_and_the_control_loop_drive_the_emulated_hand(hand, real_dir, tmp_path):
    from twin.backends import make_backend
    from twin.control.loop import run_episode

    r = Rig(hand, real_dir, watchdog_s=TOLERANT_WATCHDOG_S)
    try:
        save_config(r.cfg, tmp_path / "real.toml")
        with make_backend("real", config=tmp_path / "real.toml", spec=hand) as backend:
            res = run_episode(backend, _Wiggle(hand), n_ticks=20, seed=1, scene={"object": "cube"})
        tr = res.trial
        assert tr.meta.domain == "real" and tr.meta.object == "cube" and tr.meta.seed == 1
        assert tr.joint_pos_rad.shape == (20, 16) and tr.tactile_counts.shape == (20, 368, 3)
        assert np.all(np.diff(tr.time_s) > 0)
        assert wait_until(lambda: not r.emu.servo_on)
    finally:
        r.close()


def test_startup_without_the_hand_fails_fast_with_a_clear_error(hand, real_dir):
    r = Rig(hand, real_dir, startup_timeout_s=0.3)
    try:
        r.emu.stop()
        with pytest.raises(HardwareFault, match="no Allegro position data"):
            r.hand.reset()
    finally:
        r.close()


def test_backend_is_garbage_collected_and_stops_the_hand(hand, real_dir):
    import gc

    r = Rig(hand, real_dir, watchdog_s=TOLERANT_WATCHDOG_S)
    try:
        r.hand.reset()
        r.hand = None  # dropped without close(): the finalizer turns the hand off
        gc.collect()
        assert wait_until(lambda: not r.emu.servo_on)
    finally:
        r.xela.stop()
        r.emu.stop()
        r.rec.close()
