"""Trial files: one HDF5 file per trial, schema-versioned, written atomically, validated on read.

Layout (schema ``twin.trial`` version 1), T = ticks at the control rate (20 Hz)::

    /time_s             (T,)        float64  s since the episode start
    /wall_time_s        (T,)        float64  host monotonic clock at each tick (loop timing)
    /joint_pos_rad      (T, 16)     float32  follower joint angles
    /joint_vel_rad_s    (T, 16)     float32  follower joint velocities
    /leader_rad         (T, 16)     float32  leader joint targets (the command of that tick)
    /tactile_counts     (T, 368, 3) uint16   raw uSkin counts, xela_server order (gzip)
    /sim/object_pose    (T, 7)      float64  object position m + quaternion xyzw (sim only)
    /sim/table_pos_m    (T, 3)      float32  table top centre (sim only)
    /sim/object_nodes_m (T, N, 3)   float32  soft-body nodes (sim, soft objects; gzip)
    /sim/contacts/{tick (M,) int32, link (M,) int16, position_m (M, 3), normal (M, 3), normal_force_N (M,)}
    attrs: schema, schema_version, domain ("sim"/"real"), object, orientation_deg, seed, controller,
           transducer_id, hand_variant, control_hz, twin_version, created_utc, params_json (all sim and
           domain-randomisation parameters), success_json (evaluator flags), extra_json
"""
from __future__ import annotations

import datetime as _dt
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

SCHEMA = "twin.trial"
SCHEMA_VERSION = 1
N_JOINTS = 16
N_TAXELS = 368


class TrialError(ValueError):
    """A truncated, corrupt or ill-shaped trial file; the message names the file and the field."""


@dataclass
class ContactLog:
    """Hand-object contacts of a whole trial, one row per contact point (world frame)."""

    tick: np.ndarray  # (M,) int32
    link: np.ndarray  # (M,) int16 index into link_names
    position_m: np.ndarray  # (M, 3) float32
    normal: np.ndarray  # (M, 3) float32, object -> hand
    normal_force_N: np.ndarray  # (M,) float32
    link_names: tuple[str, ...] = ()

    @classmethod
    def empty(cls, link_names: tuple[str, ...] = ()) -> "ContactLog":
        return cls(np.zeros(0, np.int32), np.zeros(0, np.int16), np.zeros((0, 3), np.float32),
                   np.zeros((0, 3), np.float32), np.zeros(0, np.float32), tuple(link_names))


@dataclass
class SimState:
    """Privileged per-tick state of a simulated trial."""

    object_pose: np.ndarray  # (T, 7) float64
    table_pos_m: np.ndarray  # (T, 3) float32
    object_nodes_m: np.ndarray | None = None  # (T, N, 3) float32
    contacts: ContactLog | None = None


@dataclass
class TrialMeta:
    domain: str = "sim"  # "sim" or "real"
    object: str = ""
    orientation_deg: float = float("nan")
    seed: int = -1
    controller: str = ""
    transducer_id: str = ""
    hand_variant: str = "uskin_4mm"
    control_hz: float = 20.0
    twin_version: str = ""
    created_utc: str = ""
    params: dict[str, Any] = field(default_factory=dict)  # all sim + domain-randomisation parameters
    success: dict[str, Any] = field(default_factory=dict)  # evaluator flags
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass
class Trial:
    """One recorded trial (see module docstring for shapes and units)."""

    time_s: np.ndarray
    joint_pos_rad: np.ndarray
    joint_vel_rad_s: np.ndarray
    leader_rad: np.ndarray
    tactile_counts: np.ndarray
    meta: TrialMeta = field(default_factory=TrialMeta)
    sim: SimState | None = None
    wall_time_s: np.ndarray | None = None
    path: Path | None = None  # where it was read from

    @property
    def n_ticks(self) -> int:
        return int(len(self.time_s))

    def validate(self, source: str = "trial") -> None:
        """Raise TrialError naming ``source`` and the field on any shape/dtype/value problem."""
        T = self.n_ticks
        _check(source, "time_s", self.time_s, (T,))
        for name in ("joint_pos_rad", "joint_vel_rad_s", "leader_rad"):
            _check(source, name, getattr(self, name), (T, N_JOINTS))
        _check(source, "tactile_counts", self.tactile_counts, (T, N_TAXELS, 3), integer=True)
        if self.wall_time_s is not None:
            _check(source, "wall_time_s", self.wall_time_s, (T,))
        if self.meta.domain not in ("sim", "real"):
            raise TrialError(f"{source}: attribute 'domain' must be 'sim' or 'real', got {self.meta.domain!r}")
        if self.sim is not None:
            _check(source, "sim/object_pose", self.sim.object_pose, (T, 7))
            _check(source, "sim/table_pos_m", self.sim.table_pos_m, (T, 3))
            if self.sim.object_nodes_m is not None:
                n = self.sim.object_nodes_m
                if n.ndim != 3 or n.shape[0] != T or n.shape[2] != 3:
                    raise TrialError(f"{source}: field 'sim/object_nodes_m': expected (T={T}, N, 3), got {n.shape}")
                _finite(source, "sim/object_nodes_m", n)


