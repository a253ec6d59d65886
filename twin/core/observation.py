"""What a hand reports each control tick: `Observation`, and the simulator's ground truth `PrivilegedState`.

Controllers, the evaluator and the renderer read these typed records only; a backend fills them
(``twin.backends``), the world builds the ground truth (``twin.sim.world.World.privileged_state``).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from twin.core.constants import N_JOINTS, N_TAXELS


class TokenViewer(Protocol):
    """What ``Observation.build`` needs of the hand (``twin.hand.HandSpec`` is one)."""

    def token_view(self, counts: np.ndarray) -> np.ndarray:
        """(..., 368, 3) counts -> (..., 19, 48) tokens."""


@dataclass(frozen=True)
class Contact:
    """One hand-object contact (sim only), world frame."""

    link: str  # hand link name
    position_m: np.ndarray  # (3,)
    normal: np.ndarray  # (3,) unit, from object onto hand
    normal_force_N: float


@dataclass(frozen=True)
class PrivilegedState:
    """Ground truth only a simulator knows (for the evaluator, the demonstrator and the renderer).

    Poses are world frame, position m (x, y, z) + quaternion (x, y, z, w). The fields after
    ``contacts`` are None / False where the world has no object (or, for ``tactile_forces_N``,
    where no tactile model runs).
    """

    object_name: str
    object_pose: np.ndarray  # (7,) object pose
    table_pos_m: np.ndarray  # (3,) table top centre
    object_nodes_m: np.ndarray | None = None  # (N, 3) soft-body nodes; None for rigid
    contacts: tuple[Contact, ...] = ()
    time_s: float = 0.0  # simulated time of this state, s since the episode start
    table_retracted: bool = False  # the table has started moving away (the hold test)
    palm_pose: np.ndarray | None = None  # (7,) the palm_link URDF frame (not its centre of mass)
    object_size_m: np.ndarray | None = None  # (3,) the object's bounding box in its own frame
    object_long: bool = False  # an elongated object (dragged by its far end)
    object_soft: bool = False  # an FEM soft body (nodes in object_nodes_m)
    tactile_forces_N: np.ndarray | None = None  # (368, 3) true normal + 2 shear forces per taxel, N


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
    def build(cls, spec: TokenViewer, time_s: float, joint_pos_rad, joint_vel_rad_s, tactile_counts,
              privileged: PrivilegedState | None = None) -> "Observation":
        q = np.asarray(joint_pos_rad, dtype=np.float64).reshape(N_JOINTS)
        dq = np.asarray(joint_vel_rad_s, dtype=np.float64).reshape(N_JOINTS)
        tac = np.asarray(tactile_counts)
        if tac.shape != (N_TAXELS, 3):
            raise ValueError(f"tactile_counts must be ({N_TAXELS}, 3), got {tac.shape}")
        tac = tac.astype(np.uint16, copy=False)
        if not (np.isfinite(q).all() and np.isfinite(dq).all()):
            raise ValueError("joint state contains NaN/inf")
        return cls(float(time_s), q, dq, tac, spec.token_view(tac).astype(np.float32), privileged)
