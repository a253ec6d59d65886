"""Import real Allegro Hand + XELA uSkin ROS bags (ROS1 ``.bag``, ROS2 directory / ``.mcap`` / ``.db3``)
into trial files (domain ``"real"``), with the pure-Python ``rosbags`` package (no ROS install).

Streams (the Allegro SDK's ROS topics, allegro_hand_ros_v4 ``allegro_node``; XELA's ``xela_server_ros``
and ``xela_server2_ah`` messages):

- follower: ``allegroHand[_N]/joint_states`` ``sensor_msgs/JointState`` (names ``joint_0.0``..``joint_15.0``;
  mapped by NAME, never by position; ``tf_prefix/joint_3.0``-style names are matched by their suffix),
- leader: ``allegroHand[_N]/joint_cmd`` ``sensor_msgs/JointState`` (by name; a command without names
  and with 16 positions is read in joint order, as the driver's own subscriber does; messages without
  positions, i.e. torque commands, are skipped). Absent topic: leader = follower, noted in
  ``meta.extra["leader_source"]``,
- tactile: ``/xServTopic`` ``xela_server_ros/SensStream`` (ROS2: ``xela_server_ros2/msg/SensStream``) or the
  ROS2 AH bridge ``/x_taxel_ah`` ``xela_taxel_msgs/XTaxelSensorArray``. Taxels in server order: one
  sensor of 368 taxels, or several sensors concatenated in ``sensor_pos`` order (ties keep list order);
  the total must be 368.

The xela message types are registered from their ``.msg`` definitions (``get_types_from_msg``);
definitions embedded in the bag (ROS1 always, ROS2 mcap / rosbag2 >= 8) take precedence, so a bag
recorded with the ``int16`` Taxel variant reads correctly (values are reinterpreted as uint16 counts).

Resampling: one clock at ``rate_hz`` (default 20 Hz, the paper's rate) from the first time every
stream has data to the last time every stream still has data, on the bag's log timestamps (integer
ns). Each tick takes the last message at or before it (sample and hold). Velocity comes from the
JointState ``velocity`` field where every used message carries it, else from finite differences
(``np.gradient``) of the resampled positions. Gaps between consecutive messages longer than
``stale_gap_s`` (100 ms) inside the clock window are listed in ``meta.extra["stale"]``.

Errors are ONE :class:`RosbagImportError` naming the bag, the topic and the field.
"""
from __future__ import annotations

import math
import re
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np
from tqdm import tqdm

from twin.config import save_config
from twin.core.trial import N_JOINTS, N_TAXELS, Trial, TrialMeta, write_trial
from twin.hand import load_hand

# --- xela message definitions (xela_server_ros v1.7.6 msg/*.msg; xela_server_ros2 is identical) -------------
XELA_SERVER_MSGS: dict[str, str] = {
    "Taxel": "uint16 x\nuint16 y\nuint16 z\n",
    "Forces": "float32 x\nfloat32 y\nfloat32 z\n",
    "SensorFull": "uint32 message\nfloat64 time\nstring model\nuint8 sensor_pos\nTaxel[] taxels\nForces[] forces\n",
    "SensStream": "SensorFull[] sensors\n",
}
XELA_SERVER_PACKAGES = ("xela_server_ros", "xela_server_ros2")
# ROS2 AH bridge (xela_taxel_msgs README); its Taxel/Forces come from xela_server_ros2
XELA_TAXEL_MSGS: dict[str, str] = {
    "XTaxelSensor": "uint32 message\nfloat64 time\nstring model\nuint8 sensor_pos\nstring[] frame_ids\n"
                    "xela_server_ros2/Taxel[] taxels\nxela_server_ros2/Forces[] forces\n",
    "XTaxelSensorT": "uint32 message\nfloat64 time\nstring model\nuint8 sensor_pos\nstring[] frame_ids\n"
                     "xela_server_ros2/Taxel[] taxels\nxela_server_ros2/Forces[] forces\nfloat32[] temps\n",
    "XTaxelSensorArray": "std_msgs/Header header\nstring[] md_frame_ids\nXTaxelSensor[] x_modules\n",
    "XTaxelSensorTArray": "std_msgs/Header header\nstring[] md_frame_ids\nXTaxelSensorT[] x_modules\n",
}
JOINT_STATE = "sensor_msgs/msg/JointState"
TACTILE_TYPES = ("SensStream", "XTaxelSensorArray", "XTaxelSensorTArray")
DEFAULT_TACTILE_TOPICS = ("/xServTopic", "/x_taxel_ah")
_ALLEGRO_TOPIC = r"^/?allegroHand(_\d+)?/{leaf}$"
_JOINT_RE = re.compile(r"(?:^|[/_:.])joint_(\d+)\.0$")


