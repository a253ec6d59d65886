"""`twin run` (one trial on sim | replay | real) and `twin eval` (success tables)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from twin.control.demo import DemoConfig

DEFAULT_TRIAL_DIR = Path("trials")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="run one dragging trial (default: sim, embedded default scene, demonstrator)")
    p.add_argument("--backend", choices=["sim", "replay", "real"], default="sim")
    p.add_argument("--object", default=None, help="object name (objects/*.toml); default: the default scene's")
    p.add_argument("--orientation", type=float, default=None, help="object yaw relative to the palm axis, deg")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--controller", choices=["demo", "hold", "replay", "policy"], default=None,
                   help="default: demo on sim, replay (open loop) on replay/real")
    p.add_argument("--checkpoint", type=Path, help="policy checkpoint (--controller policy)")
    p.add_argument("--closed-loop-ratio", type=float, default=0.5)
    p.add_argument("--trial", type=Path, help="trial file to replay (replay backend / replay controller)")
    p.add_argument("--config", type=Path, help="backend config TOML (real: CAN + xela_server settings)")
    p.add_argument("--ticks", type=int, default=None, help="control ticks (default 630 = 31.5 s at 20 Hz)")
    p.add_argument("--out", "-o", type=Path, default=None, help="trial file to write")
    p.add_argument("--video", type=Path, default=None, help="also render the trial to this MP4")
    p.add_argument("--no-eval", action="store_true", help="skip the success evaluation (sim)")
    p.add_argument("--gui", action="store_true", help="PyBullet GUI (sim)")
    p.add_argument("--demo-config", type=Path, default=None, metavar="TOML",
                   help="demonstrator settings (DemoConfig fields; the rest keep their defaults)")
    p.add_argument("--transducer", type=Path, default=None,
                   help="transducer TOML (sim; default calibration/uskin_default.toml, or one from twin calibrate)")
    p.set_defaults(func=cmd_run)

    e = sub.add_parser("eval", help="success tables (object × orientation, k/n and %%) for a controller")
    e.add_argument("--controller", choices=["demo", "hold", "replay", "policy"], default="demo")
    e.add_argument("--checkpoint", type=Path)
    e.add_argument("--closed-loop-ratio", type=float, default=0.5)
    e.add_argument("--objects", nargs="*", default=None, metavar="NAME|FILE.toml",
                   help="shipped names or object files (objects/*.toml format); default: the 4 trained objects")
    e.add_argument("--orientations", nargs="*", type=float, default=[45.0, 90.0, 135.0],
                   help="for long objects; short objects use one pose")
    e.add_argument("--seeds", type=int, default=5, help="trials per object × orientation")
    e.add_argument("--ticks", type=int, default=None)
    e.add_argument("--workers", type=int, default=1)
    e.add_argument("--ray", default=None, help="Ray address (or 'auto')")
    e.add_argument("--demo-config", type=Path, default=None, metavar="TOML",
                   help="demonstrator settings (--controller demo); a copy is saved in --out")
    e.add_argument("--out", type=Path, default=Path("eval"))
    e.set_defaults(func=cmd_eval)


def _summary(trial, path: Path) -> str:
    import numpy as np

    m = trial.meta
    lines = [f"trial      {path}",
             f"domain     {m.domain}   controller {m.controller}   ticks {trial.n_ticks} ({trial.time_s[-1]:.2f} s)"]
    if m.object:
        lines.append(f"object     {m.object}   orientation {m.orientation_deg:g}°   seed {m.seed}")
    tac = trial.tactile_counts.astype(np.int32)
    dz = tac[:, :, 2] - tac[0, :, 2]
    lines.append(f"tactile    max Δz {int(dz.max())} counts, taxels ever > 50 counts: {int((dz > 50).any(0).sum())}/368")
    err = np.abs(trial.leader_rad - trial.joint_pos_rad).mean()
    lines.append(f"tracking   mean |leader − follower| {err:.3f} rad")
    if m.success:
        s = m.success
        lines.append(f"success    {s.get('success')}  (aligned {s.get('aligned')}, axis error {s.get('axis_error_deg')}°,"
                     f" held {s.get('held')})")
    return "\n".join(lines)


def cmd_run(args: argparse.Namespace) -> int:
    from twin.data.trial import write_trial

    ticks = args.ticks
    if args.backend == "sim":
        from twin.control.tasks import run_sim_trial
        from twin.sim.config import SceneConfig

        obj = args.object or SceneConfig().object
        orient = args.orientation if args.orientation is not None else SceneConfig().yaw_deg
        opts = {"backend": {"gui": bool(args.gui), "transducer": str(args.transducer or "")}, "checkpoint": args.checkpoint, "trial": args.trial,
                "closed_loop_ratio": args.closed_loop_ratio}
        if args.demo_config:
            from twin.config import config_to_dict

            opts["demo"] = config_to_dict(load_demo_config_arg(args.demo_config, args.controller or "demo", "run"))
        trial = run_sim_trial(obj, orient, args.seed, args.controller or "demo", ticks=ticks or 630,
                              evaluate=not args.no_eval, options=opts, progress=True)
        out = args.out or DEFAULT_TRIAL_DIR / f"run_sim_{obj}_{int(orient):03d}deg_s{args.seed:04d}.h5"
    else:
        from twin.backends import make_backend
        from twin.control.loop import run_episode
        from twin.control.tasks import make_controller

        src = args.trial or _latest_sim_trial()
        if args.backend == "replay":
            if src is None:
                print("twin run --backend replay: no trial to replay; pass --trial or run `twin run` first",
                      file=sys.stderr)
                return 2
            backend = make_backend("replay", trial=src)
        else:
            backend = make_backend("real", config=args.config)
        ctrl_name = args.controller or ("replay" if src is not None else "hold")
        with backend:
            ctrl = make_controller(ctrl_name, backend.spec, checkpoint=args.checkpoint, trial=src,
                                   closed_loop_ratio=args.closed_loop_ratio)
            trial = run_episode(backend, ctrl, ticks, seed=args.seed, progress=True).trial
        out = args.out or DEFAULT_TRIAL_DIR / f"run_{args.backend}_s{args.seed:04d}.h5"
    write_trial(trial, out)
    print(_summary(trial, out))
    if args.video:
        from twin.render import render_trial

        render_trial(out, args.video)
        print(f"video      {args.video}")
    return 0


def load_demo_config_arg(path: Path, controller: str, verb: str) -> DemoConfig:
    """A ``--demo-config`` argument of ``twin {verb}`` (run, eval, collect): the DemoConfig it holds (the rest of
    the fields keep their defaults), validated; exits with one line naming the file and the field on a bad file.
    A task carries it as ``options["demo"] = config_to_dict(...)``."""
    from twin.config import ConfigError, load_config
    from twin.control.demo import DemoConfig

    if controller != "demo":
        raise SystemExit(f"twin {verb}: --demo-config applies to --controller demo, not {controller!r}")
    try:
        return load_config(DemoConfig, path)
    except ConfigError as exc:
        raise SystemExit(f"twin {verb}: {exc}") from exc


def _latest_sim_trial() -> Path | None:
    cands = sorted(DEFAULT_TRIAL_DIR.glob("run_sim_*.h5"), key=lambda p: p.stat().st_mtime)
    return cands[-1] if cands else None


TRAINED_OBJECTS = ("corrugated_box", "pet_bottle_bag", "stuffed_apple", "sponge")
SHORT_OBJECT_YAW_DEG = 90.0  # short objects are trained and tested at one pose (as in twin collect --paper)


def cmd_eval(args: argparse.Namespace) -> int:
    from twin.control.evaluate import EvalRecord, success_table, table_markdown, write_tables
    from twin.data.collect import TrialTask, collect, object_entry
    from twin.data.trial import read_meta
    from twin.sim.objects import load_object_spec

    objects = args.objects or list(TRAINED_OBJECTS)
    opts = {"closed_loop_ratio": args.closed_loop_ratio}
    if args.checkpoint:
        opts["checkpoint"] = str(args.checkpoint)
    if args.ticks:
        opts["ticks"] = args.ticks
    if args.demo_config:
        from twin.config import config_to_dict, save_config

        demo = load_demo_config_arg(args.demo_config, args.controller, "eval")
        opts["demo"] = config_to_dict(demo)
        save_config(demo, args.out / "demo_config.toml")
    tasks = []
    long_of: dict[str, bool] = {}
    for obj in objects:
        spec = load_object_spec(obj)  # a bad name or object file: one error naming it, before any trial runs
        label, text = object_entry(obj)
        if label in long_of:
            raise SystemExit(f"twin eval: --objects: {obj!r} gives the label {label!r} twice (rename the file)")
        long_of[label] = spec.long
        orients = args.orientations if spec.long else [SHORT_OBJECT_YAW_DEG]
        for o in orients:
            for s in range(args.seeds):
                tasks.append(TrialTask(object=label, orientation_deg=float(o), seed=s, controller=args.controller,
                                       options=dict(opts), object_toml=text))
    trial_dir = args.out / "trials"
    report = collect(tasks, trial_dir, workers=args.workers, ray_address=args.ray, progress=True)
    records = []
    for t in tasks:
        p = trial_dir / t.filename()
        if not p.exists():
            continue
        m = read_meta(p)
        records.append(EvalRecord(args.controller, t.object, t.orientation_deg if long_of[t.object] else None,
                                  bool(m.success.get("success", False))))
    csv_path, md_path = write_tables(records, args.out, stem=f"success_{args.controller}")
    header, rows = success_table(records)
    print(table_markdown(header, rows))
    print(report.format())
    print(f"wrote {csv_path} and {md_path}")
    return 0
