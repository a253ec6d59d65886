"""`twin bench --compare`: each number's change against a saved run."""
from __future__ import annotations

import json

import pytest

from twin.bench import compare_results, format_comparison, load_results
from twin.cli import UsageError


def test_compare_pairs_the_numbers_both_runs_have():
    old = {"render": {"fps_1_worker": 10.0, "encoder": "libx264", "nested": {"ms": 4.0}, "section_wall_s": 9.0},
           "gone": {"x": 1.0}}
    new = {"render": {"fps_1_worker": 25.0, "encoder": "libx264", "nested": {"ms": 2.0}, "ok": True,
                      "section_wall_s": 3.0},
           "learn": {"speedup": 3.0}, "zero": {"a": 1.0}}
    old["zero"] = {"a": 0.0}
    rows = compare_results(old, new)
    assert rows == [("render", "fps_1_worker", 10.0, 25.0, 2.5), ("render", "nested.ms", 4.0, 2.0, 0.5),
                    ("zero", "a", 0.0, 1.0, None)]
    text = format_comparison(rows, "old.json")
    assert "old.json" in text and "2.50x" in text and "0.50x" in text and "n/a" in text
    assert "(no number in common)" in format_comparison([], "old.json")


def test_a_saved_run_that_is_not_bench_output_is_one_error_naming_the_file(tmp_path):
    good = tmp_path / "run.json"
    good.write_text(json.dumps({"sim": {"rtf": 17.0}}))
    assert load_results(good) == {"sim": {"rtf": 17.0}}
    bad = tmp_path / "list.json"
    bad.write_text("[1, 2]")
    with pytest.raises(UsageError, match="list.json"):
        load_results(bad)
