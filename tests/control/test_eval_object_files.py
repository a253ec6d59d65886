"""`twin eval` / `twin collect` with an object file of the user's (objects/*.toml format) instead of a shipped
name: the trials run that object, the tables label it by the file's stem, the trial file keeps its text, and a
bad file is one clear error naming the file and the field."""
from __future__ import annotations

import csv
import re
from pathlib import Path

import pytest

from twin.core.trial import read_trial
from twin.render.scene import load_object_visual

SHIPPED = Path(__file__).resolve().parents[2] / "objects" / "stuffed_apple.toml"


def _variant(tmp_path: Path, name: str, **fields: str) -> Path:
    """A copy of the shipped stuffed apple with top-level ``fields`` replaced (TOML value text)."""
    text = SHIPPED.read_text()
    for k, v in fields.items():
        text, n = re.subn(rf"(?m)^{k}\s*=.*$", f"{k} = {v}", text)
        assert n == 1, k
    path = tmp_path / name
    path.write_text(text)
    return path


def test_eval_runs_an_object_file_and_labels_it_by_the_file(tmp_path, twin_cli):
    path = _variant(tmp_path, "heavy_apple.toml", mass_kg="0.25", size_m="[0.05, 0.05, 0.05]")
    twin_cli("eval", "--objects", str(path), "stuffed_apple", "--seeds", "1", "--ticks", "5", "--out", "ev",
             cwd=tmp_path)
    with open(tmp_path / "ev" / "success_demo.csv") as f:
        labels = {row["object"] for row in csv.DictReader(f)}
    assert labels == {"heavy_apple", "stuffed_apple"}
    files = sorted((tmp_path / "ev" / "trials").glob("*.h5"))
    (mine,) = [p for p in files if p.name.startswith("heavy_apple_")]
    trial = read_trial(mine)
    assert trial.meta.object == "stuffed_apple"  # the name inside the file
    assert trial.meta.extra["object_toml"] == path.read_text()
    params = trial.meta.params["scene"]
    assert abs(params["mass_kg"] / params["mass_scale"] - 0.25) < 1e-9  # the sim ran the file's object
    spec, warn = load_object_visual(trial.meta.object, trial.meta.extra["object_toml"])
    assert warn is None and tuple(spec.size_m) == (0.05, 0.05, 0.05)  # the render draws it, not the shipped one


def test_collect_keeps_an_edited_object_file_apart_and_runs_it_from_the_text(tmp_path, twin_cli):
    path = _variant(tmp_path, "my apple.toml", mass_kg="0.2")
    first = twin_cli("collect", "--objects", str(path), "--out", "c", "--dry-run", cwd=tmp_path).stdout.split()
    _variant(tmp_path, "my apple.toml", mass_kg="0.3")
    edited = twin_cli("collect", "--objects", str(path), "--out", "c", "--dry-run", cwd=tmp_path).stdout.split()
    assert len(first) == len(edited) == 1 and first != edited  # a hash of the text is part of the file name
    assert first[0].startswith("my_apple_090deg_s0000_f")
    twin_cli("collect", "--objects", str(path), "--out", "c", "--workers", "1", "--option", "ticks=3",
             "--no-progress", cwd=tmp_path)
    path.unlink()  # the trial file keeps the object it ran
    (done,) = (tmp_path / "c").glob("*.h5")
    assert read_trial(done).meta.extra["object_toml"].count("mass_kg = 0.3") == 1


def test_a_bad_object_file_is_one_error_naming_the_file_and_field(tmp_path, twin_cli):
    bad = _variant(tmp_path, "bad.toml", mass_kg="-1.0")
    for verb in (["eval", "--seeds", "1", "--ticks", "5", "--out", "ev"],
                 ["collect", "--out", "c", "--dry-run"]):
        for obj, words in ((str(bad), ("bad.toml", "mass_kg")), (str(tmp_path / "nosuch.toml"), ("nosuch.toml",))):
            p = twin_cli(*verb, "--objects", obj, cwd=tmp_path, check=False)
            assert p.returncode != 0, (verb, obj)
            assert all(w in p.stderr for w in words) and "Traceback" not in p.stderr, (verb, p.stderr)
    assert not (tmp_path / "ev").exists() and not (tmp_path / "c").exists()  # nothing was run or written


