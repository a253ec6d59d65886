"""`twin import --rosbag`: ROS1 and ROS2 bags written here with rosbags' own writers (no ROS install),
converted, and checked against the recorded values (by joint name, at the 20 Hz ticks)."""
from __future__ import annotations

import bisect
import json
from pathlib import Path

import numpy as np
import pytest

rosbags = pytest.importorskip("rosbags")

from rosbags.typesys import Stores, get_typestore  # noqa: E402

from twin.data.rosbag import (RosbagImportConfig, RosbagImportError, convert_rosbag,  # noqa: E402
                              import_rosbags, register_xela_types)
from twin.core.trial import read_trial  # noqa: E402
from twin.tactile.xela import parse_frame  # noqa: E402

JS = "sensor_msgs/msg/JointState"
BASE_NS = 1_700_000_000 * 10**9  # epoch-like bag time
JOINTS = [f"joint_{i}.0" for i in range(16)]


@pytest.fixture(scope="module")
def frame(real_dir: Path) -> np.ndarray:
    return parse_frame((real_dir / "XR23AHRCPP_frame.json").read_text(), source="XR23AHRCPP_frame.json").counts


def _times(rng, start_s: float, period_s: float, end_s: float, jitter: float) -> list[int]:
    out, t = [], start_s
    while t < end_s:
        out.append(BASE_NS + int(round((t + rng.uniform(-jitter, jitter) * period_s) * 1e9)))
        t += period_s
    return sorted(set(out))


class Recording:
    """Ground truth of one synthetic recording: per stream the bag times (ns) and the values."""

    def __init__(self, frame: np.ndarray, *, seed: int = 0, duration_s: float = 2.0, gap_s: tuple | None = None,
                 with_cmd: bool = True):
        rng = np.random.default_rng(seed)
        self.js_t = _times(rng, 0.011, 0.003, duration_s, 0.2)  # ~333 Hz
        if gap_s:
            self.js_t = [t for t in self.js_t if not (gap_s[0] <= (t - BASE_NS) / 1e9 < gap_s[1])]
        self.js_q = [rng.uniform(-0.5, 1.5, 16) for _ in self.js_t]  # by joint index
        self.js_v = [rng.uniform(-2, 2, 16) for _ in self.js_t]
        self.js_perm = [rng.permutation(16) for _ in self.js_t]  # name order of each message
        self.cmd_t = _times(rng, 0.047, 0.02, duration_s, 0.1) if with_cmd else []  # ~50 Hz
        self.cmd_q = [rng.uniform(-0.5, 1.5, 16) for _ in self.cmd_t]
        self.cmd_perm = [rng.permutation(16) for _ in self.cmd_t]
        self.tac_t = _times(rng, 0.029, 1 / 83, duration_s, 0.1)  # 83 Hz
        self.tac = [(frame.astype(np.int64) + (k % 37)).astype(np.uint16) for k in range(len(self.tac_t))]

    def t0(self) -> int:
        return max(self.js_t[0], self.tac_t[0], *(self.cmd_t[:1]))

    def held(self, times: list[int], tick_ns: int) -> int:
        return bisect.bisect_right(times, tick_ns) - 1


