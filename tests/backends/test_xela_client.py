"""XelaClient against the loopback xela_server emulator (real WebSocket transport, no mocks)."""
from __future__ import annotations

import time

import numpy as np
import pytest

from twin.backends.emulators import XelaServerEmulator
from _peers import wait_until
from twin.backends.xela_ws import XelaClient
from twin.tactile.xela import parse_frame

pytestmark = pytest.mark.xdist_group("realtime")  # wall-clock checks: see tests/conftest.py


@pytest.fixture
def server(real_dir):
    srv = XelaServerEmulator(frame_paths=[real_dir / "XR23AHRCPP_frame.json"]).start()
    yield srv
    srv.stop()


def test_welcome_then_real_frames(server, real_dir):
    assert server.port > 0
    ref = parse_frame((real_dir / "XR23AHRCPP_frame.json").read_text(), source="ref").counts
    with XelaClient("127.0.0.1", server.port) as cli:
        s1 = cli.wait_for_frame(3.0)
        s2 = cli.wait_for_frame(1.0, after_seq=s1.seq)
        np.testing.assert_array_equal(s2.frame.counts, ref)
        assert s2.frame.counts.shape == (368, 3) and s2.frame.counts.dtype == np.uint16
        assert s2.frame.message > s1.frame.message
        st = cli.stats()
        assert st.welcome is not None and st.welcome["message"] == "Welcome"
        assert st.connected and st.connects == 1 and st.bad_frames == 0
        assert cli.age_s() < 0.5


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
    with XelaClient(url=server.url) as cli:
        cli.wait_for_frame(3.0)
        server.go_stale()
        assert wait_until(lambda: cli.stats().stale_frames >= 5)
        assert cli.age_s() > 0.03
        server.resume()
        cli.wait_for_frame(1.0)
        assert cli.age_s() < 0.1


def test_reconnects_with_backoff_after_the_server_goes_away(server):
    with XelaClient(url=server.url, reconnect_min_s=0.02, reconnect_max_s=0.2) as cli:
        cli.wait_for_frame(3.0)
        server.stop()
        assert wait_until(lambda: not cli.stats().connected)
        time.sleep(0.3)
        assert cli.age_s() > 0.3
        assert "Refused" in (cli.stats().last_error or "")
        server.start()  # same port
        cli.wait_for_frame(3.0)
        st = cli.stats()
        assert st.connects == 2 and st.disconnects == 1 and st.connected


def test_no_server_times_out_cleanly():
    srv = XelaServerEmulator().start()
    port = srv.port
    srv.stop()  # nothing listens there now
    cli = XelaClient("127.0.0.1", port, reconnect_min_s=0.02).start()
    t0 = time.monotonic()
    with pytest.raises(TimeoutError, match=str(port)):
        cli.wait_for_frame(0.3)
    cli.stop()
    assert time.monotonic() - t0 < 2.5 and not cli.running
