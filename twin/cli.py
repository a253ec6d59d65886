"""`twin <verb>`: one command for the whole toolkit.

Each verb lives with its package and registers itself through a ``register(subparsers)``
function (listed in ``VERB_MODULES``); the heavy imports happen only when a verb runs.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys

VERB_MODULES = [
    "twin.hand.cli",      # info
    "twin.tactile.cli",   # calibrate
    "twin.control.cli",   # run, eval
    "twin.data.cli",      # collect, export, import
    "twin.render.cli",    # render
    "twin.learn.cli",     # train, analyze
    "twin.bench",         # bench
]


def build_parser() -> argparse.ArgumentParser:
    from twin import __version__

    ap = argparse.ArgumentParser(prog="twin", description="PyBullet digital twin of the Allegro Hand v4 + XELA uSkin")
    ap.add_argument("--version", action="version", version=f"twin {__version__}")
    sub = ap.add_subparsers(dest="verb", metavar="<verb>")
    for mod in VERB_MODULES:
        try:
            m = importlib.import_module(mod)
        except ModuleNotFoundError as exc:
            if exc.name and exc.name.startswith("twin"):
                continue  # that part of the toolkit is not installed/built
            raise
        m.register(sub)
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    if not getattr(args, "func", None):
        ap.print_help()
        return 0
    try:
        rc = args.func(args)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # our own errors name the file/field: one line, no traceback
        if os.environ.get("TWIN_DEBUG") or not _is_user_error(exc):
            raise
        print(f"twin {args.verb}: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 2
    return int(rc or 0)


def _is_user_error(exc: BaseException) -> bool:
    """Errors raised by twin about bad input or missing hardware (set TWIN_DEBUG=1 for tracebacks)."""
    return isinstance(exc, FileNotFoundError) or type(exc).__module__.startswith("twin.")


if __name__ == "__main__":
    sys.exit(main())
