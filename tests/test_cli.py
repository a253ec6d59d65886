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
