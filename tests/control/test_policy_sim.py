"""A policy trained by `twin train` on a small sim dataset completes full trials through the sim backend."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from twin.config import dumps_toml
from twin.orchestrate.tasks import run_sim_trial
from twin.core.trial import read_trial, write_trial


@pytest.mark.slow
def test_trained_policy_runs_full_sim_trial(tmp_path, hand):
    data = tmp_path / "sim"
    for seed, (obj, yaw) in enumerate([("corrugated_box", 45.0), ("corrugated_box", 135.0),
                                        ("stuffed_apple", 90.0), ("corrugated_box", 90.0)]):
        tr = run_sim_trial(obj, yaw, seed, "hold", ticks=40, evaluate=False)
        tr.leader_rad[:] = tr.leader_rad + 0.02 * np.sin(np.arange(40) / 5.0)[:, None]  # some motion to learn
        write_trial(tr, data / f"t{seed}.h5")
    cfg = {
        "out_dir": str(tmp_path / "run"),
        "data": {"val_fraction": 0.0, "max_ticks": 40, "sources": [{"name": "sim", "path": str(data), "weight": 1.0}]},
        "model": {"kind": "vit_lstm"},
        "optim": {"steps": 10, "batch_size": 4, "lr": 1e-3, "device": "cpu", "log_every": 5, "val_every": 0,
                  "ckpt_every": 0},
    }
    (tmp_path / "cfg.toml").write_text(dumps_toml(cfg))
    subprocess.run([sys.executable, "-m", "twin", "train", "--config", str(tmp_path / "cfg.toml"), "--no-progress"],
                   check=True, capture_output=True, text=True)
    ckpt = tmp_path / "run" / "last.pt"
    assert ckpt.is_file()
    out = tmp_path / "policy.h5"
    subprocess.run([sys.executable, "-m", "twin", "run", "--backend", "sim", "--controller", "policy", "--checkpoint",
                    str(ckpt), "--object", "corrugated_box", "--orientation", "90", "--out", str(out)],
                   check=True, capture_output=True, text=True)
    tr = read_trial(out)
    assert tr.n_ticks == 630 and tr.meta.controller == "policy"
    assert np.isfinite(tr.leader_rad).all()
    assert (tr.leader_rad >= hand.lower_rad - 1e-6).all() and (tr.leader_rad <= hand.upper_rad + 1e-6).all()
    assert "success" in tr.meta.success  # evaluated with the paper's criteria
