"""XelaClient against the loopback xela_server emulator (real WebSocket transport, no mocks)."""
from __future__ import annotations

import asyncio
import json
import logging
import re
import threading
import time
import uuid
from typing import Callable

import numpy as np
import pytest

from twin.backends.emulators import XelaServerEmulator
from _peers import ManualClock, wait_until
from twin.backends.xela_ws import XelaClient
from twin.tactile.xela import parse_frame


@pytest.fixture
def server(real_dir):
    srv = XelaServerEmulator(frame_paths=[real_dir / "XR23AHRCPP_frame.json"]).start()
    yield srv
    srv.stop()


def test_welcome_then_real_frames(server, real_dir):
    assert server.port > 0
    ref = parse_frame((real_dir / "XR23AHRCPP_frame.json").read_text(), source="ref").counts
    clock = ManualClock()
    with XelaClient("127.0.0.1", server.port, clock=clock) as cli:
        s1 = cli.wait_for_frame(3.0)
        s2 = cli.wait_for_frame(1.0, after_seq=s1.seq)
        np.testing.assert_array_equal(s2.frame.counts, ref)
        assert s2.frame.counts.shape == (368, 3) and s2.frame.counts.dtype == np.uint16
        assert s2.frame.message > s1.frame.message
        st = cli.stats()
        assert st.welcome is not None and st.welcome["message"] == "Welcome"
        assert st.connected and st.connects == 1 and st.bad_frames == 0
        # receive times are on the client's clock: frames arrive at its reading, and the age is measured on it
        assert s1.rx_time_s == s2.rx_time_s == clock() and cli.age_s() == 0.0
        clock.advance(0.25)
        assert wait_until(lambda: cli.latest().rx_time_s == clock())  # the stream goes on: a frame at 1000.25 s
        assert cli.age_s() == 0.0 and cli.age_s(now=clock() + 0.1) == pytest.approx(0.1)


def test_malformed_frames_are_counted_not_raised(server):
    with XelaClient(url=server.url) as cli:
        cli.wait_for_frame(3.0)
        for kind in ("json", "count", "hex", "binary"):
            server.inject_malformed(kind)
        assert wait_until(lambda: cli.stats().bad_frames >= 4)
        errs = " | ".join(cli.errors)
        assert "not valid JSON" in errs and "expected 1104" in errs and "bad hex" in errs
        seq = cli.latest().seq
        cli.wait_for_frame(1.0, after_seq=seq)  # good frames keep coming on the same connection
        assert cli.stats().connects == 1 and cli.running


def test_stale_frames_do_not_refresh_the_age(server):
    clock = ManualClock()
    with XelaClient(url=server.url, clock=clock) as cli:
        cli.wait_for_frame(3.0)
        server.go_stale()
        assert wait_until(lambda: cli.stats().stale_frames >= 5)
        clock.advance(0.2)
        n = cli.stats().stale_frames
        assert wait_until(lambda: cli.stats().stale_frames >= n + 5)  # more stale frames at 1000.2 s
        assert cli.age_s() == pytest.approx(0.2) and cli.latest().rx_time_s == 1000.0
        server.resume()
        s = cli.wait_for_frame(1.0)
        # a fresh frame refreshed the age: it counts from that frame's arrival, after the resume
        assert s.rx_time_s == clock() and cli.age_s() == 0.0


def test_reconnects_with_backoff_after_the_server_goes_away(server):
    clock = ManualClock()
    with XelaClient(url=server.url, reconnect_min_s=0.02, reconnect_max_s=0.2, clock=clock) as cli:
        cli.wait_for_frame(3.0)
        server.stop()
        assert wait_until(lambda: not cli.stats().connected)
        assert wait_until(lambda: "Refused" in (cli.stats().last_error or ""))  # it tried again
        clock.advance(0.3)
        assert cli.age_s() == pytest.approx(0.3)  # no frame while the server is away
        server.start()  # same port
        s = cli.wait_for_frame(3.0)
        st = cli.stats()
        assert st.connects == 2 and st.disconnects == 1 and st.connected
        assert s.rx_time_s == clock() and cli.age_s() == 0.0


@pytest.mark.wallclock
def test_no_server_times_out_cleanly():
    srv = XelaServerEmulator().start()
    port = srv.port
    srv.stop()  # nothing listens there now
    cli = XelaClient("127.0.0.1", port, reconnect_min_s=0.02).start()
    t0 = time.monotonic()
    with pytest.raises(TimeoutError, match=str(port)):
        cli.wait_for_frame(0.3)
    cli.stop()
    # the 0.3 s timeout plus stopping the client thread (a reconnect back-off of 20 ms): seconds spare
    assert time.monotonic() - t0 < 5.0 and not cli.running


