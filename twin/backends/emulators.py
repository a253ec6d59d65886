"""Emulated peers for running the ``real`` backend without hardware (and for its tests).

* :class:`AllegroEmulator` -- an Allegro v4 firmware on a python-can bus (default the in-process
  ``virtual`` interface; use the same ``channel`` name for the backend). It answers servo on/off,
  honours set-periodic-read by streaming the 4 position frames at that period, and integrates the
  torques it receives into a per-joint model ``I*ddq = tau + tau_ext - b*dq`` with hard joint limits.
* :class:`XelaServerEmulator` -- a loopback xela_server (``ws://127.0.0.1:<port>``, port 0 picks a
  free one) that sends the Welcome message and then streams frames at 83 Hz: the real capture
  ``real/XR23AHRCPP_frame.json`` in the reference data folder ``$TWIN_SHARED``, or any given
  (368, 3) / (T, 368, 3) counts. It can pause, go stale, inject malformed frames, drop its clients
  and stop mid-episode.

Usage::

    with AllegroEmulator("twin-demo") as hand, XelaServerEmulator() as xela:
        cfg = RealConfig(can=CanConfig(interface="virtual", channel="twin-demo"),
                         xela=XelaConfig(port=xela.port))
        with RealBackend(cfg) as hand_if:
            obs = hand_if.reset()
"""
from __future__ import annotations

import argparse
import asyncio
import collections
import json
import math
import os
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from twin.backends.allegro_can import (
    ID_INFO, ID_SERIAL, N_FINGERS, N_JOINTS, CanFrame, CanProtocolError, FingerPosition, OtherFrame, PeriodicRead,
    ServoCommand, TorqueCommand, decode_message, encode_position, wire_id,
)
from twin.hand import load_hand
from twin.tactile.xela import N_TAXELS, parse_frame, serialize_frame

try:  # websockets >= 13
    from websockets.asyncio.server import serve as _ws_serve
except ImportError:  # pragma: no cover
    from websockets import serve as _ws_serve  # type: ignore[no-redef]


# ============================================================================ Allegro
@dataclass(frozen=True)
class EmulatorEvent:
    """Something the emulated hand received: ``kind`` in servo_on/servo_off/periodic/torque/bad."""

    time_s: float  # monotonic
    kind: str
    detail: object = None