class RosbagImportError(ValueError):
    """A bag that cannot become a trial; the message names the bag, the topic and the field."""


@dataclass
class RosbagImportConfig:
    """Settings of ``twin import --rosbag`` (saved as ``import_rosbag.toml`` next to the trials)."""

    joint_topic: str = ""  # "" = auto (allegroHand[_N]/joint_states)
    cmd_topic: str = ""  # "" = auto (allegroHand[_N]/joint_cmd; absent -> leader = follower)
    tactile_topic: str = ""  # "" = auto (/xServTopic, /x_taxel_ah or the one SensStream topic)
    rate_hz: float = 20.0  # output clock
    stale_gap_s: float = 0.1  # message gaps longer than this are reported in meta.extra["stale"]
    object: str = ""
    orientation_deg: float = float("nan")

    def validate(self) -> None:
        if not (self.rate_hz > 0 and math.isfinite(self.rate_hz)):
            raise ValueError(f"field 'rate_hz' must be a positive number, got {self.rate_hz!r}")
        if not (self.stale_gap_s > 0 and math.isfinite(self.stale_gap_s)):
            raise ValueError(f"field 'stale_gap_s' must be a positive number, got {self.stale_gap_s!r}")


# --- bag access ---------------------------------------------------------------------------------------------

def _require_rosbags():
    try:
        import rosbags  # noqa: F401
    except ModuleNotFoundError as exc:  # pragma: no cover - depends on the install
        raise RosbagImportError("reading ROS bags needs the 'rosbags' package: pip install 'twin[ros]'") from exc


def _is_ros1(path: Path) -> bool:
    return path.is_file() and path.suffix == ".bag"


def _open_reader(path: Path):
    """An opened rosbags Reader (ROS1 or ROS2) for ``path``; the caller closes it."""
    _require_rosbags()
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such bag")
    if _is_ros1(path):
        from rosbags.rosbag1 import Reader  # imported on use: rosbags (optional) is heavy to load
    elif path.is_dir() or path.suffix in (".mcap", ".db3"):
        from rosbags.rosbag2 import Reader  # imported on use: rosbags (optional) is heavy to load
    else:
        raise RosbagImportError(f"{path}: not a ROS bag (expected a ROS1 .bag file, or a ROS2 bag directory, "
                                f".mcap or .db3 file)")
    try:
        reader = Reader(path)
        reader.open()
    except FileNotFoundError:
        raise
    except Exception as exc:
        raise RosbagImportError(f"{path}: cannot open the bag: {exc}") from exc
    return reader


def _embedded_types(connections) -> dict:
    """Types from the message definitions stored in the bag (only the connections we read)."""
    from rosbags.interfaces import MessageDefinitionFormat  # imported on use: rosbags (optional) is heavy to load
    from rosbags.typesys import get_types_from_idl, get_types_from_msg  # imported on use: rosbags (optional) is heavy to load

    typs: dict = {}
    for c in connections:
        fmt, data = c.msgdef.format, c.msgdef.data
        if fmt == MessageDefinitionFormat.MSG and data:
            typs.update(get_types_from_msg(data, c.msgtype))
        elif fmt == MessageDefinitionFormat.IDL and data:
            sep = "=" * 80 + "\n"
            if data.startswith(f"{sep}IDL: "):
                for part in data.split(sep)[1:]:
                    typs.update(get_types_from_idl(part.split("\n", 1)[1]))
            else:
                typs.update(get_types_from_idl(data))
    return typs


