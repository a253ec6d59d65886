"""Trial files: one HDF5 file per trial, schema-versioned, written atomically, validated on read.

Layout (schema ``twin.trial`` version 1), T = ticks at the control rate (20 Hz)::

    /time_s             (T,)        float64  s since the episode start
    /wall_time_s        (T,)        float64  host monotonic clock at each tick (loop timing)
    /joint_pos_rad      (T, 16)     float32  follower joint angles
    /joint_vel_rad_s    (T, 16)     float32  follower joint velocities
    /leader_rad         (T, 16)     float32  leader joint targets (the command of that tick)
    /leader_label_rad   (T, 16)     float32  optional: the command the demonstrator meant, where noise was
                                             added to the one it sent (the imitation target; see
                                             ``Trial.leader_target_rad``)
    /tactile_counts     (T, 368, 3) uint16   raw uSkin counts, xela_server order (gzip)
    /sim/object_pose    (T, 7)      float64  object position m + quaternion xyzw (sim only)
    /sim/table_pos_m    (T, 3)      float32  table top centre (sim only)
    /sim/object_nodes_m (T, N, 3)   float32  soft-body nodes (sim, soft objects; gzip)
    /sim/contacts/{tick (M,) int32, link (M,) int16, position_m (M, 3), normal (M, 3), normal_force_N (M,)}
    attrs: schema, schema_version, domain ("sim"/"real"), object, orientation_deg, seed, controller,
           transducer_id, hand_variant, control_hz, twin_version, created_utc, params_json (all sim and
           domain-randomisation parameters), success_json (evaluator flags), extra_json, n_ticks

Integrity: the first 512 bytes are an HDF5 user block holding a seal, ``TWIN-TRIAL-SEAL`` + JSON
``{"size": bytes, "crc32": of every byte after the user block}``; readers check it before HDF5 parses
anything, so a truncated or bit-flipped file is one clear TrialError (a damaged HDF5 header can
otherwise crash the HDF5 library itself). Files without a seal (written before it existed) are read
unchecked. The seal is checked on every read with ``verify=True`` (one sequential read of the file).

Metadata: the attributes (root, and ``sim/contacts``) carry their own CRC32, ``attrs_crc32``, over a
canonical text of every other attribute; the seal repeats the root one. Both are checked on EVERY
read, also with ``verify=False`` (it costs the 512-byte user block only), so a flipped byte never
silently changes the object, seed, parameters, ... of a trial. Files written before the attribute
checksum existed (no ``attrs_crc32`` attribute, no ``attrs_crc32`` in the seal) still load,
unchecked, as before (backwards compatible). In addition every dataset carries the HDF5 fletcher32 checksum filter (per chunk), so bytes flipped
anywhere in the data make the read fail instead of returning wrong numbers; a truncated file fails
HDF5's end-of-file check on open. Files written before the checksum was added read the same (the
filter is optional per dataset). Writes go to a hidden temporary name in the same folder, are
fsync'ed, then renamed over the final name, so a crash never leaves a partial file under the final
name (and never damages a previous file of that name).
"""
from __future__ import annotations

import contextlib
import datetime as _dt
import io
import json
import os
import secrets
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import h5py
import numpy as np

from twin import __version__
from twin.core.constants import N_JOINTS, N_TAXELS

SCHEMA = "twin.trial"
SCHEMA_VERSION = 1
USERBLOCK = 512  # bytes reserved before the HDF5 superblock for the integrity seal
SEAL_MAGIC = b"TWIN-TRIAL-SEAL "
ATTRS_CRC = "attrs_crc32"  # attribute (and seal key): CRC32 of the other attributes, see _attrs_crc
HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"  # HDF5 format spec: superblock at byte 0, 512, 1024, 2048, ...


class TrialError(ValueError):
    """A truncated, corrupt or ill-shaped trial file; the message names the file and the field."""


