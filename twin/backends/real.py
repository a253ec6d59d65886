"""The ``real`` backend: the Allegro Hand v4 over CAN plus XELA uSkin over xela_server.

Same interface as the sim and replay backends::

    cfg = load_config(RealConfig, "real.toml")
    with RealBackend(cfg) as hand:
        obs = hand.reset()                     # servo on, wait for data, hold the current pose
        for _ in range(630):
            hand.command(controller.act(obs))  # clamped to limits and to max_step_rad per tick
            obs = hand.step()                  # waits for the next 20 Hz tick

Threads: ``allegro-can`` (CAN receive, joint filter, PD at the hand's 333 Hz stream, watchdog),
``xela-ws`` (asyncio WebSocket client). The caller's thread only sets targets and reads
snapshots. Safety: the watchdog in the PD thread sends zero torque and servo off as soon as joint
or tactile data is older than ``watchdog_s`` (0.1 s); step()/command()/observe() then raise
:class:`HardwareFault` until the next reset(). close() (also on exceptions, Ctrl-C and interpreter
exit) sends zero torque, servo off and stops the position stream.

Example ``real.toml``::

    pd_hz = 333.0
    control_hz = 20.0
    watchdog_s = 0.1
    max_step_rad = 0.1
    [can]
    interface = "socketcan"
    channel = "can0"
    [xela]
    host = "192.168.0.10"
"""
from __future__ import annotations

import time
import weakref
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from twin.backends.allegro_can import AllegroCAN, HardwareFault, JointState
from twin.backends.base import HandBackend
from twin.core.observation import Observation
from twin.backends.xela_ws import XelaClient, expected_model
from twin.config import config_to_dict
from twin.hand import HandSpec, load_hand

__all__ = ["CanConfig", "XelaConfig", "RealConfig", "RealBackend", "HardwareFault"]


@dataclass
class CanConfig:
    """CAN link to the hand (python-can ``interface``/``channel``; "virtual" for the emulator)."""

    interface: str = "pcan"
    channel: str = "PCAN_USBBUS1"
    bitrate: int = 1_000_000  # bit/s; the Allegro uses 1 Mbit/s
    device_id: int = 0  # 0..3, low 2 bits of every wire id

    def validate(self) -> None:
        if not self.interface:
            raise ValueError("can.interface must not be empty")
        if not 0 <= self.device_id <= 3:
            raise ValueError(f"can.device_id must be 0..3, got {self.device_id}")
        if self.bitrate <= 0:
            raise ValueError(f"can.bitrate must be > 0, got {self.bitrate}")


@dataclass
class XelaConfig:
    """xela_server WebSocket (ws://host:port)."""

    host: str = "127.0.0.1"
    port: int = 5000
    open_timeout_s: float = 1.0
    reconnect_min_s: float = 0.05
    reconnect_max_s: float = 1.0
    max_clock_skew_s: float = 0.0  # > 0: reject frames whose sender time is further from ours (same-PC server)

    def validate(self) -> None:
        if not 1 <= self.port <= 65535:
            raise ValueError(f"xela.port must be 1..65535, got {self.port}")
        if self.open_timeout_s <= 0 or self.reconnect_min_s <= 0 or self.reconnect_max_s < self.reconnect_min_s:
            raise ValueError("xela timeouts must be > 0 and reconnect_max_s >= reconnect_min_s")
        if self.max_clock_skew_s < 0:
            raise ValueError("xela.max_clock_skew_s must be >= 0")


@dataclass
class RealConfig:
    """The real hand: links, rates and safety limits."""

    can: CanConfig = field(default_factory=CanConfig)
    xela: XelaConfig = field(default_factory=XelaConfig)
    pd_hz: float = 333.0  # hand position stream = PD rate; sent as a whole-ms period (3 ms)
    control_hz: float = 20.0  # step() rate
    watchdog_s: float = 0.1  # joint or tactile data older than this -> zero torque + servo off
    max_step_rad: float = 0.1  # largest target change per control tick, per joint
    startup_timeout_s: float = 2.0  # reset() waits this long for joint and tactile data

    @property
    def position_period_ms(self) -> int:
        return int(round(1000.0 / self.pd_hz))

    def validate(self) -> None:
        self.can.validate()
        self.xela.validate()
        if not self.pd_hz > 0 or not self.control_hz > 0:
            raise ValueError("pd_hz and control_hz must be > 0")
        ms = 1000.0 / self.pd_hz
        if not 1 <= round(ms) <= 100 or abs(round(ms) - ms) > 0.05 * ms:
            raise ValueError(f"pd_hz = {self.pd_hz} is not a whole-ms period (1..100 ms); use e.g. 333, 500, 250")
        if self.control_hz >= self.pd_hz:
            raise ValueError(f"control_hz ({self.control_hz}) must be below pd_hz ({self.pd_hz})")
        if not self.watchdog_s > 2.0 / self.pd_hz:
            raise ValueError(f"watchdog_s = {self.watchdog_s} must exceed two PD periods")
        if not 0 < self.max_step_rad <= 1.0:
            raise ValueError(f"max_step_rad must be in (0, 1], got {self.max_step_rad}")
        if not self.startup_timeout_s > 0:
            raise ValueError("startup_timeout_s must be > 0")