def _check(source: str, name: str, arr, shape: tuple, integer: bool = False) -> None:
    if arr is None:
        raise TrialError(f"{source}: field '{name}' is missing")
    a = np.asarray(arr)
    if a.shape != shape:
        raise TrialError(f"{source}: field '{name}': expected shape {shape}, got {a.shape}")
    if integer:
        if a.dtype != np.uint16:
            raise TrialError(f"{source}: field '{name}': expected uint16 counts, got {a.dtype}")
    else:
        _finite(source, name, a)


def _finite(source: str, name: str, a: np.ndarray) -> None:
    if not np.isfinite(a).all():
        bad = np.argwhere(~np.isfinite(a))[0]
        raise TrialError(f"{source}: field '{name}': non-finite value at index {tuple(int(i) for i in bad)}")


def write_trial(trial: Trial, path: str | os.PathLike, *, compression: int = 4) -> Path:
    """Validate and write ``trial`` to ``path`` atomically (temporary name, then rename)."""
    import h5py

    from twin import __version__

    path = Path(path)
    trial.validate(str(path))
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    meta = trial.meta
    gz = dict(compression="gzip", compression_opts=compression, shuffle=True)
    try:
        with h5py.File(tmp, "w") as f:
            f.attrs["schema"] = SCHEMA
            f.attrs["schema_version"] = SCHEMA_VERSION
            f.attrs["domain"] = meta.domain
            f.attrs["object"] = meta.object
            f.attrs["orientation_deg"] = float(meta.orientation_deg)
            f.attrs["seed"] = int(meta.seed)
            f.attrs["controller"] = meta.controller
            f.attrs["transducer_id"] = meta.transducer_id
            f.attrs["hand_variant"] = meta.hand_variant
            f.attrs["control_hz"] = float(meta.control_hz)
            f.attrs["twin_version"] = meta.twin_version or __version__
            f.attrs["created_utc"] = meta.created_utc or _dt.datetime.now(_dt.timezone.utc).isoformat()
            f.attrs["params_json"] = json.dumps(meta.params, default=_json_default)
            f.attrs["success_json"] = json.dumps(meta.success, default=_json_default)
            f.attrs["extra_json"] = json.dumps(meta.extra, default=_json_default)
            f.attrs["n_ticks"] = trial.n_ticks
            f.create_dataset("time_s", data=np.asarray(trial.time_s, np.float64))
            if trial.wall_time_s is not None:
                f.create_dataset("wall_time_s", data=np.asarray(trial.wall_time_s, np.float64))
            for name in ("joint_pos_rad", "joint_vel_rad_s", "leader_rad"):
                f.create_dataset(name, data=np.asarray(getattr(trial, name), np.float32))
            f.create_dataset("tactile_counts", data=np.asarray(trial.tactile_counts, np.uint16), **gz)
            if trial.sim is not None:
                g = f.create_group("sim")
                g.create_dataset("object_pose", data=np.asarray(trial.sim.object_pose, np.float64))
                g.create_dataset("table_pos_m", data=np.asarray(trial.sim.table_pos_m, np.float32))
                if trial.sim.object_nodes_m is not None:
                    g.create_dataset("object_nodes_m", data=np.asarray(trial.sim.object_nodes_m, np.float32), **gz)
                c = trial.sim.contacts
                if c is not None:
                    cg = g.create_group("contacts")
                    cg.attrs["link_names"] = json.dumps(list(c.link_names))
                    cg.create_dataset("tick", data=np.asarray(c.tick, np.int32))
                    cg.create_dataset("link", data=np.asarray(c.link, np.int16))
                    cg.create_dataset("position_m", data=np.asarray(c.position_m, np.float32), **gz)
                    cg.create_dataset("normal", data=np.asarray(c.normal, np.float32), **gz)
                    cg.create_dataset("normal_force_N", data=np.asarray(c.normal_force_N, np.float32), **gz)
            f.flush()
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _read(f, name: str, source: str) -> np.ndarray:
    if name not in f:
        raise TrialError(f"{source}: field '{name}' is missing")
    try:
        return f[name][()]
    except (OSError, RuntimeError, ValueError) as exc:
        raise TrialError(f"{source}: field '{name}' is corrupt or truncated ({exc})") from exc


