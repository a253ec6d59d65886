"""The 20 Hz run loop: identical for every backend, records every tick into a `Trial`."""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
from tqdm import tqdm

from twin.backends.base import HandBackend
from twin.config import config_to_dict
from twin.control.base import Controller
from twin.core.observation import Observation
from twin.core.trial import ContactLog, SimState, Trial, TrialMeta

PAPER_TRIAL_TICKS = 630  # 31.5 s at 20 Hz


@dataclass
class EpisodeRecorder:
    """Accumulates one row per tick: the observation of tick t and the command chosen at t."""

    time_s: list[float] = field(default_factory=list)
    wall_time_s: list[float] = field(default_factory=list)
    q: list[np.ndarray] = field(default_factory=list)
    dq: list[np.ndarray] = field(default_factory=list)
    leader: list[np.ndarray] = field(default_factory=list)
    label: list[np.ndarray] = field(default_factory=list)  # the controller's intended command, where it has one
    tactile: list[np.ndarray] = field(default_factory=list)
    object_pose: list[np.ndarray] = field(default_factory=list)
    table_pos: list[np.ndarray] = field(default_factory=list)
    nodes: list[np.ndarray] = field(default_factory=list)
    contact_rows: list[tuple] = field(default_factory=list)
    link_names: dict[str, int] = field(default_factory=dict)

    def add(self, obs: Observation, leader_rad: np.ndarray, wall_s: float,
            label_rad: np.ndarray | None = None) -> None:
        """One tick: the observation, the (16,) rad command sent and, for a controller that sends its
        intended command with noise added (``label_rad`` attribute), the (16,) rad intended command."""
        tick = len(self.time_s)
        if label_rad is not None:
            self.label.append(np.asarray(label_rad, dtype=np.float64).reshape(16))
        self.time_s.append(obs.time_s)
        self.wall_time_s.append(wall_s)
        self.q.append(obs.joint_pos_rad)
        self.dq.append(obs.joint_vel_rad_s)
        self.leader.append(np.asarray(leader_rad, dtype=np.float64))
        self.tactile.append(obs.tactile_counts)
        p = obs.privileged
        if p is not None:
            self.object_pose.append(np.asarray(p.object_pose, dtype=np.float64))
            self.table_pos.append(np.asarray(p.table_pos_m, dtype=np.float32))
            if p.object_nodes_m is not None:
                self.nodes.append(np.asarray(p.object_nodes_m, dtype=np.float32))
            for c in p.contacts:
                li = self.link_names.setdefault(c.link, len(self.link_names))
                self.contact_rows.append((tick, li, c.position_m, c.normal, c.normal_force_N))

    def to_trial(self, meta: TrialMeta) -> Trial:
        T = len(self.time_s)
        sim = None
        if self.object_pose and len(self.object_pose) == T:
            nodes = np.stack(self.nodes) if self.nodes and len(self.nodes) == T else None
            names = tuple(sorted(self.link_names, key=self.link_names.get))
            if self.contact_rows:
                tick, link, pos, nrm, f = zip(*self.contact_rows)
                contacts = ContactLog(np.asarray(tick, np.int32), np.asarray(link, np.int16),
                                      np.asarray(pos, np.float32), np.asarray(nrm, np.float32),
                                      np.asarray(f, np.float32), names)
            else:
                contacts = ContactLog.empty(names)
            sim = SimState(np.stack(self.object_pose), np.stack(self.table_pos), nodes, contacts)
        return Trial(
            time_s=np.asarray(self.time_s, np.float64), joint_pos_rad=np.stack(self.q).astype(np.float32),
            joint_vel_rad_s=np.stack(self.dq).astype(np.float32), leader_rad=np.stack(self.leader).astype(np.float32),
            tactile_counts=np.stack(self.tactile).astype(np.uint16), meta=meta, sim=sim,
            wall_time_s=np.asarray(self.wall_time_s, np.float64),
            leader_label_rad=np.stack(self.label).astype(np.float32) if self.label and len(self.label) == T else None,
        )


@dataclass
class EpisodeResult:
    trial: Trial
    final_obs: Observation
    loop_overruns: int  # ticks whose controller+step took longer than the control period (hardware)


def run_episode(backend: HandBackend, controller: Controller, n_ticks: int | None = None, *,
                seed: int | None = None, scene: Any = None, progress: bool = False,
                on_tick: Callable[[int, Observation, np.ndarray], None] | None = None) -> EpisodeResult:
    """Run one episode at the backend's control rate and record it.

    Each tick t: observe -> ``controller.act`` -> ``backend.command`` -> ``backend.step``. Row t of the
    trial holds the observation of tick t and the leader command chosen from it. ``n_ticks`` defaults
    to the backend's ``episode_ticks`` (replay) or the paper's 630.
    """
    if n_ticks is None:
        n_ticks = backend.episode_ticks or PAPER_TRIAL_TICKS
    obs = backend.reset(seed=seed, scene=scene)
    info = backend.metadata()
    controller.reset(info)
    rec = EpisodeRecorder()
    period = 1.0 / backend.control_hz
    overruns = 0
    t0 = time.monotonic()
    bar = None
    if progress:
        bar = tqdm(total=n_ticks, desc=f"{info.get('object', 'episode')}", unit="tick", leave=False)
    try:
        for tick in range(n_ticks):
            start = time.monotonic()
            leader = np.asarray(controller.act(obs), dtype=np.float64).reshape(16)
            if not np.isfinite(leader).all():
                raise ValueError(f"controller {controller.name!r} returned a non-finite command at tick {tick}")
            rec.add(obs, leader, start - t0, getattr(controller, "label_rad", None))
            if on_tick is not None:
                on_tick(tick, obs, leader)
            backend.command(leader)
            if tick == n_ticks - 1:
                break  # the last row is recorded; no step past the end (replay has exactly n ticks)
            obs = backend.step()
            if backend.domain == "real" and time.monotonic() - start > period * 1.5:
                overruns += 1
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    meta = TrialMeta(
        domain=info.get("domain", backend.domain), object=str(info.get("object", "")),
        orientation_deg=float(info.get("orientation_deg", float("nan"))),
        seed=int(info.get("seed", -1) if info.get("seed") is not None else -1),
        controller=getattr(controller, "name", type(controller).__name__),
        transducer_id=str(info.get("transducer_id", "")), hand_variant=backend.spec.variant,
        control_hz=float(backend.control_hz), params=dict(info.get("params", {})),
        extra={k: v for k, v in info.items() if k not in {"domain", "object", "orientation_deg", "seed",
                                                          "transducer_id", "params"}},
    )
    cfg = getattr(controller, "config", None)
    if cfg is not None and dataclasses.is_dataclass(cfg):
        meta.extra["controller_config"] = config_to_dict(cfg)  # e.g. the demonstrator's DemoConfig
    log = getattr(controller, "log", None)
    if isinstance(log, list) and log:  # e.g. the demonstrator's decisions: (tick, phase, note)
        meta.extra["controller_log"] = [list(entry) for entry in log]
    return EpisodeResult(rec.to_trial(meta), obs, overruns)
