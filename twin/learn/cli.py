"""`twin train` and `twin analyze`."""
from __future__ import annotations

import argparse
import json
import sys


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train the ViT-LSTM / an ablation on mixed real + sim trials")
    p.add_argument("--config", required=True, help="training/<name>.toml")
    p.add_argument("--out", default=None, help="output directory (overrides out_dir)")
    p.add_argument("--device", default=None, help="auto | cpu | cuda[:N] (overrides optim.device)")
    p.add_argument("--steps", type=int, default=None, help="optimiser steps (overrides optim.steps)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_train)

    a = sub.add_parser("analyze", help="attention per finger and PCA of the LSTM state (PNG)")
    a.add_argument("--checkpoint", default=None, help="a .pt from twin train (model.json, normalizer.json beside it)")
    a.add_argument("trials", nargs="*", help="trial files, directories or globs")
    a.add_argument("--curves", nargs="+", default=None, metavar="RUN_DIR",
                   help="plot training/validation loss curves of these twin train runs (loss_curves.png)")
    a.add_argument("--out", required=True, help="output directory for the figures")
    a.add_argument("--device", default="cpu")
    a.add_argument("--max-attention-plots", type=int, default=12)
    a.set_defaults(func=_analyze)


def _train(args: argparse.Namespace) -> int:
    from twin.config import ConfigError
    from twin.learn.train import load_train_config, train

    try:
        cfg = load_train_config(args.config)
    except ConfigError as exc:
        print(f"twin train: {exc}", file=sys.stderr)
        return 2
    try:
        res = train(cfg, out_dir=args.out, device=args.device, steps=args.steps, resume=args.resume,
                    progress=not args.no_progress)
    except (FileNotFoundError, FileExistsError, ValueError) as exc:
        print(f"twin train: {exc}", file=sys.stderr)
        return 2
    print(json.dumps({"out_dir": str(res.out_dir), "last": str(res.last), "best": str(res.best), "step": res.step,
                      "parameters": res.parameters["total"], "val": res.val}, indent=1))
    return 0


def _analyze(args: argparse.Namespace) -> int:
    from pathlib import Path

    from twin.learn.analysis import analyze, plot_loss_curves

    if args.curves:
        curves = plot_loss_curves(args.curves, Path(args.out) / "loss_curves.png")
        print(json.dumps({name: {"last_train": c["train"][-1] if c["train"] else None,
                                 "last_val": c["val"][-1] if c["val"] else None, "steps": c["steps"][-1:]}
                          for name, c in curves.items()}, indent=1))
        if not args.checkpoint:
            return 0
    if not args.checkpoint or not args.trials:
        print("twin analyze: needs --checkpoint and trial files (or --curves RUN_DIR...)", file=sys.stderr)
        return 2
    try:
        s = analyze(args.checkpoint, args.trials, args.out, device=args.device,
                    max_attention_plots=args.max_attention_plots)
    except (FileNotFoundError, ValueError) as exc:
        print(f"twin analyze: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(s, indent=1))
    return 0
