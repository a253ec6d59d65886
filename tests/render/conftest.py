"""Fixtures: small synthetic trial files for the render tests."""
from __future__ import annotations

from pathlib import Path

import pytest

from render_trials import make_trial
from twin.core.trial import write_trial


@pytest.fixture(scope="session")
def sim_trial_path(tmp_path_factory, hand) -> Path:
    return write_trial(make_trial(hand), tmp_path_factory.mktemp("trials") / "sim.h5")


@pytest.fixture(scope="session")
def real_trial_path(tmp_path_factory, hand) -> Path:
    return write_trial(make_trial(hand, sim=False), tmp_path_factory.mktemp("trials") / "real.h5")


@pytest.fixture(scope="session")
def soft_trial_path(tmp_path_factory, hand) -> Path:
    return write_trial(make_trial(hand, soft=True), tmp_path_factory.mktemp("trials") / "soft.h5")