# ----------------------------------------------------------------------------- an independent peer
class Peer:
    """A minimal xela_server stand-in written directly on ``websockets`` (not XelaServerEmulator):
    sends a Welcome to each client, then exactly the messages the test hands to :meth:`send`."""

    def __init__(self):
        from websockets.asyncio.server import serve

        self._serve = serve
        self.loop = asyncio.new_event_loop()
        self.clients: list = []
        self.accepted = 0
        self._thread = threading.Thread(target=self.loop.run_forever, name="test-xela-peer", daemon=True)
        self._thread.start()
        self.server = asyncio.run_coroutine_threadsafe(self._start(), self.loop).result(5.0)
        self.port = int(list(self.server.sockets)[0].getsockname()[1])
        self.url = f"ws://127.0.0.1:{self.port}"

    async def _start(self):
        return await self._serve(self._handler, "127.0.0.1", 0, max_size=None, compression=None)

    async def _handler(self, ws):
        self.accepted += 1
        await ws.send(json.dumps({"message": "Welcome", "time": time.time(), "version": "test-peer"}))
        self.clients.append(ws)
        await ws.wait_closed()

    def send(self, *texts: str | bytes) -> None:
        """Send these messages, in order, to every connected client."""
        async def go():
            for t in texts:
                for ws in list(self.clients):
                    await ws.send(t)
        asyncio.run_coroutine_threadsafe(go(), self.loop).result(10.0)

    def close(self) -> None:
        async def stop():
            self.server.close()
            for ws in list(self.clients):
                await ws.close()
            await self.server.wait_closed()
        try:
            asyncio.run_coroutine_threadsafe(stop(), self.loop).result(5.0)
        finally:
            self.loop.call_soon_threadsafe(self.loop.stop)
            self._thread.join(5.0)
            self.loop.close()


@pytest.fixture
def peer():
    p = Peer()
    yield p
    p.close()


@pytest.fixture(scope="module")
def real_text(real_dir) -> dict[str, str]:
    return {n: (real_dir / f"{n}_frame.json").read_text() for n in ("XR23AHRCPP", "XR23AHLCPP")}


def numbered(text: str, message: int) -> str:
    """The real frame's text (raw newlines kept) with its counter set to ``message``."""
    out, n = re.subn(r'"message":\d+', f'"message":{message}', text, count=1)
    assert n == 1
    return out


def _flip(text: str, at: int) -> bytes:
    b = bytearray(text.encode())
    b[at] ^= 0xC0
    return bytes(b)


