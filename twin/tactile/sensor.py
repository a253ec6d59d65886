"""The simulated uSkin sensor: contact field + transducer at its own rate, with latency.

``SimTactileSensor(world)`` uses only ``world.client_id``, ``hand_id``, ``link_index``,
``object`` (``body_id``, ``is_soft``, ``spec`` (soft stiffness, friction) and, for a soft object, an
applied ``friction`` or ``world.scene_params()['friction']`` if present) and ``table_id``; rigid
frictions are read from the engine (what the world applied, randomisation included).
Call ``maybe_sample(t_s)`` after every physics step; ``latest(t_s)`` gives what a reader sees
at ``t_s`` (the newest sample taken at or before ``t_s - latency_s``).
"""
from __future__ import annotations

import collections
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pybullet as p

from twin.assets import asset_dir
from twin.config import load_config
from twin.hand import HandSpec, load_hand
from twin.tactile.field import BodyRef, ContactField, FieldParams, shape_link
from twin.tactile.soft import object_model
from twin.tactile.transducer import DEFAULT_CONFIG, Transducer, TransducerParams, load_baseline
from twin.tactile.xela import XelaFrame, parse_frame, serialize_frame

MAX_RATE_HZ = 83.0  # uSPa46 spec


@dataclass(frozen=True)
class TactileSample:
    """One sensor sample: counts (368, 3) uint16 raw, forces_N (368, 3) float (counts -> N), time_s."""

    time_s: float
    counts: np.ndarray
    forces_N: np.ndarray
    true_forces_N: np.ndarray | None = None  # the contact field before the transducer (privileged)
    message: int = 0

    def to_json(self, model: str = "XR23AHRCPP", temp_K: np.ndarray | float | None = 297.1) -> str:
        """The xela_server WebSocket JSON frame of this sample (``data`` hex, ``integer``, ``calibrated``)."""
        temp = None if temp_K is None else np.broadcast_to(np.asarray(temp_K, float), (len(self.counts),))
        return serialize_frame(self.counts, message=self.message, time_s=self.time_s, model=model,
                               forces_N=self.forces_N, temp_K=temp)

    @classmethod
    def from_frame(cls, frame: XelaFrame | str | bytes, transducer: Transducer | None = None) -> TactileSample:
        """A sample from a parsed (or raw JSON) frame; N from ``calibrated`` or else ``transducer``."""
        if not isinstance(frame, XelaFrame):
            frame = parse_frame(frame)
        forces = frame.forces_N
        if forces is None:
            forces = transducer.to_newtons(frame.counts) if transducer is not None else np.full(frame.counts.shape,
                                                                                               np.nan)
        return cls(time_s=frame.time_s, counts=frame.counts, forces_N=forces, message=frame.message)


@dataclass
class SensorConfig:
    """Both halves of the sensor model (``calibration/uskin_default.toml`` holds the transducer)."""

    field: FieldParams
    transducer: TransducerParams


def _object_friction(world, obj, soft: bool) -> float:
    """The friction the engine applies to the world's object: a rigid body's lateral friction as set in
    the engine (World randomises it: nominal x friction scale), else the applied value the world
    recorded (an explicit ``friction`` on the object record, or the scene parameters of the last
    reset), else the record's spec (0.5 without one)."""
    if not soft:
        cid, bid = world.client_id, int(obj.body_id)
        return float(p.getDynamicsInfo(bid, shape_link(cid, bid), physicsClientId=cid)[1])
    applied = getattr(obj, "friction", None)
    if applied is None:
        params = getattr(world, "scene_params", None)
        params = params() if callable(params) else None
        spec = getattr(obj, "spec", None)
        if isinstance(params, dict) and "friction" in params and (
                spec is None or params.get("object", getattr(spec, "name", None)) == getattr(spec, "name", None)):
            applied = params["friction"]
    if applied is None:
        applied = getattr(getattr(obj, "spec", None), "friction", 0.5)
    return float(applied)


def world_bodies(world) -> list[BodyRef]:
    """BodyRefs of the world's object (soft or rigid) and table, with the frictions in force."""
    out = []
    obj = getattr(world, "object", None)
    if obj is not None and getattr(obj, "body_id", None) is not None:
        spec = getattr(obj, "spec", None)
        soft = bool(getattr(obj, "is_soft", False))
        model = object_model(spec) if soft and getattr(spec, "soft_params", None) is not None else None
        out.append(BodyRef(int(obj.body_id), soft, _object_friction(world, obj, soft), model))
    table = getattr(world, "table_id", None)
    if table is not None and table >= 0:
        # the lawn is link 0 of the table (a prismatic joint on a fixed base); a jointless table is its base
        fr = p.getDynamicsInfo(table, shape_link(world.client_id, table), physicsClientId=world.client_id)[1]
        out.append(BodyRef(int(table), False, float(fr)))
    return out


