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
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from twin.hand import HandSpec


@dataclass(frozen=True)
class Contact:
    """One hand-object contact (sim only), world frame."""

    link: str  # hand link name
    position_m: np.ndarray  # (3,)
    normal: np.ndarray  # (3,) unit, from object onto hand
    normal_force_N: float


@dataclass(frozen=True)
class PrivilegedState:
    """Ground truth only a simulator knows (for the evaluator, the demonstrator and the renderer)."""

    object_name: str
    object_pose: np.ndarray  # (7,) position m (x, y, z) + quaternion (x, y, z, w), world frame
    table_pos_m: np.ndarray  # (3,) table top centre, world frame
    object_nodes_m: np.ndarray | None = None  # (N, 3) soft-body nodes, world frame; None for rigid
    contacts: tuple[Contact, ...] = ()
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Observation:
    """What the hand reports at one control tick.

    joint_pos_rad (16,) follower joint angles; joint_vel_rad_s (16,);
    tactile_counts (368, 3) uint16 raw counts in xela_server order;
    tactile_tokens (19, 48) float32 token view of the raw counts (see HandSpec.token_view).
    """

    time_s: float
    joint_pos_rad: np.ndarray
    joint_vel_rad_s: np.ndarray
    tactile_counts: np.ndarray
    tactile_tokens: np.ndarray
    privileged: PrivilegedState | None = None

    @classmethod
    def build(cls, spec: HandSpec, time_s: float, joint_pos_rad, joint_vel_rad_s, tactile_counts,
              privileged: PrivilegedState | None = None) -> "Observation":
        q = np.asarray(joint_pos_rad, dtype=np.float64).reshape(16)
        dq = np.asarray(joint_vel_rad_s, dtype=np.float64).reshape(16)
        tac = np.asarray(tactile_counts)
        if tac.shape != (368, 3):
            raise ValueError(f"tactile_counts must be (368, 3), got {tac.shape}")
        tac = tac.astype(np.uint16, copy=False)
        if not (np.isfinite(q).all() and np.isfinite(dq).all()):
            raise ValueError("joint state contains NaN/inf")
        return cls(float(time_s), q, dq, tac, spec.token_view(tac).astype(np.float32), privileged)


class HandBackend(ABC):
    """A hand you can reset, observe, command and step at the control rate (20 Hz by default)."""

    spec: HandSpec
    control_hz: float = 20.0
    domain: str = "sim"  # "sim" or "real": the trial file's domain tag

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
