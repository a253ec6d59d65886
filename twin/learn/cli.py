"""`twin train`, `twin export-policy` and `twin analyze`."""
from __future__ import annotations

import argparse
import json
import sys

from twin.cli import UsageError, number_in


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train the ViT-LSTM / an ablation on mixed real + sim trials")
    p.add_argument("--config", required=True,
                   help="a training config: a shipped name (vit_lstm, lstm_only, ...; `twin configs training`) or a path")
    p.add_argument("--out", default=None, help="output directory (overrides out_dir)")
    p.add_argument("--device", default=None, help="auto | cpu | cuda[:N] (overrides optim.device)")
    p.add_argument("--steps", type=number_in(int, 1), default=None, help="optimiser steps, >= 1 (overrides optim.steps)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    p.add_argument("--until", type=number_in(int, 1), default=None, metavar="STEP",
                   help="stop after this step of the schedule (a chunk; continue later with --resume)")
    p.add_argument("--init", default=None, metavar="CKPT",
                   help="start from this checkpoint's weights, model config and normaliser, with a fresh optimiser "
                        "and schedule (fine-tuning; overrides init_from)")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_train)

    x = sub.add_parser("export-policy", help="a small fp16 copy of a checkpoint to run or ship (policy.pt + sidecars)")
    x.add_argument("checkpoint", help="a .pt from twin train (model.json, normalizer.json, config.toml beside it)")
    x.add_argument("--out", required=True, help="output directory (e.g. policies/my_policy)")
    x.add_argument("--card", action="append", default=[], metavar="KEY=VALUE",
                   help="a fact for card.json (data plan, wall time, machine, ...), repeatable")
    x.set_defaults(func=_export)

    a = sub.add_parser("analyze", help="attention per finger and PCA of the LSTM state (PNG)")
    a.add_argument("--checkpoint", default=None, help="a .pt from twin train (model.json, normalizer.json beside it)")
    a.add_argument("trials", nargs="*", help="trial files, directories or globs")
    a.add_argument("--curves", nargs="+", default=None, metavar="RUN_DIR",
                   help="plot training/validation loss curves of these twin train runs (loss_curves.png)")
    a.add_argument("--out", required=True, help="output directory for the figures")
    a.add_argument("--device", default="cpu")
    a.add_argument("--max-attention-plots", type=number_in(int, 0), default=12)
    a.set_defaults(func=_analyze)


def _train(args: argparse.Namespace) -> int:
    from twin.assets import find_config
    from twin.config import ConfigError

    try:
        path = find_config("training", args.config)
    except FileNotFoundError as exc:
        raise UsageError("--config", str(exc)) from None
    from twin.learn.train import load_train_config, train
    from twin.orchestrate.campaigns import evaluate_in_sim

    try:
        cfg = load_train_config(path)
    except ConfigError as exc:
        raise UsageError("--config", str(exc)) from None
    try:
        res = train(cfg, out_dir=args.out, device=args.device, steps=args.steps, resume=args.resume,
                    progress=not args.no_progress, sim_evaluator=evaluate_in_sim, until=args.until,
                    init_from=args.init)
    except (FileNotFoundError, FileExistsError, ValueError) as exc:
        print(f"twin train: {exc}", file=sys.stderr)
        return 2
    if res.rank == 0:  # one summary per torchrun launch
        print(json.dumps({"out_dir": str(res.out_dir), "last": str(res.last), "best": str(res.best), "step": res.step,
                          "parameters": res.parameters["total"], "val": res.val, "best_success": res.best_success},
                         indent=1))
    return 0


def _export(args: argparse.Namespace) -> int:
    from twin.learn.checkpoint import CheckpointError, export_policy

    card = {}
    for item in args.card:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise UsageError("--card", f"expected KEY=VALUE, got {item!r}")
        card[key] = value
    try:
        path = export_policy(args.checkpoint, args.out, card)
    except CheckpointError as exc:
        print(f"twin export-policy: {exc}", file=sys.stderr)
        return 2
    print(f"{path} ({path.stat().st_size / 1e6:.1f} MB)")
    return 0


def _check_analyze_args(args: argparse.Namespace) -> None:
    """Attention/PCA analysis needs a checkpoint and trials: UsageError naming the missing one."""
    if not args.checkpoint:
        raise UsageError("--checkpoint", "needs a checkpoint (a .pt from `twin train`) and trial files, "
                                         "or --curves RUN_DIR...")
    if not args.trials:
        raise UsageError("TRIALS", "needs trial files, folders or globs to analyse with --checkpoint")


def _analyze(args: argparse.Namespace) -> int:
    from pathlib import Path

    if not args.curves:
        _check_analyze_args(args)
    from twin.learn.analysis import analyze, plot_loss_curves

    if args.curves:
        curves = plot_loss_curves(args.curves, Path(args.out) / "loss_curves.png")
        print(json.dumps({name: {"last_train": c["train"][-1] if c["train"] else None,
                                 "last_val": c["val"][-1] if c["val"] else None, "steps": c["steps"][-1:]}
                          for name, c in curves.items()}, indent=1))
        if not args.checkpoint:
            return 0
    _check_analyze_args(args)
    try:
        s = analyze(args.checkpoint, args.trials, args.out, device=args.device,
                    max_attention_plots=args.max_attention_plots)
    except (FileNotFoundError, ValueError) as exc:
        print(f"twin analyze: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(s, indent=1))
    return 0
