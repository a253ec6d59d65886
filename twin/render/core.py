"""``render_trial``: a trial file -> an H.264 MP4 with one frame per tick.

Each tick is rebuilt from the logged state (joint angles via resetJointState, object pose or
soft-body nodes, table position) in a PyBullet DIRECT client that never steps, then drawn with the
CPU tiny renderer (or EGL when asked and available) and composed with the overlays of
:mod:`twin.render.frames`. With ``workers > 1`` the ticks are cut into chunks of
``config.chunk_ticks`` rendered by a spawn-context process pool (one client per worker); frames
are written in tick order, at most ``2 * workers`` chunks in flight. A frame depends only on its
tick, so the output does not depend on ``workers``.
"""
from __future__ import annotations

import hashlib
import os
import sys
import time
import warnings
from collections import deque
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field, replace
from multiprocessing import get_context
from pathlib import Path
from typing import Iterator

import numpy as np

from twin.core.trial import Trial, read_trial
from twin.hand import load_hand
from twin.hand.spec import VARIANT_FILES
from twin.render.config import RenderConfig
from twin.render.frames import FrameRenderer
from twin.render.video import Mp4Writer
from twin.stdio import redirect_fd


@dataclass
class RenderReport:
    """What :func:`render_trial` produced."""

    path: Path
    n_frames: int
    width: int
    height: int
    fps: float
    codec: str
    workers: int
    renderer: str  # "tiny" or "egl"
    object_kind: str  # "none", "box", "spec_mesh", "soft_spec", "soft_hull"
    hand_pose_source: str  # "params" or "default"
    wall_s: float
    frames_per_s: float
    bytes: int
    sha256: str
    warnings: list[str] = field(default_factory=list)


def _as_trial(trial_or_path):
    if isinstance(trial_or_path, Trial):
        trial_or_path.validate(str(trial_or_path.path or "trial"))
        return trial_or_path
    return read_trial(trial_or_path)


def _hand_for(trial):
    variant = trial.meta.hand_variant
    if variant in VARIANT_FILES:
        return load_hand(variant=variant), None
    return load_hand(), f"unknown hand_variant {variant!r}; rendering the default hand"


# ---------------------------------------------------------------------- workers
_WORKER: dict = {}


def _worker_init(trial, config: RenderConfig) -> None:
    import warnings as _w

    # a worker has nothing to say on stdout: C-level output (pybullet, EGL) goes to stderr for its lifetime
    _WORKER["stdout"] = redirect = redirect_fd(1, 2)  # kept referenced: held until the worker exits
    redirect.__enter__()

    _w.simplefilter("ignore", RuntimeWarning)  # reported once by the parent
    hand, _ = _hand_for(trial)
    _WORKER["r"] = FrameRenderer(trial, hand, config)


def _worker_chunk(start: int, stop: int) -> list[np.ndarray]:
    r = _WORKER["r"]
    return [r.render(t) for t in range(start, stop)]


def _spawn_can_start() -> bool:
    """Spawned workers re-import ``__main__`` from its file; a main read from stdin cannot be."""
    main = sys.modules.get("__main__")
    path = getattr(main, "__file__", None)
    return path is None or os.path.exists(path)