@dataclass
class ContactLog:
    """Hand-object contacts of a whole trial, one row per contact point (world frame)."""

    tick: np.ndarray  # (M,) int32
    link: np.ndarray  # (M,) int16 index into link_names
    position_m: np.ndarray  # (M, 3) float32
    normal: np.ndarray  # (M, 3) float32, object -> hand
    normal_force_N: np.ndarray  # (M,) float32; NaN where the engine reports no force (soft bodies)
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
    leader_label_rad: np.ndarray | None = None  # (T, 16) rad: the intended command, where noise was sent

    @property
    def n_ticks(self) -> int:
        return int(len(self.time_s))

    @property
    def leader_target_rad(self) -> np.ndarray:
        """(T, 16) rad: the command a learner imitates, ``leader_label_rad`` where the trial has it (a
        demonstration whose sent command carried injected noise), else the command sent."""
        return self.leader_rad if self.leader_label_rad is None else self.leader_label_rad

    def validate(self, source: str = "trial") -> None:
        """Raise TrialError naming ``source`` and the field on any shape/dtype/value problem."""
        T = self.n_ticks
        _check(source, "time_s", self.time_s, (T,))
        for name in ("joint_pos_rad", "joint_vel_rad_s", "leader_rad"):
            _check(source, name, getattr(self, name), (T, N_JOINTS))
        _check(source, "tactile_counts", self.tactile_counts, (T, N_TAXELS, 3), integer=True)
        if self.wall_time_s is not None:
            _check(source, "wall_time_s", self.wall_time_s, (T,))
        if self.leader_label_rad is not None:
            _check(source, "leader_label_rad", self.leader_label_rad, (T, N_JOINTS))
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
            c = self.sim.contacts
            if c is not None:
                M = int(np.asarray(c.tick).shape[0]) if np.asarray(c.tick).ndim == 1 else -1
                if M < 0:
                    raise TrialError(f"{source}: field 'sim/contacts/tick': expected shape (M,), got {np.asarray(c.tick).shape}")
                _check(source, "sim/contacts/link", c.link, (M,), kind="i")
                _check(source, "sim/contacts/tick", c.tick, (M,), kind="i")
                _check(source, "sim/contacts/position_m", c.position_m, (M, 3))
                _check(source, "sim/contacts/normal", c.normal, (M, 3))
                # NaN = no engine force (rigid-soft contacts report none; see twin.sim.world.contacts)
                _check(source, "sim/contacts/normal_force_N", np.nan_to_num(np.asarray(c.normal_force_N, float),
                                                                            nan=0.0), (M,))
                tick = np.asarray(c.tick)
                if M and (tick.min() < 0 or tick.max() >= T):
                    raise TrialError(f"{source}: field 'sim/contacts/tick': values must lie in [0, {T}), "
                                     f"got [{tick.min()}, {tick.max()}]")
                link = np.asarray(c.link)
                if M and c.link_names and (link.min() < 0 or link.max() >= len(c.link_names)):
                    raise TrialError(f"{source}: field 'sim/contacts/link': index out of range of "
                                     f"{len(c.link_names)} link_names")


