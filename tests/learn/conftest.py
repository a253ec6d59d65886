"""Fixtures for twin.learn: synthetic trial sets on disk and one tiny trained checkpoint (built once per test run)."""
from __future__ import annotations

from pathlib import Path

import pytest
import torch

torch.set_num_threads(1)  # the machine is shared; keep each test on one core


@pytest.fixture(scope="session")
def trial_dirs(tmp_path_factory, hand) -> dict[str, Path]:
    """{'sim': 6 sim trials, 'real': 4 real trials} (box / sponge at 90 deg), T = 40 ticks, structured."""
    from twin.learn.synthetic import write_synthetic_set

    root = tmp_path_factory.mktemp("trials")
    kw = dict(n_ticks=40, objects=("box", "sponge"), orientations=(90.0,))  # strata of >= 2 trials (val split)
    write_synthetic_set(hand, root / "sim", n=6, domain="sim", seed=0, **kw)
    write_synthetic_set(hand, root / "real", n=4, domain="real", seed=100, **kw)
    return {"sim": root / "sim", "real": root / "real", "root": root}


@pytest.fixture(scope="session")
def trained_run(tmp_path_factory, trial_dirs):
    """A ViT-LSTM trained for a few steps on mixed sim + real (TrainResult)."""
    from twin.learn.data import SourceConfig
    from twin.learn.train import OptimConfig, TrainConfig, train

    out = tmp_path_factory.mktemp("run")
    cfg = TrainConfig(out_dir=str(out))
    cfg.data.sources = [SourceConfig(path=str(trial_dirs["sim"]), weight=0.5, name="sim"),
                        SourceConfig(path=str(trial_dirs["real"]), weight=0.5, name="real")]
    cfg.data.val_fraction = 0.25
    cfg.optim = OptimConfig(steps=12, batch_size=4, lr=1e-3, log_every=4, val_every=6, ckpt_every=6, device="cpu")
    return train(cfg, progress=False)
