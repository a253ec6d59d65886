"""One sim trial as a task: the demonstrator's search over variants."""
from __future__ import annotations

import pytest

from twin.orchestrate import tasks
from twin.sim.world import SimulationDiverged


def _diverging_first(monkeypatch, n_bad: int) -> list[int]:
    real, calls = tasks._run_sim_trial, []

    def run(*a, **kw):
        calls.append(len(calls))
        if len(calls) <= n_bad:
            raise SimulationDiverged("pet_bottle_bag", 0, 1.0, "a node is 1.02 m from the workspace centre")
        return real(*a, **kw)

    monkeypatch.setattr(tasks, "_run_sim_trial", run)
    return calls


def test_a_diverged_attempt_fails_and_the_search_goes_on(monkeypatch):
    calls = _diverging_first(monkeypatch, 1)
    trial = tasks.run_sim_trial("corrugated_box", 90.0, 0, "demo", ticks=5, options={"attempts": 2})
    rec = trial.meta.extra["demo_attempts"]
    assert len(calls) == 2 and [r["attempt"] for r in rec] == [0, 1]
    assert rec[0]["success"] is False and "diverged" in rec[0]["diverged"]
    assert "diverged" not in rec[1]


def test_a_search_whose_every_attempt_diverges_raises(monkeypatch):
    _diverging_first(monkeypatch, 2)
    with pytest.raises(SimulationDiverged):
        tasks.run_sim_trial("corrugated_box", 90.0, 0, "demo", ticks=5, options={"attempts": 2})
