"""`twin <verb>`: one command for the whole toolkit.

Each verb lives with its package and registers itself through a ``register(subparsers)``
function (listed in ``VERB_MODULES``); the heavy imports happen only when a verb runs.

Usage errors, whoever finds them, are one line on stderr and exit status 2:

* argparse's own (unknown flag, bad choice, a value that fails a ``type=`` such as
  :func:`number_in`): ``twin run: --orientation: expected a number in 0..180 (deg), got 999``;
* a verb's own checks raise :class:`UsageError` (``flag``, ``message``), printed the same way;
* twin's own errors about bad input files or missing hardware (a ``twin.*`` exception or
  FileNotFoundError): ``twin VERB: ErrorType: message``.

``TWIN_DEBUG=1`` shows the traceback of the last kind; ``TWIN_VERBOSE=1`` lets PyBullet print its
build banner (``import twin`` silences it: :func:`twin.stdio.quiet_pybullet_import`).
"""
from __future__ import annotations

import argparse
import importlib
import math
import os
import sys
from collections.abc import Callable

VERB_MODULES = [
    "twin.hand.cli",      # info
    "twin.tactile.cli",   # calibrate
    "twin.orchestrate.cli",  # run, eval, collect
    "twin.data.cli",      # export, import
    "twin.render.cli",    # render
    "twin.learn.cli",     # train, analyze
    "twin.bench",         # bench
]


class UsageError(Exception):
    """A bad command-line argument, found by a verb: ``twin VERB: FLAG: MESSAGE`` on stderr, exit 2.

    ``flag`` names the option or argument (``"--checkpoint"``, ``"TRIAL"``); ``message`` says what is
    expected (and what was given)."""

    def __init__(self, flag: str, message: str) -> None:
        super().__init__(f"{flag}: {message}")
        self.flag, self.message = flag, message


class TwinArgumentParser(argparse.ArgumentParser):
    """argparse with one-line errors (``twin run: --seed: invalid int value: 'x' (twin run -h ...)``)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        if message.startswith("argument "):
            message = message[len("argument "):]
        self.exit(2, f"{self.prog}: {message} (`{self.prog} -h` lists the options)\n")


def number_in(kind: type, lo: float | None = None, hi: float | None = None, *, lo_open: bool = False,
              unit: str = "") -> Callable[[str], float]:
    """An argparse ``type=``: ``kind`` (int or float) parsed from the text and checked to lie in
    ``lo..hi`` (either may be None = unbounded; ``lo_open``: above ``lo``, not equal); a finite number
    for floats. The error names the range, e.g. ``expected an integer >= 0, got -1``."""
    what = "an integer" if kind is int else "a number"
    if lo is not None and hi is not None:
        expect = f"{what} in {lo:g}..{hi:g}" if not lo_open else f"{what} > {lo:g} and <= {hi:g}"
    elif lo is not None:
        expect = f"{what} {'>' if lo_open else '>='} {lo:g}"
    elif hi is not None:
        expect = f"{what} <= {hi:g}"
    else:
        expect = what
    expect += f" ({unit})" if unit else ""

    def parse(text: str) -> float:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {expect}, got {text!r}") from None
        if (not math.isfinite(value) or (lo is not None and (value <= lo if lo_open else value < lo))
                or (hi is not None and value > hi)):
            raise argparse.ArgumentTypeError(f"expected {expect}, got {text}")
        return value

    parse.__name__ = kind.__name__  # argparse's own messages name the type
    return parse


def register_configs(sub: argparse._SubParsersAction) -> None:
    """`twin configs [KIND]`: the shipped configs and where they live."""
    p = sub.add_parser("configs", help="list the shipped configs (training, objects, calibration) and where they live",
                       description="Shipped configs are found by name or by path: `--config vit_lstm` and "
                                   "`--config training/vit_lstm.toml` are the same file, also outside the checkout.")
    from twin.assets import CONFIG_KINDS

    p.add_argument("kind", nargs="?", choices=CONFIG_KINDS, help="one kind only")
    p.set_defaults(func=_cmd_configs)


def _cmd_configs(args: argparse.Namespace) -> int:
    from twin.assets import CONFIG_KINDS, asset_dir, list_configs

    for kind in [args.kind] if args.kind else CONFIG_KINDS:
        print(f"{kind:<12} {asset_dir(kind)}")
        print(f"  {' '.join(list_configs(kind))}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The ``twin`` parser with every installed verb registered."""
    from twin import __version__

    ap = TwinArgumentParser(prog="twin", description="PyBullet digital twin of the Allegro Hand v4 + XELA uSkin")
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
    register_configs(sub)
    return ap


def main(argv: list[str] | None = None) -> int:
    """Run ``twin ARGV``; returns the exit status (2 for usage errors, one line on stderr)."""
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
    except UsageError as exc:
        print(f"twin {args.verb}: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # our own errors name the file/field: one line, no traceback
        if os.environ.get("TWIN_DEBUG") or not _is_user_error(exc):
            raise
        print(f"twin {args.verb}: {type(exc).__name__}: {_one_line(exc)}", file=sys.stderr)
        return 2
    return int(rc or 0)


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split())


def _is_user_error(exc: BaseException) -> bool:
    """Errors raised by twin about bad input or missing hardware (set TWIN_DEBUG=1 for tracebacks)."""
    return isinstance(exc, FileNotFoundError) or type(exc).__module__.startswith("twin.")


if __name__ == "__main__":  # `python -m twin.cli`: the module proper, so that UsageError is one class
    from twin.cli import main as _main

    sys.exit(_main())
