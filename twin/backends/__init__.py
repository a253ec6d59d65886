"""One hand interface (`HandBackend`) for the sim, a replayed trial and the real Allegro + XELA."""
from __future__ import annotations

import os
from pathlib import Path

from twin.backends.base import Contact, HandBackend, Observation, PrivilegedState
from twin.config import load_config

__all__ = ["Contact", "HandBackend", "Observation", "PrivilegedState", "make_backend"]


def make_backend(name: str, **kwargs) -> HandBackend:
    """``sim`` (SimBackendConfig fields as kwargs), ``replay`` (trial=PATH), ``real`` (config=RealConfig|PATH).

    Each backend is imported when it is made: the sim loads PyBullet, the real hand python-can and
    websockets, and importing the interface loads neither."""
    if name == "sim":
        from twin.backends.sim import SimBackend, SimBackendConfig

        spec = kwargs.pop("spec", None)
        cfg = kwargs.pop("config", None) or SimBackendConfig(**kwargs)
        return SimBackend(cfg, spec)
    if name == "replay":
        from twin.backends.replay import ReplayBackend

        return ReplayBackend(kwargs["trial"], kwargs.get("spec"))
    if name == "real":
        from twin.backends.real import RealBackend, RealConfig

        cfg = kwargs.get("config")
        if cfg is None or isinstance(cfg, (str, os.PathLike)):
            cfg = load_config(RealConfig, Path(cfg)) if cfg else RealConfig()
        return RealBackend(cfg, kwargs.get("spec"))
    raise ValueError(f"unknown backend {name!r}; expected sim, replay or real")
