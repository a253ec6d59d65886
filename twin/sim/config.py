"""World and scene configs (dataclasses, TOML-loadable with ``twin.config.load_config``)."""
from __future__ import annotations

from dataclasses import dataclass, field

ORIENTATIONS_DEG = (45.0, 68.0, 90.0, 113.0, 135.0)


@dataclass
class WorldConfig:
    """Physics and mount settings.

    World frame: table top at z = 0, +x = away from the hand (the fingers' direction projected on
    the table), +z up. The palm pad centre sits at (0, 0, palm_height_m); the hand is palm-down and
    pitched by ``hand_pitch_deg`` (fingertips lowered toward the table).
    """

    physics_hz: float = 240.0
    control_hz: float = 20.0
    gui: bool = False
    gravity_m_s2: float = 9.81
    palm_height_m: float = 0.105           # palm pad centre above the table top
    hand_pitch_deg: float = 5.0            # + = finger direction tilted down toward the table
    armature_kgm2: float = 3e-3            # added to every finger link inertia (reflected rotor inertia)
    joint_filter: bool = False             # the Allegro SDK's q/dq filter (allegro_node.cpp) before the PD law
    table_size_m: tuple[float, float, float] = (0.50, 0.50, 0.04)
    table_center_x_m: float = 0.10
    table_mass_kg: float = 5.0
    lawn_friction: float = 1.1             # artificial lawn
    lawn_contact_stiffness: float = 3.0e4  # N/m, slightly compliant turf
    lawn_contact_damping: float = 3.0e2    # N s/m
    retract_distance_m: float = 0.30
    retract_speed_m_s: float = 0.30
    retract_force_N: float = 500.0
    solver_iterations: int = 50
    soft_substeps: int = 3                 # engine sub-steps per physics step when the object is FEM (numSubSteps);
                                           # the PD torque is held over them (still a 240 Hz law). 1 = off
    divergence_limit_m: float = 1.0        # soft nodes: non-finite, |x|, |y| or z above this, or a bounding-box
                                           # side above this = diverged (World raises SimulationDiverged)

    def validate(self) -> None:
        if not self.physics_hz > 0 or not self.control_hz > 0:
            raise ValueError("physics_hz and control_hz must be > 0")
        ratio = self.physics_hz / self.control_hz
        if abs(ratio - round(ratio)) > 1e-9:
            raise ValueError(f"physics_hz/control_hz must be an integer, got {ratio}")
        if self.armature_kgm2 < 0:
            raise ValueError("armature_kgm2 must be >= 0")
        if int(self.soft_substeps) != self.soft_substeps or self.soft_substeps < 1:
            raise ValueError(f"soft_substeps must be an integer >= 1, got {self.soft_substeps}")
        if not self.divergence_limit_m > 0:
            raise ValueError(f"divergence_limit_m must be > 0, got {self.divergence_limit_m}")


@dataclass
class RandomizationConfig:
    """Domain randomisation ranges (uniform); scales multiply the object file's values."""

    enabled: bool = True
    friction_scale: tuple[float, float] = (0.85, 1.15)
    lawn_friction_scale: tuple[float, float] = (0.9, 1.1)
    mass_scale: tuple[float, float] = (0.85, 1.15)
    stiffness_scale: tuple[float, float] = (0.8, 1.25)
    yaw_jitter_deg: float = 3.0
    position_jitter_m: float = 0.005

    def validate(self) -> None:
        for name in ("friction_scale", "lawn_friction_scale", "mass_scale", "stiffness_scale"):
            lo, hi = getattr(self, name)
            if not 0 < lo <= hi:
                raise ValueError(f"{name}: need 0 < lo <= hi, got {(lo, hi)}")
        if self.yaw_jitter_deg < 0 or self.position_jitter_m < 0:
            raise ValueError("jitters must be >= 0")


@dataclass
class SceneConfig:
    """One trial's scene. ``yaw_deg``: angle about +z from the hand's forward axis (+x) to the
    object's long axis (object x); 90° = long axis parallel to the palm's transverse axis (+y,
    index side), i.e. already aligned. ``offset_m``: (x, y) shift from the default spot."""

    object: str = "corrugated_box"
    yaw_deg: float = 90.0
    offset_m: tuple[float, float] = (0.0, 0.0)
    object_distance_m: float = 0.085   # object centre, +x from the palm pad centre
    seed: int = 0
    randomization: RandomizationConfig = field(default_factory=RandomizationConfig)

    def validate(self) -> None:
        if not self.object:
            raise ValueError("object: must name an object")
