"""`twin run` (one trial on sim | replay | real), `twin eval` (success tables) and `twin collect`
(parallel, resumable trial collection)."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from twin.cli import UsageError, number_in
from twin.orchestrate.plan import (PAPER_ORIENTATIONS_DEG, PAPER_TABLES, SHORT_POSE_DEG, TRAINED_OBJECTS, TrialTask,
                                    object_entry, paper_plan, plan_tasks)

if TYPE_CHECKING:
    from twin.control.demo import DemoConfig

DEFAULT_TRIAL_DIR = Path("trials")
ORIENTATION = number_in(float, 0.0, 180.0, unit="deg, the object's yaw; the paper's are 45, 68, 90, 113, 135")
SEED = number_in(int, 0)
TICKS = number_in(int, 1, unit="control ticks at 20 Hz")
RATIO = number_in(float, 0.0, 1.0)
WORKERS = number_in(int, 0)
EMULATOR_HINT = ("no hardware? start `python -m twin.backends.emulators` and use [can] interface = \"udp_multicast\", "
                 "channel = \"239.74.163.2\" with the [xela] defaults")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="run one dragging trial (default: sim, embedded default scene, demonstrator)")
    p.add_argument("--backend", choices=["sim", "replay", "real"], default="sim")
    p.add_argument("--object", default=None, help="object name (objects/*.toml); default: the default scene's")
    p.add_argument("--orientation", type=ORIENTATION, default=None,
                   help="object yaw relative to the palm axis, 0..180 deg (default 90)")
    p.add_argument("--seed", type=SEED, default=0, help="scene and randomisation seed, >= 0")
    p.add_argument("--controller", choices=["demo", "hold", "replay", "policy"], default=None,
                   help="default: demo on sim, replay (open loop) on replay/real")
    p.add_argument("--checkpoint", type=Path, help="policy checkpoint (--controller policy; default: the shipped policies/vit_lstm_sim)")
    p.add_argument("--closed-loop-ratio", type=RATIO, default=0.5, help="policy: 0..1 (default 0.5)")
    p.add_argument("--trial", type=Path, help="trial file to replay (replay backend / replay controller)")
    p.add_argument("--config", type=Path, help="backend config TOML (real: CAN + xela_server settings)")
    p.add_argument("--ticks", type=TICKS, default=None,
                   help="control ticks, >= 1 (default 630 = 31.5 s of simulated time at 20 Hz)")
    p.add_argument("--out", "-o", type=Path, default=None, help="trial file to write")
    p.add_argument("--video", type=Path, default=None, help="also render the trial to this MP4")
    p.add_argument("--no-eval", action="store_true", help="skip the success evaluation (sim)")
    p.add_argument("--gui", action="store_true", help="PyBullet GUI (sim)")
    p.add_argument("--demo-config", type=Path, default=None, metavar="TOML",
                   help="demonstrator settings (DemoConfig: [touch], [pull], [align], [thumb], [drag], [grasp], "
                        "[soft], [leader] tables; the rest keep their defaults)")
    p.add_argument("--transducer", type=Path, default=None,
                   help="transducer TOML (sim; default calibration/uskin_default.toml, or one from twin calibrate)")
    p.set_defaults(func=cmd_run)

    e = sub.add_parser("eval", help="success tables (object × orientation, k/n and %%) for a controller")
    e.add_argument("--controller", choices=["demo", "hold", "replay", "policy"], default="demo")
    e.add_argument("--checkpoint", type=Path, help="policy checkpoint (--controller policy; default: the shipped policies/vit_lstm_sim)")
    e.add_argument("--closed-loop-ratio", type=RATIO, default=0.5, help="policy: 0..1 (default 0.5)")
    e.add_argument("--objects", nargs="+", default=None, metavar="NAME|FILE.toml",
                   help="shipped names or object files (objects/*.toml format); default: the 4 trained objects")
    e.add_argument("--orientations", nargs="+", type=ORIENTATION, default=None,
                   help="0..180 deg, for long objects; short objects use one pose")
    e.add_argument("--table", choices=sorted(PAPER_TABLES), default=None,
                   help="the objects, orientations and trials per condition of the paper's Table II (trained "
                        "objects), III (box at 45-135°), IV (untrained objects of known shape) or V (irregular)")
    e.add_argument("--seeds", type=number_in(int, 1), default=None,
                   help="trials per object × orientation, >= 1 (default 5, or the --table's count)")
    e.add_argument("--first-seed", type=SEED, default=0,
                   help="seeds run from this one (default 0): evaluate on seeds no tuning has seen")
    e.add_argument("--ticks", type=TICKS, default=None, help="control ticks per trial, >= 1 (default 630)")
    e.add_argument("--attempts", type=number_in(int, 1), default=1,
                   help="demo: search, rerunning a failed scene with up to this many variants in all (default 1); "
                        "tables for the first try and for the search")
    e.add_argument("--workers", type=WORKERS, default=1, help="local worker processes (0 = in-process)")
    e.add_argument("--ray", default=None, help="Ray address (or 'auto')")
    e.add_argument("--demo-config", type=Path, default=None, metavar="TOML",
                   help="demonstrator settings (--controller demo); a copy is saved in --out")
    e.add_argument("--replay-from", type=Path, default=None, metavar="DIR",
                   help="--controller replay: training trial files; each scene replays the most similar "
                        "successful one open loop (same kind of object, nearest size, nearest orientation)")
    e.add_argument("--out", type=Path, default=Path("eval"))
    e.set_defaults(func=cmd_eval)

    p = sub.add_parser("collect", help="run many trials (processes or Ray) into trial files, resumably",
                       description="Run trials into OUT (one HDF5 file each). Re-running the same command "
                                   "resumes: finished files are verified and skipped.")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (trial files, collect.toml, report)")
    p.add_argument("--paper", action="store_true",
                   help="the paper's 240-trial plan (4 objects x 60; long ones at 45/90/135 deg)")
    p.add_argument("--objects", nargs="+", metavar="NAME|FILE.toml",
                   help="shipped objects (e.g. corrugated_box sponge) or object files (objects/*.toml format)")
    p.add_argument("--orientations", nargs="+", type=ORIENTATION, metavar="DEG", default=None,
                   help="initial object orientations, 0..180 deg (default 90)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--seeds", type=number_in(int, 1), metavar="N",
                   help="seeds 0..N-1 per object x orientation, N >= 1 (default 1)")
    g.add_argument("--seed-list", nargs="+", type=number_in(int, 0), metavar="S", help="explicit seeds, >= 0")
    p.add_argument("--controller", default="demo", help="controller name passed to the runner (default demo)")
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                   help="runner option (value parsed as JSON if possible), repeatable; part of the file name")
    p.add_argument("--demo-config", type=Path, default=None, metavar="TOML",
                   help="demonstrator settings (DemoConfig tables, as for run) for --controller demo")
    p.add_argument("--workers", type=number_in(int, 0), default=1,
                   help="local worker processes (default 1; 0 = in-process)")
    p.add_argument("--ray", metavar="ADDRESS", default=None,
                   help="run on Ray: 'local' (private instance), 'auto', 'HOST:PORT' or 'ray://HOST:PORT'")
    p.add_argument("--max-tasks-per-child", type=int, default=None, help=argparse.SUPPRESS)
    p.add_argument("--dry-run", action="store_true", help="print the plan and exit")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument("--runner", default=None, help=argparse.SUPPRESS)  # advanced: module:function
    p.set_defaults(func=run_collect)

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


def _existing_file(path: Path | None, flag: str, what: str) -> None:
    """UsageError naming ``flag`` unless ``path`` is None or an existing file."""
    if path is not None and not path.is_file():
        raise UsageError(flag, f"{path}: no such {what}")


def check_controller_args(args: argparse.Namespace, controller: str) -> None:
    """The files a controller needs (``--checkpoint`` for policy), given and present, before anything runs;
    a policy without ``--checkpoint`` gets the shipped one (``args.checkpoint`` is set to it)."""
    if controller == "policy" and args.checkpoint is None:
        from twin.assets import shipped_policy

        try:  # the shipped ViT-LSTM (policies/), trained on simulated demonstrations
            args.checkpoint = shipped_policy()
        except FileNotFoundError:
            raise UsageError("--checkpoint", "--controller policy needs a checkpoint: a .pt from `twin train` "
                                             "(e.g. --checkpoint runs/vit_lstm/best.pt)") from None
    _existing_file(args.checkpoint, "--checkpoint", "checkpoint file")


def object_arg(name_or_path: str, flag: str) -> str:
    """An ``--object``/``--objects`` value checked before any trial runs: a shipped name (also given as
    ``objects/NAME.toml`` outside the checkout) or an object file of the ``objects/*.toml`` format.
    Returns the shipped name or the path; UsageError naming ``flag``, the file and the field."""
    from twin.assets import shipped_config
    from twin.sim.objects import is_object_path, load_object_spec

    if is_object_path(name_or_path) and not Path(name_or_path).is_file():
        shipped = shipped_config("objects", name_or_path)
        if shipped is not None:
            name_or_path = shipped.stem
    try:
        load_object_spec(name_or_path)
    except ValueError as exc:  # ObjectSpecError: names the file (and the field)
        raise UsageError(flag, str(exc)) from None
    return name_or_path


def _check_run_args(args: argparse.Namespace) -> None:
    """Every `twin run` mistake that can be seen before a trial starts: one UsageError naming the flag."""
    controller = args.controller or ("demo" if args.backend == "sim" else "replay")
    check_controller_args(args, controller)
    _existing_file(args.trial, "--trial", "trial file")
    if args.backend == "sim" and controller == "replay" and args.trial is None:
        raise UsageError("--trial", "--controller replay needs a trial file to replay (--trial FILE.h5)")
    if args.backend == "real":
        if args.config is None:
            raise UsageError("--config", "the real backend needs a config TOML with [can] interface/channel "
                                         "(the default would be pcan on PCAN_USBBUS1) and [xela] host/port, see "
                                         f"'Running the real hand' in the README; {EMULATOR_HINT}")
        _existing_file(args.config, "--config", "backend config file")
    if args.backend != "sim":
        for flag, given in (("--object", args.object), ("--orientation", args.orientation),
                            ("--transducer", args.transducer), ("--gui", args.gui)):
            if given is not None and given is not False:  # (--orientation 0 is given)
                raise UsageError(flag, f"applies to --backend sim only (the {args.backend} backend has "
                                       "its own object and sensors)")
    if args.object:
        args.object = object_arg(args.object, "--object")
    if args.transducer:
        from twin.assets import find_config

        try:
            args.transducer = find_config("calibration", args.transducer)
        except FileNotFoundError as exc:
            raise UsageError("--transducer", str(exc)) from None
    if args.video is not None and args.video.suffix.lower() != ".mp4":
        raise UsageError("--video", f"{args.video}: expected an .mp4 file name")


def cmd_run(args: argparse.Namespace) -> int:
    _check_run_args(args)
    demo = None
    if args.demo_config:
        from twin.config import config_to_dict

        demo = config_to_dict(load_demo_config_arg(args.demo_config, args.controller or "demo", "run"))
    from twin.core.trial import write_trial

    ticks = args.ticks
    if args.backend == "sim":
        from twin.orchestrate.tasks import run_sim_trial
        from twin.sim.config import SceneConfig

        obj = args.object or SceneConfig().object
        orient = args.orientation if args.orientation is not None else SceneConfig().yaw_deg
        opts = {"backend": {"gui": bool(args.gui), "transducer": str(args.transducer or "")}, "checkpoint": args.checkpoint, "trial": args.trial,
                "closed_loop_ratio": args.closed_loop_ratio}
        if demo is not None:
            opts["demo"] = demo
        trial = run_sim_trial(obj, orient, args.seed, args.controller or "demo", ticks=ticks or 630,
                              evaluate=not args.no_eval, options=opts, progress=True)
        out = args.out or DEFAULT_TRIAL_DIR / f"run_sim_{obj}_{int(orient):03d}deg_s{args.seed:04d}.h5"
    else:
        from twin.backends import make_backend
        from twin.control.loop import run_episode
        from twin.orchestrate.tasks import make_controller

        src = args.trial or _latest_sim_trial()
        if args.backend == "replay":
            if src is None:
                raise UsageError("--trial", f"no trial to replay (none in {DEFAULT_TRIAL_DIR}/): pass --trial FILE.h5 "
                                            "or run `twin run --backend sim` first")
            backend = make_backend("replay", trial=src)
        else:
            backend = make_backend("real", config=args.config)
        ctrl_name = args.controller or ("replay" if src is not None else "hold")
        if ctrl_name == "replay" and src is None:
            raise UsageError("--trial", f"--controller replay needs a trial file to replay (none in "
                                        f"{DEFAULT_TRIAL_DIR}/): pass --trial FILE.h5")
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
    A task carries it as ``options["demo"] = config_to_dict(...)``. Mistakes raise :class:`UsageError`."""
    from twin.config import ConfigError, load_config
    from twin.control.demo import DemoConfig

    if controller not in ("demo", "dagger"):
        raise UsageError("--demo-config", f"applies to --controller demo or dagger, not {controller!r}")
    _existing_file(path, "--demo-config", "demonstrator config file")
    try:
        return load_config(DemoConfig, path)
    except ConfigError as exc:
        raise UsageError("--demo-config", str(exc)) from None


def _latest_sim_trial() -> Path | None:
    cands = sorted(DEFAULT_TRIAL_DIR.glob("run_sim_*.h5"), key=lambda p: p.stat().st_mtime)
    return cands[-1] if cands else None


def _replay_candidates(folder: Path) -> list:
    """The trial files under ``folder`` as open-loop replay candidates (their objects' kind and size)."""
    from twin.control.replay import ReplayCandidate
    from twin.data.dataset import find_trials
    from twin.core.trial import read_meta
    from twin.sim.objects import load_object_spec, object_source

    if not folder.is_dir():
        raise UsageError("--replay-from", f"{folder}: no such folder")
    out = []
    for path in find_trials(folder):
        m = read_meta(path)
        with object_source(m.object, m.extra.get("object_toml", "")) as obj:
            spec = load_object_spec(obj)
        ok = m.success.get("success") if m.success else None
        out.append(ReplayCandidate(path=path, object=m.object, long=spec.long, size_m=tuple(spec.size_m),
                                   orientation_deg=float(m.orientation_deg), seed=int(m.seed),
                                   success=None if ok is None else bool(ok)))
    return out


def cmd_eval(args: argparse.Namespace) -> int:
    if (args.controller == "replay") != (args.replay_from is not None):
        raise UsageError("--replay-from", "open-loop replay needs training trials to choose from (--controller "
                                          "replay --replay-from DIR), and only replay takes them")
    check_controller_args(args, args.controller)
    replay_pool = _replay_candidates(args.replay_from) if args.replay_from else None
    plan: dict[str, tuple[float, ...] | None] = {}  # object -> orientations (None: long ones all, short one pose)
    if args.table:
        if args.objects or args.orientations:
            raise UsageError("--table", f"Table {args.table} fixes the objects and orientations; drop "
                                        "--objects/--orientations")
        conditions, per_condition = PAPER_TABLES[args.table]
        plan = dict(conditions)
        args.seeds = args.seeds or per_condition
    objects = [object_arg(o, "--objects") for o in plan or args.objects or TRAINED_OBJECTS]
    orientations = args.orientations or list(PAPER_ORIENTATIONS_DEG)
    args.seeds = args.seeds or 5
    from twin.control.evaluate import EvalRecord, success_table, table_markdown, write_tables
    from twin.orchestrate.collect import collect
    from twin.core.trial import read_meta
    from twin.sim.objects import load_object_spec

    opts = {"closed_loop_ratio": args.closed_loop_ratio}
    if args.checkpoint:
        opts["checkpoint"] = str(args.checkpoint)
    if args.ticks:
        opts["ticks"] = args.ticks
    if args.attempts > 1:
        if args.controller != "demo":
            raise UsageError("--attempts", f"a search needs --controller demo, got {args.controller!r}")
        opts["attempts"] = args.attempts
    demo = load_demo_config_arg(args.demo_config, args.controller, "eval") if args.demo_config else None
    if demo is not None:
        from twin.config import config_to_dict

        opts["demo"] = config_to_dict(demo)
    tasks = []
    yaw_columns: dict[str, bool] = {}
    for obj in objects:
        spec = load_object_spec(obj)  # a bad name or object file: one error naming it, before any trial runs
        label, text = object_entry(obj)
        if label in yaw_columns:
            raise UsageError("--objects", f"{obj!r} gives the label {label!r} twice (rename the file)")
        yaw_columns[label] = spec.long
        given = plan.get(obj)
        orients = list(given) if given else (orientations if spec.long else [SHORT_POSE_DEG])
        if given:
            yaw_columns[label] = True  # a table's orientations are columns, short objects' too (Table V)
        for o in orients:
            task_opts = dict(opts)
            if replay_pool is not None:
                from twin.control.replay import most_similar_trial

                try:
                    task_opts["trial"] = str(most_similar_trial(spec.long, spec.size_m, float(o), replay_pool).path)
                except ValueError as exc:
                    raise UsageError("--replay-from", f"{args.replay_from}: {exc} for {label}") from None
            for s in range(args.first_seed, args.first_seed + args.seeds):
                tasks.append(TrialTask(object=label, orientation_deg=float(o), seed=s, controller=args.controller,
                                       options=dict(task_opts), object_toml=text))
    if demo is not None:
        from twin.config import save_config

        save_config(demo, args.out / "demo_config.toml")
    trial_dir = args.out / "trials"
    report = collect(tasks, trial_dir, workers=args.workers, ray_address=args.ray, progress=True)
    records, first = [], []
    for t in tasks:
        p = trial_dir / t.filename()
        orient = t.orientation_deg if yaw_columns[t.object] else None
        if not p.exists():  # a trial whose soft object diverged is a failure, not left out
            if report.failed.get(t.filename(), "").startswith("SimulationDiverged"):
                records.append(EvalRecord(args.controller, t.object, orient, False))
                first.append(records[-1])
            continue
        m = read_meta(p)
        records.append(EvalRecord(args.controller, t.object, orient, bool(m.success.get("success", False))))
        tries = m.extra.get("demo_attempts")
        first.append(EvalRecord(args.controller, t.object, orient,
                                bool(tries[0]["success"]) if tries else records[-1].success))
    tables = [("", records)]
    if args.attempts > 1:
        tables = [("first try", first), (f"search, up to {args.attempts} attempts", records)]
    for i, (what, recs) in enumerate(tables):
        stem = f"success_{args.controller}" + ("_first_try" if what == "first try" else "")
        csv_path, md_path = write_tables(recs, args.out, stem=stem)
        header, rows = success_table(recs)
        if what:
            print(f"{what}:")
        print(table_markdown(header, rows))
        print(f"wrote {csv_path} and {md_path}")
    print(report.format())
    return 0


def _parse_options(items: list[str]) -> dict:
    out = {}
    for it in items:
        k, sep, v = it.partition("=")
        if not sep or not k:
            raise UsageError("--option", f"expected KEY=VALUE, got {it!r}")
        try:
            out[k] = json.loads(v)
        except json.JSONDecodeError:
            out[k] = v
    return out


def build_plan(args: argparse.Namespace):
    options = _parse_options(args.option)
    if args.demo_config:
        from twin.config import config_to_dict

        options["demo"] = config_to_dict(load_demo_config_arg(args.demo_config, args.controller, "collect"))
    if args.paper:
        if args.objects or args.orientations or args.seeds or args.seed_list:
            raise UsageError("--paper", "fixes objects, orientations and seeds; drop those options")
        return paper_plan(controller=args.controller, options=options)
    if not args.objects:
        raise UsageError("--objects", "give --objects NAME|FILE.toml ... or --paper")
    from twin.sim.objects import is_object_path

    # a bad object file: one error naming it and the field, before any trial runs
    # (plain names are the runner's business: --runner may know others)
    args.objects = [object_arg(o, "--objects") if is_object_path(o) else o for o in args.objects]
    seeds = args.seed_list if args.seed_list else (args.seeds if args.seeds else 1)
    return plan_tasks(args.objects, args.orientations or [90.0], seeds, controller=args.controller, options=options)


def run_collect(args: argparse.Namespace) -> int:
    from twin.orchestrate.collect import DEFAULT_RUNNER, CollectError, collect

    try:
        tasks = build_plan(args)
    except ValueError as exc:
        print(f"twin collect: {exc}", file=sys.stderr)
        return 2
    if args.dry_run:
        for t in tasks:
            print(t.filename())
        print(f"{len(tasks)} trials", file=sys.stderr)
        return 0
    config = {"argv": sys.argv[1:], "paper": bool(args.paper)}
    try:
        report = collect(tasks, args.out, runner=args.runner or DEFAULT_RUNNER, workers=args.workers,
                         ray_address=args.ray, progress=not args.no_progress,
                         max_tasks_per_child=args.max_tasks_per_child, config=config)
    except CollectError as exc:
        print(f"twin collect: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(report.to_dict(), indent=1, default=str))
    else:
        print(report.format())
    return 0 if report.ok else 1