def iter_frames(trial_or_path, config: RenderConfig | None = None, *, info: dict | None = None) -> Iterator[np.ndarray]:
    """Frames (H, W, 3) uint8 RGB of every tick in order (the same ones :func:`render_trial` encodes).

    ``info`` (optional dict) is filled with renderer, object_kind, hand_pose_source and warnings.
    """
    cfg = config or RenderConfig()
    cfg.validate()
    trial = _as_trial(trial_or_path)
    if trial.n_ticks == 0:
        raise ValueError(f"{trial.path or 'trial'}: no ticks to render")
    hand, warn = _hand_for(trial)
    info = {} if info is None else info
    info["warnings"] = [warn] if warn else []
    # The parent always builds one scene: it renders in-process when workers == 1, and otherwise
    # surfaces the scene's warnings/fallbacks once.
    renderer = FrameRenderer(trial, hand, cfg)
    info.update(renderer=renderer.scene.renderer, object_kind=renderer.scene.object_kind,
                hand_pose_source=renderer.scene.placement.hand_source)
    info["warnings"] += renderer.warnings
    for w in info["warnings"]:
        warnings.warn(w, RuntimeWarning, stacklevel=2)
    T = trial.n_ticks
    workers = min(cfg.workers, max(1, -(-T // cfg.chunk_ticks)))
    if workers > 1 and not _spawn_can_start():
        msg = ("workers > 1 needs an importable __main__ (a script file or module, not `python -`); "
               "rendering with 1 worker")
        warnings.warn(msg, RuntimeWarning, stacklevel=2)
        info["warnings"].append(msg)
        workers = 1
    if workers <= 1:
        try:
            for t in range(T):
                yield renderer.render(t)
        finally:
            renderer.close()
        return
    renderer.close()
    wcfg = replace(cfg, progress=False)
    chunks = [(s, min(T, s + cfg.chunk_ticks)) for s in range(0, T, cfg.chunk_ticks)]
    ctx = get_context("spawn")
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_worker_init,
                             initargs=(trial, wcfg)) as pool:
        pending: deque = deque()
        it = iter(chunks)
        for s, e in it:
            pending.append(pool.submit(_worker_chunk, s, e))
            if len(pending) >= 2 * workers:
                break
        try:
            while pending:
                frames = pending.popleft().result()
                nxt = next(it, None)
                if nxt is not None:
                    pending.append(pool.submit(_worker_chunk, *nxt))
                yield from frames
        finally:  # consumer stopped early or a chunk failed: drop the queued work
            for fut in pending:
                fut.cancel()


def render_trial(trial_or_path, out_path: str | os.PathLike, config: RenderConfig | None = None) -> RenderReport:
    """Render a trial (a :class:`twin.core.trial.Trial` or a path) to an H.264 MP4 at ``out_path``.

    One frame per tick at ``config.fps`` (0 = the trial's ``control_hz``). A bad trial file raises
    :class:`twin.core.trial.TrialError` (from ``read_trial``) before anything is written; the MP4
    appears atomically. Returns a :class:`RenderReport`.
    """
    cfg = config or RenderConfig()
    cfg.validate()
    trial = _as_trial(trial_or_path)
    fps = cfg.fps or float(trial.meta.control_hz) or 20.0
    out_path = Path(out_path)
    info: dict = {}
    t0 = time.perf_counter()
    writer = Mp4Writer(out_path, cfg.width, cfg.height, fps, crf=cfg.crf, preset=cfg.preset)
    bar = None
    try:
        frames = iter_frames(trial, cfg, info=info)
        if cfg.progress:
            from tqdm import tqdm  # imported on use: tqdm is heavy to load

            bar = tqdm(total=trial.n_ticks, desc=f"render {out_path.name}", unit="frame", file=sys.stderr,
                       leave=False)
        for frame in frames:
            writer.write(frame)
            if bar is not None:
                bar.update(1)
        path = writer.close()
    except BaseException:
        writer.abort()
        raise
    finally:
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - t0
    data = path.read_bytes()
    return RenderReport(path=path, n_frames=writer.n_frames, width=cfg.width, height=cfg.height, fps=fps,
                        codec="h264", workers=cfg.workers, renderer=info.get("renderer", "tiny"),
                        object_kind=info.get("object_kind", "none"), hand_pose_source=info.get("hand_pose_source", ""),
                        wall_s=wall, frames_per_s=writer.n_frames / wall if wall > 0 else 0.0, bytes=len(data),
                        sha256=hashlib.sha256(data).hexdigest(), warnings=list(info.get("warnings", [])))