def xela_types() -> dict:
    """Parse trees of the xela message types (both ROS1 and ROS2 package names), for a rosbags typestore."""
    from rosbags.typesys import get_types_from_msg  # imported on use: rosbags (optional) is heavy to load

    typs: dict = {}
    for pkg in XELA_SERVER_PACKAGES:
        for name, text in XELA_SERVER_MSGS.items():
            typs.update(get_types_from_msg(text, f"{pkg}/msg/{name}"))
    for name, text in XELA_TAXEL_MSGS.items():
        typs.update(get_types_from_msg(text, f"xela_taxel_msgs/msg/{name}"))
    return typs


def build_typestore(connections, *, ros1: bool):
    """A typestore for these connections: the bag's own definitions, then the standard ROS types and the
    xela types for anything the bag does not define."""
    from rosbags.typesys import Stores, get_typestore  # imported on use: rosbags (optional) is heavy to load

    base = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    typs = _embedded_types(connections)
    for name, tree in {**base.fielddefs, **xela_types()}.items():
        typs.setdefault(name, tree)
    store = get_typestore(Stores.EMPTY)
    store.register(typs)
    return store


def register_xela_types(typestore) -> None:
    """Register the xela message types in an existing rosbags typestore (e.g. to write test bags)."""
    have = set(typestore.fielddefs)
    typestore.register({k: v for k, v in xela_types().items() if k not in have})


# --- topic selection ----------------------------------------------------------------------------------------

def _norm(topic: str) -> str:
    return "/" + topic.lstrip("/")


def _short_type(msgtype: str) -> str:
    return msgtype.rsplit("/", 1)[-1]


def _pick_topic(bag: Path, topics: dict[str, str], given: str, role: str, *, leaf: str | None,
                types: Sequence[str], defaults: Sequence[str] = (), optional: bool = False,
                flag: str = "") -> str | None:
    """The topic for ``role``: the one given (checked), else the default names, else the only topic of
    a matching type. ``topics`` maps normalised topic -> msgtype."""
    def type_ok(t: str) -> bool:
        return t in types or _short_type(t) in types

    listing = ", ".join(f"{k} [{v}]" for k, v in sorted(topics.items())) or "none"
    if given:
        t = _norm(given)
        if t not in topics:
            raise RosbagImportError(f"{bag}: topic '{t}' ({role}, {flag}) is not in the bag; topics: {listing}")
        if not type_ok(topics[t]):
            raise RosbagImportError(f"{bag}: topic '{t}' ({role}) has message type {topics[t]}, expected "
                                    f"{' or '.join(types)}")
        return t
    cands = [t for t in topics if leaf and re.match(_ALLEGRO_TOPIC.format(leaf=re.escape(leaf)), t)]
    cands += [t for t in defaults if t in topics and t not in cands]
    if not cands:
        typed = [t for t, ty in topics.items() if type_ok(ty)]
        if leaf:
            typed = [t for t in typed if t.endswith("/" + leaf)]
        cands = typed
    if len(cands) > 1:
        raise RosbagImportError(f"{bag}: several candidate {role} topics {sorted(cands)}; choose one with {flag}")
    if not cands:
        if optional:
            return None
        want = f"allegroHand[_N]/{leaf}" if leaf else " or ".join(defaults)
        raise RosbagImportError(f"{bag}: no {role} topic ({want}, type {' or '.join(types)}) in the bag; "
                                f"topics: {listing}; name it with {flag}")
    t = cands[0]
    if not type_ok(topics[t]):
        raise RosbagImportError(f"{bag}: topic '{t}' ({role}) has message type {topics[t]}, expected "
                                f"{' or '.join(types)}")
    return t


# --- per-stream extraction ----------------------------------------------------------------------------------

