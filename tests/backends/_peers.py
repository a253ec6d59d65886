"""Test helpers shared by the hardware-free backend tests: a CAN bus recorder, a polling wait and a clock
that moves only when the test says so."""
from __future__ import annotations

import threading
import time

import can


class BusRecorder:
    """Records every frame on a python-can virtual channel (list of can.Message)."""

    def __init__(self, channel: str):
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.msgs: list[can.Message] = []
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self):
        while not self._stop.is_set():
            m = self.bus.recv(timeout=0.01)
            if m is not None:
                self.msgs.append(m)

    def close(self):
        self._stop.set()
        self._t.join(2)
        self.bus.shutdown()

    def by_msg_id(self, msg_id: int):
        return [m for m in list(self.msgs) if (m.arbitration_id >> 2) == msg_id]

    of = by_msg_id

    def torques(self):
        return [m for m in list(self.msgs) if 0x60 <= (m.arbitration_id >> 2) < 0x64]


def wait_until(pred, timeout_s=3.0):
    """Poll ``pred`` every 5 ms until true or ``timeout_s``; returns its last value."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.005)
    return pred()


class ManualClock:
    """A clock (s) for ``XelaClient(clock=...)``: ``clock()`` reads it; it moves only by ``advance(dt_s)``."""

    def __init__(self, t0_s: float = 1000.0):
        self.t_s = float(t0_s)

    def __call__(self) -> float:
        return self.t_s

    def advance(self, dt_s: float) -> None:
        self.t_s += float(dt_s)
