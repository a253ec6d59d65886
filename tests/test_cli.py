"""`twin` as a newcomer meets it: help, `info`, `configs`, and one line (exit 2, the flag named) for each
common mistake of every verb, found before any simulation starts."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from twin.cli import main

DEMO_TYPO = "max_align_pull = 2\n"  # a typo of a flat key (max_align_pulls, DemoConfig's [align] max_pulls)

# (argv, words the one stderr line must contain). Files named here are made by ``_workdir``:
# rest.json (a file), trial.h5 (an empty file), typo.toml (a demo config with an unknown key).
MISTAKES: list[tuple[list[str], tuple[str, ...]]] = [
    (["frob"], ("frob",)),
    (["info", "--variant", "left"], ("--variant",)),
    (["configs", "nope"], ("kind",)),
    # calibrate
    (["calibrate", "--rest", "rest.json"], ("--name",)),
    (["calibrate", "--name", "a/b", "--rest", "rest.json"], ("--name", "a/b")),
    (["calibrate", "--name", "mine", "--rest", "missing.json"], ("--rest", "missing.json")),
    (["calibrate", "--name", "mine", "--rest", "rest.json", "--loaded", "gone.json"], ("--loaded", "gone.json")),
    (["calibrate", "--name", "mine", "--rest", "rest.json", "--base", "nope"], ("--base", "uskin_default")),
    # run
    (["run", "--controller", "policy", "--checkpoint", "missing.pt"], ("--checkpoint", "missing.pt")),
    (["run", "--controller", "replay"], ("--trial",)),
    (["run", "--trial", "missing.h5", "--controller", "replay"], ("--trial", "missing.h5")),
    (["run", "--backend", "replay"], ("--trial", "twin run --backend sim")),
    (["run", "--backend", "real"], ("--config", "PCAN_USBBUS1", "python -m twin.backends.emulators")),
    (["run", "--backend", "real", "--config", "real.toml"], ("--config", "real.toml")),
    (["run", "--backend", "replay", "--trial", "trial.h5", "--object", "sponge"], ("--object", "sim")),
    (["run", "--backend", "replay", "--trial", "trial.h5", "--orientation", "0"], ("--orientation", "sim")),
    (["run", "--backend", "bogus"], ("--backend", "bogus")),
    (["run", "--orientation", "999"], ("--orientation", "0..180", "999")),
    (["run", "--orientation", "-5"], ("--orientation", "0..180")),
    (["run", "--orientation", "nan"], ("--orientation", "0..180")),
    (["run", "--orientation", "ninety"], ("--orientation", "ninety")),
    (["run", "--seed", "-1"], ("--seed", ">= 0")),
    (["run", "--ticks", "0"], ("--ticks", ">= 1")),
    (["run", "--closed-loop-ratio", "1.5"], ("--closed-loop-ratio", "0..1")),
    (["run", "--object", "no_such_object"], ("--object", "no_such_object.toml", "sponge")),
    (["run", "--transducer", "nope"], ("--transducer", "uskin_default")),
    (["run", "--demo-config", "typo.toml"], ("--demo-config", "typo.toml", "max_align_pull")),
    (["run", "--demo-config", "gone.toml"], ("--demo-config", "gone.toml")),
    (["run", "--controller", "hold", "--demo-config", "typo.toml"], ("--demo-config", "--controller demo")),
    (["run", "--video", "out.avi"], ("--video", ".mp4")),
    (["run", "--frobnicate"], ("--frobnicate",)),
    # eval
    (["eval", "--seeds", "0"], ("--seeds", ">= 1")),
    (["eval", "--orientations", "200"], ("--orientations", "0..180")),
    (["eval", "--orientations"], ("--orientations",)),
    (["eval", "--controller", "replay"], ("--replay-from", "DIR")),
    (["eval", "--replay-from", "."], ("--replay-from", "only replay")),
    (["eval", "--controller", "replay", "--replay-from", "nope"], ("--replay-from", "nope", "no such folder")),
    (["eval", "--table", "V", "--objects", "cup"], ("--table", "Table V fixes")),
    (["eval", "--table", "VI"], ("--table", "invalid choice")),
    (["eval", "--attempts", "2", "--controller", "hold"], ("--attempts", "demo")),
    (["eval", "--objects", "sponge", "nope"], ("--objects", "nope.toml")),
    (["eval", "--ticks", "-3"], ("--ticks", ">= 1")),
    (["eval", "--workers", "-1"], ("--workers", ">= 0")),
    (["eval", "--demo-config", "typo.toml"], ("--demo-config", "max_align_pull")),
    # collect
    (["collect", "--objects", "sponge"], ("--out",)),
    (["collect", "--out", "c"], ("--objects", "--paper")),
    (["collect", "--out", "c", "--paper", "--objects", "sponge"], ("--paper",)),
    (["collect", "--out", "c", "--objects", "sponge", "--option", "novalue"], ("--option", "KEY=VALUE")),
    (["collect", "--out", "c", "--objects", "sponge", "--seeds", "0"], ("--seeds", ">= 1")),
    (["collect", "--out", "c", "--objects", "sponge", "--seed-list", "-1"], ("--seed-list", ">= 0")),
    (["collect", "--out", "c", "--objects", "sponge", "--orientations", "181"], ("--orientations", "0..180")),
    (["collect", "--out", "c", "--objects", "sponge", "--workers", "-2"], ("--workers", ">= 0")),
    (["collect", "--out", "c", "--objects", "missing.toml"], ("--objects", "missing.toml")),
    (["collect", "--out", "c", "--objects", "sponge", "--demo-config", "typo.toml"], ("--demo-config",)),
    # export / import
    (["export", "trial.h5"], ("--lerobot",)),
    (["export", "--lerobot", "ds", "gone/*.h5"], ("TRIAL_SOURCES", "gone/*.h5")),
    (["import", "--out", "d"], ("--rosbag",)),
    (["import", "--rosbag", "run1.bag", "--out", "d"], ("--rosbag", "run1.bag")),
    (["import", "--rosbag", "trial.h5", "--out", "d", "--rate-hz", "0"], ("--rate-hz", "> 0")),
    (["import", "--rosbag", "trial.h5", "--out", "d", "--orientation", "400"], ("--orientation", "0..180")),
    # render
    (["render", "missing.h5"], ("TRIAL", "missing.h5")),
    (["render", "trial.h5", "-o", "trial.avi"], ("--out", ".mp4")),
    (["render", "trial.h5", "--width", "32"], ("--width", "64")),
    (["render", "trial.h5", "--width", "321"], ("--width", "even")),
    (["render", "trial.h5", "--crf", "99"], ("--crf", "0..51")),
    (["render", "trial.h5", "--fps", "-1"], ("--fps",)),
    (["render", "trial.h5", "--workers", "0"], ("--workers", ">= 1")),
    (["render", "trial.h5", "--camera", "1,2"], ("--camera", "DIST,YAW,PITCH")),
    # train / analyze
    (["train"], ("--config",)),
    (["train", "--config", "nope"], ("--config", "vit_lstm")),
    (["train", "--config", "vit_lstm", "--steps", "0"], ("--steps", ">= 1")),
    (["analyze", "trial.h5"], ("--out",)),
    (["analyze", "trial.h5", "--out", "a"], ("--checkpoint",)),
    (["analyze", "--checkpoint", "c.pt", "--out", "a"], ("TRIALS",)),
    # bench
    (["bench", "--only", "nope"], ("--only",)),
    (["bench", "--compare", "nope.json"], ("--compare", "nope.json", "cannot read")),
    (["bench", "--compare", "typo.toml"], ("--compare", "typo.toml", "not JSON")),
]


def _workdir(tmp_path: Path) -> Path:
    (tmp_path / "rest.json").write_text("{}")
    (tmp_path / "trial.h5").write_bytes(b"")
    (tmp_path / "typo.toml").write_text(DEMO_TYPO)
    return tmp_path


def _one_usage_line(rc: int, err: str, words: tuple[str, ...], argv: list[str]) -> None:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2, (argv, rc, err)
    assert "Traceback" not in err, (argv, err)
    assert len(lines) == 1, (argv, lines)
    for w in words:
        assert w in lines[0], (argv, w, lines[0])


@pytest.mark.parametrize("argv,words", MISTAKES, ids=[" ".join(a) for a, _ in MISTAKES])
def test_a_mistake_is_one_line_exit_2_naming_the_flag(argv, words, tmp_path, monkeypatch, capsys):
    """Run in-process: every case must fail in argument checking, before any trial, model or video."""
    work = _workdir(tmp_path)
    monkeypatch.chdir(work)
    before = sorted(p.name for p in work.iterdir())
    try:
        rc = main(argv)
    except SystemExit as exc:  # argparse's own errors
        rc = exc.code
    _one_usage_line(rc, capsys.readouterr().err, words, argv)
    assert sorted(p.name for p in work.iterdir()) == before, argv  # nothing ran, nothing was written


@pytest.mark.parametrize("argv,words", [
    (["run", "--controller", "policy", "--checkpoint", "missing.pt"], ("--checkpoint", "missing.pt")),
    (["run", "--backend", "real"], ("--config", "emulators")),
    (["eval", "--seeds", "0"], ("--seeds",)),
    (["run", "--demo-config", "typo.toml"], ("--demo-config", "max_align_pull")),
])
def test_mistakes_from_the_command_line(argv, words, tmp_path, twin_cli):
    """The same through `python -m twin` (the entry point, a fresh process)."""
    p = twin_cli(*argv, cwd=_workdir(tmp_path), check=False)
    _one_usage_line(p.returncode, p.stderr, words, argv)
    assert p.stdout == ""


def test_info_json():
    out = subprocess.run([sys.executable, "-m", "twin", "info", "--json"], capture_output=True, text=True, check=True)
    s = json.loads(out.stdout)
    assert s["dof"] == 16 and s["taxels"] == 368 and len(s["tokens"]) == 19 and s["token_values"] == 912


def test_pybullet_banner_only_when_verbose(tmp_path):
    """Importing twin's PyBullet modules prints nothing (the banner is C output) unless TWIN_VERBOSE=1."""
    env = {k: v for k, v in os.environ.items() if k != "TWIN_VERBOSE"}
    code = "import twin.tactile.field, sys; sys.stdout.write('ok')"
    runs = {verbose: subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True,
                                    check=True, env={**env, **({"TWIN_VERBOSE": "1"} if verbose else {})})
            for verbose in (False, True)}
    assert runs[False].stdout == "ok" and runs[False].stderr == ""
    assert "pybullet build time" in runs[True].stderr