def test_eval_runs_the_seeds_asked_for_and_tables_a_search_by_try(tmp_path, twin_cli):
    out = twin_cli("eval", "--objects", "stuffed_apple", "--seeds", "2", "--first-seed", "7", "--ticks", "5",
                   "--attempts", "2", "--out", "ev", cwd=tmp_path).stdout
    files = sorted((tmp_path / "ev" / "trials").glob("*.h5"))
    assert [read_trial(p).meta.seed for p in files] == [7, 8]
    for p in files:  # 5 ticks grasp nothing: both tries ran and failed
        assert [t["success"] for t in read_trial(p).meta.extra["demo_attempts"]] == [False, False]
    assert "first try:" in out and "search, up to 2 attempts:" in out
    for stem in ("success_demo_first_try", "success_demo"):
        with open(tmp_path / "ev" / f"{stem}.csv") as f:
            assert [(row["object"], row["success"]) for row in csv.DictReader(f)] == [("stuffed_apple", "0")] * 2


def test_eval_table_runs_the_papers_conditions(tmp_path, twin_cli):
    from twin.orchestrate.plan import PAPER_TABLES

    twin_cli("eval", "--table", "III", "--seeds", "1", "--ticks", "1", "--out", "t3", cwd=tmp_path)
    with open(tmp_path / "t3" / "success_demo.csv") as f:
        rows = [(r["object"], float(r["orientation_deg"])) for r in csv.DictReader(f)]
    assert rows == [("corrugated_box", o) for o in (45.0, 68.0, 90.0, 113.0, 135.0)]  # 68° and 113°: untrained
    conditions, n = PAPER_TABLES["V"]
    assert n == 4 and dict(conditions)["cup"] == (45.0, 90.0, 135.0)  # a short object turned, as in the paper
    assert sum(len(o) if o else 1 for _, o in PAPER_TABLES["II"][0]) == 8 and PAPER_TABLES["II"][1] == 5


def test_open_loop_replay_sends_the_most_similar_successful_training_trial(tmp_path, twin_cli):
    from twin.control.replay import ReplayCandidate, most_similar_trial

    def cand(name, long, size, yaw, seed=0, success=True):
        return ReplayCandidate(Path(f"{name}_{yaw:g}_{seed}.h5"), name, long, size, yaw, seed, success)

    pool = [cand("corrugated_box", True, (0.2, 0.06, 0.05), 45.0), cand("corrugated_box", True, (0.2, 0.06, 0.05), 90.0),
            cand("pet_bottle_bag", True, (0.22, 0.07, 0.07), 90.0),
            cand("corrugated_box", True, (0.2, 0.06, 0.05), 90.0, seed=1, success=False),
            cand("stuffed_apple", False, (0.07, 0.07, 0.07), 90.0)]
    # a 0.21 x 0.065 x 0.055 long object at 80°: the box (nearer in size), at 90° (nearer in yaw), seed 0
    assert most_similar_trial(True, (0.21, 0.065, 0.055), 80.0, pool) == pool[1]
    assert most_similar_trial(False, (0.08, 0.08, 0.08), 45.0, pool).object == "stuffed_apple"
    with pytest.raises(ValueError, match="short"):
        most_similar_trial(False, (0.08, 0.08, 0.08), 45.0, pool[:4])
    # end to end: a never-evaluated (so not failed) training trial of a short object replayed on another one
    twin_cli("collect", "--objects", "stuffed_apple", "--seeds", "1", "--out", "train", "--workers", "1",
             "--option", "ticks=3", "--option", "evaluate=false", "--no-progress", cwd=tmp_path)
    twin_cli("eval", "--controller", "replay", "--replay-from", "train", "--objects", "stuffed_dice",
             "--seeds", "1", "--first-seed", "5", "--ticks", "3", "--out", "ev", cwd=tmp_path)
    (done,) = (tmp_path / "ev" / "trials").glob("*.h5")
    meta = read_trial(done).meta
    (src,) = (tmp_path / "train").glob("*.h5")
    assert meta.controller == "replay" and Path(meta.extra["replayed_trial"]).name == src.name