class _Stream:
    """Timestamps (ns, sorted) and raw payloads of one topic; messages deserialised on demand."""

    def __init__(self, topic: str, msgtype: str, deser: Callable[[bytes, str], Any]):
        self.topic, self.msgtype, self._deser = topic, msgtype, deser
        self.t_ns: list[int] = []
        self.raw: list[bytes] = []
        self._cache: dict[int, Any] = {}

    def finish(self) -> None:
        order = np.argsort(np.asarray(self.t_ns, np.int64), kind="stable")
        self.t_ns = np.asarray(self.t_ns, np.int64)[order]
        self.raw = [self.raw[i] for i in order]

    def msg(self, i: int, bag: Path):
        if i not in self._cache:
            try:
                self._cache[i] = self._deser(self.raw[i], self.msgtype)
            except Exception as exc:
                raise RosbagImportError(f"{bag}: topic '{self.topic}' message {i}: cannot deserialise "
                                        f"{self.msgtype}: {exc}") from exc
        return self._cache[i]


def _joint_index(names: Sequence[str], joint_names: Sequence[str], where: str) -> np.ndarray:
    """(16,) index into ``names`` for each hand joint, by name (exact, else the ``joint_N.0`` suffix)."""
    names = [str(n) for n in names]
    pos = {n: i for i, n in enumerate(names)}
    by_num: dict[int, list[int]] = {}
    for i, n in enumerate(names):
        m = _JOINT_RE.search(n)
        if m:
            by_num.setdefault(int(m.group(1)), []).append(i)
    idx = np.empty(len(joint_names), np.int64)
    for j, jn in enumerate(joint_names):
        if jn in pos:
            idx[j] = pos[jn]
            continue
        m = _JOINT_RE.search(jn)
        hits = by_num.get(int(m.group(1)), []) if m else []
        if len(hits) != 1:
            why = "is missing" if not hits else f"matches several names {[names[h] for h in hits]}"
            raise RosbagImportError(f"{where}: field 'name': joint '{jn}' {why} (names: {names})")
        idx[j] = hits[0]
    return idx


def _joint_values(msg, field_name: str, joint_names: Sequence[str], where: str, cache: dict,
                  *, positional_ok: bool = False) -> np.ndarray | None:
    """(16,) float64 of ``field_name`` mapped by name; None where the field is empty."""
    vals = np.asarray(getattr(msg, field_name), np.float64).ravel()
    if vals.size == 0:
        return None
    names = tuple(msg.name)
    if field_name == "velocity" and vals.size != len(names):
        return None  # optional field: an odd length means "no velocity", not a broken message
    if not names:
        if positional_ok and vals.size == len(joint_names):
            return vals
        raise RosbagImportError(f"{where}: field 'name' is empty ({vals.size} {field_name} values); joints are "
                                f"mapped by name")
    if vals.size != len(names):
        raise RosbagImportError(f"{where}: field '{field_name}' has {vals.size} values for {len(names)} names")
    if names not in cache:
        cache[names] = _joint_index(names, joint_names, where)
    out = vals[cache[names]]
    if not np.isfinite(out).all():
        if field_name == "velocity":
            return None
        raise RosbagImportError(f"{where}: field '{field_name}': non-finite value")
    return out


def tactile_counts_from_msg(msg, where: str) -> np.ndarray:
    """(368, 3) uint16 counts in server order from a SensStream / XTaxelSensorArray message."""
    sensors = getattr(msg, "sensors", None)
    field_name = "sensors"
    if sensors is None:
        sensors, field_name = getattr(msg, "x_modules", None), "x_modules"
    if sensors is None:
        raise RosbagImportError(f"{where}: message has no 'sensors' / 'x_modules' field")
    if len(sensors) == 0:
        raise RosbagImportError(f"{where}: field '{field_name}' is empty, expected sensors with {N_TAXELS} "
                                f"taxels in total")
    order = sorted(range(len(sensors)), key=lambda i: int(sensors[i].sensor_pos))
    parts = []
    for i in order:
        tx = sensors[i].taxels
        parts.append(np.array([(t.x, t.y, t.z) for t in tx], np.int64).reshape(len(tx), 3))
    counts = np.concatenate(parts, axis=0)
    if counts.shape[0] != N_TAXELS:
        per = ", ".join(f"sensor_pos {int(sensors[i].sensor_pos)}: {len(sensors[i].taxels)}" for i in order)
        raise RosbagImportError(f"{where}: field '{field_name}[].taxels' has {counts.shape[0]} taxels in total "
                                f"({per}), expected {N_TAXELS}")
    if counts.min() < 0:  # the int16 Taxel variant (xela readme): reinterpret as raw uint16 counts
        counts = counts & 0xFFFF
    if counts.max() > 0xFFFF:
        raise RosbagImportError(f"{where}: field '{field_name}[].taxels': value {int(counts.max())} is outside "
                                f"the 16-bit count range")
    return counts.astype(np.uint16)


