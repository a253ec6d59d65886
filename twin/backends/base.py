"""The one hand interface: `HandBackend` and the typed `Observation` it returns.

Every backend (``sim``, ``replay``, ``real``) implements the same five calls, so a
controller runs unchanged on any of them::

    with make_backend("sim") as hand:
        obs = hand.reset(seed=0)
        for _ in range(630):
            hand.command(controller.act(obs))
            obs = hand.step()
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

import numpy as np

from twin.core.observation import Contact, Observation, PrivilegedState
from twin.hand import HandSpec

__all__ = ["Contact", "HandBackend", "Observation", "PrivilegedState"]


class HandBackend(ABC):
    """A hand you can reset, observe, command and step at the control rate (20 Hz by default)."""

    spec: HandSpec
    control_hz: float = 20.0
    domain: str = "sim"  # "sim" or "real": the trial file's domain tag
    episode_ticks: int | None = None  # a fixed episode length (replay: the recorded trial's); None: no limit

    @abstractmethod
    def reset(self, *, seed: int | None = None, scene: Any = None) -> Observation:
        """Start a new episode; returns the first observation."""

    @abstractmethod
    def observe(self) -> Observation:
        """The latest observation, without advancing time."""

    @abstractmethod
    def command(self, leader_targets_rad: np.ndarray) -> None:
        """Set the (16,) leader joint targets applied from the next step on."""

    @abstractmethod
    def step(self) -> Observation:
        """Advance one control tick (physics steps in sim; wait for the next tick on hardware)."""

    def close(self) -> None:
        """Release the backend (servo off on hardware)."""

    def metadata(self) -> dict[str, Any]:
        """Attributes recorded in the trial file (domain, object, orientation, seed, parameters...)."""
        return {"domain": self.domain, "control_hz": self.control_hz}

    def __enter__(self) -> "HandBackend":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
