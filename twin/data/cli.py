"""`twin collect` (parallel, resumable trial collection), `twin export` (LeRobot v3.0) and `twin import`
(real ROS bags -> trial files)."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from twin.cli import UsageError, number_in


_ORIENTATION = number_in(float, 0.0, 180.0, unit="deg, the object's yaw")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("collect", help="run many trials (processes or Ray) into trial files, resumably",
                       description="Run trials into OUT (one HDF5 file each). Re-running the same command "
                                   "resumes: finished files are verified and skipped.")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (trial files, collect.toml, report)")
    p.add_argument("--paper", action="store_true",
                   help="the paper's 240-trial plan (4 objects x 60; long ones at 45/90/135 deg)")
    p.add_argument("--objects", nargs="+", metavar="NAME|FILE.toml",
                   help="shipped objects (e.g. corrugated_box sponge) or object files (objects/*.toml format)")
    p.add_argument("--orientations", nargs="+", type=_ORIENTATION, metavar="DEG", default=None,
                   help="initial object orientations, 0..180 deg (default 90)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--seeds", type=number_in(int, 1), metavar="N",
                   help="seeds 0..N-1 per object x orientation, N >= 1 (default 1)")
    g.add_argument("--seed-list", nargs="+", type=number_in(int, 0), metavar="S", help="explicit seeds, >= 0")
    p.add_argument("--controller", default="demo", help="controller name passed to the runner (default demo)")
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                   help="runner option (value parsed as JSON if possible), repeatable; part of the file name")
    p.add_argument("--demo-config", type=Path, default=None, metavar="TOML",
                   help="demonstrator settings (DemoConfig fields) for --controller demo")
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

    e = sub.add_parser("export", help="export trial files (LeRobot v3.0 dataset)")
    e.add_argument("--lerobot", required=True, metavar="DIR", help="write a LeRobot v3.0 dataset to DIR")
    e.add_argument("sources", nargs="+", metavar="TRIAL_SOURCES", help="trial files, folders or glob patterns")
    e.add_argument("--tactile", choices=("raw", "tokens"), default="raw",
                   help="observation.tactile as 1104 raw counts (default) or the 912 token vector")
    e.add_argument("--task", default=None, metavar="TEMPLATE",
                   help="task text template ({object}, {object_words}, {orientation_deg}, {domain})")
    e.add_argument("--only-success", action="store_true", help="drop trials the evaluator marked unsuccessful")
    e.add_argument("--overwrite", action="store_true", help="replace DIR if it exists")
    e.add_argument("--no-progress", action="store_true")
    e.set_defaults(func=run_export)

    i = sub.add_parser("import", help="convert real Allegro + uSkin ROS bags (ROS1 .bag, ROS2 dir/.mcap/.db3) "
                                      "into trial files",
                       description="Convert each bag into OUT/<bag name>.h5 (domain real), resampled onto one "
                                   "clock (default 20 Hz). Needs the 'rosbags' package (pip install 'twin[ros]').")
    i.add_argument("--rosbag", nargs="+", required=True, metavar="BAG", help="ROS1 .bag files, ROS2 bag folders, "
                                                                            ".mcap or .db3 files")
    i.add_argument("--out", required=True, metavar="DIR", help="output folder for the trial files")
    i.add_argument("--joint-topic", default="", metavar="T",
                   help="follower sensor_msgs/JointState topic (default: allegroHand[_N]/joint_states)")
    i.add_argument("--cmd-topic", default="", metavar="T",
                   help="leader sensor_msgs/JointState topic (default: allegroHand[_N]/joint_cmd if present, "
                        "else leader = follower)")
    i.add_argument("--tactile-topic", default="", metavar="T",
                   help="xela SensStream / XTaxelSensorArray topic (default: /xServTopic or /x_taxel_ah)")
    i.add_argument("--rate-hz", type=number_in(float, 0.0, 1000.0, lo_open=True, unit="Hz"), default=20.0,
                   help="output clock in Hz, > 0 (default 20, the paper's rate)")
    i.add_argument("--stale-gap-s", type=float, default=0.1, help=argparse.SUPPRESS)
    i.add_argument("--object", default="", metavar="NAME", help="object name stored in the trial")
    i.add_argument("--orientation", type=_ORIENTATION, default=float("nan"), metavar="DEG",
                   help="initial object orientation in deg stored in the trial")
    i.add_argument("--overwrite", action="store_true", help="replace existing trial files")
    i.add_argument("--no-progress", action="store_true")
    i.set_defaults(func=run_import)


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
    from twin.data.collect import paper_plan, plan_tasks

    options = _parse_options(args.option)
    if args.demo_config:
        from twin.config import config_to_dict
        from twin.control.cli import load_demo_config_arg

        options["demo"] = config_to_dict(load_demo_config_arg(args.demo_config, args.controller, "collect"))
    if args.paper:
        if args.objects or args.orientations or args.seeds or args.seed_list:
            raise UsageError("--paper", "fixes objects, orientations and seeds; drop those options")
        return paper_plan(controller=args.controller, options=options)
    if not args.objects:
        raise UsageError("--objects", "give --objects NAME|FILE.toml ... or --paper")
    from twin.control.cli import object_arg
    from twin.sim.objects import is_object_path

    # a bad object file: one error naming it and the field, before any trial runs
    # (plain names are the runner's business: --runner may know others)
    args.objects = [object_arg(o, "--objects") if is_object_path(o) else o for o in args.objects]
    seeds = args.seed_list if args.seed_list else (args.seeds if args.seeds else 1)
    return plan_tasks(args.objects, args.orientations or [90.0], seeds, controller=args.controller, options=options)


def run_collect(args: argparse.Namespace) -> int:
    from twin.data.collect import DEFAULT_RUNNER, CollectError, collect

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


def _check_sources(sources: list[str], flag: str) -> None:
    """Each of ``sources`` is an existing file or folder, or a glob that matches something."""
    import glob

    for src in sources:
        if not Path(src).exists() and not glob.glob(src):
            raise UsageError(flag, f"{src}: no such file, folder or glob match")


def run_export(args: argparse.Namespace) -> int:
    _check_sources(args.sources, "TRIAL_SOURCES")
    from twin.data.lerobot import DEFAULT_TASK, ExportError, export_lerobot
    from twin.core.trial import TrialError

    try:
        info = export_lerobot(args.sources, args.lerobot, tactile=args.tactile, task_template=args.task or DEFAULT_TASK,
                              overwrite=args.overwrite, only_success=args.only_success,
                              progress=not args.no_progress)
    except (ExportError, TrialError, FileNotFoundError) as exc:
        print(f"twin export: {exc}", file=sys.stderr)
        return 2
    print(f"wrote LeRobot {info['codebase_version']} dataset {args.lerobot}: {info['total_episodes']} episodes, "
          f"{info['total_frames']} frames at {info['fps']} fps")
    return 0


def run_import(args: argparse.Namespace) -> int:
    _check_sources(args.rosbag, "--rosbag")
    from twin.data.rosbag import RosbagImportConfig, RosbagImportError, import_rosbags
    from twin.core.trial import read_meta

    cfg = RosbagImportConfig(joint_topic=args.joint_topic, cmd_topic=args.cmd_topic,
                             tactile_topic=args.tactile_topic, rate_hz=args.rate_hz,
                             stale_gap_s=args.stale_gap_s, object=args.object, orientation_deg=args.orientation)
    try:
        cfg.validate()
        paths = import_rosbags(args.rosbag, args.out, cfg, overwrite=args.overwrite,
                               progress=not args.no_progress)
    except (RosbagImportError, ValueError, FileNotFoundError) as exc:
        print(f"twin import: {exc}", file=sys.stderr)
        return 2
    for p in paths:
        extra = read_meta(p).extra
        notes = []
        if extra.get("leader_is_follower"):
            notes.append(f"leader = {extra.get('leader_source')}")
        for role, g in extra.get("stale", {}).items():
            notes.append(f"{role}: {g['n_gaps']} gap(s) > {extra.get('stale_gap_s')} s, max {g['max_gap_s']} s")
        print(f"{p}" + (f"  [{'; '.join(notes)}]" if notes else ""))
    print(f"imported {len(paths)} bag(s) into {args.out}", file=sys.stderr)
    return 0