def _joint_msg(ts, ros1: bool, t_ns: int, q: np.ndarray, perm: np.ndarray, v: np.ndarray | None):
    Time = ts.types["builtin_interfaces/msg/Time"]
    Header = ts.types["std_msgs/msg/Header"]
    stamp = Time(sec=t_ns // 10**9, nanosec=t_ns % 10**9)
    header = Header(seq=0, stamp=stamp, frame_id="") if ros1 else Header(stamp=stamp, frame_id="")
    return ts.types[JS](header=header, name=[JOINTS[i] for i in perm], position=np.asarray(q[perm], np.float64),
                        velocity=np.asarray(v[perm], np.float64) if v is not None else np.zeros(0),
                        effort=np.zeros(16))


def _sens_msg(ts, pkg: str, counts: np.ndarray, sizes: list[int], order: list[int]):
    Taxel, Forces = ts.types[f"{pkg}/msg/Taxel"], ts.types[f"{pkg}/msg/Forces"]
    SensorFull, SensStream = ts.types[f"{pkg}/msg/SensorFull"], ts.types[f"{pkg}/msg/SensStream"]
    bounds = np.cumsum([0] + sizes)
    sensors = [SensorFull(message=1, time=0.0, model="XR23AHRCPP", sensor_pos=pos + 1,
                          taxels=[Taxel(x=int(a), y=int(b), z=int(c))
                                  for a, b, c in counts[bounds[pos]:bounds[pos + 1]]],
                          forces=[Forces(x=0.0, y=0.0, z=0.0)])
               for pos in range(len(sizes))]
    return SensStream(sensors=[sensors[i] for i in order])


def write_bag(path: Path, rec: Recording, *, ros1: bool, prefix: str = "/allegroHand_0", velocity: bool = True,
              tactile_topic: str = "/xServTopic", sizes: list[int] | None = None, order: list[int] | None = None,
              storage: str = "sqlite3", tactile: bool = True, embed_defs: bool = True, typestore=None) -> Path:
    ts = typestore or get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    register_xela_types(ts)
    pkg = "xela_server_ros" if ros1 else "xela_server_ros2"
    sizes = sizes or [368]
    order = order or list(range(len(sizes)))
    ser = ts.serialize_ros1 if ros1 else ts.serialize_cdr
    msgs = []  # (t, topic, msgtype, msg)
    for k, t in enumerate(rec.js_t):
        msgs.append((t, f"{prefix}/joint_states", JS,
                     _joint_msg(ts, ros1, t, rec.js_q[k], rec.js_perm[k], rec.js_v[k] if velocity else None)))
    for k, t in enumerate(rec.cmd_t):
        msgs.append((t, f"{prefix}/joint_cmd", JS, _joint_msg(ts, ros1, t, rec.cmd_q[k], rec.cmd_perm[k], None)))
    if tactile:
        for k, t in enumerate(rec.tac_t):
            msgs.append((t, tactile_topic, f"{pkg}/msg/SensStream", _sens_msg(ts, pkg, rec.tac[k], sizes, order)))
    msgs.sort(key=lambda m: m[0])
    if ros1:
        from rosbags.rosbag1 import Writer

        writer = Writer(path)
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        writer = Writer(path, version=9, storage_plugin=StoragePlugin[storage.upper()])
    conns = {}
    with writer as w:
        for t, topic, typ, msg in msgs:
            if topic not in conns:
                if embed_defs:
                    conns[topic] = w.add_connection(topic, typ, typestore=ts)
                else:  # like bags from older rosbag2 versions: no message definitions stored
                    conns[topic] = w.add_connection(topic, typ, msgdef="", rihs01="RIHS01_" + "0" * 64)
            w.write(conns[topic], t, ser(msg, typ))
    return path


def check_trial(trial, rec: Recording, *, velocity: bool):
    T = trial.n_ticks
    t0 = rec.t0()
    assert trial.meta.domain == "real"
    assert trial.meta.control_hz == 20.0
    np.testing.assert_allclose(np.diff(trial.time_s), 0.05, atol=1e-9)
    assert trial.time_s[0] == 0.0
    end = min(rec.js_t[-1], rec.tac_t[-1], *(rec.cmd_t[-1:]))
    assert T == (end - t0) // 50_000_000 + 1
    for k in range(T):
        tick = t0 + k * 50_000_000
        i = rec.held(rec.js_t, tick)
        np.testing.assert_array_equal(trial.joint_pos_rad[k], rec.js_q[i].astype(np.float32))
        if velocity:
            np.testing.assert_array_equal(trial.joint_vel_rad_s[k], rec.js_v[i].astype(np.float32))
        if rec.cmd_t:
            np.testing.assert_array_equal(trial.leader_rad[k], rec.cmd_q[rec.held(rec.cmd_t, tick)].astype(np.float32))
        np.testing.assert_array_equal(trial.tactile_counts[k], rec.tac[rec.held(rec.tac_t, tick)])
    if not rec.cmd_t:
        np.testing.assert_array_equal(trial.leader_rad, trial.joint_pos_rad)
    if not velocity:
        q = trial.joint_pos_rad.astype(np.float64)
        np.testing.assert_allclose(trial.joint_vel_rad_s, np.gradient(q, trial.time_s, axis=0), rtol=1e-4, atol=1e-3)


def test_ros1_bag(tmp_path, frame):
    rec = Recording(frame, seed=1, gap_s=(1.0, 1.3))
    bag = write_bag(tmp_path / "grasp_01.bag", rec, ros1=True)
    cfg = RosbagImportConfig(object="sponge", orientation_deg=90.0)
    [path] = import_rosbags([bag], tmp_path / "out", cfg, progress=False)
    assert path.name == "grasp_01.h5"
    trial = read_trial(path)  # validates
    check_trial(trial, rec, velocity=True)
    assert trial.meta.object == "sponge" and trial.meta.orientation_deg == 90.0
    ex = trial.meta.extra
    assert ex["topics"] == {"joint_states": "/allegroHand_0/joint_states", "joint_cmd": "/allegroHand_0/joint_cmd",
                            "tactile": "/xServTopic"}
    assert ex["leader_is_follower"] is False and ex["velocity_source"] == "JointState.velocity"
    assert list(ex["stale"]) == ["joint_states"]  # the 300 ms hole, nothing else
    g = ex["stale"]["joint_states"]
    assert g["n_gaps"] == 1 and 0.29 < g["gaps"][0]["gap_s"] < 0.31 and g["max_gap_s"] == g["gaps"][0]["gap_s"]
    np.testing.assert_allclose(trial.wall_time_s - trial.wall_time_s[0], trial.time_s, atol=1e-6)
    assert (tmp_path / "out" / "import_rosbag.toml").is_file()
    with pytest.raises(RosbagImportError, match="exists"):
        import_rosbags([bag], tmp_path / "out", cfg, progress=False)


def test_ros2_bag_multi_sensor_no_cmd_no_velocity(tmp_path, frame):
    rec = Recording(frame, seed=2, with_cmd=False)
    # five sensors (thumb, index, middle, ring, palm sizes), listed out of sensor_pos order
    # and no message definitions in the bag: the built-in sensor_msgs + xela .msg types are used
    bag = write_bag(tmp_path / "r2", rec, ros1=False, prefix="/allegroHand", velocity=False,
                    sizes=[62, 78, 78, 78, 72], order=[3, 0, 4, 2, 1], embed_defs=False)
    trial = convert_rosbag(bag)
    check_trial(trial, rec, velocity=False)
    ex = trial.meta.extra
    assert ex["leader_is_follower"] is True and "no joint_cmd" in ex["leader_source"]
    assert ex["velocity_source"].startswith("finite differences")
    assert [s["sensor_pos"] for s in ex["tactile_sensors"]] == [1, 2, 3, 4, 5]
    assert ex["stale"] == {}


def test_ros2_mcap_file(tmp_path, frame):
    rec = Recording(frame, seed=3, duration_s=1.0)
    d = write_bag(tmp_path / "m", rec, ros1=False, storage="mcap", tactile_topic="/x_serv")
    [mcap] = list(d.glob("*.mcap"))
    with pytest.raises(RosbagImportError, match="tactile"):  # non-default name, but the only SensStream topic
        convert_rosbag(mcap, RosbagImportConfig(tactile_topic="/xServTopic"))
    trial = convert_rosbag(mcap)
    check_trial(trial, rec, velocity=True)
    assert trial.meta.extra["topics"]["tactile"] == "/x_serv"


def test_int16_taxel_variant(tmp_path, frame):
    """A bag recorded with Taxel{int16 x,y,z} (the xela readme's variant): the bag's own definition is used and
    the wrapped values come back as the raw uint16 counts."""
    from rosbags.typesys import get_types_from_msg

    from twin.data.rosbag import XELA_SERVER_MSGS

    ts = get_typestore(Stores.ROS1_NOETIC)
    typs = {}
    for name, text in {**XELA_SERVER_MSGS, "Taxel": "int16 x\nint16 y\nint16 z\n"}.items():
        typs.update(get_types_from_msg(text, f"xela_server_ros/msg/{name}"))
    ts.register(typs)
    rec = Recording(frame, seed=9, duration_s=0.5)
    truth = list(rec.tac)
    rec.tac = [c.view(np.int16) for c in truth]  # what an int16 publisher puts on the wire
    bag = write_bag(tmp_path / "i16.bag", rec, ros1=True, typestore=ts)
    rec.tac = truth
    check_trial(convert_rosbag(bag), rec, velocity=True)


def test_missing_tactile_topic(tmp_path, frame):
    rec = Recording(frame, seed=4, duration_s=0.5)
    bag = write_bag(tmp_path / "nt.bag", rec, ros1=True, tactile=False)
    with pytest.raises(RosbagImportError) as ei:
        convert_rosbag(bag)
    msg = str(ei.value)
    assert str(bag) in msg and "tactile" in msg and "--tactile-topic" in msg


def test_explicit_topic_errors(tmp_path, frame):
    rec = Recording(frame, seed=5, duration_s=0.5)
    bag = write_bag(tmp_path / "e.bag", rec, ros1=True)
    with pytest.raises(RosbagImportError, match=r"'/nope'.*not in the bag"):
        convert_rosbag(bag, RosbagImportConfig(cmd_topic="/nope"))
    with pytest.raises(RosbagImportError, match=r"'/xServTopic'.*message type"):
        convert_rosbag(bag, RosbagImportConfig(joint_topic="xServTopic"))


def test_367_taxels(tmp_path, frame):
    rec = Recording(frame, seed=6, duration_s=0.5)
    rec.tac = [c[:367] for c in rec.tac]
    bag = write_bag(tmp_path / "short.bag", rec, ros1=True, sizes=[367])
    with pytest.raises(RosbagImportError) as ei:
        convert_rosbag(bag)
    msg = str(ei.value)
    assert str(bag) in msg and "'/xServTopic'" in msg and "taxels" in msg and "367" in msg and "368" in msg


def test_missing_joint_name(tmp_path, frame):
    rec = Recording(frame, seed=7, duration_s=0.3, with_cmd=False)
    rec.js_perm = [p[p != 5] for p in rec.js_perm]  # joint_states without joint_5.0 (15 names)
    bag = write_bag(tmp_path / "j.bag", rec, ros1=True)
    with pytest.raises(RosbagImportError,
                       match=r"'/allegroHand_0/joint_states'.*field 'name'.*'joint_5\.0' is missing"):
        convert_rosbag(bag)


def test_cli_import(tmp_path, frame, capsys):
    from twin.cli import main

    rec = Recording(frame, seed=8, duration_s=0.6, with_cmd=False)
    bag = write_bag(tmp_path / "c.bag", rec, ros1=True)
    out = tmp_path / "o"
    assert main(["import", "--rosbag", str(bag), "--out", str(out), "--rate-hz", "10", "--object", "box",
                 "--orientation", "45", "--no-progress"]) == 0
    assert "leader = follower" in capsys.readouterr().out
    t = read_trial(out / "c.h5")
    assert t.meta.control_hz == 10.0 and t.meta.object == "box" and t.meta.orientation_deg == 45.0
    np.testing.assert_allclose(np.diff(t.time_s), 0.1, atol=1e-9)
    assert json.loads(json.dumps(t.meta.extra))["leader_is_follower"] is True
    assert main(["import", "--rosbag", str(tmp_path / "absent.bag"), "--out", str(out)]) == 2
    assert "absent.bag" in capsys.readouterr().err


# ----------------------------------------------------------------------------- one clear error per bad bag
def _ros1_bag(path: Path, msgs: list[tuple[int, str, str, object]]) -> Path:
    """A ROS1 bag of exactly these (t_ns, topic, msgtype, message) records."""
    from rosbags.rosbag1 import Writer

    ts = get_typestore(Stores.ROS1_NOETIC)
    register_xela_types(ts)
    conns = {}
    with Writer(path) as w:
        for t, topic, typ, msg in sorted(msgs, key=lambda m: m[0]):
            if topic not in conns:
                conns[topic] = w.add_connection(topic, typ, typestore=ts)
            w.write(conns[topic], t, ts.serialize_ros1(msg, typ))
    return path


def _parts(frame: np.ndarray, n: int = 40, *, js=True, tac=True, q=None, js_topic="/allegroHand_0/joint_states",
           tac_topic="/xServTopic", tac_sizes=(368,), t_tac_ns=0):
    ts = get_typestore(Stores.ROS1_NOETIC)
    register_xela_types(ts)
    out = []
    for k in range(n):
        t = BASE_NS + k * 10_000_000
        if js:
            qq = np.zeros(16) if q is None else q
            out.append((t, js_topic, JS, _joint_msg(ts, True, t, qq, np.arange(16), np.zeros(16))))
        if tac:
            out.append((t + 3_000_000 + t_tac_ns, tac_topic, "xela_server_ros/msg/SensStream",
                        _sens_msg(ts, "xela_server_ros", frame[: sum(tac_sizes)], list(tac_sizes),
                                  list(range(len(tac_sizes))))))
    return out


def _string_msgs(topic: str, n: int = 5):
    ts = get_typestore(Stores.ROS1_NOETIC)
    S = ts.types["std_msgs/msg/String"]
    return [(BASE_NS + k * 10_000_000, topic, "std_msgs/msg/String", S(data="x")) for k in range(n)]


BAD_BAGS = [
    ("no joint_states", lambda f: _parts(f, js=False), {},
     r"no follower joint_states topic \(allegroHand\[_N\]/joint_states, type sensor_msgs/msg/JointState\) in the bag; "
     r"topics: /xServTopic \[xela_server_ros/msg/SensStream\]; name it with --joint-topic"),
    ("no tactile", lambda f: _parts(f, tac=False), {}, r"no tactile topic .*--tactile-topic"),
    ("joint_states of the wrong type", lambda f: _parts(f, js=False) + _string_msgs("/allegroHand_0/joint_states"), {},
     r"topic '/allegroHand_0/joint_states' \(follower joint_states\) has message type std_msgs/msg/String, "
     r"expected sensor_msgs/msg/JointState"),
    ("xServTopic of the wrong type", lambda f: _parts(f, tac=False) + _string_msgs("/xServTopic"), {},
     r"topic '/xServTopic' \(tactile\) has message type std_msgs/msg/String, expected SensStream"),
    ("joint_cmd of the wrong type", lambda f: _parts(f) + _string_msgs("/allegroHand_0/joint_cmd"), {},
     r"topic '/allegroHand_0/joint_cmd' \(leader joint_cmd\) has message type std_msgs/msg/String"),
    ("given tactile topic missing", lambda f: _parts(f), {"tactile_topic": "/x_taxel_ah"},
     r"topic '/x_taxel_ah' \(tactile, --tactile-topic\) is not in the bag"),
    ("two joint_states topics", lambda f: _parts(f) + _parts(f, tac=False, js_topic="/allegroHand_1/joint_states"), {},
     r"several candidate follower joint_states topics .*choose one with --joint-topic"),
    ("non-finite position", lambda f: _parts(f, q=np.full(16, np.nan)), {},
     r"topic '/allegroHand_0/joint_states' message \d+: field 'position': non-finite value"),
    ("367 taxels over two sensors", lambda f: _parts(f, tac_sizes=(300, 67)), {},
     r"topic '/xServTopic' message \d+: field 'sensors\[\]\.taxels' has 367 taxels in total "
     r"\(sensor_pos 1: 300, sensor_pos 2: 67\), expected 368"),
    ("no sensors in the tactile message", lambda f: _parts(f, tac_sizes=()), {},
     r"topic '/xServTopic' message \d+: field 'sensors' is empty, expected sensors with 368 taxels"),
    ("no overlap in time", lambda f: _parts(f, tac=False) + _parts(f, js=False, t_tac_ns=10**9), {},
     r"never all have data at the same time"),
]


@pytest.mark.parametrize("case", BAD_BAGS, ids=[c[0] for c in BAD_BAGS])
def test_each_bad_bag_gives_one_import_error(tmp_path, frame, case):
    _, build, cfg, want = case
    bag = _ros1_bag(tmp_path / "bad.bag", build(frame))
    with pytest.raises(RosbagImportError, match=want) as ei:
        convert_rosbag(bag, RosbagImportConfig(**cfg))
    assert str(ei.value).startswith(f"{bag}: ")


def test_a_good_minimal_bag_converts(tmp_path, frame):
    """The control for the table above: the same builder without a defect imports."""
    trial = convert_rosbag(_ros1_bag(tmp_path / "ok.bag", _parts(frame)))
    assert trial.n_ticks == 8 and trial.meta.extra["leader_is_follower"] is True
    np.testing.assert_array_equal(trial.tactile_counts[0], frame)


@pytest.mark.parametrize("name, data, want", [
    ("garbage.bag", b"not a bag at all", r"garbage\.bag: cannot open the bag"),
    ("empty.bag", b"", r"empty\.bag: cannot open the bag"),
    ("trial.h5", b"\x89HDF", r"trial\.h5: not a ROS bag"),
])
def test_not_a_bag(tmp_path, name, data, want):
    p = tmp_path / name
    p.write_bytes(data)
    with pytest.raises(RosbagImportError, match=want):
        convert_rosbag(p)