class AllegroEmulator:
    """Emulated Allegro v4 firmware + joint dynamics on a python-can bus.

    Joint model per joint: ``I * ddq = tau + tau_ext - b * dq`` (exact solution for piecewise
    constant torque), hard limits = spec limits widened by ``hard_margin_rad`` (velocity zeroed at a
    limit). Torques act only while the servo is on. ``q_rad`` / ``torque_Nm`` expose the truth.

    Clocks. By default the joints move on the wall clock, as a real hand does: a host PD loop that
    runs late (a busy machine) leaves its last torque acting for longer. With ``lockstep=True`` the
    emulated hand has its own clock: after each position set it waits (up to ``reply_timeout_s`` of
    wall time) for the host's four torque frames and then integrates exactly one stream period, so
    the closed loop runs as if the host were always on time, whatever the load; position frames carry
    the emulated time as their bus timestamp. :meth:`hold_torque` schedules a late host
    deterministically: the next ``n`` replies are ignored and the hand keeps the torque it had.
    """

    def __init__(self, channel: str, *, interface: str = "virtual", spec=None, device_id: int = 0,
                 q0_rad: np.ndarray | None = None, inertia_kgm2: float = 2e-3, damping_Nms: float = 0.05,
                 hard_margin_rad: float = 0.1, hw_version: int = 4, serial: str = "EMU00001",
                 bus_kwargs: dict | None = None, log_sets: int = 8192, lockstep: bool = False,
                 reply_timeout_s: float = 0.25):
        if spec is None:
            spec = load_hand()
        self.spec = spec
        self.channel, self.interface, self.device_id = channel, interface, int(device_id)
        self.bus_kwargs = dict(bus_kwargs or {})
        self.lockstep = bool(lockstep)
        self.reply_timeout_s = float(reply_timeout_s)
        if self.lockstep and interface == "virtual":
            self.bus_kwargs.setdefault("preserve_timestamps", True)  # position frames carry emulated time
        self.inertia = float(inertia_kgm2)
        self.damping = float(damping_Nms)
        self.lo = np.asarray(spec.lower_rad, dtype=np.float64) - hard_margin_rad
        self.hi = np.asarray(spec.upper_rad, dtype=np.float64) + hard_margin_rad
        self.hw_version, self.serial = int(hw_version), serial
        q0 = np.asarray(spec.home_rad if q0_rad is None else q0_rad, dtype=np.float64).reshape(N_JOINTS)
        self._lock = threading.Lock()
        self._q = np.clip(q0, self.lo, self.hi)
        self._dq = np.zeros(N_JOINTS)
        self._tau = np.zeros(N_JOINTS)
        self._tau_ext = np.zeros(N_JOINTS)
        self._servo = False
        self._period_ms = 0
        self._streaming = True
        self._responding = True
        self._t_phys = time.monotonic()
        self._t_emu = 0.0  # emulated time (s) in lockstep
        self._t_wall0 = time.time()  # bus-timestamp origin of the emulated clock
        self._t_start = time.monotonic()
        self._reply_mask = 0  # fingers whose torque frame arrived since the last position set
        self._host_pd = False  # a torque frame arrived since servo on: the host runs its PD loop
        self._hold = 0  # replies still to ignore (hold_torque)
        self._bus = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.events: collections.deque[EmulatorEvent] = collections.deque(maxlen=100_000)
        self.sent_sets: collections.deque[tuple[float, np.ndarray, np.ndarray]] = collections.deque(maxlen=log_sets)
        self.counts = collections.Counter()

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> "AllegroEmulator":
        import can  # imported on use: python-can is heavy to load

        if self._thread is not None:
            return self
        self._bus = can.Bus(interface=self.interface, channel=self.channel, **self.bus_kwargs)
        self._stop.clear()
        self._t_phys = time.monotonic()
        self._t_wall0 = time.time() - self._t_emu
        self._t_start = time.monotonic()
        self._thread = threading.Thread(target=self._run, name="allegro-emulator", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Power the emulated hand off: the thread ends and the bus closes (a vanished peer)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        self._thread = None
        if self._bus is not None:
            self._bus.shutdown()
        self._bus = None

    def __enter__(self) -> "AllegroEmulator":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # ------------------------------------------------------------------ truth and knobs
    @property
    def q_rad(self) -> np.ndarray:
        """(16,) true joint angles in rad."""
        with self._lock:
            return self._q.copy()

    @property
    def dq_rad_s(self) -> np.ndarray:
        with self._lock:
            return self._dq.copy()

    @property
    def torque_Nm(self) -> np.ndarray:
        """(16,) the torques last decoded from torque frames (PWM / 1200)."""
        with self._lock:
            return self._tau.copy()

    @property
    def servo_on(self) -> bool:
        return self._servo

    @property
    def time_s(self) -> float:
        """Emulated time in s: stream periods integrated so far (lockstep), else wall time."""
        return self._t_emu if self.lockstep else time.monotonic() - self._t_start

    def hold_torque(self, n_periods: int) -> None:
        """A late host, scheduled: ignore the torque frames of the next ``n_periods`` position sets,
        so the hand keeps the torque it has (as it does when no PD cycle runs)."""
        with self._lock:
            self._hold = int(n_periods)

    @property
    def period_ms(self) -> int:
        return self._period_ms

    def set_q(self, q_rad: np.ndarray) -> None:
        """Place the joints at ``q_rad`` (16,) at rest."""
        with self._lock:
            self._q = np.clip(np.asarray(q_rad, dtype=np.float64).reshape(N_JOINTS), self.lo, self.hi)
            self._dq = np.zeros(N_JOINTS)

    def set_external_torque(self, tau_Nm: np.ndarray) -> None:
        """A (16,) disturbance torque in Nm (e.g. contact), applied regardless of the servo."""
        with self._lock:
            self._tau_ext = np.asarray(tau_Nm, dtype=np.float64).reshape(N_JOINTS).copy()

    def set_streaming(self, on: bool) -> None:
        """Stop / resume sending position frames while still listening (a stalled hand)."""
        self._streaming = bool(on)

    def inject(self, arbitration_id: int, data: bytes = b"", *, is_remote: bool = False) -> None:
        """Put any raw frame on the bus (malformed DLC, unknown ids...)."""
        self._send(CanFrame(int(arbitration_id), bytes(data), is_remote))

    def torque_events(self) -> list[EmulatorEvent]:
        return [e for e in list(self.events) if e.kind == "torque"]

    # ------------------------------------------------------------------ thread
    def _send(self, fr: CanFrame) -> None:
        msg = fr.to_message()
        if self.lockstep:
            msg.timestamp = time.time()  # the bus keeps sender timestamps in lockstep
        self._send_message(msg)

    def _send_message(self, msg) -> None:
        bus = self._bus
        if bus is None:
            return
        try:
            bus.send(msg)
            self.counts["tx"] += 1
        except Exception:  # noqa: BLE001
            self.counts["tx_err"] += 1

    def _advance(self, now: float) -> None:
        """Integrate the wall time since the last call (at most 50 ms at once)."""
        with self._lock:
            h = min(now - self._t_phys, 0.05)
            self._t_phys = now
            self._integrate(h)

    def _integrate(self, h: float) -> None:
        """Advance the joints by ``h`` s under the torque in force (caller holds the lock)."""
        if h <= 0:
            return
        tau = (self._tau if self._servo else 0.0) + self._tau_ext
        b, inertia = self.damping, self.inertia
        e = math.exp(-b * h / inertia)
        v_inf = tau / b
        q = self._q + v_inf * h + (self._dq - v_inf) * (inertia / b) * (1.0 - e)
        dq = v_inf + (self._dq - v_inf) * e
        hit = (q < self.lo) | (q > self.hi)
        self._q = np.clip(q, self.lo, self.hi)
        dq[hit] = 0.0
        self._dq = dq

    def _handle(self, msg, now: float) -> None:
        try:
            rec = decode_message(msg)
        except CanProtocolError as exc:
            self.counts["bad"] += 1
            self.events.append(EmulatorEvent(now, "bad", str(exc)))
            return
        if rec.device_id != self.device_id:
            return
        if isinstance(rec, ServoCommand):
            self._servo = rec.on
            self._host_pd = False
            if not rec.on:
                with self._lock:
                    self._tau = np.zeros(N_JOINTS)
            self.events.append(EmulatorEvent(now, "servo_on" if rec.on else "servo_off"))
        elif isinstance(rec, PeriodicRead):
            self._period_ms = rec.position_ms
            self.events.append(EmulatorEvent(now, "periodic", rec))
        elif isinstance(rec, TorqueCommand):
            f = rec.finger
            with self._lock:
                if self._servo and self._hold <= 0:
                    self._tau[4 * f:4 * f + 4] = rec.torque_Nm
                self._reply_mask |= 1 << f
                self._host_pd = self._host_pd or self._servo
            self.counts["torque_frames"] += 1
            self.events.append(EmulatorEvent(now, "torque", rec))
        elif isinstance(rec, OtherFrame) and rec.is_remote:
            if rec.msg_id == ID_INFO:
                data = bytes([self.hw_version & 0xFF, 0, 1, 0, 0, 30, 1 if self._servo else 0, 0])
                self._send(CanFrame(wire_id(ID_INFO, self.device_id), data))
            elif rec.msg_id == ID_SERIAL:
                self._send(CanFrame(wire_id(ID_SERIAL, self.device_id), self.serial.encode()[:8].ljust(8, b"0")))
        elif isinstance(rec, FingerPosition):
            pass  # another hand on the bus

    def _emit_positions(self, now: float) -> None:
        with self._lock:
            q = self._q.copy()
            self._reply_mask = 0
            if self._hold > 0:
                self._hold -= 1
        frames = [encode_position(f, q[4 * f:4 * f + 4], self.device_id) for f in range(N_FINGERS)]
        counts = np.concatenate([np.frombuffer(fr.data, dtype="<i2") for fr in frames]).astype(np.int64)
        self.sent_sets.append((self._t_emu if self.lockstep else now, q, counts))
        for fr in frames:
            if self.lockstep:
                msg = fr.to_message()
                msg.timestamp = self._t_wall0 + self._t_emu
                self._send_message(msg)
            else:
                self._send(fr)
        self.counts["sets"] += 1

    def _step_lockstep(self, period_s: float) -> None:
        """Integrate exactly one stream period on the emulated clock."""
        with self._lock:
            self._integrate(period_s)
        self._t_emu += period_s

    def _run(self) -> None:
        next_emit: float | None = None
        self._last_emit_wall = time.monotonic()
        self._waiting_reply = False
        while not self._stop.is_set():
            bus = self._bus
            if bus is None:
                break
            now = time.monotonic()
            period = self._period_ms / 1000.0
            if period > 0 and next_emit is None:
                next_emit = now + period
            timeout = 0.005 if next_emit is None else min(max(next_emit - now, 0.0), 0.005)
            if self._waiting_reply:
                timeout = 0.001  # recv returns as soon as the reply's frames arrive
            try:
                msg = bus.recv(timeout=timeout)
            except Exception:  # noqa: BLE001 - bus closed under us
                break
            now = time.monotonic()
            if not self.lockstep:
                self._advance(now)
            if msg is not None:
                self._handle(msg, now)
            period = self._period_ms / 1000.0
            if period <= 0:
                next_emit = None
                continue
            if next_emit is not None and now >= next_emit:
                if self.lockstep:
                    # the host's reply to the last set (all four torque frames), unless it does not
                    # run a PD loop or is later than reply_timeout_s (then the hand keeps its torque)
                    waiting = self._servo and self._host_pd and self._reply_mask != 0x0F
                    self._waiting_reply = waiting and now - self._last_emit_wall < self.reply_timeout_s
                    if self._waiting_reply:
                        continue
                    self._step_lockstep(period)
                self._last_emit_wall = now
                if self._streaming:
                    self._emit_positions(now)
                next_emit += period
                if next_emit < now:  # fell behind (scheduling): resynchronise, don't burst
                    next_emit = now + period


# ============================================================================ xela_server
def default_frame_path() -> Path | None:
    """The real right-hand capture ``$TWIN_SHARED/real/XR23AHRCPP_frame.json``; None when the
    ``TWIN_SHARED`` environment variable is unset or the file is not there."""
    env = os.environ.get("TWIN_SHARED")
    if not env:
        return None
    p = Path(env) / "real" / "XR23AHRCPP_frame.json"
    return p if p.is_file() else None


def rest_counts() -> np.ndarray:
    """A synthetic (368, 3) rest frame (x = y = 0x8000, z = 36535, the real hand's z mean)."""
    c = np.empty((N_TAXELS, 3), dtype=np.uint16)
    c[:, 0] = c[:, 1] = 0x8000
    c[:, 2] = 36535
    return c


MALFORMED = {
    "json": lambda good: good[: len(good) // 2],  # truncated JSON
    "count": lambda good: json.dumps({"message": 1, "time": time.time(), "sensors": 1, "1": {
        "model": "XR23AHRCPP", "taxels": N_TAXELS, "integer": [32768] * (N_TAXELS * 3 - 3)}}),
    "hex": lambda good: json.dumps({"message": 1, "time": time.time(), "sensors": 1, "1": {
        "model": "XR23AHRCPP", "data": ",".join(["ZZZZ"] * (N_TAXELS * 3))}}),
    "binary": lambda good: b"\x00\xff\x00garbage",
}


class XelaServerEmulator:
    """Loopback xela_server: Welcome, then frames at ``rate_hz`` (83 Hz) to every client.

    ``counts``: None -> the frame file(s) ``frame_paths`` (default: the real capture,
    :func:`default_frame_path`, or a synthetic rest frame without it); a (368, 3) array -> that
    frame; (T, 368, 3) -> cycled.
    ``noise_counts`` adds Gaussian noise (std, counts) from ``np.random.default_rng(seed)``.
    ``model`` is the sensor model it reports: None -> that of the first frame file (the left capture
    reports ``XR23AHLCPP``), else ``XR23AHRCPP``.
    """

    def __init__(self, counts: np.ndarray | None = None, *, frame_paths: list[Path] | None = None,
                 host: str = "127.0.0.1", port: int = 0, rate_hz: float = 83.0, noise_counts: float = 0.0,
                 seed: int = 0, send_welcome: bool = True, model: str | None = None):
        if counts is None:
            paths = list(frame_paths) if frame_paths else [p for p in [default_frame_path()] if p is not None]
            parsed = [parse_frame(Path(p).read_text(), source=str(p)) for p in paths]
            frames = [f.counts for f in parsed]
            counts = np.stack(frames) if frames else rest_counts()[None]
            if model is None and parsed:
                model = parsed[0].model
        model = "XR23AHRCPP" if model is None else str(model)
        counts = np.asarray(counts)
        if counts.ndim == 2:
            counts = counts[None]
        if counts.shape[1:] != (N_TAXELS, 3):
            raise ValueError(f"counts must be (368, 3) or (T, 368, 3), got {counts.shape}")
        self._counts = counts.astype(np.uint16)
        self.host, self._port_req, self.rate_hz = host, int(port), float(rate_hz)
        self.noise_counts = float(noise_counts)
        self._rng = np.random.default_rng(seed)
        self.send_welcome, self.model = send_welcome, model
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._server = None
        self._clients: set = set()
        self._port: int | None = None
        self._paused = False
        self._stale = False
        self._inject: collections.deque = collections.deque()
        self._message = 0
        self._last_text: str | None = None
        self.frames_sent = 0
        self.last_good_send_wall_s: float | None = None

    # ------------------------------------------------------------------ lifecycle
    @property
    def port(self) -> int:
        if self._port is None:
            raise RuntimeError("XelaServerEmulator not started")
        return self._port

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def start(self, timeout_s: float = 5.0) -> "XelaServerEmulator":
        """Bind (port 0 -> a free port, see :attr:`port`) and start streaming."""
        if self._thread is not None:
            return self
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, name="xela-emulator", daemon=True)
        self._thread.start()
        fut = asyncio.run_coroutine_threadsafe(self._start(), self._loop)
        fut.result(timeout_s)
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        """Close the server and every connection now (the peer vanishes); idempotent."""
        loop = self._loop
        if loop is None:
            return
        try:
            asyncio.run_coroutine_threadsafe(self._stop(), loop).result(timeout_s)
        finally:
            loop.call_soon_threadsafe(loop.stop)
            if self._thread is not None:
                self._thread.join(timeout_s)
            loop.close()
            self._loop = None
            self._thread = None
            self._port_req = self._port or self._port_req  # a restart reuses the same port

    def __enter__(self) -> "XelaServerEmulator":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # ------------------------------------------------------------------ knobs
    def pause(self) -> None:
        """Keep the connection open but send nothing."""
        self._paused = True

    def resume(self) -> None:
        self._paused = False
        self._stale = False

    def go_stale(self) -> None:
        """Keep sending, but repeat the last frame (same message counter): stale data."""
        self._stale = True

    def inject(self, text: str | bytes) -> None:
        """Send ``text`` once (in place of the next frame) to every client."""
        self._inject.append(text)

    def inject_malformed(self, kind: str = "json") -> None:
        """Inject a malformed frame: ``json`` (truncated), ``count`` (wrong value count), ``hex``, ``binary``."""
        if kind not in MALFORMED:
            raise ValueError(f"kind must be one of {sorted(MALFORMED)}, got {kind!r}")
        good = self._last_text or serialize_frame(self._counts[0])
        self._inject.append(MALFORMED[kind](good))

    def set_counts(self, counts: np.ndarray) -> None:
        """Stream these (368, 3) or (T, 368, 3) counts from now on."""
        c = np.asarray(counts)
        self._counts = (c[None] if c.ndim == 2 else c).astype(np.uint16)

    def drop_clients(self) -> None:
        """Close every client connection but keep listening (clients should reconnect)."""
        if self._loop is not None:
            asyncio.run_coroutine_threadsafe(self._close_clients(), self._loop).result(2.0)

    @property
    def n_clients(self) -> int:
        return len(self._clients)

    # ------------------------------------------------------------------ async side
    async def _start(self) -> None:
        self._server = await _ws_serve(self._handler, self.host, self._port_req, compression=None,
                                       max_size=None)
        self._port = int(list(self._server.sockets)[0].getsockname()[1])
        self._producer = asyncio.get_running_loop().create_task(self._produce())

    async def _close_clients(self) -> None:
        for ws in list(self._clients):
            try:
                await ws.close()
            except Exception:  # noqa: BLE001
                pass

    async def _stop(self) -> None:
        self._producer.cancel()
        self._server.close()
        await self._close_clients()
        try:
            await asyncio.wait_for(self._server.wait_closed(), 2.0)
        except (asyncio.TimeoutError, Exception):  # noqa: BLE001
            pass
        self._clients.clear()

    async def _handler(self, ws, *_path) -> None:
        if self.send_welcome:
            await ws.send(json.dumps({"message": "Welcome", "time": time.time(), "version": "twin-emulator",
                                      "sensors": 1, "model": self.model}))
        self._clients.add(ws)
        try:
            await ws.wait_closed()
        finally:
            self._clients.discard(ws)

    def _next_text(self) -> tuple[str | bytes, bool]:
        if self._inject:
            return self._inject.popleft(), False
        if self._stale and self._last_text is not None:
            return self._last_text, False
        self._message += 1
        c = self._counts[(self._message - 1) % len(self._counts)]
        if self.noise_counts > 0:
            c = np.clip(c + self._rng.normal(0.0, self.noise_counts, c.shape), 0, 0xFFFF).round().astype(np.uint16)
        text = serialize_frame(c, message=self._message, model=self.model, version="twin-emulator")
        self._last_text = text
        return text, True

    async def _produce(self) -> None:
        period = 1.0 / self.rate_hz
        loop = asyncio.get_running_loop()
        nxt = loop.time()
        while True:
            nxt += period
            delay = nxt - loop.time()
            if delay < -period:
                nxt = loop.time()
                delay = 0.0
            await asyncio.sleep(max(delay, 0.0))
            if self._paused or not self._clients:
                continue
            text, good = self._next_text()
            for ws in list(self._clients):
                try:
                    await ws.send(text)
                except Exception:  # noqa: BLE001 - client gone
                    self._clients.discard(ws)
            self.frames_sent += 1
            if good:
                self.last_good_send_wall_s = time.time()


# ============================================================================ command line
def main(argv: list[str] | None = None) -> int:
    """Run both emulators until Ctrl-C, for a RealBackend in another process.

    The in-process ``virtual`` CAN interface cannot cross processes: use e.g.
    ``--interface udp_multicast --channel 239.74.163.2`` or ``--interface socketcan --channel vcan0``
    and the same two values in the backend's ``[can]`` table.
    """
    ap = argparse.ArgumentParser(prog="python -m twin.backends.emulators", description=main.__doc__)
    ap.add_argument("--interface", default="udp_multicast")
    ap.add_argument("--channel", default="239.74.163.2")
    ap.add_argument("--device-id", type=int, default=0)
    ap.add_argument("--xela-port", type=int, default=5000)
    ap.add_argument("--frame", type=Path, action="append",
                    help="xela frame JSON file(s) to stream (default: $TWIN_SHARED/real/XR23AHRCPP_frame.json, "
                         "else a synthetic rest frame)")
    ap.add_argument("--noise-counts", type=float, default=0.0)
    args = ap.parse_args(argv)
    with AllegroEmulator(args.channel, interface=args.interface, device_id=args.device_id) as hand, \
            XelaServerEmulator(frame_paths=args.frame, port=args.xela_port, noise_counts=args.noise_counts) as xela:
        print(f"Allegro emulator on CAN interface={args.interface!r} channel={args.channel!r}; "
              f"xela_server emulator on {xela.url}. Ctrl-C to stop.", file=sys.stderr)
        try:
            while True:
                time.sleep(1.0)
                print(f"servo={'on' if hand.servo_on else 'off'} period={hand.period_ms} ms "
                      f"sets={hand.counts['sets']} torque_frames={hand.counts['torque_frames']} "
                      f"xela_frames={xela.frames_sent}", file=sys.stderr)
        except KeyboardInterrupt:
            pass
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