class SimTactileSensor:
    """uSkin emulation on a world: rate ``rate_hz`` (<= 83), latency ``latency_s``, noise from the transducer."""

    def __init__(self, world, params: TransducerParams | None = None, rate_hz: float = 20.0,
                 latency_s: float = 0.0, seed: int | None = None, field_params: FieldParams | None = None,
                 spec: HandSpec | None = None, transducer: Transducer | None = None):
        if not 0 < rate_hz <= MAX_RATE_HZ:
            raise ValueError(f"rate_hz must be in (0, {MAX_RATE_HZ}], got {rate_hz}")
        if latency_s < 0:
            raise ValueError(f"latency_s must be >= 0, got {latency_s}")
        self.world = world
        self.spec = spec or load_hand()
        self.rate_hz, self.latency_s = float(rate_hz), float(latency_s)
        self.field = ContactField(world.client_id, world.hand_id, world.link_index, self.spec, field_params)
        if transducer is None:
            if params is None:
                params = load_config(TransducerParams, asset_dir("calibration") / DEFAULT_CONFIG)
            base = Path(params.baseline_file)
            base = base if base.is_absolute() else asset_dir("calibration") / base
            transducer = Transducer.from_params(params, spec=self.spec, baseline=load_baseline(base), seed=seed)
        self.transducer = transducer
        self._buf: collections.deque[TactileSample] = collections.deque()
        self.reset(seed=seed)

    @property
    def param_id(self) -> str:
        return self.transducer.param_id

    def reset(self, seed: int | None = None) -> None:
        """Clear the field state, the transducer state (re-seeded) and the delay line."""
        self.field.reset()
        self.transducer.reset(seed=seed)
        self._bodies_cache: tuple | None = None
        self._buf.clear()
        self._next_t = float(getattr(self.world, "time_s", 0.0))
        self._count = 0
        self._rest = self._make(self._next_t, np.zeros((self.field.n, 3)))

    def _make(self, t_s: float, forces: np.ndarray, readings: tuple[np.ndarray, np.ndarray] | None = None
              ) -> TactileSample:
        """The sample of the field ``forces`` (368, 3) N at ``t_s`` s; ``readings``: its counts and newtons
        if taken already (else the transducer takes them)."""
        counts, newtons = self.transducer.sample(forces, t_s) if readings is None else readings
        self._count += 1
        return TactileSample(time_s=t_s, counts=counts, forces_N=newtons, true_forces_N=forces, message=self._count)

    def _bodies(self) -> list[BodyRef]:
        """:func:`world_bodies`, re-read when the world's object or table changes (and at ``reset``)."""
        obj = getattr(self.world, "object", None)
        key = (getattr(obj, "body_id", None), getattr(self.world, "table_id", None))
        cached = self._bodies_cache
        if cached is None or cached[0] is not obj or cached[1] != key:
            cached = self._bodies_cache = (obj, key, world_bodies(self.world))
        return cached[2]

    def sample_now(self, t_s: float) -> TactileSample:
        """Compute one sample at ``t_s`` from the current physics state (not queued)."""
        forces, counts, newtons = self.field.sample(self._bodies(), self.transducer, t_s)
        return self._make(t_s, forces, (counts, newtons))

    def maybe_sample(self, t_s: float) -> TactileSample | None:
        """Call after every physics step: samples if a sample time is due and queues it."""
        if t_s + 1e-9 < self._next_t:
            return None
        s = self.sample_now(t_s)
        self._buf.append(s)
        period = 1.0 / self.rate_hz
        self._next_t += period * max(1, int(np.floor((t_s - self._next_t) / period + 1e-9)) + 1)
        keep = self.latency_s + 2 * period
        while len(self._buf) > 2 and self._buf[1].time_s <= t_s - keep:
            self._buf.popleft()
        return s

    def latest(self, t_s: float) -> TactileSample:
        """The newest sample taken at or before ``t_s - latency_s`` (the rest reading before the first)."""
        cutoff = t_s - self.latency_s + 1e-9
        for s in reversed(self._buf):
            if s.time_s <= cutoff:
                return s
        return self._rest