def _tactile_guard(xela: XelaClient):
    """PD-thread guard: a reason when the latest good xela frame is older than the limit."""

    def guard(now: float, limit_s: float) -> str | None:
        age = xela.age_s(now)
        if age > limit_s:
            st = xela.stats()
            return (f"tactile data stale: none for {1e3 * age:.0f} ms > {1e3 * limit_s:.0f} ms "
                    f"from {xela.url} (connected={st.connected}, last error: {st.last_error})")
        return None

    return guard


def _shutdown(can: AllegroCAN, xela: XelaClient) -> None:
    """Finalizer (GC or interpreter exit): torque off, servo off, threads stopped."""
    try:
        can.close()
    finally:
        xela.stop()


class RealBackend(HandBackend):
    """The real Allegro + XELA hand behind :class:`HandBackend` (``domain = "real"``)."""

    domain = "real"

    def __init__(self, config: RealConfig | None = None, spec: HandSpec | None = None):
        self.config = config or RealConfig()
        self.config.validate()
        self.spec = spec or load_hand()
        self.control_hz = float(self.config.control_hz)
        self._period_s = 1.0 / self.control_hz
        c = self.config
        self.can = AllegroCAN(self.spec, interface=c.can.interface, channel=c.can.channel, bitrate=c.can.bitrate,
                              device_id=c.can.device_id, position_period_ms=c.position_period_ms,
                              watchdog_s=c.watchdog_s)
        self.xela = XelaClient(c.xela.host, c.xela.port, open_timeout_s=c.xela.open_timeout_s,
                               reconnect_min_s=c.xela.reconnect_min_s, reconnect_max_s=c.xela.reconnect_max_s,
                               max_clock_skew_s=c.xela.max_clock_skew_s,
                               expected_model=expected_model(self.spec.variant))  # XR23AHRCPP / XR23AHLCPP
        self.can.add_guard(_tactile_guard(self.xela))  # holds no reference to self (finalizer below)
        self._finalizer = weakref.finalize(self, _shutdown, self.can, self.xela)
        self._lo = np.asarray(self.spec.lower_rad, dtype=np.float64)
        self._hi = np.asarray(self.spec.upper_rad, dtype=np.float64)
        self._started = False
        self._closed = False
        self._t0 = 0.0
        self._next_tick = 0.0
        self._tick_base: np.ndarray | None = None  # command in force at the last tick
        self._last_cmd: np.ndarray | None = None
        self.ticks = 0
        self.overruns = 0
        self.clamped_commands = 0
        self._seed: int | None = None
        self._scene: Any = None

    # ------------------------------------------------------------------ safety
    @property
    def fault(self) -> str | None:
        """The latched hardware fault, or None."""
        return self.can.fault

    def _raise_if_fault(self) -> None:
        if self.can.fault is not None:
            raise HardwareFault(f"real hand stopped (zero torque, servo off): {self.can.fault}; call reset() to resume")
        if self._started and not self.can.thread_alive:
            self.can.trip("CAN/PD thread not running")
            raise HardwareFault(f"real hand stopped: CAN/PD thread not running ({self.can.stats().last_error})")

    def _check_fresh(self, now: float) -> None:
        """Backup of the PD-thread watchdog, run on the caller's thread."""
        wd = self.config.watchdog_s
        # generous grace: the PD thread normally trips first and names the cause; this catches a
        # PD thread that is stuck
        grace = 2.0 * wd + 0.05
        ja, ta = self.can.data_age_s(now), self.xela.age_s(now)
        if ja > grace:
            self.can.trip(f"joint data stale: none for {1e3 * ja:.0f} ms (checked in step)")
        elif ta > grace:
            self.can.trip(f"tactile data stale: none for {1e3 * ta:.0f} ms (checked in step)")
        self._raise_if_fault()

    def _safe_stop(self, reason: str) -> None:
        self.can.trip(reason)

    # ------------------------------------------------------------------ HandBackend
    def reset(self, *, seed: int | None = None, scene: Any = None) -> Observation:
        """Servo on, stream positions, wait for joint and tactile data, hold the current pose.

        ``seed``/``scene`` are recorded in :meth:`metadata` only (the real world is set up by hand).
        Raises HardwareFault (torque off) when data does not arrive within ``startup_timeout_s``.
        """
        if self._closed:
            raise RuntimeError("RealBackend is closed; make a new one")
        self._seed, self._scene = seed, scene
        cfg = self.config
        try:
            self.can.disable_pd(zero_torque=self.can.is_open)
            self.can.open()
            self.xela.start()
            self.can.clear_fault()
            self.can.send_zero_torque()
            self.can.servo_on()
            self.can.set_periodic_read(cfg.position_period_ms)
            deadline = time.monotonic() + cfg.startup_timeout_s
            st = self.can.wait_for_state(cfg.startup_timeout_s)
            try:
                self.xela.wait_for_frame(max(deadline - time.monotonic(), 0.01))  # a fresh one
            except TimeoutError as exc:
                raise HardwareFault(str(exc)) from exc
            st = self.can.wait_for_state(max(deadline - time.monotonic(), 0.05), after_seq=st.seq)
            hold = np.clip(st.q_rad, self._lo, self._hi)
            self.can.clear_log()
            self.can.enable_pd(hold)
        except BaseException:
            self.can.disable_pd(zero_torque=self.can.is_open)
            if self.can.is_open:
                self.can.servo_off()
            raise
        self._tick_base = hold.copy()
        self._last_cmd = hold.copy()
        self._started = True
        self.ticks = 0
        self.overruns = 0
        self.clamped_commands = 0
        self._t0 = time.monotonic()
        self._next_tick = self._t0 + self._period_s
        return self.observe()

    def _require_started(self) -> None:
        if not self._started:
            raise RuntimeError("RealBackend: call reset() first")

    def observe(self) -> Observation:
        """The latest joint state (raw decoded angles, filtered velocity) and tactile frame."""
        self._require_started()
        self._raise_if_fault()
        st: JointState | None = self.can.latest()
        tac = self.xela.latest()
        if st is None or tac is None:
            raise HardwareFault("no joint or tactile data yet")
        return Observation.build(self.spec, time.monotonic() - self._t0, st.q_rad, st.dq_filt_rad_s,
                                 tac.frame.counts)

    def command(self, leader_targets_rad: np.ndarray) -> None:
        """Set the (16,) leader targets in rad, clamped to the joint limits and to ``max_step_rad``
        from the command in force at the previous tick. NaN/inf or a wrong shape -> ValueError."""
        self._require_started()
        self._raise_if_fault()
        q = np.asarray(leader_targets_rad, dtype=np.float64)
        if q.shape != (16,):
            raise ValueError(f"leader_targets_rad must be (16,), got {q.shape}")
        if not np.isfinite(q).all():
            raise ValueError("leader_targets_rad contains NaN/inf")
        base = self._tick_base
        s = self.config.max_step_rad
        out = np.clip(q, self._lo, self._hi)
        out = np.clip(out, base - s, base + s)
        out = np.clip(out, self._lo, self._hi)
        if not np.array_equal(out, q):
            self.clamped_commands += 1
        self._last_cmd = out
        self.can.set_target(out)

    def step(self) -> Observation:
        """Wait for the next control tick (monotonic clock) and return the observation there.

        Raises HardwareFault (torque already off) when the watchdog tripped; on KeyboardInterrupt the
        hand is stopped before the interrupt propagates.
        """
        self._require_started()
        try:
            self._raise_if_fault()
            now = time.monotonic()
            wait = self._next_tick - now
            if wait > 0:
                self.can.fault_event.wait(wait)
            now = time.monotonic()
            if now - self._next_tick > self._period_s:
                self.overruns += 1
                self._next_tick = now  # late by more than a tick: resynchronise, don't burst
            self._next_tick += self._period_s
            self._check_fresh(now)
            self.ticks += 1
            self._tick_base = self._last_cmd.copy()
            return self.observe()
        except KeyboardInterrupt:
            self._safe_stop("KeyboardInterrupt in step()")
            raise

    def close(self) -> None:
        """Zero torque, servo off, stop the stream and both threads (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self._started = False
        self._finalizer()  # runs _shutdown once

    def __exit__(self, *exc) -> None:
        self.close()

    def metadata(self) -> dict[str, Any]:
        """Trial attributes (same keys as the sim backend). ``scene`` may be an object name or a
        dict with ``object`` / ``orientation_deg`` describing what was placed in the real hand."""
        sc = self._scene
        obj, yaw = "", float("nan")
        if isinstance(sc, str):
            obj = sc
        elif isinstance(sc, dict):
            obj = str(sc.get("object", ""))
            yaw = float(sc.get("orientation_deg", float("nan")))
        tac = self.xela.latest()
        st = self.can.stats()
        return {
            "domain": self.domain, "control_hz": self.control_hz, "object": obj, "orientation_deg": yaw,
            "seed": -1 if self._seed is None else int(self._seed),
            "transducer_id": f"xela:{tac.frame.model}" if tac is not None else "xela",
            "params": {"real": config_to_dict(self.config)},
            "pd_hz_measured": float(st.pd_rate_hz), "xela_url": self.xela.url,
            "can_bad_frames": int(st.bad_frames + st.unknown_frames),
            "xela_bad_frames": int(self.xela.stats().bad_frames), "clamped_commands": int(self.clamped_commands),
        }
