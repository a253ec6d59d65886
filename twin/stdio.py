"""C-level output control: point file descriptor 1 or 2 elsewhere for a while, and let PyBullet be
imported without its build banner.

PyBullet (and its EGL plugin, and its loaders) write with C ``printf``/``fprintf``, past Python's
``sys.stdout``/``sys.stderr``; only redirecting the file descriptors silences or moves them.

* :func:`redirect_fd` -- ``with redirect_fd(1, 2):`` sends C writes to stdout to stderr meanwhile
  (``twin render --json`` keeps stdout for its JSON); ``redirect_fd(2, os.devnull)`` drops them.
* :func:`quiet_pybullet_import` -- every later ``import pybullet`` of this process drops the
  ``pybullet build time: ...`` banner, unless ``TWIN_VERBOSE=1``, wherever it happens (a one-shot import hook; ``import twin`` installs it, so spawned worker
  processes are quiet too).
"""
from __future__ import annotations

import contextlib
import importlib.abc
import importlib.machinery
import os
import sys
from collections.abc import Iterator
from types import ModuleType

_STREAMS = {1: "stdout", 2: "stderr"}


def verbose() -> bool:
    """``TWIN_VERBOSE`` is set to something other than ``""``/``0``: show what libraries print."""
    return os.environ.get("TWIN_VERBOSE", "") not in ("", "0")


def _flush_c_stdio() -> None:
    try:
        import ctypes

        ctypes.CDLL(None).fflush(None)  # C stdio buffers written while redirected go where they were meant
    except (OSError, AttributeError):  # pragma: no cover - no libc (not on our platforms)
        pass


@contextlib.contextmanager
def redirect_fd(fd: int, target: int | str) -> Iterator[None]:
    """Point file descriptor ``fd`` (1 = stdout, 2 = stderr) at ``target`` (another descriptor, or a
    path such as ``os.devnull``) until the block ends; C-level writes included. Does nothing when the
    Python stream of ``fd`` has no real descriptor (pytest's capture, an embedding host)."""
    stream = getattr(sys, _STREAMS.get(fd, ""), None)
    try:
        if stream is None or stream.fileno() != fd:
            raise ValueError
    except (AttributeError, OSError, ValueError):
        yield
        return
    stream.flush()
    saved = os.dup(fd)
    opened = os.open(target, os.O_WRONLY) if isinstance(target, str) else None
    try:
        os.dup2(opened if opened is not None else target, fd)
        yield
    finally:
        _flush_c_stdio()
        with contextlib.suppress(ValueError, OSError):
            stream.flush()
        os.dup2(saved, fd)
        os.close(saved)
        if opened is not None:
            os.close(opened)


class _QuietLoader(importlib.abc.Loader):
    """Wraps the loader of the pybullet extension: its C init (which prints the banner) runs silenced."""

    def __init__(self, inner: importlib.abc.Loader) -> None:
        self.inner = inner

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> ModuleType | None:
        with redirect_fd(1, os.devnull), redirect_fd(2, os.devnull):
            return self.inner.create_module(spec)

    def exec_module(self, module: ModuleType) -> None:
        with redirect_fd(1, os.devnull), redirect_fd(2, os.devnull):
            self.inner.exec_module(module)


class _QuietPybulletFinder(importlib.abc.MetaPathFinder):
    """Finds ``pybullet`` with the regular finders once, and hands back its spec with a silencing loader."""

    def find_spec(self, fullname: str, path=None, target=None) -> importlib.machinery.ModuleSpec | None:
        if fullname != "pybullet":
            return None
        with contextlib.suppress(ValueError):
            sys.meta_path.remove(self)  # one shot: the real finders answer from here on
        if verbose():
            return None
        for finder in sys.meta_path:
            find = getattr(finder, "find_spec", None)
            spec = find(fullname, path, target) if find else None
            if spec is not None:
                if spec.loader is not None and hasattr(spec.loader, "create_module"):
                    spec.loader = _QuietLoader(spec.loader)
                return spec
        return None


def quiet_pybullet_import() -> None:
    """Make the next ``import pybullet`` of this process drop its build banner (unless ``TWIN_VERBOSE=1``
    then); nothing to do when it is already imported."""
    if "pybullet" in sys.modules or any(isinstance(f, _QuietPybulletFinder) for f in sys.meta_path):
        return
    sys.meta_path.insert(0, _QuietPybulletFinder())