def _gaps(t_ns: np.ndarray, lo: int, hi: int, gap_s: float, limit: int = 20) -> dict:
    """Gaps between consecutive messages longer than ``gap_s`` overlapping [lo, hi] (ns), relative to lo."""
    d = np.diff(t_ns)
    keep = (d > gap_s * 1e9) & (t_ns[1:] > lo) & (t_ns[:-1] < hi)
    i = np.nonzero(keep)[0]
    inside = t_ns[(t_ns >= lo) & (t_ns <= hi)]
    max_gap = float(np.diff(np.concatenate([[lo], inside, [hi]])).max() / 1e9) if hi > lo else 0.0
    return {
        "n_gaps": int(i.size), "max_gap_s": round(max_gap, 6),
        "gaps": [{"from_s": round((int(t_ns[k]) - lo) / 1e9, 6), "to_s": round((int(t_ns[k + 1]) - lo) / 1e9, 6),
                  "gap_s": round(int(d[k]) / 1e9, 6)} for k in i[:limit]],
    }


# --- conversion ---------------------------------------------------------------------------------------------

def convert_rosbag(path: str | Path, config: RosbagImportConfig | None = None, *, joint_names: Sequence[str] | None
                   = None) -> Trial:
    """Read one bag and resample it into a :class:`Trial` (domain "real", not yet written).

    Output: ``time_s (T,)`` s from the first tick; ``joint_pos_rad``, ``joint_vel_rad_s``, ``leader_rad``
    ``(T, 16)`` in ``twin.hand`` joint order; ``tactile_counts (T, 368, 3) uint16`` in xela_server order;
    ``wall_time_s (T,)`` the bag (epoch) time of each tick. Raises RosbagImportError naming bag, topic, field.
    """
    cfg = config or RosbagImportConfig()
    try:
        cfg.validate()
    except ValueError as exc:
        raise RosbagImportError(f"rosbag import config: {exc}") from exc
    bag = Path(path)
    if joint_names is None:
        joint_names = load_hand().joint_names
    joint_names = list(joint_names)
    if len(joint_names) != N_JOINTS:
        raise RosbagImportError(f"joint_names: expected {N_JOINTS} names, got {len(joint_names)}")

    ros1 = _is_ros1(bag)
    reader = _open_reader(bag)
    try:
        conns = list(reader.connections)
        topics: dict[str, str] = {}
        for c in conns:
            t = _norm(c.topic)
            if t in topics and topics[t] != c.msgtype:
                raise RosbagImportError(f"{bag}: topic '{t}' carries two message types ({topics[t]}, {c.msgtype})")
            topics[t] = c.msgtype
        jt = _pick_topic(bag, topics, cfg.joint_topic, "follower joint_states", leaf="joint_states",
                         types=(JOINT_STATE,), flag="--joint-topic")
        ct = _pick_topic(bag, topics, cfg.cmd_topic, "leader joint_cmd", leaf="joint_cmd", types=(JOINT_STATE,),
                         optional=True, flag="--cmd-topic")
        tt = _pick_topic(bag, topics, cfg.tactile_topic, "tactile", leaf=None, types=TACTILE_TYPES,
                         defaults=DEFAULT_TACTILE_TOPICS, flag="--tactile-topic")
        wanted = {t for t in (jt, ct, tt) if t}
        used = [c for c in conns if _norm(c.topic) in wanted]
        try:
            store = build_typestore(used, ros1=ros1)
        except Exception as exc:
            raise RosbagImportError(f"{bag}: cannot build the message types of topics {sorted(wanted)}: {exc}") from exc
        deser = store.deserialize_ros1 if ros1 else store.deserialize_cdr
        streams = {t: _Stream(t, topics[t], deser) for t in wanted}
        try:
            for c, t_ns, raw in reader.messages(connections=used):
                s = streams[_norm(c.topic)]
                s.t_ns.append(int(t_ns))
                s.raw.append(bytes(raw))
        except Exception as exc:
            raise RosbagImportError(f"{bag}: cannot read messages: {exc}") from exc
    finally:
        reader.close()
    for s in streams.values():
        s.finish()
        if len(s.t_ns) == 0 and s.topic != ct:
            raise RosbagImportError(f"{bag}: topic '{s.topic}' has no messages")

    js, ts = streams[jt], streams[tt]
    extra: dict[str, Any] = {"source": "rosbag", "bag": str(bag), "ros_version": 1 if ros1 else 2,
                             "time_source": "bag log timestamps",
                             "topics": {"joint_states": jt, "joint_cmd": ct, "tactile": tt},
                             "msgtypes": {t: topics[t] for t in sorted(wanted)},
                             "message_counts": {t: int(len(streams[t].t_ns)) for t in sorted(wanted)}}

    # leader: every cmd message with positions (deserialised eagerly: small, and torque-only ones are skipped)
    cmd_t, cmd_q = None, None
    if ct is not None:
        cs, cache, keep_t, keep_q = streams[ct], {}, [], []
        for i in range(len(cs.t_ns)):
            q = _joint_values(cs.msg(i, bag), "position", joint_names, f"{bag}: topic '{ct}' message {i}", cache,
                              positional_ok=True)
            if q is not None:
                keep_t.append(int(cs.t_ns[i]))
                keep_q.append(q)
        if keep_t:
            cmd_t, cmd_q = np.asarray(keep_t, np.int64), np.asarray(keep_q)
            extra["leader_source"] = f"joint_cmd position ({ct})"
        else:
            extra["leader_source"] = f"follower ({ct} has no messages with positions)"
    else:
        extra["leader_source"] = "follower (no joint_cmd topic in the bag)"
    extra["leader_is_follower"] = cmd_t is None

    starts = [int(js.t_ns[0]), int(ts.t_ns[0])] + ([int(cmd_t[0])] if cmd_t is not None else [])
    ends = [int(js.t_ns[-1]), int(ts.t_ns[-1])] + ([int(cmd_t[-1])] if cmd_t is not None else [])
    t0, t1 = max(starts), min(ends)
    if t1 < t0:
        raise RosbagImportError(f"{bag}: the streams {sorted(wanted)} never all have data at the same time "
                                f"(latest start {t0 / 1e9:.3f} s > earliest end {t1 / 1e9:.3f} s, bag time)")
    n = int(math.floor((t1 - t0) * cfg.rate_hz / 1e9 + 1e-9)) + 1
    ticks = t0 + np.round(np.arange(n) * (1e9 / cfg.rate_hz)).astype(np.int64)
    ticks = ticks[ticks <= t1]
    T = len(ticks)

    def held(t_ns: np.ndarray) -> np.ndarray:
        return np.searchsorted(t_ns, ticks, side="right") - 1  # last message at or before each tick

    # follower
    ji = held(js.t_ns)
    q = np.empty((T, N_JOINTS))
    v = np.empty((T, N_JOINTS))
    have_vel, cache = True, {}
    for k, i in enumerate(ji):
        where = f"{bag}: topic '{jt}' message {int(i)}"
        m = js.msg(int(i), bag)
        pos = _joint_values(m, "position", joint_names, where, cache)
        if pos is None:
            raise RosbagImportError(f"{where}: field 'position' is empty")
        q[k] = pos
        if have_vel:
            vel = _joint_values(m, "velocity", joint_names, where, cache)
            if vel is None:
                have_vel = False
            else:
                v[k] = vel
    time_s = (ticks - t0) / 1e9
    if not have_vel:
        v = np.gradient(q, time_s, axis=0) if T > 1 else np.zeros_like(q)
    extra["velocity_source"] = "JointState.velocity" if have_vel else "finite differences of resampled positions"

    leader = q.copy() if cmd_t is None else cmd_q[held(cmd_t)]

    # tactile
    ti = held(ts.t_ns)
    frames = {int(i): tactile_counts_from_msg(ts.msg(int(i), bag), f"{bag}: topic '{tt}' message {int(i)}")
              for i in np.unique(ti)}
    tactile = np.stack([frames[int(i)] for i in ti])
    first = ts.msg(int(ti[0]), bag)
    sens = getattr(first, "sensors", None) or getattr(first, "x_modules", [])
    extra["tactile_sensors"] = [{"sensor_pos": int(s.sensor_pos), "model": str(s.model), "taxels": len(s.taxels)}
                                for s in sorted(sens, key=lambda s: int(s.sensor_pos))]

    # staleness
    stale = {}
    gaps = {"joint_states": _gaps(js.t_ns, t0, int(ticks[-1]), cfg.stale_gap_s),
            "tactile": _gaps(ts.t_ns, t0, int(ticks[-1]), cfg.stale_gap_s)}
    if cmd_t is not None:
        gaps["joint_cmd"] = _gaps(cmd_t, t0, int(ticks[-1]), cfg.stale_gap_s)
    for role, g in gaps.items():
        if g["n_gaps"]:
            stale[role] = g
    extra["max_gap_s"] = {role: g["max_gap_s"] for role, g in gaps.items()}
    extra["stale_gap_s"] = cfg.stale_gap_s
    extra["stale"] = stale
    extra["start_time_ns"] = int(t0)

    meta = TrialMeta(domain="real", object=cfg.object, orientation_deg=float(cfg.orientation_deg),
                     control_hz=float(cfg.rate_hz), extra=extra)
    trial = Trial(time_s=time_s, joint_pos_rad=q.astype(np.float32), joint_vel_rad_s=v.astype(np.float32),
                  leader_rad=leader.astype(np.float32), tactile_counts=tactile, meta=meta,
                  wall_time_s=ticks / 1e9)
    trial.validate(str(bag))
    return trial


