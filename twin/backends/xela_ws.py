"""XELA xela_server (1.7/1.8) WebSocket client: ``ws://host:5000``, a Welcome message, then JSON frames.

:class:`XelaClient` runs an asyncio loop in one daemon thread (``xela-ws``). It connects,
skips the Welcome message, parses every frame with the ONE parser
(:func:`twin.tactile.xela.parse_frame`) and keeps the latest good frame with its receive time.

* Bad frames (any :class:`~twin.tactile.xela.FrameError`: invalid JSON, wrong taxel count, bad
  hex, ...; a frame of another sensor ``model`` than ``expected_model``) are counted and recorded,
  never raised, and the client keeps the same connection. Only transport errors (refused, reset,
  closed, a message over :data:`MAX_WS_MESSAGE_BYTES`) end a connection; it is retried with
  exponential backoff.
* Stale frames (message counter not increasing, or, optionally, a sender clock too far from ours)
  are counted and do not refresh the age. A counter that goes *backwards* for
  ``resync_after`` consecutive frames that themselves increase (a restarted server behind a proxy
  that kept our connection open) is taken as the new sequence: a logged warning, ``resyncs`` + 1.

Readers on other threads only read immutable snapshots (:class:`XelaSample`, :class:`XelaStats`).
"""
from __future__ import annotations

import asyncio
import collections
import json
import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import Callable

from twin.tactile.xela import MAX_FRAME_BYTES, N_TAXELS, FrameError, XelaFrame, parse_frame

try:  # websockets >= 13
    from websockets.asyncio.client import connect as _ws_connect
except ImportError:  # pragma: no cover - websockets 12 legacy API
    from websockets import connect as _ws_connect  # type: ignore[no-redef]

DEFAULT_PORT = 5000
# Largest WebSocket message accepted at all. Messages up to this size reach the parser (over
# MAX_FRAME_BYTES: one bad frame, same connection); a larger one is a transport error (websockets
# closes with code 1009) and the client reconnects. Bounds the memory a peer can make us buffer.
MAX_WS_MESSAGE_BYTES = 4 * MAX_FRAME_BYTES
RESYNC_AFTER = 5  # consecutive backwards (but increasing) counters before following the new sequence

log = logging.getLogger(__name__)


def expected_model(variant: str) -> str:
    """The XELA uSkin product on a hand variant (XELA's model names): ``XR23AHLCPP`` on the left hand
    (``*_left`` variants), ``XR23AHRCPP`` otherwise."""
    return "XR23AHLCPP" if str(variant).endswith("_left") else "XR23AHRCPP"


def _connect_kwargs() -> dict:
    """No compression (xela_server does not use it), and no system proxy for a lab-LAN sensor."""
    import inspect

    try:
        params = inspect.signature(_ws_connect.__init__).parameters
    except (TypeError, ValueError):  # pragma: no cover
        params = {}
    kw: dict = {"compression": None}
    if "proxy" in params:  # websockets >= 15 honours *_proxy env variables by default
        kw["proxy"] = None
    return kw


@dataclass(frozen=True)
class XelaSample:
    """The latest good frame; ``rx_time_s`` receive time on the client's ``clock`` (s; host monotonic by
    default), ``rx_wall_s`` time.time()."""

    frame: XelaFrame
    seq: int
    rx_time_s: float
    rx_wall_s: float


@dataclass(frozen=True)
class XelaStats:
    """Counters since start."""

    url: str
    connected: bool
    connects: int
    disconnects: int
    frames: int  # good frames
    bad_frames: int  # FrameError (invalid JSON, wrong count, bad hex, ...) and wrong-model frames
    stale_frames: int  # counter not increasing / sender clock too old
    welcome: dict | None
    last_error: str | None
    wrong_model_frames: int = 0  # of bad_frames: a sensor model other than expected_model
    resyncs: int = 0  # counter went backwards RESYNC_AFTER times in a row: followed the new sequence
    expected_model: str | None = None