# one malformed message per fuzz family (see tests/tactile/test_frame_fuzz.py), keyed by what it breaks
MALFORMED_FAMILIES: dict[str, Callable[[str], str | bytes]] = {
    "truncated": lambda t: t[: len(t) // 3],
    "byte flip (not UTF-8)": lambda t: _flip(t, 200),
    "byte flip (bad hex)": lambda t: t.replace("8056", "8\x056", 1),
    "1e999 in taxels": lambda t: t.replace('"taxels":368', '"taxels":1e999', 1),
    "1e999 in message": lambda t: re.sub(r'"message":\d+', '"message":1e999', t, count=1),
    "null sensor": lambda t: '{"message":1,"time":1.0,"1":null}',
    "taxels null": lambda t: '{"message":1,"time":1.0,"1":{"model":"XR23AHRCPP","taxels":null}}',
    "true as a count": lambda t: re.sub(r'"integer":\[\d+', '"integer":[true', t, count=1),
    "string as a count": lambda t: re.sub(r'"integer":\[\d+', '"integer":["32768"', t, count=1),
    "deep brackets": lambda t: "[" * 100000,
    "deep brackets in a Welcome": lambda t: '{"message":"Welcome","x":' + "[" * 3000,
    "NaN temperature": lambda t: re.sub(r'"temp":\[[\d.E]+', '"temp":[NaN', t, count=1),
    "over 1 MiB": lambda t: t[:-2] + " " * (1 << 20) + t[-2:],
    "not JSON at all": lambda t: b"\x00\xff\x00garbage",
}


def test_malformed_families_between_good_frames_keep_the_connection(peer, real_text):
    good = real_text["XR23AHRCPP"]
    with XelaClient(url=peer.url, expected_model="XR23AHRCPP") as cli:
        assert wait_until(lambda: peer.clients, 5.0)
        k = 1
        peer.send(numbered(good, k))
        cli.wait_for_frame(5.0, after_seq=0)
        for name, make in MALFORMED_FAMILIES.items():
            bad = make(good)
            peer.send(bad, numbered(good, k + 1))
            k += 1
            assert wait_until(lambda: cli.stats().frames == k, 5.0), (name, cli.stats())
            assert cli.latest().frame.message == k
        st = cli.stats()
        assert st.connects == 1 and st.disconnects == 0 and st.connected and peer.accepted == 1
        assert st.bad_frames == len(MALFORMED_FAMILIES) and st.frames == k and st.stale_frames == 0
        errs = list(cli.errors)
        assert len(errs) == len(MALFORMED_FAMILIES)
        assert all("parser failed" not in e for e in errs)  # every one was a FrameError
        joined = " | ".join(errs)
        for part in ("nesting depth 100000", "not UTF-8", "field 'taxels'", "expected an integer count, got true", "got string '32768'",
                     "field 'temp' value 0 (taxel 0): nan is not finite", "exceeds the 1048576"):
            assert part in joined
        np.testing.assert_array_equal(cli.latest().frame.counts, parse_frame(good).counts)


def test_wrong_model_frames_are_bad_and_named(peer, real_text):
    with XelaClient(url=peer.url, expected_model="XR23AHRCPP") as cli:
        assert wait_until(lambda: peer.clients, 5.0)
        peer.send(*(numbered(real_text["XR23AHLCPP"], m) for m in range(1, 4)))
        assert wait_until(lambda: cli.stats().bad_frames == 3, 5.0)
        st = cli.stats()
        assert st.wrong_model_frames == 3 and st.frames == 0 and st.connects == 1
        assert "'XR23AHLCPP'" in st.last_error and "'XR23AHRCPP'" in st.last_error
        with pytest.raises(TimeoutError, match=r"3 frames of sensor model 'XR23AHLCPP', expected 'XR23AHRCPP'"):
            cli.wait_for_frame(0.2)
        peer.send(numbered(real_text["XR23AHRCPP"], 4))  # the right hand's frames are accepted
        assert cli.wait_for_frame(5.0, after_seq=0).frame.model == "XR23AHRCPP"


def test_restarted_server_counter_resynchronises(peer, real_text, caplog):
    good = real_text["XR23AHRCPP"]
    with XelaClient(url=peer.url, resync_after=5) as cli:
        assert wait_until(lambda: peer.clients, 5.0)
        peer.send(*(numbered(good, m) for m in range(1000, 1003)))
        assert wait_until(lambda: cli.stats().frames == 3, 5.0)
        # older frames in no order (a replay): stale, never followed
        peer.send(*(numbered(good, m) for m in (900, 800, 700, 600, 500, 400, 1002)))
        assert wait_until(lambda: cli.stats().stale_frames == 7, 5.0)
        assert cli.stats().resyncs == 0 and cli.latest().frame.message == 1002
        # a restarted server behind a proxy: the same connection, a counter from 1 upwards
        with caplog.at_level(logging.WARNING, logger="twin.backends.xela_ws"):
            peer.send(*(numbered(good, m) for m in range(1, 8)))
            assert wait_until(lambda: cli.stats().frames == 6, 5.0), cli.stats()
        st = cli.stats()
        assert st.resyncs == 1 and st.stale_frames == 7 + 4 and st.connects == 1
        assert cli.latest().frame.message == 7  # 5 resynchronised, then 6 and 7 followed
        assert any("resynchronised" in r.getMessage() for r in caplog.records)


def test_real_backend_reset_fails_on_the_wrong_hand(real_dir):
    """Only XR23AHLCPP (left) frames reach a right-hand RealBackend: reset() is a HardwareFault
    naming both models, and the same left frames serve a left-hand backend."""
    from twin.backends.emulators import AllegroEmulator
    from twin.backends.real import CanConfig, HardwareFault, RealBackend, RealConfig, XelaConfig
    from twin.hand import load_hand

    left = parse_frame((real_dir / "XR23AHLCPP_frame.json").read_text()).counts
    for variant, ok in (("uskin_4mm", False), ("uskin_4mm_left", True)):
        spec = load_hand(variant)
        ch = f"xela-model-{uuid.uuid4().hex[:8]}"
        with AllegroEmulator(ch, spec=spec), \
                XelaServerEmulator(frame_paths=[real_dir / "XR23AHLCPP_frame.json"]) as srv:
            assert srv.model == "XR23AHLCPP"
            cfg = RealConfig(can=CanConfig(interface="virtual", channel=ch), watchdog_s=0.5, startup_timeout_s=1.5,
                             xela=XelaConfig(port=srv.port, reconnect_min_s=0.02))
            with RealBackend(cfg, spec=spec) as hand:
                if ok:
                    obs = hand.reset()
                    np.testing.assert_array_equal(obs.tactile_counts, left)
                    assert hand.xela.stats().wrong_model_frames == 0
                else:
                    with pytest.raises(HardwareFault, match=r"model 'XR23AHLCPP', expected 'XR23AHRCPP'"):
                        hand.reset()
                    assert hand.xela.stats().wrong_model_frames > 0
