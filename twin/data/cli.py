"""`twin export` (LeRobot v3.0) and `twin import` (real ROS bags -> trial files)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from twin.cli import UsageError, number_in


_ORIENTATION = number_in(float, 0.0, 180.0, unit="deg, the object's yaw")


def register(sub: argparse._SubParsersAction) -> None:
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
