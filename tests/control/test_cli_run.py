"""`twin run` end to end from the command line: sim -> trial file (+ video), then replay of it."""
from __future__ import annotations

from twin.core.trial import read_trial
from twin.render import probe_video


def test_run_sim_then_replay_with_video(tmp_path, twin_cli):
    # a shipped object given by its path in the checkout works from any folder (here: no objects/ in it)
    out = twin_cli("run", "--backend", "sim", "--controller", "hold", "--ticks", "20", "--object",
                   "objects/stuffed_apple.toml", "--no-eval", "--video", "run.mp4", cwd=tmp_path)
    assert "trial      trials/run_sim_stuffed_apple_090deg_s0000.h5" in out.stdout
    assert "pybullet build time" not in out.stderr
    tr = read_trial(tmp_path / "trials" / "run_sim_stuffed_apple_090deg_s0000.h5")
    assert tr.n_ticks == 20 and tr.meta.domain == "sim" and tr.sim is not None
    info = probe_video(tmp_path / "run.mp4")
    assert info.is_h264 and info.n_frames == 20
    # replay with no other argument: the latest sim trial, open-loop replay of its leader joints
    out = twin_cli("run", "--backend", "replay", cwd=tmp_path)
    assert "controller replay" in out.stdout
    rep = read_trial(tmp_path / "trials" / "run_replay_s0000.h5")
    assert rep.n_ticks == 20
    assert (rep.leader_rad == tr.leader_rad).all()


def test_run_reports_bad_input_in_one_line(tmp_path, twin_cli):
    p = twin_cli("run", "--object", "no_such_object", cwd=tmp_path, check=False)
    assert p.returncode == 2
    assert "no_such_object.toml" in p.stderr and "Traceback" not in p.stderr