def _check(source: str, name: str, arr, shape: tuple, integer: bool = False, kind: str = "") -> None:
    if arr is None:
        raise TrialError(f"{source}: field '{name}' is missing")
    a = np.asarray(arr)
    if a.shape != shape:
        raise TrialError(f"{source}: field '{name}': expected shape {shape}, got {a.shape}")
    if kind:
        if a.dtype.kind not in ("iu" if kind == "i" else kind):
            raise TrialError(f"{source}: field '{name}': expected an integer dtype, got {a.dtype}")
        return
    if not integer and a.dtype.kind not in "fiu":
        raise TrialError(f"{source}: field '{name}': expected numbers, got dtype {a.dtype}")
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
    """Validate and write ``trial`` to ``path`` atomically (temporary name, fsync, then rename)."""
    path = Path(path)
    trial.validate(str(path))
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    meta = trial.meta
    ck = dict(fletcher32=True)  # per-chunk checksum: corruption is an error on read, never silent
    gz = dict(compression="gzip", compression_opts=compression, shuffle=True, fletcher32=True)
    T = trial.n_ticks
    try:
        with h5py.File(tmp, "w", userblock_size=USERBLOCK) as f:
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
            f.attrs["n_ticks"] = T
            f.attrs[ATTRS_CRC] = _attrs_crc(f.attrs)
            f.create_dataset("time_s", data=np.asarray(trial.time_s, np.float64), **ck)
            if trial.wall_time_s is not None:
                f.create_dataset("wall_time_s", data=np.asarray(trial.wall_time_s, np.float64), **ck)
            for name in ("joint_pos_rad", "joint_vel_rad_s", "leader_rad"):
                f.create_dataset(name, data=np.asarray(getattr(trial, name), np.float32), **ck)
            if trial.leader_label_rad is not None:
                f.create_dataset("leader_label_rad", data=np.asarray(trial.leader_label_rad, np.float32), **ck)
            f.create_dataset("tactile_counts", data=np.asarray(trial.tactile_counts, np.uint16),
                             chunks=(max(1, min(T, 128)), N_TAXELS, 3), **gz)
            if trial.sim is not None:
                g = f.create_group("sim")
                g.create_dataset("object_pose", data=np.asarray(trial.sim.object_pose, np.float64), **ck)
                g.create_dataset("table_pos_m", data=np.asarray(trial.sim.table_pos_m, np.float32), **ck)
                if trial.sim.object_nodes_m is not None:
                    g.create_dataset("object_nodes_m", data=np.asarray(trial.sim.object_nodes_m, np.float32), **gz)
                c = trial.sim.contacts
                if c is not None:
                    cg = g.create_group("contacts")
                    cg.attrs["link_names"] = json.dumps(list(c.link_names))
                    cg.attrs[ATTRS_CRC] = _attrs_crc(cg.attrs)
                    cg.create_dataset("tick", data=np.asarray(c.tick, np.int32), **ck)
                    cg.create_dataset("link", data=np.asarray(c.link, np.int16), **ck)
                    cg.create_dataset("position_m", data=np.asarray(c.position_m, np.float32), **gz)
                    cg.create_dataset("normal", data=np.asarray(c.normal, np.float32), **gz)
                    cg.create_dataset("normal_force_N", data=np.asarray(c.normal_force_N, np.float32), **gz)
            f.flush()
        _seal(tmp)
        _fsync_path(tmp)
        os.replace(tmp, path)
        _fsync_dir(path.parent)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def _canon(v: Any) -> str:
    """One attribute value as canonical text (type-tagged; floats exact, NaN included)."""
    if isinstance(v, np.ndarray) and v.shape == ():
        v = v.item()
    if isinstance(v, bytes):
        return "b" + v.hex()
    if isinstance(v, str):
        return "s" + v
    if isinstance(v, (bool, np.bool_)):
        return "?" + str(bool(v))
    if isinstance(v, (int, np.integer)):
        return f"i{int(v)}"
    if isinstance(v, (float, np.floating)):
        return "f" + float(v).hex()
    a = np.asarray(v)
    body = repr(a.tolist()) if a.dtype.kind == "O" else a.tobytes().hex()
    return f"a{a.dtype.str}{a.shape}{body}"


def _attrs_crc(attrs: Any) -> int:
    """CRC32 of every attribute except ``attrs_crc32`` itself: sorted names, type-tagged values."""
    items = [[k, _canon(attrs[k])] for k in sorted(attrs.keys()) if k != ATTRS_CRC]
    return zlib.crc32(json.dumps(items, ensure_ascii=True).encode("ascii"))


def _seal(p: Path) -> None:
    """Write the size + CRC32 seal (and the root attributes' CRC32) into the user block of a closed file."""
    with h5py.File(p, "r") as f:
        attrs_crc = int(f.attrs[ATTRS_CRC])
    with open(p, "r+b") as fh:
        fh.seek(USERBLOCK)
        crc, size = 0, USERBLOCK
        while chunk := fh.read(1 << 20):
            crc = zlib.crc32(chunk, crc)
            size += len(chunk)
        head = SEAL_MAGIC + json.dumps({"size": size, "crc32": crc, ATTRS_CRC: attrs_crc}).encode() + b"\n"
        fh.seek(0)
        fh.write(head.ljust(USERBLOCK, b"\0"))


def _parse_seal(head: bytes, src: str) -> dict | None:
    """The seal in the user block ``head`` (the file's first bytes), or None for an unsealed file."""
    if not head.startswith(SEAL_MAGIC):
        return None  # an unsealed (older) file: nothing to check
    try:
        seal = json.loads(head[len(SEAL_MAGIC):USERBLOCK].split(b"\n", 1)[0])
        if not isinstance(seal, dict):
            raise TypeError(f"a JSON {type(seal).__name__}, not an object")
        seal["size"], seal["crc32"] = int(seal["size"]), int(seal["crc32"])
        if ATTRS_CRC in seal:
            seal[ATTRS_CRC] = int(seal[ATTRS_CRC])
    except (ValueError, KeyError, TypeError) as exc:
        raise _err(src, "field 'seal' (user block) is corrupt", exc) from exc
    return seal


