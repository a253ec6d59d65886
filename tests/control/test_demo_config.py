"""`--demo-config`: demonstrator settings from a TOML file reach the controller, the trial file and the
eval folder; a bad file is one clear error naming the file and the field."""
from __future__ import annotations

import numpy as np

from twin.config import load_config
from twin.control.demo import DemoConfig
from twin.core.trial import read_trial


def _touch_tick(trial) -> int:
    """The first tick at which the index finger's base flexion (joint 1) is commanded past 0.2 rad: the
    straight finger (-0.15 rad) lowering onto the object's top (touch.finger_rad[0] = 0.95 rad)."""
    return int(np.argmax(trial.leader_rad[:, 1] > 0.2))


def test_run_uses_the_demo_config_and_records_it(tmp_path, twin_cli):
    (tmp_path / "demo.toml").write_text("[touch]\nstart_tick = 2\n\n[align]\nmax_pulls = 1\n")
    twin_cli("run", "--object", "corrugated_box", "--orientation", "45", "--ticks", "45", "--no-eval",
             "--out", "a.h5", cwd=tmp_path)
    twin_cli("run", "--object", "corrugated_box", "--orientation", "45", "--ticks", "45", "--no-eval",
             "--out", "b.h5", "--demo-config", "demo.toml", cwd=tmp_path)
    a, b = read_trial(tmp_path / "a.h5"), read_trial(tmp_path / "b.h5")
    ca, cb = a.meta.extra["controller_config"], b.meta.extra["controller_config"]
    assert ca["touch"]["start_tick"] == DemoConfig().touch.start_tick == 4
    assert cb["touch"]["start_tick"] == 2 and cb["align"]["max_pulls"] == 1
    assert cb["drag"]["pulls"] == DemoConfig().drag.pulls  # the rest: defaults
    # the touch starts 2 ticks earlier: the fingers are lowered 2 ticks earlier
    assert _touch_tick(a) - _touch_tick(b) == 2 and _touch_tick(b) > 0


def test_eval_saves_the_demo_config_next_to_its_tables(tmp_path, twin_cli):
    (tmp_path / "demo.toml").write_text("settle_max_ticks = 0\n")  # the flat layout of earlier files
    twin_cli("eval", "--objects", "stuffed_apple", "--seeds", "1", "--ticks", "5", "--demo-config", "demo.toml",
             "--out", "ev", cwd=tmp_path)
    saved = load_config(DemoConfig, tmp_path / "ev" / "demo_config.toml")
    assert saved.drag.settle_max_ticks == 0 and saved.drag.pulls == DemoConfig().drag.pulls
    assert "[drag]" in (tmp_path / "ev" / "demo_config.toml").read_text()  # saved in the table layout
    (trial_file,) = (tmp_path / "ev" / "trials").glob("*.h5")
    assert read_trial(trial_file).meta.extra["controller_config"]["drag"]["settle_max_ticks"] == 0


def test_collect_keeps_trials_of_another_demo_config_apart(tmp_path, twin_cli):
    (tmp_path / "demo.toml").write_text("[drag]\npulls = 1\n")
    plain = twin_cli("collect", "--objects", "sponge", "--out", "c", "--dry-run", cwd=tmp_path).stdout.split()
    tuned = twin_cli("collect", "--objects", "sponge", "--out", "c", "--dry-run", "--demo-config", "demo.toml",
                     cwd=tmp_path).stdout.split()
    assert len(plain) == len(tuned) == 1 and plain != tuned  # the options hash is part of the file name


def test_a_bad_demo_config_is_one_error_naming_the_file_and_field(tmp_path, twin_cli):
    cases = {"neg.toml": ("[align]\nmax_pulls = -1\n", "max_pulls"),
             "typo.toml": ("max_align_pull = 2\n", "max_align_pull"),  # a flat key misspelt
             "type.toml": ('[drag]\npulls = "two"\n', "pulls")}
    for name, (text, field) in cases.items():
        (tmp_path / name).write_text(text)
        for verb in (["run", "--ticks", "5"], ["eval", "--seeds", "1", "--ticks", "5", "--out", "ev"],
                     ["collect", "--objects", "sponge", "--out", "c", "--dry-run"]):
            p = twin_cli(*verb, "--demo-config", name, cwd=tmp_path, check=False)
            assert p.returncode != 0, (verb, name)
            assert name in p.stderr and field in p.stderr and "Traceback" not in p.stderr, (verb, p.stderr)
    p = twin_cli("eval", "--controller", "hold", "--demo-config", "neg.toml", "--out", "ev", cwd=tmp_path, check=False)
    assert p.returncode != 0 and "--controller demo" in p.stderr and "Traceback" not in p.stderr
    assert not (tmp_path / "ev").exists()  # nothing was run or written
