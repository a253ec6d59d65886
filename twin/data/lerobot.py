"""Export trial files as a LeRobot v3.0 dataset (``twin export --lerobot DIR TRIALS...``).

Layout written (one episode per trial, episodes in sorted file order, no videos)::

    DIR/meta/info.json                            codebase_version "v3.0", fps, features, totals, paths
    DIR/meta/stats.json                           per feature: min/max/mean/std/count + q01/q10/q50/q90/q99
    DIR/meta/tasks.parquet                        task_index (int64), task (str; the pandas index)
    DIR/meta/episodes/chunk-000/file-000.parquet  one row per episode: episode_index, tasks, length,
                                                  data/chunk_index, data/file_index, dataset_from_index,
                                                  dataset_to_index, meta/episodes/*, stats/<feature>/<stat>,
                                                  and twin's domain, object, orientation_deg, seed, success,
                                                  controller, source_file
    DIR/data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet   frames (files roll over at
                                                  data_files_size_in_mb; chunks hold chunks_size files)
    DIR/meta/twin.json                            twin's own notes: domain codes, tactile layout, sources

Frame columns (features):
    observation.state    (16,)   float32  follower joint angles, rad (joint_0.0 .. joint_15.0)
    observation.tactile  (1104,) float32  raw uSkin counts, taxel-major (taxel 0 x,y,z, taxel 1 ...), in
                                          xela_server order (= trial (T, 368, 3) flattened) -- default;
                         (912,)  float32  or, with tactile="tokens", the paper's 19x48 token vector
                                          (dead modules zeroed), see ``HandSpec.token_flat``
    action               (16,)   float32  leader joint targets, rad (the command of that tick; where the
                                          demonstrator sent it with noise, the command it meant)
    domain               (1,)    int64    0 = sim, 1 = real (per frame; also per episode as a string)
    timestamp            (1,)    float32  frame_index / fps, s (the trial's own time_s stays in the trial)
    frame_index, episode_index, index, task_index   (1,) int64

Raw counts are the default: they are the general form (any tokenisation, normalisation or dead-module
mask can be applied later); counts up to 65535 are exact in float32. Normalisation to [0.1, 0.9]
(the paper) is left to the consumer, using stats.json.

The export is atomic: it is built in a hidden sibling folder and renamed to DIR at the end.
"""
from __future__ import annotations

import json
import os
import shutil
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

import numpy as np
from tqdm import tqdm

from twin import __version__
from twin.core.trial import N_JOINTS, N_TAXELS, Trial, read_trial
from twin.data.dataset import find_trials
from twin.hand import load_hand

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
DATA_FILE_SIZE_MB = 100
VIDEO_FILE_SIZE_MB = 500
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
DOMAIN_CODES = {"sim": 0, "real": 1}
QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}
DEFAULT_TASK = "drag the {object_words} into the hand"
ROBOT_TYPE = "allegro_hand_v4_uskin"


class ExportError(ValueError):
    """Inputs cannot be exported (mixed fps, no trials, target exists); names the file/field."""


@dataclass
class _Feature:
    dtype: str
    shape: tuple[int, ...]
    names: list[str] | None

    def info(self) -> dict[str, Any]:
        return {"dtype": self.dtype, "shape": list(self.shape), "names": self.names}


def _features(tactile: str) -> dict[str, _Feature]:
    joints = [f"joint_{i}.0" for i in range(N_JOINTS)]
    if tactile == "raw":
        tac = _Feature("float32", (N_TAXELS * 3,), [f"taxel_{i:03d}_{a}" for i in range(N_TAXELS) for a in "xyz"])
    else:
        spec = load_hand()
        names = [f"{n}_{k:02d}" for n in spec.tokens.names for k in range(48)]
        tac = _Feature("float32", (len(names),), names)
    return {
        "observation.state": _Feature("float32", (N_JOINTS,), joints),
        "observation.tactile": tac,
        "action": _Feature("float32", (N_JOINTS,), joints),
        "domain": _Feature("int64", (1,), ["sim=0,real=1"]),
        "timestamp": _Feature("float32", (1,), None),
        "frame_index": _Feature("int64", (1,), None),
        "episode_index": _Feature("int64", (1,), None),
        "index": _Feature("int64", (1,), None),
        "task_index": _Feature("int64", (1,), None),
    }


def _task_text(template: str, trial: Trial) -> str:
    m = trial.meta
    return template.format(object=m.object, object_words=m.object.replace("_", " "),
                           orientation_deg=m.orientation_deg, domain=m.domain)


def _episode_columns(trial: Trial, ep: int, start: int, task_index: int, fps: float, tactile: str,
                     spec) -> dict[str, np.ndarray]:
    T = trial.n_ticks
    counts = np.asarray(trial.tactile_counts)
    if tactile == "raw":
        tac = counts.reshape(T, N_TAXELS * 3).astype(np.float32)
    else:
        tac = spec.token_flat(counts.astype(np.float32)).astype(np.float32)
    fi = np.arange(T, dtype=np.int64)
    return {
        "observation.state": np.asarray(trial.joint_pos_rad, np.float32),
        "observation.tactile": tac,
        "action": np.asarray(trial.leader_target_rad, np.float32),
        "domain": np.full(T, DOMAIN_CODES[trial.meta.domain], np.int64),
        "timestamp": (fi / fps).astype(np.float32),
        "frame_index": fi,
        "episode_index": np.full(T, ep, np.int64),
        "index": start + fi,
        "task_index": np.full(T, task_index, np.int64),
    }


