"""The assets are found from an installed wheel: build it, install it in a fresh venv, run `twin info` elsewhere."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import venv
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_wheel_install_finds_assets(tmp_path):
    wheel_dir = tmp_path / "wheels"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w",
                    str(wheel_dir), str(REPO)], check=True, cwd=tmp_path)
    wheel = next(wheel_dir.glob("twin-*.whl"))
    env_dir = tmp_path / "venv"
    venv.create(env_dir, system_site_packages=True, with_pip=True)
    py = env_dir / "bin" / "python"
    subprocess.run([str(py), "-m", "pip", "install", "-q", "--no-deps", "--force-reinstall", str(wheel)], check=True)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    installed_only = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}  # not the checkout (conftest)
    out = subprocess.run([str(env_dir / "bin" / "twin"), "info", "--json"], cwd=elsewhere, capture_output=True,
                         text=True, check=True, env=installed_only)
    info = json.loads(out.stdout)
    assert info["taxels"] == 368
    assert "site-packages" in info["urdf"] and str(REPO) not in info["urdf"]
    pol = subprocess.run([str(py), "-c", "from twin.assets import shipped_policy; print(shipped_policy())"],
                         cwd=elsewhere, capture_output=True, text=True, check=True, env=installed_only)
    assert "site-packages" in pol.stdout and pol.stdout.strip().endswith("policy.pt")
