"""`twin collect`: plans, file names, process pool, resume, corruption, failures, SIGKILL + restart, Ray."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest

from twin.data import read_trial, write_trial
from twin.orchestrate.collect import CollectError, collect
from twin.orchestrate.plan import TrialTask, paper_plan, plan_tasks
from twin.data.synthetic import synthetic_trial

HERE = Path(__file__).resolve().parent
RUNNER = "twin_data_dummy_runner:run"


def _env(**extra) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(HERE), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env.update({k: str(v) for k, v in extra.items()})
    return env


def _trials(d: Path) -> list[str]:
    return sorted(p.name for p in d.glob("*.h5"))


def test_filenames_and_plans():
    assert TrialTask("corrugated_box", 90, 3).filename() == "corrugated_box_090deg_s0003.h5"
    assert TrialTask("sponge", 67.5, 12, "vit_lstm").filename() == "sponge_067p5deg_s0012_vit_lstm.h5"
    assert TrialTask("sponge", -45, 0).filename() == "sponge_m045deg_s0000.h5"
    a, b = TrialTask("sponge", 90, 0, options={"x": 1}), TrialTask("sponge", 90, 0, options={"x": 2})
    assert a.filename() != b.filename() and a.filename() == TrialTask("sponge", 90, 0, options={"x": 1}).filename()
    with pytest.raises(ValueError):
        TrialTask("bad/name", 90, 0)
    mine = TrialTask("my_box", 90, 0, object_toml='name = "corrugated_box"\n')  # an object file's text
    assert mine.recorded_object() == "corrugated_box" and TrialTask.from_dict(mine.to_dict()) == mine
    assert mine.filename().startswith("my_box_090deg_s0000_f") and "object_toml" not in TrialTask("a", 90, 0).to_dict()
    with pytest.raises(ValueError, match="my_box"):
        TrialTask("my_box", 90, 0, object_toml="name = \n")
    with pytest.raises(ValueError, match="nosuch.toml"):
        plan_tasks(["nosuch.toml"], 90, 1)
    tasks = plan_tasks(["a", "b"], [45, 90], 3)
    assert len(tasks) == 12 and tasks[0] == TrialTask("a", 45.0, 0) and tasks[-1] == TrialTask("b", 90.0, 2)
    assert [t.seed for t in plan_tasks("a", 90, [5, 7])] == [5, 7]
    with pytest.raises(ValueError, match="two tasks"):
        plan_tasks("a", [90, 90.0], 1)
    paper = paper_plan()
    assert len(paper) == 240 and len({t.filename() for t in paper}) == 240
    count: dict = {}
    for t in paper:
        count[(t.object, t.orientation_deg)] = count.get((t.object, t.orientation_deg), 0) + 1
    assert count == {("corrugated_box", 45.0): 20, ("corrugated_box", 90.0): 20, ("corrugated_box", 135.0): 20,
                     ("pet_bottle_bag", 45.0): 20, ("pet_bottle_bag", 90.0): 20, ("pet_bottle_bag", 135.0): 20,
                     ("stuffed_apple", 90.0): 60, ("sponge", 90.0): 60}
    assert all(len({t.seed for t in paper if t.object == o}) == 60 for o in ("corrugated_box", "sponge"))


@pytest.mark.processes  # two worker processes
def test_collect_pool_resume_and_failures(tmp_path: Path, monkeypatch):
    monkeypatch.setenv("TWIN_DUMMY_FAIL_SEED", "2")
    tasks = plan_tasks(["sponge", "corrugated_box"], [45, 90], 3)
    rep = collect(tasks, tmp_path, runner=RUNNER, workers=2, progress=False)
    assert len(rep.done) == 8 and set(rep.failed) == {t.filename() for t in tasks if t.seed == 2}
    assert "dummy failure for seed 2" in next(iter(rep.failed.values())) and not rep.ok
    assert len(_trials(tmp_path)) == 8
    for name in _trials(tmp_path):
        t = read_trial(tmp_path / name)
        assert t.meta.object in name
    # plan and report saved next to the output
    cfg = tomllib.loads((tmp_path / "collect.toml").read_text())
    assert cfg["runner"] == RUNNER and cfg["n_tasks"] == 12
    assert len(json.loads((tmp_path / "manifest.json").read_text())["tasks"]) == 12
    assert json.loads((tmp_path / "collect_report.json").read_text())["done"] == rep.done
    # resume: finished ones are skipped, the failed ones are redone; a corrupt final is quarantined and redone
    monkeypatch.delenv("TWIN_DUMMY_FAIL_SEED")
    victim = tmp_path / tasks[0].filename()
    victim.write_bytes(victim.read_bytes()[:2000])
    rep2 = collect(tasks, tmp_path, runner=RUNNER, workers=0, progress=False)
    assert rep2.ok and len(rep2.skipped) == 7 and len(rep2.done) == 5 and len(rep2.quarantined) == 1
    assert len(_trials(tmp_path)) == 12 and read_trial(victim).n_ticks == 12
    assert len(list((tmp_path / ".corrupt").iterdir())) == 1
    assert not (tmp_path / ".staging").exists()


def test_collect_rejects_bad_runner_output_and_conflicts(tmp_path: Path):
    t = plan_tasks("sponge", 90, 2)
    rep = collect(t, tmp_path / "g", runner="twin_data_dummy_runner:write_garbage", workers=0, progress=False)
    assert len(rep.failed) == 2 and not _trials(tmp_path / "g")
    rep = collect(t, tmp_path / "w", runner="twin_data_dummy_runner:write_wrong_task", workers=0, progress=False)
    assert "does not match the task" in rep.failed[t[0].filename()] and not _trials(tmp_path / "w")
    # a valid file of another controller under the same name is never overwritten
    d = tmp_path / "c"
    write_trial(synthetic_trial(5, seed=0, object="sponge", controller="other"), d / t[0].filename())
    before = (d / t[0].filename()).read_bytes()
    rep = collect(t, d, runner=RUNNER, workers=0, progress=False)
    assert "belongs to another task" in rep.failed[t[0].filename()] and (d / t[0].filename()).read_bytes() == before
    with pytest.raises(CollectError, match="cannot import"):
        collect(t, tmp_path / "x", runner="no_such_module_xyz:run", progress=False)


@pytest.mark.processes  # two worker processes
def test_worker_crash_is_contained(tmp_path: Path):
    tasks = plan_tasks("sponge", 90, 2) + plan_tasks("sponge", 45, 1, options={"crash": True})
    rep = collect(tasks, tmp_path, runner=RUNNER, workers=2, progress=False)
    assert len(rep.done) == 2 and list(rep.failed) == [tasks[2].filename()] and "died" in rep.failed[tasks[2].filename()]


@pytest.mark.processes  # two worker processes
def test_kill_and_restart_cli(tmp_path: Path):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "twin", "collect", "--out", str(out), "--objects", "sponge", "corrugated_box",
           "--orientations", "45", "90", "--seeds", "4", "--workers", "2", "--runner", RUNNER, "--no-progress"]
    proc = subprocess.Popen(cmd, env=_env(TWIN_DUMMY_SLEEP_S=0.4), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while len(_trials(out)) < 3 and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.05)
        assert proc.poll() is None, "collect finished before it could be killed"
        os.killpg(proc.pid, signal.SIGKILL)  # the CLI and its workers, like a node dying
    finally:
        proc.wait(timeout=30)
    partial = _trials(out)
    assert 3 <= len(partial) < 16
    for name in partial:  # whatever has a final name is complete
        read_trial(out / name)
    r = subprocess.run(cmd, env=_env(TWIN_DUMMY_SLEEP_S=0), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    final = _trials(out)
    assert len(final) == 16 == len(set(final))
    assert {t.filename() for t in plan_tasks(["sponge", "corrugated_box"], [45, 90], 4)} == set(final)
    for name in final:
        read_trial(out / name)
    assert f"{len(partial)} skipped" in r.stdout
    assert not [p for p in out.rglob("*") if p.name.endswith(".tmp")]


def test_cli_dry_run_paper():
    r = subprocess.run([sys.executable, "-m", "twin", "collect", "--out", "unused", "--paper", "--dry-run"],
                       capture_output=True, text=True, check=True)
    names = r.stdout.split()
    assert len(names) == 240 and names[0] == "corrugated_box_045deg_s0000.h5"


@pytest.mark.processes  # two worker processes
def test_ray_local(tmp_path: Path):
    pytest.importorskip("ray")
    tasks = plan_tasks("pet_bottle_bag", [45, 135], 2)
    rep = collect(tasks, tmp_path, runner=RUNNER, workers=2, ray_address="local", progress=False)
    assert rep.ok and rep.backend == "ray" and len(rep.done) == 4, rep.format()
    for t in tasks:
        assert read_trial(tmp_path / t.filename()).meta.seed == t.seed


def test_a_resumed_collect_never_mixes_demonstrator_settings(tmp_path: Path):
    # a demonstrator trial made by a version with other defaults (here: one without soft.release_back_m) is left
    # alone and reported, not skipped as done; one made with the same settings is skipped
    tasks = [TrialTask("sponge", 90.0, 0, options={"ticks": 20, "evaluate": False})]
    assert collect(tasks, tmp_path, workers=0, progress=False).done == [tasks[0].filename()]
    again = collect(tasks, tmp_path, workers=0, progress=False)
    assert again.ok and again.skipped == [tasks[0].filename()]
    path = tmp_path / tasks[0].filename()
    old = read_trial(path)
    del old.meta.extra["controller_config"]["soft"]["release_back_m"]
    write_trial(old, path)
    before = path.read_bytes()
    rep = collect(tasks, tmp_path, workers=0, progress=False)
    assert not rep.ok and not rep.done and not rep.skipped
    why = rep.failed[tasks[0].filename()]
    assert "demonstrator settings soft.release_back_m 'not recorded' != 0.025" in why and str(path) in why
    assert path.read_bytes() == before
