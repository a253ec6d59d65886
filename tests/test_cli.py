import json
import subprocess
import sys


def test_info_json():
    out = subprocess.run([sys.executable, "-m", "twin", "info", "--json"], capture_output=True, text=True, check=True)
    s = json.loads(out.stdout)
    assert s["dof"] == 16 and s["taxels"] == 368 and len(s["tokens"]) == 19 and s["token_values"] == 912


def test_help_lists_verbs():
    out = subprocess.run([sys.executable, "-m", "twin", "--help"], capture_output=True, text=True, check=True)
    assert "info" in out.stdout


def test_bench_json_is_clean_json():
    """`twin bench --json` prints one JSON object even when C libraries print to stdout (loadSoftBody)."""
    out = subprocess.run([sys.executable, "-m", "twin", "bench", "--only", "tactile", "--quick", "--json"],
                         capture_output=True, text=True, check=True)
    res = json.loads(out.stdout)
    t = res["tactile"]
    assert t["trial_rigid_emulation_ms_per_sample"] > 0 and t["trial_rigid_physics_ms_per_tick"] > 0
    assert "trial_rigid_ratio_emulation_per_physics_tick" in t
