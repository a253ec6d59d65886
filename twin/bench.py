"""`twin bench [--json] [--only SECTION ...]`: speed, as ratios measured in one run.

Sections are contributed by the packages (``BENCH_SECTIONS``): each is a function
``bench(quick: bool) -> dict`` returning named numbers; ratios are computed inside a section
from timings taken in the same run, so they compare like with like on this machine.
"""
from __future__ import annotations

import argparse
import importlib
import json
import sys
import time

from twin.stdio import redirect_fd

BENCH_SECTIONS = {
    "sim": "twin.sim.bench:bench",            # ms per tick, real-time factor, physics-only cost
    "tactile": "twin.tactile.bench:bench",    # emulation cost per sample vs physics
    "collect": "twin.data.bench:bench",       # trials per hour, 1 vs 2 workers
    "render": "twin.render.bench:bench",      # frames per second, 1 vs 2 workers
    "learn": "twin.learn.bench:bench",        # training step time, old vs fused (fp32, bf16), inference latency
}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="benchmarks (ratios measured in the same run)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--only", nargs="*", choices=sorted(BENCH_SECTIONS), help="sections to run")
    p.add_argument("--quick", action="store_true", help="fewer repetitions")
    p.set_defaults(func=run)


def _load(target: str):
    mod, _, fn = target.partition(":")
    try:
        return getattr(importlib.import_module(mod), fn)
    except ModuleNotFoundError as exc:
        if exc.name and exc.name.startswith("twin"):
            return None
        raise


def run(args: argparse.Namespace) -> int:
    if not args.json:
        return _run(args)
    # --json: stdout carries only the JSON object; whatever the sections (or C libraries) print goes to stderr
    with redirect_fd(1, 2):
        results = _collect(args)
    print(json.dumps(results, indent=2))
    return 0


def _run(args: argparse.Namespace) -> int:
    _collect(args)
    return 0


def _collect(args: argparse.Namespace) -> dict[str, dict]:
    results: dict[str, dict] = {}
    for name in args.only or list(BENCH_SECTIONS):
        fn = _load(BENCH_SECTIONS[name])
        if fn is None:
            continue
        t0 = time.perf_counter()
        if not args.json:
            print(f"[bench] {name} ...", file=sys.stderr, flush=True)
        res = fn(quick=args.quick)
        res["section_wall_s"] = round(time.perf_counter() - t0, 2)
        results[name] = res
        if not args.json:
            print(f"== {name}")
            for k, v in res.items():
                print(f"  {k:<40} {v}")
    return results
