"""Run loop + replay backend + open-loop replay controller on a synthetic recorded trial."""
from __future__ import annotations

import numpy as np
import pytest

from twin.backends import make_backend
from twin.control.evaluate import EvalRecord, axis_error_deg, success_table, table_markdown, write_tables
from twin.control.loop import run_episode
from twin.control.replay import HoldController, ReplayController
from twin.data import SimState, Trial, TrialMeta, read_trial, write_trial


def _trial(T=30, seed=0) -> Trial:
    rng = np.random.default_rng(seed)
    t = np.arange(T) / 20.0
    q = 0.3 * np.sin(t[:, None] + np.arange(16)[None]) + 0.4
    tac = (32768 + rng.integers(-5, 5, (T, 368, 3))).astype(np.uint16)
    pose = np.tile([0.1, 0.0, 0.02, 0, 0, 0, 1.0], (T, 1))
    return Trial(t, q, np.gradient(q, axis=0) * 20, q + 0.05, tac,
                 TrialMeta(domain="sim", object="sponge", orientation_deg=90.0, seed=seed, controller="demo"),
                 SimState(pose, np.zeros((T, 3)), None, None))


def test_replay_backend_and_controller_round_trip(tmp_path, hand):
    src = write_trial(_trial(), tmp_path / "src.h5")
    backend = make_backend("replay", trial=src)
    ctrl = ReplayController(src)
    res = run_episode(backend, ctrl)
    tr = res.trial
    orig = read_trial(src)
    assert tr.n_ticks == orig.n_ticks == backend.episode_ticks
    np.testing.assert_allclose(tr.joint_pos_rad, orig.joint_pos_rad)
    np.testing.assert_array_equal(tr.tactile_counts, orig.tactile_counts)
    np.testing.assert_allclose(tr.leader_rad, orig.leader_rad)  # open-loop replay sends the recorded leader
    np.testing.assert_allclose(np.stack(backend.commands), orig.leader_rad)
    assert tr.sim is not None and tr.sim.object_pose.shape == (30, 7)
    assert tr.meta.object == "sponge" and tr.meta.controller == "replay"
    out = write_trial(tr, tmp_path / "rec.h5")
    assert read_trial(out).n_ticks == 30


def test_replay_past_end_raises(tmp_path):
    backend = make_backend("replay", trial=write_trial(_trial(5), tmp_path / "a.h5"))
    backend.reset()
    for _ in range(4):
        backend.step()
    with pytest.raises(EOFError, match="replay past its last tick"):
        backend.step()


def test_loop_rejects_nan_command(tmp_path, hand):
    backend = make_backend("replay", trial=write_trial(_trial(5), tmp_path / "a.h5"))

    class Bad(HoldController):
        name = "bad"

        def act(self, obs):
            return np.full(16, np.nan)

    with pytest.raises(ValueError, match="non-finite command at tick 0"):
        run_episode(backend, Bad(hand.home_rad))


def test_axis_error():
    ident = np.array([0, 0, 0, 1.0])
    assert axis_error_deg(ident, ident, (1, 0, 0), (1, 0, 0)) == pytest.approx(0)
    s = np.sin(np.radians(30) / 2)
    q30 = np.array([0, 0, s, np.cos(np.radians(30) / 2)])
    assert axis_error_deg(q30, ident, (1, 0, 0), (1, 0, 0)) == pytest.approx(30, abs=1e-6)
    q180 = np.array([0, 0, 1.0, 0])
    assert axis_error_deg(q180, ident, (1, 0, 0), (1, 0, 0)) == pytest.approx(0, abs=1e-6)


def test_success_tables(tmp_path):
    recs = [EvalRecord("demo", "corrugated_box", 45.0, True), EvalRecord("demo", "corrugated_box", 45.0, False),
            EvalRecord("demo", "sponge", None, True)]
    header, rows = success_table(recs)
    assert header == ["controller", "corrugated_box 45°", "sponge", "Success Rate"]
    assert rows == [["demo", "1/2", "1/1", "67%"]]
    csv_path, md_path = write_tables(recs, tmp_path)
    assert "| demo | 1/2 | 1/1 | 67% |" in md_path.read_text()
    assert len(csv_path.read_text().splitlines()) == 4
    assert table_markdown(header, rows).startswith("| controller")