def test_info_lists_links_in_kinematic_order_and_where_configs_live(capsys):
    assert main(["info"]) == 0
    out = capsys.readouterr().out
    block = out.split("taxels (1104 values):\n")[1].split("modules:")[0]
    links = [ln.split()[0] for ln in block.strip().splitlines()]
    assert links == ["palm_link", "link_1.0", "link_2.0", "link_3.0", "link_5.0", "link_6.0", "link_7.0",
                     "link_9.0", "link_10.0", "link_11.0", "link_14.0", "link_15.0"]
    assert "twin configs" in out
    for kind in ("training", "objects", "calibration"):
        assert any(ln.split()[:1] == [kind] and Path(ln.split()[1]).is_dir() for ln in out.splitlines()), kind


def test_configs_are_found_by_name_or_path_from_anywhere(tmp_path, monkeypatch, capsys):
    from twin.assets import asset_dir, find_config

    monkeypatch.chdir(tmp_path)  # no training/ here: the shipped file is meant
    shipped = asset_dir("training") / "vit_lstm.toml"
    for arg in ("vit_lstm", "vit_lstm.toml", "training/vit_lstm.toml"):
        assert find_config("training", arg) == shipped, arg
    assert find_config("calibration", "uskin_default") == asset_dir("calibration") / "uskin_default.toml"
    own = tmp_path / "training" / "vit_lstm.toml"  # a file of the user's at that path wins
    own.parent.mkdir()
    own.write_text("out_dir = 'mine'\n")
    assert find_config("training", "training/vit_lstm.toml") == Path("training/vit_lstm.toml")
    assert main(["configs"]) == 0
    out = capsys.readouterr().out
    assert str(asset_dir("objects")) in out and "vit_lstm" in out and "corrugated_box" in out


def test_help_lists_verbs():
    out = subprocess.run([sys.executable, "-m", "twin", "--help"], capture_output=True, text=True, check=True)
    assert "info" in out.stdout and "configs" in out.stdout


def test_bench_json_is_clean_json():
    """`twin bench --json` prints one JSON object even when C libraries print to stdout (loadSoftBody)."""
    out = subprocess.run([sys.executable, "-m", "twin", "bench", "--only", "tactile", "--quick", "--json"],
                         capture_output=True, text=True, check=True)
    res = json.loads(out.stdout)
    t = res["tactile"]
    assert t["trial_rigid_emulation_ms_per_sample"] > 0 and t["trial_rigid_physics_ms_per_tick"] > 0
    assert "trial_rigid_ratio_emulation_per_physics_tick" in t
