"""Open-loop replay of a trial's leader joints (the paper's baseline controller)."""
from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from twin.core.observation import Observation
from twin.core.trial import Trial, read_trial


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


@dataclass(frozen=True)
class ReplayCandidate:
    """A training trial that open-loop replay may send: where it is and what it did."""

    path: Path
    object: str
    long: bool  # the object's kind (objects/*.toml ``long``)
    size_m: tuple[float, float, float]  # the object's extents (m)
    orientation_deg: float  # NaN where not recorded
    seed: int
    success: bool | None  # None: never evaluated


def most_similar_trial(long: bool, size_m: Sequence[float], orientation_deg: float,
                       candidates: Sequence[ReplayCandidate]) -> ReplayCandidate:
    """The paper's open-loop baseline (Sec. V-E) replays "the motions in training data of the object with
    shape and orientation similar to the unknown object". Here: among the successful (or never evaluated)
    candidates of the same kind (long or not), the nearest object size (sorted extents, Euclidean),
    then the nearest orientation, then the lowest seed and path. ValueError when none is of that kind."""
    pool = [c for c in candidates if c.long == long and c.success is not False]
    if not pool:
        raise ValueError(f"no successful training trial of a {'long' if long else 'short'} object to replay")
    want = sorted(float(v) for v in size_m)

    def key(c: ReplayCandidate):
        shape = math.dist(sorted(c.size_m), want)
        turn = abs(c.orientation_deg - orientation_deg) if math.isfinite(c.orientation_deg) else 180.0
        return (round(shape, 6), turn, c.seed, str(c.path))

    return min(pool, key=key)


class HoldController:
    """Holds one pose (the hand's home pose by default)."""

    name = "hold"

    def __init__(self, pose_rad: np.ndarray):
        self.pose = np.asarray(pose_rad, dtype=np.float64).reshape(16)

    def reset(self, info: dict[str, Any] | None = None) -> None:
        pass

    def act(self, obs: Observation) -> np.ndarray:
        return self.pose.copy()
