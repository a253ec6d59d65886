"""`twin run` end to end from the command line: sim -> trial file (+ video), then replay of it."""
from __future__ import annotations

import subprocess
import sys

from twin.data.trial import read_trial
from twin.render import probe_video


def _twin(*args, cwd):
    return subprocess.run([sys.executable, "-m", "twin", *args], cwd=cwd, capture_output=True, text=True, check=True)


def test_run_sim_then_replay_with_video(tmp_path):
    out = _twin("run", "--backend", "sim", "--controller", "hold", "--ticks", "20", "--object", "stuffed_apple",
                "--no-eval", "--video", "run.mp4", cwd=tmp_path)
    assert "trial      trials/run_sim_stuffed_apple_090deg_s0000.h5" in out.stdout
    tr = read_trial(tmp_path / "trials" / "run_sim_stuffed_apple_090deg_s0000.h5")
    assert tr.n_ticks == 20 and tr.meta.domain == "sim" and tr.sim is not None
    info = probe_video(tmp_path / "run.mp4")
    assert info.is_h264 and info.n_frames == 20
    # replay with no other argument: the latest sim trial, open-loop replay of its leader joints
    out = _twin("run", "--backend", "replay", cwd=tmp_path)
    assert "controller replay" in out.stdout
    rep = read_trial(tmp_path / "trials" / "run_replay_s0000.h5")
    assert rep.n_ticks == 20
    assert (rep.leader_rad == tr.leader_rad).all()


def test_run_reports_bad_input_in_one_line(tmp_path):
    p = subprocess.run([sys.executable, "-m", "twin", "run", "--object", "no_such_object"], cwd=tmp_path,
                       capture_output=True, text=True)
    assert p.returncode == 2
    assert "no_such_object.toml" in p.stderr and "Traceback" not in p.stderr
