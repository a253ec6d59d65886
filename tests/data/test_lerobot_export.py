"""LeRobot v3.0 export, checked against the v3 layout with a small schema checker."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from twin.data import read_trial, write_trial
from twin.data.synthetic import synthetic_trial

INFO_KEYS = {"codebase_version", "robot_type", "total_episodes", "total_frames", "total_tasks", "chunks_size",
             "data_files_size_in_mb", "video_files_size_in_mb", "fps", "splits", "data_path", "video_path", "features"}
DEFAULT_FEATURES = {"timestamp": "float32", "frame_index": "int64", "episode_index": "int64", "index": "int64",
                    "task_index": "int64"}
EPISODE_COLS = {"episode_index", "tasks", "length", "data/chunk_index", "data/file_index", "dataset_from_index",
                "dataset_to_index", "meta/episodes/chunk_index", "meta/episodes/file_index"}


def check_lerobot_v3(root: Path) -> dict:
    """A minimal LeRobot v3.0 schema checker; returns info.json."""
    info = json.loads((root / "meta" / "info.json").read_text())
    assert INFO_KEYS <= set(info), INFO_KEYS - set(info)
    assert info["codebase_version"] == "v3.0"
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    feats = info["features"]
    for k, dt in DEFAULT_FEATURES.items():
        assert feats[k]["dtype"] == dt and feats[k]["shape"] == [1]
    for k, ft in feats.items():
        assert "/" not in k and set(ft) >= {"dtype", "shape", "names"}
        assert ft["dtype"] != "video"
        if ft["names"] is not None:
            assert len(ft["names"]) == int(np.prod(ft["shape"])) or ft["shape"] == [1]
    eps = pq.read_table(root / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    assert EPISODE_COLS <= set(eps[0])
    assert [e["episode_index"] for e in eps] == list(range(info["total_episodes"]))
    assert sum(e["length"] for e in eps) == info["total_frames"]
    data_files = sorted((root / "data").glob("chunk-*/file-*.parquet"))
    frames = 0
    for f in data_files:
        t = pq.read_table(f)
        assert set(t.column_names) == set(feats), set(t.column_names) ^ set(feats)
        for k, ft in feats.items():
            col = t.column(k)
            arr = col.combine_chunks()
            if ft["shape"] == [1]:
                assert str(arr.type) == {"float32": "float", "int64": "int64"}[ft["dtype"]], (k, arr.type)
            else:
                assert arr.type.list_size == ft["shape"][0], (k, arr.type)
                assert str(arr.type.value_type) == {"float32": "float"}[ft["dtype"]]
        frames += t.num_rows
    assert frames == info["total_frames"]
    stats = json.loads((root / "meta" / "stats.json").read_text())
    for k, ft in feats.items():
        assert {"min", "max", "mean", "std", "count"} <= set(stats[k])
        assert len(stats[k]["mean"]) == ft["shape"][0]
    tasks = pq.read_table(root / "meta" / "tasks.parquet")
    assert tasks.column_names == ["task_index", "task"] and tasks.num_rows == info["total_tasks"]
    # every episode's rows are where its metadata says
    for e in eps:
        t = pq.read_table(root / info["data_path"].format(chunk_index=e["data/chunk_index"],
                                                           file_index=e["data/file_index"]))
        idx = np.asarray(t.column("index"))
        sel = np.flatnonzero(np.asarray(t.column("episode_index")) == e["episode_index"])
        assert len(sel) == e["length"]
        assert idx[sel[0]] == e["dataset_from_index"] and idx[sel[-1]] + 1 == e["dataset_to_index"]
        assert np.array_equal(np.asarray(t.column("frame_index"))[sel], np.arange(e["length"]))
    return info


@pytest.fixture()
def trials(tmp_path: Path) -> list[Path]:
    out = []
    specs = [("corrugated_box", 45.0, "sim", 11), ("corrugated_box", 90.0, "sim", 7), ("sponge", 90.0, "real", 9)]
    for i, (obj, o, dom, T) in enumerate(specs):
        out.append(write_trial(synthetic_trial(T, seed=i, object=obj, orientation_deg=o, domain=dom),
                               tmp_path / "trials" / f"{i}_{obj}.h5"))
    return out


def test_export_cli_layout(trials: list[Path], tmp_path: Path):
    ds = tmp_path / "lr"
    subprocess.run([sys.executable, "-m", "twin", "export", "--lerobot", str(ds), str(tmp_path / "trials"),
                    "--no-progress"], check=True, capture_output=True, text=True)
    info = check_lerobot_v3(ds)
    assert info["total_episodes"] == 3 and info["total_frames"] == 27 and info["fps"] == 20
    assert info["features"]["observation.tactile"]["shape"] == [1104]
    eps = pq.read_table(ds / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    assert [e["length"] for e in eps] == [11, 7, 9] and [e["domain"] for e in eps] == ["sim", "sim", "real"]
    assert eps[0]["tasks"] == ["drag the corrugated box into the hand"] and info["total_tasks"] == 2
    data = pq.read_table(ds / "data" / "chunk-000" / "file-000.parquet")
    assert np.asarray(data.column("domain")).tolist() == [0] * 18 + [1] * 9
    tr = read_trial(trials[2])
    tac = np.stack(data.column("observation.tactile").to_numpy(zero_copy_only=False)[18:])
    np.testing.assert_array_equal(tac, tr.tactile_counts.reshape(9, 1104).astype(np.float32))
    act = np.stack(data.column("action").to_numpy(zero_copy_only=False)[:11])
    np.testing.assert_array_equal(act, read_trial(trials[0]).leader_rad)
    # refuses to clobber, replaces with --overwrite
    r = subprocess.run([sys.executable, "-m", "twin", "export", "--lerobot", str(ds), str(trials[0]), "--no-progress"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "already exists" in r.stderr


def test_export_tokens_and_file_rollover(trials: list[Path], tmp_path: Path):
    from twin.data.lerobot import export_lerobot

    ds = tmp_path / "tok"
    info = export_lerobot(trials, ds, tactile="tokens", data_file_size_mb=0.05, progress=False)
    assert info["features"]["observation.tactile"]["shape"] == [912]
    assert len(list((ds / "data").glob("chunk-000/file-*.parquet"))) == 3  # one episode per file at this size
    check_lerobot_v3(ds)
    info2 = export_lerobot(trials[:1], ds, overwrite=True, progress=False)
    assert info2["total_episodes"] == 1 and check_lerobot_v3(ds)["total_frames"] == 11


def test_mixed_fps_is_refused(tmp_path: Path):
    from twin.data.lerobot import ExportError, export_lerobot

    a = write_trial(synthetic_trial(5, control_hz=20.0), tmp_path / "a.h5")
    b = write_trial(synthetic_trial(5, control_hz=30.0), tmp_path / "b.h5")
    with pytest.raises(ExportError, match="control_hz"):
        export_lerobot([a, b], tmp_path / "x", progress=False)
    assert not (tmp_path / "x").exists()
