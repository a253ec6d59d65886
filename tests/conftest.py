"""Shared fixtures: the hand, and the reference data folder (its ``real/`` recordings, read-only)."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
# Subprocesses of the tests (`python -m twin ...` in a temporary folder, spawned workers) import the
# twin of this checkout, whichever twin the interpreter has installed.
os.environ["PYTHONPATH"] = os.pathsep.join([str(REPO)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep)
                                                         if p and p != str(REPO)])

# Time in the tests. The joints' motion is checked on the emulated hand's own clock
# (``AllegroEmulator(lockstep=True)``: it waits for each PD reply), so those checks do not depend on
# how busy the machine is; a late host is scheduled on that clock (``hold_torque``), not left to luck.
# The tactile client's receive times and ages are checked on a clock the test moves by hand
# (``XelaClient(clock=...)``, ``tests/backends/_peers.ManualClock``). Tests that are not about the
# watchdog run with a load-tolerant one (0.5 s). What must be timed on the wall clock (the 100 ms
# watchdogs, the 20 Hz pacing, a timeout) is marked ``@pytest.mark.wallclock``; those tests run one
# after another on one worker under ``pytest -n 2`` (they form the xdist group "wallclock", with
# ``--dist loadgroup`` in pyproject.toml), and the tests that start several processes
# (``@pytest.mark.processes``) join that group, so they never share the 2 cores with a wall-clock
# check. Each wall-clock bound states its slack where it is asserted. ``tests/stress.sh`` runs the
# suite repeatedly beside busy processes and counts failures per test.
WALLCLOCK_GROUP = "wallclock"


def pytest_collection_modifyitems(config, items) -> None:
    """Put the ``wallclock`` and ``processes`` tests in one xdist group (see the note above)."""
    for item in items:
        if item.get_closest_marker("wallclock") or item.get_closest_marker("processes"):
            item.add_marker(pytest.mark.xdist_group(WALLCLOCK_GROUP))


def shared_dir() -> Path:
    """The reference data folder: ``$TWIN_SHARED``, else (a test-time convention) a folder named
    ``shared`` beside the checkout (CI lays a copy there) or beside its parent folder."""
    env = os.environ.get("TWIN_SHARED")
    cands = [Path(env)] if env else []
    cands += [REPO.parent / "shared", REPO.parent.parent / "shared"]
    for c in cands:
        if (c / "real" / "XR23AHRCPP_frame.json").is_file():
            return c
    raise FileNotFoundError(f"shared/ reference data not found (tried {cands}); set TWIN_SHARED")


@pytest.fixture(scope="session")
def shared() -> Path:
    return shared_dir()


@pytest.fixture(scope="session")
def real_dir(shared: Path) -> Path:
    return shared / "real"


@pytest.fixture(scope="session")
def hand():
    from twin.hand import load_hand

    return load_hand()


def _run_twin(*args: str, cwd: Path, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "twin", *args], cwd=cwd, capture_output=True, text=True,
                          check=check)


@pytest.fixture(scope="session")
def twin_cli():
    """``twin_cli(*args, cwd=DIR, check=True)``: run ``python -m twin ARGS`` in DIR, output captured."""
    return _run_twin
