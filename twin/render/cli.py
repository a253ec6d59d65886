"""`twin render TRIAL.h5 -o out.mp4`: a trial file -> H.264 MP4 with taxel overlays.

Settings come from ``--config render.toml`` (a :class:`twin.render.RenderConfig`), then the flags
override; the settings used are saved next to the video as ``<out>.render.toml``.
"""
from __future__ import annotations

import argparse
import json
import sys
import warnings
from pathlib import Path

from twin.cli import UsageError, number_in


def _camera(text: str):
    from twin.render.config import CameraConfig

    try:
        v = [float(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--camera {text!r}: expected numbers DIST,YAW,PITCH[,TX,TY,TZ]") from None
    if len(v) not in (3, 6):
        raise argparse.ArgumentTypeError(f"--camera {text!r}: expected DIST,YAW,PITCH[,TX,TY,TZ] (3 or 6 numbers)")
    cam = CameraConfig(distance_m=v[0], yaw_deg=v[1], pitch_deg=v[2], target_m=tuple(v[3:6]) if len(v) == 6 else None)
    try:
        cam.validate()
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"--camera {text!r}: {exc}") from None
    return cam


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("render", help="render a trial file to a browser-playable MP4 with taxel overlays")
    p.add_argument("trial", type=Path, help="trial file (.h5)")
    p.add_argument("-o", "--out", type=Path, default=None, help="output .mp4 (default: next to the trial)")
    p.add_argument("--config", type=Path, default=None, help="RenderConfig TOML")
    p.add_argument("--width", type=number_in(int, 64, 7680, unit="px, even"), default=None,
                   help="frame width px, even, >= 64 (default 640)")
    p.add_argument("--height", type=number_in(int, 64, 4320, unit="px, even"), default=None,
                   help="frame height px, even, >= 64 (default 480)")
    p.add_argument("--fps", type=number_in(float, 0.0, 1000.0, unit="frames/s; 0 = the trial's rate"), default=None,
                   help="playback rate (default: the trial's 20 Hz)")
    p.add_argument("--workers", type=number_in(int, 1), default=None, help="render processes, >= 1 (default 1)")
    p.add_argument("--camera", type=_camera, action="append", default=None, metavar="DIST,YAW,PITCH[,TX,TY,TZ]",
                   help="a camera (m, deg, deg[, target m]); repeat to tile several views")
    p.add_argument("--egl", action="store_true", help="try the EGL renderer plugin (falls back to CPU)")
    p.add_argument("--no-overlays", action="store_true", help="3-D view only")
    p.add_argument("--no-glyphs", action="store_true", help="no pressed-taxel dots on the 3-D hand")
    p.add_argument("--no-shadows", action="store_true", help="no shadows (faster)")
    p.add_argument("--baseline", choices=["first", "min"], default=None, help="taxel zero (default: first tick)")
    p.add_argument("--force-max", type=number_in(float, 0.0, lo_open=True, unit="N"), default=None, metavar="N",
                   help="top of the colour scale (N)")
    p.add_argument("--crf", type=number_in(int, 0, 51), default=None, help="x264 quality 0..51 (default 20)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(func=run)


def build_config(args: argparse.Namespace):
    """RenderConfig from --config plus the flags (flags win)."""
    from dataclasses import replace

    from twin.config import load_config
    from twin.render.config import RenderConfig

    cfg = load_config(RenderConfig, args.config) if args.config else RenderConfig()
    over = {k: v for k, v in dict(width=args.width, height=args.height, fps=args.fps, workers=args.workers,
                                  cameras=args.camera, baseline=args.baseline, force_max_N=args.force_max,
                                  crf=args.crf).items() if v is not None}
    if args.egl:
        over["egl"] = True
    if args.no_overlays:
        over["overlays"] = False
    if args.no_glyphs:
        over["hand_glyphs"] = False
    if args.no_shadows:
        over["shadows"] = False
    if args.quiet or args.json:
        over["progress"] = False
    cfg = replace(cfg, **over)
    cfg.validate()
    return cfg


def save_render_config(cfg, path: Path) -> None:
    """Save the settings as TOML (cameras as inline tables; an automatic target is omitted)."""
    from twin.config import atomic_write_text, config_to_dict, dumps_toml

    d = config_to_dict(cfg)
    d["cameras"] = [{k: v for k, v in c.items() if v is not None} for c in d["cameras"]]
    atomic_write_text(path, dumps_toml(d))


def run(args: argparse.Namespace) -> int:
    from twin.config import ConfigError
    from twin.core.trial import TrialError
    from twin.render.core import render_trial
    from twin.stdio import redirect_fd

    if not args.trial.is_file():
        raise UsageError("TRIAL", f"{args.trial}: no such trial file (the main job writes trials/run_sim_*.h5)")
    out = args.out or args.trial.with_suffix(".mp4")
    if out.suffix.lower() != ".mp4":
        raise UsageError("--out", f"{out}: expected an .mp4 file name")
    for flag, v in (("--width", args.width), ("--height", args.height)):
        if v is not None and v % 2:
            raise UsageError(flag, f"expected an even number of pixels (H.264 yuv420p), got {v}")
    try:
        cfg = build_config(args)
    except (ConfigError, ValueError) as exc:
        raise UsageError("--config" if args.config else "options", str(exc)) from None
    try:
        with warnings.catch_warnings(), redirect_fd(1, 2):  # stdout: only our summary / JSON
            warnings.simplefilter("ignore", RuntimeWarning)  # listed from the report below
            rep = render_trial(args.trial, out, cfg)
    except TrialError as exc:
        print(f"twin render: {exc}", file=sys.stderr)
        return 2
    save_render_config(cfg, out.with_suffix(".render.toml"))
    if args.json:
        d = dict(rep.__dict__)
        d["path"] = str(rep.path)
        print(json.dumps(d, indent=2))
    else:
        print(f"{rep.path}: {rep.n_frames} frames {rep.width}x{rep.height} @ {rep.fps:g} fps, {rep.codec}, "
              f"{rep.bytes / 1e6:.2f} MB, {rep.frames_per_s:.1f} frames/s rendered ({rep.workers} worker(s), "
              f"{rep.renderer})")
        for w in rep.warnings:
            print(f"  warning: {w}", file=sys.stderr)
    return 0