def _arrow_table(cols: dict[str, np.ndarray], feats: dict[str, _Feature]):
    import pyarrow as pa  # imported on use: pyarrow is heavy to load

    arrays, fields = [], []
    for key, ft in feats.items():
        a = cols[key]
        if ft.shape == (1,):
            arr = pa.array(a.reshape(-1))
        else:
            n = ft.shape[0]
            arr = pa.FixedSizeListArray.from_arrays(pa.array(np.ascontiguousarray(a).reshape(-1)), n)
        arrays.append(arr)
        fields.append(pa.field(key, arr.type))
    return pa.Table.from_arrays(arrays, schema=pa.schema(fields))


def _stats(a: np.ndarray) -> dict[str, np.ndarray]:
    """Per-dimension stats of (N, D) or (N,) values, LeRobot style (shape-(1,) features -> length-1 lists)."""
    x = np.asarray(a, np.float64)
    if x.ndim == 1:
        x = x[:, None]
    out = {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0),
           "count": np.array([x.shape[0]], np.int64)}
    qs = np.quantile(x, list(QUANTILES.values()), axis=0)
    for k, q in zip(QUANTILES, qs):
        out[k] = q
    return out


def _aggregate(per_ep: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Exact min/max/mean/std over episodes; quantiles as count-weighted means (as LeRobot aggregates)."""
    n = np.array([s["count"][0] for s in per_ep], np.float64)
    w = n / n.sum()
    mean = sum(wi * s["mean"] for wi, s in zip(w, per_ep))
    var = sum(wi * (s["std"] ** 2 + (s["mean"] - mean) ** 2) for wi, s in zip(w, per_ep))
    out = {"min": np.min([s["min"] for s in per_ep], 0), "max": np.max([s["max"] for s in per_ep], 0),
           "mean": mean, "std": np.sqrt(np.maximum(var, 0.0)), "count": np.array([int(n.sum())], np.int64)}
    for k in QUANTILES:
        out[k] = sum(wi * s[k] for wi, s in zip(w, per_ep))
    return out


def _tasks_table(tasks: list[str]):
    """tasks.parquet as LeRobot writes it from pandas: column task_index, index named "task"."""
    import pyarrow as pa  # imported on use: pyarrow is heavy to load

    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
                            "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
             "metadata": None},
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object",
             "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.0",
    }
    schema = pa.schema([pa.field("task_index", pa.int64()), pa.field("task", pa.string())],
                       metadata={b"pandas": json.dumps(pandas_meta).encode()})
    return pa.Table.from_arrays([pa.array(range(len(tasks)), pa.int64()), pa.array(tasks, pa.string())],
                                schema=schema)


def export_lerobot(sources: str | os.PathLike | Iterable[str | os.PathLike], out_dir: str | os.PathLike, *,
                   tactile: str = "raw", task_template: str = DEFAULT_TASK, overwrite: bool = False,
                   only_success: bool = False, data_file_size_mb: float = DATA_FILE_SIZE_MB,
                   chunks_size: int = CHUNKS_SIZE, robot_type: str = ROBOT_TYPE,
                   progress: bool = True) -> dict[str, Any]:
    """Write the trials in ``sources`` (files/dirs/globs) as a LeRobot v3.0 dataset at ``out_dir``.

    ``tactile``: "raw" (1104 counts, default) or "tokens" (912, the paper's vector). ``task_template``
    is formatted with object, object_words, orientation_deg, domain. ``only_success`` drops trials
    whose evaluator flag ``success`` is false. Returns the written info.json dict.
    """
    import pyarrow.parquet as pq  # imported on use: pyarrow is heavy to load

    if tactile not in ("raw", "tokens"):
        raise ExportError(f"tactile must be 'raw' or 'tokens', got {tactile!r}")
    out = Path(out_dir)
    if out.exists() and not overwrite:
        raise ExportError(f"{out}: already exists (pass overwrite=True / --overwrite to replace it)")
    paths = find_trials(sources)
    if not paths:
        raise ExportError(f"no trial files in {sources}")
    spec = None
    if tactile == "tokens":
        spec = load_hand()
    feats = _features(tactile)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent))
    try:
        it = tqdm(paths, desc="export", unit="trial", file=sys.stderr, disable=not progress)
        fps: float | None = None
        fps_src = ""
        tasks: list[str] = []
        task_ids: dict[str, int] = {}
        ep_rows: list[dict[str, Any]] = []
        ep_stats: list[dict[str, dict[str, np.ndarray]]] = []
        chunk, file_i = 0, 0
        writer = None
        file_bytes = 0
        limit = data_file_size_mb * 1024 * 1024
        total = 0
        n_files = 0
        for p in it:
            trial = read_trial(p, load_sim=False)
            m = trial.meta
            if only_success and m.success.get("success") is False:
                continue
            if trial.n_ticks == 0:
                continue
            if fps is None:
                fps, fps_src = m.control_hz, str(p)
            elif abs(m.control_hz - fps) > 1e-9:
                raise ExportError(f"{p}: attribute 'control_hz' is {m.control_hz} but {fps_src} has {fps}; "
                                  f"a LeRobot dataset has one fps -- export them separately")
            text = _task_text(task_template, trial)
            if text not in task_ids:
                task_ids[text] = len(tasks)
                tasks.append(text)
            ep = len(ep_rows)
            cols = _episode_columns(trial, ep, total, task_ids[text], fps, tactile, spec)
            table = _arrow_table(cols, feats)
            if writer is not None and file_bytes + table.nbytes > limit and file_bytes > 0:
                writer.close()
                writer = None
                file_i += 1
                if file_i >= chunks_size:
                    chunk, file_i = chunk + 1, 0
            if writer is None:
                dp = tmp / DATA_PATH.format(chunk_index=chunk, file_index=file_i)
                dp.parent.mkdir(parents=True, exist_ok=True)
                writer = pq.ParquetWriter(dp, table.schema, compression="zstd")
                file_bytes = 0
                n_files += 1
            writer.write_table(table)
            file_bytes += table.nbytes
            T = trial.n_ticks
            st = {k: _stats(cols[k]) for k in feats}
            ep_stats.append(st)
            row: dict[str, Any] = {
                "episode_index": ep, "tasks": [text], "length": T,
                "data/chunk_index": chunk, "data/file_index": file_i,
                "dataset_from_index": total, "dataset_to_index": total + T,
                "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
                "domain": m.domain, "object": m.object, "orientation_deg": float(m.orientation_deg),
                "seed": int(m.seed), "controller": m.controller,
                "success": (None if m.success.get("success") is None else bool(m.success["success"])),
                "source_file": str(p),
            }
            for k, s in st.items():
                for sk, v in s.items():
                    row[f"stats/{k}/{sk}"] = v.tolist()
            ep_rows.append(row)
            total += T
        if writer is not None:
            writer.close()
        if not ep_rows:
            raise ExportError(f"no exportable trials in {sources} (all empty or filtered out)")
        _write_episodes(tmp, ep_rows)
        pq.write_table(_tasks_table(tasks), tmp / "meta" / "tasks.parquet")
        stats = {k: {sk: v.tolist() for sk, v in _aggregate([s[k] for s in ep_stats]).items()} for k in feats}
        _write_json(tmp / "meta" / "stats.json", stats)
        fps_out: float | int = int(round(fps)) if abs(fps - round(fps)) < 1e-9 else fps
        info = {
            "codebase_version": CODEBASE_VERSION, "robot_type": robot_type,
            "total_episodes": len(ep_rows), "total_frames": total, "total_tasks": len(tasks),
            "chunks_size": chunks_size, "data_files_size_in_mb": data_file_size_mb,
            "video_files_size_in_mb": VIDEO_FILE_SIZE_MB, "fps": fps_out,
            "splits": {"train": f"0:{len(ep_rows)}"},
            "data_path": DATA_PATH, "video_path": None,
            "features": {k: f.info() for k, f in feats.items()},
        }
        _write_json(tmp / "meta" / "info.json", info)

        _write_json(tmp / "meta" / "twin.json", {
            "twin_version": __version__, "tactile": tactile,
            "tactile_layout": ("(368, 3) counts flattened taxel-major, xela_server order" if tactile == "raw"
                               else "19 tokens x 48 (16 taxels x 3), dead modules zeroed"),
            "domain_codes": DOMAIN_CODES, "task_template": task_template,
            "episodes": [{"episode_index": r["episode_index"], "source_file": r["source_file"], "domain": r["domain"]}
                         for r in ep_rows],
        })
        if out.exists():
            old = out.with_name(f".{out.name}.old.{os.getpid()}")
            os.replace(out, old)
            os.replace(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return info


def _write_episodes(root: Path, rows: list[dict[str, Any]]) -> None:
    import pyarrow as pa  # imported on use: pyarrow is heavy to load
    import pyarrow.parquet as pq  # imported on use: pyarrow is heavy to load

    keys = list(rows[0])
    cols = {}
    for k in keys:
        vals = [r[k] for r in rows]
        if k.startswith("stats/"):
            inner = pa.int64() if k.endswith("/count") else pa.float64()
            cols[k] = pa.array(vals, pa.list_(inner))
        elif k == "tasks":
            cols[k] = pa.array(vals, pa.list_(pa.string()))
        elif k == "success":
            cols[k] = pa.array(vals, pa.bool_())
        elif isinstance(vals[0], str):
            cols[k] = pa.array(vals, pa.string())
        elif isinstance(vals[0], float):
            cols[k] = pa.array(vals, pa.float64())
        else:
            cols[k] = pa.array(vals, pa.int64())
    path = root / EPISODES_PATH.format(chunk_index=0, file_index=0)
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.table(cols), path)


def _write_json(path: Path, data: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=4) + "\n")
