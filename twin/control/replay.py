"""Open-loop replay of a trial's leader joints (the paper's baseline controller)."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from twin.backends.base import Observation
from twin.data.trial import Trial, read_trial


class ReplayController:
    """Sends the recorded leader joints of ``trial`` tick by tick, ignoring observations; holds the
    last command after the recording ends."""

    name = "replay"

    def __init__(self, trial: Trial | str | os.PathLike):
        self.trial = trial if isinstance(trial, Trial) else read_trial(Path(trial))
        self._tick = 0

    def reset(self, info: dict[str, Any] | None = None) -> None:
        self._tick = 0

    def act(self, obs: Observation) -> np.ndarray:
        k = min(self._tick, self.trial.n_ticks - 1)
        self._tick += 1
        return np.asarray(self.trial.leader_rad[k], dtype=np.float64)


class HoldController:
    """Holds one pose (the hand's home pose by default)."""

    name = "hold"

    def __init__(self, pose_rad: np.ndarray):
        self.pose = np.asarray(pose_rad, dtype=np.float64).reshape(16)

    def reset(self, info: dict[str, Any] | None = None) -> None:
        pass

    def act(self, obs: Observation) -> np.ndarray:
        return self.pose.copy()
