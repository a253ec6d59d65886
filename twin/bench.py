"""`twin bench [--json] [--only SECTION ...] [--compare OLD.json]`: speed, as ratios measured in one run.

Sections are contributed by the packages (``BENCH_SECTIONS``): each is a function
``bench(quick: bool) -> dict`` returning named numbers; ratios are computed inside a section
from timings taken in the same run, so they compare like with like on this machine.
"""
from __future__ import annotations

import argparse
import importlib
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

from twin.cli import UsageError
from twin.stdio import redirect_fd

BENCH_SECTIONS = {
    "sim": "twin.sim.bench:bench",            # ms per tick, real-time factor, physics-only cost
    "tactile": "twin.tactile.bench:bench",    # emulation cost per sample vs physics
    "collect": "twin.orchestrate.bench:bench",  # trials per hour, 1 vs 2 workers
    "render": "twin.render.bench:bench",      # frames per second, 1 vs 2 workers
    "learn": "twin.learn.bench:bench",        # training step time, old vs fused (fp32, bf16), inference latency
}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="benchmarks (ratios measured in the same run)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--only", nargs="*", choices=sorted(BENCH_SECTIONS), help="sections to run")
    p.add_argument("--quick", action="store_true", help="fewer repetitions")
    p.add_argument("--compare", type=Path, default=None, metavar="OLD.json",
                   help="also print each number's change against a saved `twin bench --json` run "
                        "(to stderr with --json)")
    p.set_defaults(func=run)


def load_results(path: Path) -> dict[str, dict]:
    """A saved `twin bench --json` run: {section: {name: value}}; ValueError naming the file otherwise."""
    try:
        data = json.loads(Path(path).read_text())
    except OSError as exc:
        raise UsageError("--compare", f"{path}: cannot read ({exc.strerror or exc})") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise UsageError("--compare", f"{path}: not JSON ({exc})") from None
    if not isinstance(data, dict) or not all(isinstance(v, dict) for v in data.values()):
        raise UsageError("--compare", f"{path}: expected the JSON object of `twin bench --json` "
                                      "({section: {name: value}})")
    return data


def _numbers(section: dict, prefix: str = "") -> dict[str, float]:
    """The finite numbers of a section, nested dicts flattened to dotted names (flags and text left out)."""
    out: dict[str, float] = {}
    for k, v in section.items():
        if isinstance(v, dict):
            out.update(_numbers(v, f"{prefix}{k}."))
        elif isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
            out[f"{prefix}{k}"] = float(v)
    return out


def compare_results(old: dict[str, dict], new: dict[str, dict]) -> list[tuple[str, str, float, float, float | None]]:
    """Rows (section, name, old, new, new / old) for every number both runs have (ratio None where old
    is 0), in the new run's order; sections or names only one run has are left out."""
    rows = []
    for sec, res in new.items():
        before = _numbers(old.get(sec, {}))
        for name, v in _numbers(res).items():
            if name in before and name != "section_wall_s":
                o = before[name]
                rows.append((sec, name, o, v, v / o if o != 0 else None))
    return rows


def format_comparison(rows: list[tuple[str, str, float, float, float | None]], old_name: str) -> str:
    """A text table of ``compare_results`` rows: old, new, and the change as new / old."""
    lines = [f"== compared with {old_name} (change = new / old)"]
    for sec, name, o, v, r in rows:
        change = "   n/a" if r is None else f"{r:6.2f}x"
        lines.append(f"  {sec + '.' + name:<56} {o:>12.4g} {v:>12.4g} {change}")
    if not rows:
        lines.append("  (no number in common)")
    return "\n".join(lines)


def _load(target: str):
    mod, _, fn = target.partition(":")
    try:
        return getattr(importlib.import_module(mod), fn)
    except ModuleNotFoundError as exc:
        if exc.name and exc.name.startswith("twin"):
            return None
        raise


def run(args: argparse.Namespace) -> int:
    old = load_results(args.compare) if args.compare else None  # a bad file: one line before any timing
    if not args.json:
        results = _collect(args)
    else:
        # --json: stdout carries only the JSON object; whatever the sections (or C libraries) print goes to stderr
        with redirect_fd(1, 2):
            results = _collect(args)
        print(json.dumps(results, indent=2), flush=True)
    if old is not None:
        print(format_comparison(compare_results(old, results), str(args.compare)),
              file=sys.stderr if args.json else sys.stdout)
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