def trial_name(bag: str | Path) -> str:
    """Output file name of a bag: its (directory or file) stem + ``.h5``."""
    p = Path(bag)
    return (p.name if p.is_dir() else p.stem) + ".h5"


def import_rosbags(bags: Iterable[str | Path], out_dir: str | Path, config: RosbagImportConfig | None = None, *,
                   overwrite: bool = False, progress: bool = True) -> list[Path]:
    """Convert each bag into ``out_dir/<bag stem>.h5`` (atomic writes); saves ``import_rosbag.toml``.

    Refuses to replace existing trial files unless ``overwrite``; checks every bag's output name first.
    """
    cfg = config or RosbagImportConfig()
    bags = [Path(b) for b in bags]
    if not bags:
        raise RosbagImportError("no bags given")
    out = Path(out_dir)
    names: dict[str, Path] = {}
    for b in bags:
        if not b.exists():
            raise FileNotFoundError(f"{b}: no such bag")
        nm = trial_name(b)
        if nm in names:
            raise RosbagImportError(f"{b}: output name {nm} is also the name for {names[nm]}; import them into "
                                    f"different --out folders")
        names[nm] = b
        if (out / nm).exists() and not overwrite:
            raise RosbagImportError(f"{out / nm} exists (from bag {b}); pass --overwrite to replace it")
    out.mkdir(parents=True, exist_ok=True)
    save_config(cfg, out / "import_rosbag.toml")
    written = []
    it: Iterable[Path] = bags
    if progress and len(bags) > 1:
        it = tqdm(bags, desc="import", unit="bag", file=sys.stderr)
    for b in it:
        trial = convert_rosbag(b, cfg)
        written.append(write_trial(trial, out / trial_name(b)))
    return written
