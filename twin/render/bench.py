"""`twin bench --only render`: frames per second at 640 x 480, 1 vs 2 workers, in the same run.

A synthetic sim trial (``twin.data.synthetic``: the hand flexing, a box dragged over the table, the
taxels pressed as the fingers flex) is rendered end to end (scene rebuild + tiny renderer + overlays +
H.264 encode) with ``workers=1`` and ``workers=2``; ``speedup_2w`` is their ratio. Process start-up (spawn) is included, so short trials
gain less. ``cpu_parallel_ceiling_2p`` is a control taken in the same run: the speed-up of a pure
Python busy loop on 2 processes vs 1, i.e. how much of a second core this machine gives right now
(on a shared box it can be ~1.0, and then ``speedup_2w`` cannot exceed it).

``stage_ms_*`` split one worker's frame into its parts, timed in-process on the same trial: the 3-D
pass (scene update + camera at the configured ``view_scale``; ``stage_ms_view_full_res`` at scale 1
for comparison), the hand glyphs, the overlays (taxel map, joint strip, text) and the H.264 encoder
(wall time of feeding the frames to ffmpeg and finishing the file).
"""
from __future__ import annotations

import tempfile
import time
from pathlib import Path


def _busy(n: int) -> int:
    s = 0
    for i in range(n):
        s += i * i
    return s


def cpu_parallel_ceiling(n: int = 3_000_000) -> float:
    """Speed-up of 2 spawn processes over 1 on a fixed CPU-bound loop (same run, same machine)."""
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    with ProcessPoolExecutor(2, mp_context=get_context("spawn")) as pool:
        list(pool.map(_busy, [10, 10]))  # start both workers
        t0 = time.perf_counter()
        list(pool.map(_busy, [n], chunksize=1))
        list(pool.map(_busy, [n], chunksize=1))
        serial = time.perf_counter() - t0
        t0 = time.perf_counter()
        list(pool.map(_busy, [n, n], chunksize=1))
        parallel = time.perf_counter() - t0
    return serial / parallel


def stage_times(trial, n: int) -> dict:
    """Mean ms per frame of each stage of a frame (see the module doc), over ``n`` ticks of ``trial``."""
    from dataclasses import replace

    from twin.hand import load_hand
    from twin.render.config import RenderConfig
    from twin.render.frames import FrameRenderer
    from twin.render.video import Mp4Writer

    cfg = RenderConfig(workers=1, progress=False)
    out: dict = {}
    for key, c in (("view", cfg), ("view_full_res", replace(cfg, view_scale=1.0))):
        r = FrameRenderer(trial, load_hand(), c)
        try:
            r.render(0)  # warm
            r.stage_s = dict.fromkeys(r.stage_s, 0.0)
            frames = [r.render(t) for t in range(n)]
        finally:
            r.close()
        out[f"stage_ms_{key}"] = round(1e3 * r.stage_s["view"] / n, 2)
        if key == "view":
            out["stage_ms_glyphs"] = round(1e3 * r.stage_s["glyphs"] / n, 2)
            out["stage_ms_overlays"] = round(1e3 * r.stage_s["overlays"] / n, 2)
            encoded = frames  # the frames of the configured view_scale
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        w = Mp4Writer(Path(d) / "enc.mp4", cfg.width, cfg.height, 20.0, crf=cfg.crf, preset=cfg.preset)
        for f in encoded:
            w.write(f)
        w.close()
        out["stage_ms_encode"] = round(1e3 * (time.perf_counter() - t0) / n, 2)
    out["view_scale"] = cfg.view_scale
    out["preset"] = cfg.preset
    return out


def bench(quick: bool = False) -> dict:
    import warnings

    from twin.render.config import RenderConfig
    from twin.render.core import render_trial

    from twin.data.synthetic import synthetic_trial

    T = 60 if quick else 200
    trial = synthetic_trial(T, object="corrugated_box", orientation_deg=0.0)
    out: dict = {"ticks": T, "resolution": "640x480",
                 "cpu_parallel_ceiling_2p": round(cpu_parallel_ceiling(1_500_000 if quick else 3_000_000), 3)}
    with tempfile.TemporaryDirectory() as d, warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        sha = {}
        for w in (1, 2):
            cfg = RenderConfig(workers=w, progress=False)
            t0 = time.perf_counter()
            rep = render_trial(trial, Path(d) / f"w{w}.mp4", cfg)
            dt = time.perf_counter() - t0
            out[f"frames_per_s_{w}w"] = round(T / dt, 2)
            sha[w] = rep.sha256
        out["speedup_2w"] = round(out["frames_per_s_2w"] / out["frames_per_s_1w"], 3)
        out["same_file_1w_2w"] = sha[1] == sha[2]
        out.update(stage_times(trial, 20 if quick else 60))
    return out