def _check_seal(data: bytes, src: str) -> None:
    """Raise TrialError if ``data`` (a whole file) carries a seal that does not match."""
    seal = _parse_seal(data[:USERBLOCK], src)
    if seal is None:
        return
    size, crc = seal["size"], seal["crc32"]
    if len(data) != size:
        kind = "is truncated" if len(data) < size else "has trailing bytes"
        raise TrialError(f"{src}: file {kind}: {len(data)} bytes, the seal says {size} (field 'seal.size')")
    got = zlib.crc32(memoryview(data)[USERBLOCK:])
    if got != crc:
        raise TrialError(f"{src}: file is corrupt: CRC32 {got:08x} does not match the seal {crc:08x} "
                         f"(field 'seal.crc32'; bytes changed after writing)")


def _fsync_path(p: Path) -> None:
    fd = os.open(p, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_dir(d: Path) -> None:
    """Make a rename durable (POSIX); a no-op where directories cannot be opened (Windows)."""
    try:
        fd = os.open(d, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def is_temporary(path: str | os.PathLike) -> bool:
    """True for the hidden in-progress names ``write_trial`` uses (``.NAME.PID.RAND.tmp``)."""
    name = Path(path).name
    return name.startswith(".") and name.endswith(".tmp")


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


# dataset name -> (shape after the tick axis or None for "any", numpy dtype kind(s) allowed)
_DATASETS: dict[str, tuple[tuple | None, str]] = {
    "time_s": ((), "f"),
    "wall_time_s": ((), "f"),
    "joint_pos_rad": ((N_JOINTS,), "f"),
    "joint_vel_rad_s": ((N_JOINTS,), "f"),
    "leader_rad": ((N_JOINTS,), "f"),
    "leader_label_rad": ((N_JOINTS,), "f"),
    "tactile_counts": ((N_TAXELS, 3), "u"),
    "sim/object_pose": ((7,), "f"),
    "sim/table_pos_m": ((3,), "f"),
    "sim/object_nodes_m": (None, "f"),
}
_REQUIRED = ("time_s", "joint_pos_rad", "joint_vel_rad_s", "leader_rad", "tactile_counts")
_OPTIONAL = ("wall_time_s", "leader_label_rad")  # per-tick datasets a file may leave out (None when read)
# attributes every schema-1 file carries (write_trial writes them all)
_REQUIRED_ATTRS = ("domain", "object", "orientation_deg", "seed", "controller", "control_hz")


@dataclass
class TrialInfo:
    """What ``read_info`` learns from a trial file without reading its arrays."""

    path: Path
    meta: TrialMeta
    n_ticks: int
    has_sim: bool
    size_bytes: int


def _err(src: str, what: str, exc: BaseException | None = None) -> TrialError:
    tail = f" ({type(exc).__name__}: {exc})" if exc is not None else ""
    return TrialError(f"{src}: {what}{tail}")


def _dataset(f, name: str, src: str, T: int | None):
    """The h5py dataset ``name``, its shape and dtype checked from the header (no data read)."""
    try:
        present = name in f
    except Exception as exc:  # a damaged group B-tree / link table
        raise _err(src, f"field '{name}' cannot be looked up: file is corrupt", exc) from exc
    if not present:
        raise TrialError(f"{src}: field '{name}' is missing")
    try:
        d = f[name]
        shape, dtype = tuple(d.shape), d.dtype
    except Exception as exc:
        raise _err(src, f"field '{name}' has a corrupt header", exc) from exc
    tail, kind = _DATASETS[name]
    if tail is not None:
        want = ("T",) + tail
        if len(shape) != len(want) or shape[1:] != tail:
            raise TrialError(f"{src}: field '{name}': expected shape {_fmt(want)}, got {shape}")
    if T is not None and (not shape or shape[0] != T):
        raise TrialError(f"{src}: field '{name}': has {shape[0] if shape else 'no'} ticks, expected T={T}")
    if name == "tactile_counts":
        if dtype != np.uint16:
            raise TrialError(f"{src}: field '{name}': expected uint16 counts, got {dtype}")
    elif dtype.kind not in kind:
        raise TrialError(f"{src}: field '{name}': expected a floating dtype, got {dtype}")
    return d


def _fmt(shape: tuple) -> str:
    return "(" + ", ".join(str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"


def _read(f, name: str, source: str) -> np.ndarray:
    """Read a whole dataset; any HDF5/filter error (checksum, inflate, short read) -> TrialError."""
    try:
        present = name in f
    except Exception as exc:
        raise _err(source, f"field '{name}' cannot be looked up: file is corrupt", exc) from exc
    if not present:
        raise TrialError(f"{source}: field '{name}' is missing")
    try:
        return f[name][()]
    except Exception as exc:  # h5py raises OSError/RuntimeError/ValueError/KeyError on damage
        raise _err(source, f"field '{name}' is corrupt or truncated", exc) from exc


def _check_signature(fh, size: int, seal: dict | None, src: str) -> None:
    """The HDF5 superblock signature must sit at byte 0 or 512, 1024, 2048, ... (HDF5 format spec)."""
    if seal is not None and size < seal["size"]:
        raise TrialError(f"{src}: file is truncated: {size} bytes, the seal says {seal['size']} (field 'seal.size')")
    off = 0
    while off + len(HDF5_SIGNATURE) <= size:
        fh.seek(off)
        if fh.read(len(HDF5_SIGNATURE)) == HDF5_SIGNATURE:
            return
        off = USERBLOCK if off == 0 else 2 * off
    where = "byte 0" + (f" or {USERBLOCK}, {2 * USERBLOCK}, ..." if size >= USERBLOCK + 8 else "")
    raise TrialError(f"{src}: not an HDF5 file: bad signature (field 'superblock': no HDF5 signature at {where}; "
                     f"{size} bytes)")


def _open(path: Path, verify: bool = True):
    """Open a trial file for reading: ``(h5py.File, seal or None)``.

    Always checks the user block (seal) and the HDF5 signature; with ``verify`` the whole file is
    read and checked against the seal first.
    """
    src = str(path)
    if not path.is_file():
        raise TrialError(f"{src}: no such trial file (field 'path': missing or not a regular file)")
    try:
        size = path.stat().st_size
        if size == 0:
            raise TrialError(f"{src}: file is empty (0 bytes; field 'superblock' missing, truncated)")
        with open(path, "rb") as fh:
            seal = _parse_seal(fh.read(USERBLOCK), src)
            _check_signature(fh, size, seal, src)
    except OSError as exc:
        raise _err(src, "cannot read the file (field 'superblock')", exc) from exc
    try:
        if verify:
            try:
                data = path.read_bytes()
            except OSError as exc:
                raise _err(src, "cannot read the file (field 'seal')", exc) from exc
            _check_seal(data, src)
            return h5py.File(io.BytesIO(data), "r"), seal
        return h5py.File(path, "r"), seal
    except TrialError:
        raise
    except Exception as exc:
        raise _err(src, f"not a readable HDF5 trial file (field 'superblock'; {size} bytes; truncated or corrupt)",
                   exc) from exc


def _check_attrs_crc(attrs: dict, sealed: int | None, src: str, where: str = "") -> None:
    """Compare the attributes with their ``attrs_crc32`` attribute and the seal's copy (when present)."""
    stored = attrs.get(ATTRS_CRC)
    if stored is None and sealed is None:
        return  # written before the attribute checksum existed: read unchecked (backwards compatible)
    field = f"{where}{ATTRS_CRC}"
    try:
        stored = None if stored is None else int(stored)
    except (TypeError, ValueError):
        raise TrialError(f"{src}: attribute '{field}' is not an integer: {stored!r} (attributes are corrupt)") from None
    got = _attrs_crc(attrs)
    for name, want in ((f"attribute '{field}'", stored), ("the seal", sealed)):
        if want is not None and want != got:
            raise TrialError(f"{src}: attributes are corrupt: CRC32 {got:08x} of the {where or 'root '}attributes "
                             f"does not match {name} ({want:08x}; field '{field}': metadata changed after writing)")


def _attr_str(v: Any) -> str:
    if isinstance(v, bytes):
        return v.decode("utf-8", "replace")
    if isinstance(v, np.ndarray) and v.shape == ():
        return _attr_str(v.item())
    return str(v)


def _header(f, src: str, seal: dict | None = None) -> tuple[TrialMeta, dict]:
    """Parse and check the file attributes (checksum, schema, version, metadata)."""
    try:
        keys = list(f.attrs.keys())
    except Exception as exc:
        raise _err(src, "attributes are corrupt", exc) from exc
    attrs: dict[str, Any] = {}
    for k in keys:
        try:
            attrs[k] = f.attrs[k]
        except Exception as exc:
            raise _err(src, f"attribute '{k}' is corrupt", exc) from exc
    _check_attrs_crc(attrs, None if seal is None else seal.get(ATTRS_CRC), src)
    schema = _attr_str(attrs["schema"]) if "schema" in attrs else None
    if schema != SCHEMA:
        raise TrialError(f"{src}: attribute 'schema' is {schema!r}, expected {SCHEMA!r} (not a twin trial file)")
    try:
        ver = int(attrs.get("schema_version", -1))
    except (TypeError, ValueError):
        raise TrialError(f"{src}: attribute 'schema_version' is not an integer: {attrs.get('schema_version')!r}") from None
    if ver != SCHEMA_VERSION:
        hint = "written by a newer twin; upgrade twin" if ver > SCHEMA_VERSION else "unsupported old or missing version"
        raise TrialError(f"{src}: attribute 'schema_version' is {ver}, this twin reads {SCHEMA_VERSION} ({hint})")
    for k in _REQUIRED_ATTRS:
        if k not in attrs:
            raise TrialError(f"{src}: attribute '{k}' is missing")

    def num(key: str, conv, default):
        if key not in attrs:
            return default
        try:
            return conv(attrs[key])
        except (TypeError, ValueError):
            raise TrialError(f"{src}: attribute '{key}' is not a number: {attrs[key]!r}") from None

    def js(key: str) -> dict:
        try:
            out = json.loads(_attr_str(attrs.get(key, "{}")))
        except (TypeError, ValueError) as exc:
            raise TrialError(f"{src}: attribute '{key}' is not valid JSON") from exc
        if not isinstance(out, dict):
            raise TrialError(f"{src}: attribute '{key}' must be a JSON object, got {type(out).__name__}")
        return out

    meta = TrialMeta(
        domain=_attr_str(attrs.get("domain", "")), object=_attr_str(attrs.get("object", "")),
        orientation_deg=num("orientation_deg", float, float("nan")), seed=num("seed", int, -1),
        controller=_attr_str(attrs.get("controller", "")), transducer_id=_attr_str(attrs.get("transducer_id", "")),
        hand_variant=_attr_str(attrs.get("hand_variant", "")), control_hz=num("control_hz", float, 20.0),
        twin_version=_attr_str(attrs.get("twin_version", "")), created_utc=_attr_str(attrs.get("created_utc", "")),
        params=js("params_json"), success=js("success_json"), extra=js("extra_json"),
    )
    if meta.domain not in ("sim", "real"):
        raise TrialError(f"{src}: attribute 'domain' must be 'sim' or 'real', got {meta.domain!r}")
    if not (meta.control_hz > 0 and np.isfinite(meta.control_hz)):
        raise TrialError(f"{src}: attribute 'control_hz' must be a positive number, got {meta.control_hz!r}")
    return meta, attrs


def _check_layout(f, attrs: dict, src: str) -> tuple[int, bool]:
    """Check every dataset's presence, shape and dtype from the headers; returns (T, has_sim)."""
    T = int(_dataset(f, "time_s", src, None).shape[0])
    n_attr = attrs.get("n_ticks")
    if n_attr is not None and int(n_attr) != T:
        raise TrialError(f"{src}: field 'time_s' has {T} ticks but attribute 'n_ticks' says {int(n_attr)}")
    for name in _REQUIRED[1:]:
        _dataset(f, name, src, T)
    for name in _OPTIONAL:
        if name in f:
            _dataset(f, name, src, T)
    has_sim = "sim" in f
    if has_sim:
        for name in ("sim/object_pose", "sim/table_pos_m"):
            _dataset(f, name, src, T)
        if "sim/object_nodes_m" in f:
            d = _dataset(f, "sim/object_nodes_m", src, T)
            if d.ndim != 3 or d.shape[2] != 3:
                raise TrialError(f"{src}: field 'sim/object_nodes_m': expected (T={T}, N, 3), got {d.shape}")
    return T, has_sim


def read_info(path: str | os.PathLike, *, verify: bool = True) -> TrialInfo:
    """Attributes plus a header check of every dataset (shapes, dtypes, tick counts); decodes no arrays.

    With ``verify`` (default) the file's seal (size + CRC32 of all bytes) is checked first, so any
    truncation or flipped byte is found without decompressing the data (one sequential read of the
    file). ``verify=False`` only parses the HDF5 headers (fastest; for trusted local files); the
    attribute checksum is checked either way.
    """
    path = Path(path)
    with _reading(path, verify) as (f, meta, T, has_sim, _):
        pass
    return TrialInfo(path=path, meta=meta, n_ticks=T, has_sim=has_sim, size_bytes=path.stat().st_size)


class _Stage:
    """What is being read (``at``), for an error from deep inside HDF5."""

    at = "attributes"


@contextlib.contextmanager
def _reading(path: Path, verify: bool) -> Iterator[tuple[h5py.File, TrialMeta, int, bool, _Stage]]:
    """The open file after the seal, the attributes and the dataset headers are checked: yields
    (file, meta, ticks, has_sim, stage); set ``stage.at`` to name what the body reads. Anything the
    HDF5 library raises on a damaged file becomes one TrialError naming the file and that field."""
    src = str(path)
    f, seal = _open(path, verify)
    stage = _Stage()
    try:
        with f:
            meta, attrs = _header(f, src, seal)
            stage.at = "dataset headers"
            T, has_sim = _check_layout(f, attrs, src)
            yield f, meta, T, has_sim, stage
    except TrialError:
        raise
    except Exception as exc:  # anything else the HDF5 library raises on a damaged file
        raise _err(src, f"file is corrupt (field '{stage.at}')", exc) from exc


def read_trial(path: str | os.PathLike, *, load_sim: bool = True, verify: bool = True) -> Trial:
    """Read and validate a trial file; TrialError names the file and the field.

    Detects: a missing/empty/truncated file, a wrong schema or schema_version, missing attributes
    or datasets, wrong shapes/dtypes (e.g. (T, 367, 3) tactile or float counts), and corrupt data
    (checksum / gzip errors) in any dataset it loads. ``verify`` checks the whole-file seal first
    (size + CRC32); without it, corruption is caught per dataset by the fletcher32/gzip filters, and
    the attributes by their own checksum (checked either way).
    """
    path = Path(path)
    src = str(path)
    with _reading(path, verify) as (f, meta, _, has_sim, stage):
        sim = None
        if load_sim and has_sim:
            stage.at = "sim"
            g = f["sim"]
            gs = src + ":sim"
            nodes = _read(g, "object_nodes_m", gs) if "object_nodes_m" in g else None
            contacts = None
            if "contacts" in g:
                stage.at = "sim/contacts"
                cg = g["contacts"]
                cs = src + ":sim/contacts"
                try:
                    cattrs = {k: cg.attrs[k] for k in cg.attrs.keys()}
                except Exception as exc:
                    raise _err(src, "attributes of 'sim/contacts' are corrupt", exc) from exc
                _check_attrs_crc(cattrs, None, src, "sim/contacts.")
                try:
                    names = json.loads(_attr_str(cattrs.get("link_names", "[]")))
                    if not isinstance(names, list):
                        raise TypeError(f"a JSON {type(names).__name__}, not a list")
                except Exception as exc:
                    raise _err(src, "attribute 'sim/contacts.link_names' is corrupt", exc) from exc
                contacts = ContactLog(
                    tick=_read(cg, "tick", cs), link=_read(cg, "link", cs), position_m=_read(cg, "position_m", cs),
                    normal=_read(cg, "normal", cs), normal_force_N=_read(cg, "normal_force_N", cs),
                    link_names=tuple(str(n) for n in names))
            sim = SimState(object_pose=_read(g, "object_pose", gs), table_pos_m=_read(g, "table_pos_m", gs),
                           object_nodes_m=nodes, contacts=contacts)
        stage.at = "datasets"
        trial = Trial(
            time_s=_read(f, "time_s", src), joint_pos_rad=_read(f, "joint_pos_rad", src),
            joint_vel_rad_s=_read(f, "joint_vel_rad_s", src), leader_rad=_read(f, "leader_rad", src),
            tactile_counts=_read(f, "tactile_counts", src), meta=meta, sim=sim, path=path,
            **{name: _read(f, name, src) if name in f else None for name in _OPTIONAL},
        )
    trial.validate(src)
    return trial


def read_meta(path: str | os.PathLike, *, verify: bool = True) -> TrialMeta:
    """Only the attributes, after the seal and a header check of the datasets (for indexing a directory)."""
    return read_info(path, verify=verify).meta