def read_trial(path: str | os.PathLike, *, load_sim: bool = True) -> Trial:
    """Read and validate a trial file; TrialError names the file and the field."""
    import h5py

    path = Path(path)
    src = str(path)
    if not path.is_file():
        raise TrialError(f"{src}: no such trial file")
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise TrialError(f"{src}: not a readable HDF5 trial file (truncated or corrupt: {exc})") from exc
    with f:
        try:
            attrs = dict(f.attrs)
        except (OSError, RuntimeError) as exc:
            raise TrialError(f"{src}: attributes are corrupt ({exc})") from exc
        if attrs.get("schema") != SCHEMA:
            raise TrialError(f"{src}: attribute 'schema' is {attrs.get('schema')!r}, expected {SCHEMA!r}")
        ver = int(attrs.get("schema_version", -1))
        if ver != SCHEMA_VERSION:
            raise TrialError(f"{src}: attribute 'schema_version' is {ver}, this twin reads {SCHEMA_VERSION}")

        def js(key: str) -> dict:
            try:
                return json.loads(attrs.get(key, "{}"))
            except (TypeError, json.JSONDecodeError) as exc:
                raise TrialError(f"{src}: attribute '{key}' is not valid JSON") from exc

        meta = TrialMeta(
            domain=str(attrs.get("domain", "")), object=str(attrs.get("object", "")),
            orientation_deg=float(attrs.get("orientation_deg", float("nan"))), seed=int(attrs.get("seed", -1)),
            controller=str(attrs.get("controller", "")), transducer_id=str(attrs.get("transducer_id", "")),
            hand_variant=str(attrs.get("hand_variant", "")), control_hz=float(attrs.get("control_hz", 20.0)),
            twin_version=str(attrs.get("twin_version", "")), created_utc=str(attrs.get("created_utc", "")),
            params=js("params_json"), success=js("success_json"), extra=js("extra_json"),
        )
        t = _read(f, "time_s", src)
        tac = _read(f, "tactile_counts", src)
        if tac.ndim != 3 or tac.shape[1:] != (N_TAXELS, 3):
            raise TrialError(f"{src}: field 'tactile_counts': expected shape (T, 368, 3), got {tac.shape}")
        n_attr = attrs.get("n_ticks")
        if n_attr is not None and int(n_attr) != len(t):
            raise TrialError(f"{src}: field 'time_s' has {len(t)} ticks but attribute 'n_ticks' says {int(n_attr)}")
        sim = None
        if load_sim and "sim" in f:
            g = f["sim"]
            nodes = _read(g, "object_nodes_m", src + ":sim") if "object_nodes_m" in g else None
            contacts = None
            if "contacts" in g:
                cg = g["contacts"]
                contacts = ContactLog(
                    tick=_read(cg, "tick", src), link=_read(cg, "link", src), position_m=_read(cg, "position_m", src),
                    normal=_read(cg, "normal", src), normal_force_N=_read(cg, "normal_force_N", src),
                    link_names=tuple(json.loads(cg.attrs.get("link_names", "[]"))))
            sim = SimState(object_pose=_read(g, "object_pose", src + ":sim"),
                           table_pos_m=_read(g, "table_pos_m", src + ":sim"), object_nodes_m=nodes, contacts=contacts)
        trial = Trial(
            time_s=t, joint_pos_rad=_read(f, "joint_pos_rad", src), joint_vel_rad_s=_read(f, "joint_vel_rad_s", src),
            leader_rad=_read(f, "leader_rad", src), tactile_counts=tac, meta=meta, sim=sim,
            wall_time_s=_read(f, "wall_time_s", src) if "wall_time_s" in f else None, path=path,
        )
    trial.validate(src)
    return trial


def read_meta(path: str | os.PathLike) -> TrialMeta:
    """Only the attributes (fast; for indexing a directory of trials)."""
    return read_trial(path, load_sim=False).meta
