"""`sim` backend: the PyBullet twin world + the uSkin emulation behind the `HandBackend` interface."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from twin.backends.base import HandBackend
from twin.config import config_to_dict
from twin.core.observation import Observation
from twin.hand import HandSpec, load_hand
from twin.sim.config import SceneConfig
from twin.sim.world import World, WorldConfig
from twin.tactile.sensor import SimTactileSensor
from twin.tactile.transducer import load_transducer


@dataclass
class SimBackendConfig:
    """Settings of the simulated hand (TOML-loadable with twin.config)."""

    hand_variant: str = "uskin_4mm"
    physics_hz: float = 240.0
    control_hz: float = 20.0
    gui: bool = False
    sensor_rate_hz: float = 20.0  # uSkin sample rate (the paper's logs: 20 Hz; hardware up to 83 Hz)
    sensor_latency_s: float = 0.0
    transducer: str = ""  # path of a transducer TOML; "" = calibration/uskin_default.toml
    max_step_rad: float = 0.0  # >0: clamp each command to this change per tick (as on hardware)

    def validate(self) -> None:
        if self.physics_hz <= 0 or self.control_hz <= 0:
            raise ValueError("physics_hz and control_hz must be > 0")
        ratio = self.physics_hz / self.control_hz
        if abs(ratio - round(ratio)) > 1e-9:
            raise ValueError(f"physics_hz/control_hz must be an integer, got {ratio}")
        if not 0 < self.sensor_rate_hz <= self.physics_hz:
            raise ValueError("sensor_rate_hz must be in (0, physics_hz]")
        if self.sensor_latency_s < 0:
            raise ValueError("sensor_latency_s must be >= 0")


class SimBackend(HandBackend):
    """The simulated hand. ``reset(seed=..., scene=SceneConfig | object name)``."""

    domain = "sim"

    def __init__(self, config: SimBackendConfig | None = None, spec: HandSpec | None = None):
        self.config = config or SimBackendConfig()
        self.config.validate()
        self.spec = spec or load_hand(variant=self.config.hand_variant)
        self.control_hz = self.config.control_hz
        wc = WorldConfig(physics_hz=self.config.physics_hz, control_hz=self.config.control_hz, gui=self.config.gui)
        self.world = World(wc, self.spec)
        transducer = load_transducer(self.config.transducer, spec=self.spec) if self.config.transducer else None
        self.sensor = SimTactileSensor(self.world, rate_hz=self.config.sensor_rate_hz,
                                       latency_s=self.config.sensor_latency_s, spec=self.spec, transducer=transducer)
        self._seed: int | None = None
        self._scene = None
        self._last_cmd: np.ndarray | None = None

    # -------------------------------------------------------------- HandBackend
    def reset(self, *, seed: int | None = None, scene: Any = None) -> Observation:
        if isinstance(scene, str):
            scene = SceneConfig(object=scene)
        self._seed = seed
        self._scene = scene
        self.world.reset(seed=seed, scene=scene)
        self.sensor.reset(seed=seed)
        self.sensor.maybe_sample(self.world.time_s)
        self._table_rest = np.asarray(self.world.privileged_state().table_pos_m, dtype=np.float64).copy()
        q, _ = self.world.joint_state()
        self._last_cmd = q.copy()
        return self.observe()

    def observe(self) -> Observation:
        q, dq = self.world.joint_state()
        sample = self.sensor.latest(self.world.time_s)
        priv = self.world.privileged_state()
        if self.world.object is not None:
            priv = dataclasses.replace(priv, tactile_forces_N=sample.forces_N)
        return Observation.build(self.spec, self.world.time_s, q, dq, sample.counts, priv)

    def command(self, leader_targets_rad: np.ndarray) -> None:
        q = np.asarray(leader_targets_rad, dtype=np.float64).reshape(16)
        if not np.isfinite(q).all():
            raise ValueError("leader targets contain NaN/inf")
        q = self.spec.clip_joints(q)
        if self.config.max_step_rad > 0 and self._last_cmd is not None:
            q = self._last_cmd + np.clip(q - self._last_cmd, -self.config.max_step_rad, self.config.max_step_rad)
        self._last_cmd = q
        self.world.set_leader_targets(q)

    def step(self) -> Observation:
        for _ in range(self.world.substeps_per_tick):
            self.world.step_physics()
            self.sensor.maybe_sample(self.world.time_s)
        return self.observe()

    def close(self) -> None:
        self.world.close()

    def metadata(self) -> dict[str, Any]:
        sp = self.world.scene_params()
        pos, quat = self.palm_pose()
        return {
            "domain": "sim", "control_hz": self.control_hz, "object": sp.get("object", ""),
            "orientation_deg": sp.get("yaw_deg_nominal", sp.get("yaw_deg", float("nan"))), "seed": self._seed if self._seed is not None else -1,
            "transducer_id": self.sensor.param_id,
            "params": {"scene": sp, "backend": _asdict(self.config), "world": _asdict(self.world.config),
                       "hand_base_pos_m": pos.tolist(), "hand_base_quat_xyzw": quat.tolist(),
                       "table_size_m": list(self.world.config.table_size_m)},
        }

    # -------------------------------------------------------------- sim-only (evaluator, demonstrator)
    def retract_table(self) -> None:
        """Start moving the table away (the paper's "no fall after the table moves away" test)."""
        self.world.retract_table()

    def palm_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """``palm_link`` frame position (3,) m and quaternion (4,) xyzw in the world (``World.palm_pose``)."""
        return self.world.palm_pose()

    def table_rest_pos(self) -> np.ndarray:
        """Table position at the start of the episode (3,) m."""
        return self._table_rest


def _asdict(cfg) -> dict:
    return config_to_dict(cfg)
