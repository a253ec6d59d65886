"""`twin calibrate`: fit the simulated taxels to recorded real uSkin data."""
from __future__ import annotations

import argparse
import glob
import json
import sys
from pathlib import Path

from twin.cli import UsageError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("calibrate", help="fit the transducer (baseline, noise, sensitivity) to real uSkin recordings")
    p.add_argument("--name", required=True, help="name of the fitted transducer (file stem)")
    p.add_argument("--rest", nargs="+", default=None,
                   help="unloaded recordings: xela_server JSON frames, JSON-lines logs or trial files (.h5)")
    p.add_argument("--loaded", nargs="*", default=None,
                   help="loaded xela frames with 'calibrated' forces (server calibration=on) to fit sensitivity")
    p.add_argument("--modules", nargs="+", default=None,
                   help="4x4 module recordings (.npz counts/force_N, xela_log .csv, xela JSON-lines): fit the "
                        "module model (spread, radial shear, rim; gains where forces are given)")
    split = p.add_mutually_exclusive_group()
    split.add_argument("--test", nargs="+", default=None, metavar="GLOB",
                       help="held-out module recordings: name globs (default: a third, evenly spaced by name)")
    split.add_argument("--holdout", type=int, default=None, metavar="N", help="hold out N module recordings")
    p.add_argument("--taxel-order", nargs=16, type=int, default=None, metavar="CELL",
                   help="row-major grid cell (0-15) of each recorded module taxel (default: recorded row-major)")
    p.add_argument("--frames", type=int, default=None, metavar="N",
                   help="module fit: at most N frames per recording (default 60; every 3rd frame)")
    p.add_argument("--max-evaluations", type=int, default=None, metavar="N",
                   help="module fit: at most N evaluations per starting point (default 15)")
    p.add_argument("--out", type=Path, default=Path("calibration"), help="output directory")
    p.add_argument("--base", default=None,
                   help="transducer TOML to start from: a path or a shipped name (default: uskin_default)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=run)


def _check_args(args: argparse.Namespace) -> None:
    """Mistakes visible before any file is read: UsageError naming the flag."""
    from twin.assets import find_config

    if not args.name or Path(args.name).name != args.name or args.name.startswith("."):
        raise UsageError("--name", f"expected a plain file stem such as 'my_hand', got {args.name!r}")
    if not args.rest and not args.modules:
        raise UsageError("--rest", "give --rest recordings and/or --modules recordings")
    for flag, paths in (("--rest", args.rest or []), ("--loaded", args.loaded or []), ("--modules", args.modules or [])):
        for p in paths:
            if not Path(p).exists() and not glob.glob(str(p)):
                raise UsageError(flag, f"{p}: no such file, folder or glob match")
    for flag, v in (("--frames", args.frames), ("--max-evaluations", args.max_evaluations)):
        if v is not None and v < 1:
            raise UsageError(flag, f"expected a positive number, got {v}")
    if args.base is not None:
        try:
            args.base = find_config("calibration", args.base)
        except FileNotFoundError as exc:
            raise UsageError("--base", str(exc)) from None


def run(args: argparse.Namespace) -> int:
    from twin.tactile.calibrate import calibrate
    from twin.tactile.transducer import CalibrationError

    _check_args(args)
    try:
        rep = calibrate(args.name, args.rest, args.out, loaded=args.loaded, base=args.base, modules=args.modules,
                        test=args.test, holdout=args.holdout, taxel_order=args.taxel_order,
                        fit_options={k: v for k, v in (("cap", args.frames), ("max_nfev", args.max_evaluations))
                                     if v is not None})
    except (CalibrationError, FileNotFoundError) as exc:
        print(f"twin calibrate: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(rep.to_dict(), indent=2))
        return 0
    print(f"wrote {rep.toml_path} ({rep.n_rest_frames} rest frames, {rep.n_loaded_frames} loaded frames)")
    print(f"baseline mean x/y/z {[round(v) for v in rep.baseline_mean]} counts, sd {[round(v) for v in rep.baseline_sd]}")
    if rep.noise_std_LSB:
        print(f"noise std x/y/z {[round(v, 2) for v in rep.noise_std_LSB]} LSB")
    if rep.sensitivity_LSB_per_N:
        print(f"sensitivity x/y/z {rep.sensitivity_LSB_per_N} LSB/N ({rep.sensitivity_fitted_taxels} taxels fitted)")
    if rep.modules:
        m = rep.modules
        print(f"module model: {', '.join(f'{k} {v:.4g}' for k, v in m['params'].items())}")
        print(f"held out {', '.join(m['test'])}: R2 " + ", ".join(f"{a} {v['r2']:.3f}" for a, v in m['metrics_test'].items())
              + "; RMSE " + ", ".join(f"{a} {v['rmse_LSB']:.0f}" for a, v in m['metrics_test'].items()) + " counts")
        print(f"report: {rep.toml_path.with_suffix('.report.md')}")
    print(f"use it: twin run --backend sim --transducer {rep.toml_path}")
    return 0