class XelaClient:
    """Background xela_server client. ``url`` overrides ``host``/``port`` (default ws://host:5000).

    ``max_clock_skew_s`` > 0 also rejects frames whose sender ``time`` differs from our clock by
    more than that (only meaningful when the server runs on a synchronised clock); 0 disables.
    ``expected_model`` (e.g. ``"XR23AHRCPP"``, see :func:`expected_model`): frames of any other
    sensor model are bad frames; None accepts every model. ``resync_after``: see the module doc.
    ``clock`` (s): what receive times (``XelaSample.rx_time_s``) and :meth:`age_s` are measured on;
    default ``time.monotonic``, the clock of the CAN driver's watchdog. The timeouts of
    :meth:`wait_for_frame` are wall time whatever the clock.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = DEFAULT_PORT, *, url: str | None = None,
                 n_taxels: int = N_TAXELS, sensor: str = "1", open_timeout_s: float = 1.0,
                 reconnect_min_s: float = 0.05, reconnect_max_s: float = 1.0, max_clock_skew_s: float = 0.0,
                 expected_model: str | None = None, resync_after: int = RESYNC_AFTER,
                 clock: Callable[[], float] = time.monotonic):
        if int(resync_after) < 1:
            raise ValueError(f"resync_after must be >= 1, got {resync_after}")
        self.url = url or f"ws://{host}:{int(port)}"
        self.n_taxels, self.sensor = int(n_taxels), str(sensor)
        self.expected_model = None if expected_model is None else str(expected_model)
        self.resync_after = int(resync_after)
        self.open_timeout_s = float(open_timeout_s)
        self.reconnect_min_s, self.reconnect_max_s = float(reconnect_min_s), float(reconnect_max_s)
        self.max_clock_skew_s = float(max_clock_skew_s)
        self.clock = clock
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._task: asyncio.Task | None = None
        self._stopping = False
        self._cv = threading.Condition()
        self._latest: XelaSample | None = None
        self._seq = 0
        self._last_counter: int | None = None
        self._back_run = 0  # consecutive backwards frames, each above the one before
        self._back_last: int | None = None
        self._last_wrong_model: str | None = None
        self._n = collections.Counter()
        self._connected = False
        self._welcome: dict | None = None
        self._last_error: str | None = None
        self.errors: collections.deque[str] = collections.deque(maxlen=64)

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> "XelaClient":
        """Start the background thread (connects and reconnects on its own)."""
        if self._thread is not None:
            return self
        self._stopping = False
        ready = threading.Event()
        self._thread = threading.Thread(target=self._thread_main, args=(ready,), name="xela-ws", daemon=True)
        self._thread.start()
        ready.wait(2.0)
        return self

    def stop(self, timeout_s: float = 2.0) -> None:
        """Close the connection and stop the thread (idempotent)."""
        self._stopping = True
        loop, task = self._loop, self._task
        if loop is not None and task is not None and not loop.is_closed():
            try:
                loop.call_soon_threadsafe(task.cancel)
            except RuntimeError:
                pass
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout_s)
        self._thread = None

    def __enter__(self) -> "XelaClient":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # ------------------------------------------------------------------ readers
    def latest(self) -> XelaSample | None:
        """The latest good frame (None before the first)."""
        return self._latest

    def age_s(self, now: float | None = None) -> float:
        """Seconds since the latest good frame arrived, at ``now`` (default: the ``clock``'s reading); inf
        before the first."""
        s = self._latest
        if s is None:
            return math.inf
        return (self.clock() if now is None else now) - s.rx_time_s

    def wait_for_frame(self, timeout_s: float, after_seq: int | None = None) -> XelaSample:
        """Block until a good frame newer than ``after_seq`` (default: the current one) arrives.

        Raises TimeoutError naming the URL, the bad-frame count, a model mismatch if any, and the
        last error.
        """
        after = self._seq if after_seq is None else after_seq
        deadline = time.monotonic() + timeout_s
        with self._cv:
            while self._latest is None or self._latest.seq <= after:
                left = deadline - time.monotonic()
                if left <= 0:
                    n = self._n
                    why = f"{n['bad']} bad and {n['stale']} stale frames"
                    if n["wrong_model"]:
                        why += (f"; {n['wrong_model']} frames of sensor model {self._last_wrong_model!r}, "
                                f"expected {self.expected_model!r}")
                    raise TimeoutError(f"no good xela frame from {self.url} within {timeout_s:.2f} s"
                                       f" ({why}; last error: {self._last_error})")
                self._cv.wait(min(left, 0.05))
            return self._latest

    def stats(self) -> XelaStats:
        n = self._n
        return XelaStats(self.url, self._connected, n["connects"], n["disconnects"], n["frames"], n["bad"],
                         n["stale"], self._welcome, self._last_error, n["wrong_model"], n["resyncs"],
                         self.expected_model)

    # ------------------------------------------------------------------ internals
    def _record(self, err: str) -> None:
        self._last_error = err
        self.errors.append(err)

    def _thread_main(self, ready: threading.Event) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        try:
            self._task = loop.create_task(self._main())
            ready.set()
            loop.run_until_complete(self._task)
        except asyncio.CancelledError:
            pass
        except Exception as exc:  # noqa: BLE001
            self._record(f"client loop died: {exc!r}")
        finally:
            self._connected = False
            try:
                loop.run_until_complete(loop.shutdown_asyncgens())
            finally:
                loop.close()
            ready.set()

    async def _main(self) -> None:
        backoff = self.reconnect_min_s
        while not self._stopping:
            try:
                async with _ws_connect(self.url, open_timeout=self.open_timeout_s, max_size=MAX_WS_MESSAGE_BYTES,
                                       close_timeout=0.2, **_connect_kwargs()) as ws:
                    self._n["connects"] += 1
                    self._connected = True
                    self._last_counter = None
                    self._back_run, self._back_last = 0, None
                    backoff = self.reconnect_min_s
                    async for text in ws:
                        self._handle(text)
                self._record(f"{self.url}: server closed the connection")
            except asyncio.CancelledError:
                raise
            except Exception as exc:  # noqa: BLE001 - refused, reset, handshake, timeout: retry
                self._record(f"{self.url}: {type(exc).__name__}: {exc}")
            if self._connected:
                self._n["disconnects"] += 1
            self._connected = False
            if self._stopping:
                break
            await asyncio.sleep(backoff)
            backoff = min(2 * backoff, self.reconnect_max_s)

    def _bad(self, err: str) -> None:
        self._n["bad"] += 1
        self._record(err)

    def _handle(self, text: str | bytes) -> None:
        """One WebSocket message: the Welcome, or a frame (good, bad or stale). Never raises."""
        if len(text) < 4096:
            small = text.decode("utf-8", errors="replace") if isinstance(text, (bytes, bytearray)) else text
            if "Welcome" in small:
                try:
                    doc = json.loads(small, strict=False)
                except Exception:  # noqa: BLE001 - e.g. RecursionError; parse_frame reports it below
                    doc = None
                if isinstance(doc, dict) and doc.get("message") == "Welcome":
                    self._welcome = doc
                    return
        src = f"{self.url} frame #{self._n['frames'] + self._n['bad'] + self._n['stale'] + 1}"
        try:
            frame = parse_frame(text, n_taxels=self.n_taxels, sensor=self.sensor, source=src)
        except FrameError as exc:
            self._bad(str(exc))
            return
        except Exception as exc:  # noqa: BLE001 - parse_frame raises only FrameError; never let one escape
            self._bad(f"{src}: parser failed ({type(exc).__name__}: {str(exc)[:200]})")
            return
        if self.expected_model is not None and frame.model != self.expected_model:
            self._n["wrong_model"] += 1
            self._last_wrong_model = frame.model
            self._bad(f"{src}: sensor '{self.sensor}' reports model {frame.model!r}, but this client expects "
                      f"{self.expected_model!r} (wrong hand or xela_server model setting)")
            return
        last = self._last_counter
        if last is not None and frame.message < last:
            run = self._back_run + 1 if self._back_last is not None and frame.message > self._back_last else 1
            self._back_run, self._back_last = run, frame.message
            if run < self.resync_after:
                self._n["stale"] += 1
                self._record(f"{src}: stale frame (message {frame.message} < previous {last})")
                return
            self._n["resyncs"] += 1
            self._record(f"{src}: message counter went back from {last} to {frame.message} for {run} "
                         f"frames in a row; following the new sequence (server restarted?)")
            log.warning("%s: message counter went back from %d to %d for %d frames in a row (server "
                        "restarted?); resynchronised", self.url, last, frame.message, run)
        elif last is not None and frame.message == last:
            self._back_run, self._back_last = 0, None
            self._n["stale"] += 1
            self._record(f"{src}: stale frame (message {frame.message} repeats the previous one)")
            return
        self._back_run, self._back_last = 0, None
        if self.max_clock_skew_s > 0 and abs(time.time() - frame.time_s) > self.max_clock_skew_s:
            self._n["stale"] += 1
            self._record(f"{src}: stale frame (sender time {frame.time_s:.3f} is "
                         f"{time.time() - frame.time_s:+.3f} s from ours)")
            return
        self._last_counter = frame.message
        with self._cv:
            self._seq += 1
            self._latest = XelaSample(frame, self._seq, self.clock(), time.time())
            self._n["frames"] += 1
            self._cv.notify_all()
