"""Per-channel min-max normalisation to [0.1, 0.9] (the paper's input/target scaling), JSON round trip.

Bounds are fitted on the TRAINING split only (``Normalizer.fit``). A channel whose range is below
``min_range`` (e.g. a dead tactile module, a joint that never moves) is widened symmetrically to
``min_range`` around its midpoint, so its values map near 0.5 instead of dividing by ~0. Values
outside the fitted range map outside [0.1, 0.9] (no clipping: the transform stays exactly invertible).

Modalities: ``joint`` (16,) rad — follower joints, input and target; ``leader`` (16,) rad;
``tactile`` (912,) raw counts in token-flat order (``HandSpec.token_flat``). Forward and inverse work
on numpy arrays and torch tensors of any leading shape ``(..., C)``.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import numpy as np

from twin.config import atomic_write_text

LOW, HIGH = 0.1, 0.9
DEFAULT_MIN_RANGE = {"joint": 1e-3, "leader": 1e-3, "tactile": 1.0}  # rad, rad, counts
MODALITIES = ("joint", "leader", "tactile")


@dataclass
class ChannelBounds:
    """Fitted bounds of one modality: lo (C,), hi (C,) float64, hi - lo >= min_range."""

    lo: np.ndarray
    hi: np.ndarray

    @property
    def scale(self) -> np.ndarray:
        return (HIGH - LOW) / (self.hi - self.lo)

    def forward(self, x):
        """(..., C) physical -> (..., C) normalised (LOW at lo, HIGH at hi)."""
        return _affine(x, self.lo, self.scale, LOW, inverse=False)

    def inverse(self, y):
        """(..., C) normalised -> physical; exact inverse of :meth:`forward` (up to float rounding)."""
        return _affine(y, self.lo, self.scale, LOW, inverse=True)


def _affine(x, lo: np.ndarray, scale: np.ndarray, low: float, inverse: bool):
    try:
        import torch  # imported on use: torch is heavy to load

        if isinstance(x, torch.Tensor):
            dt = x.dtype if x.is_floating_point() else torch.float32
            lo_t = torch.as_tensor(lo, dtype=torch.float64 if dt == torch.float64 else torch.float32, device=x.device)
            sc_t = torch.as_tensor(scale, dtype=lo_t.dtype, device=x.device)
            xt = x.to(lo_t.dtype)
            out = (xt - low) / sc_t + lo_t if inverse else (xt - lo_t) * sc_t + low
            return out.to(dt)
    except ImportError:  # pragma: no cover
        pass
    a = np.asarray(x)
    dt = a.dtype if np.issubdtype(a.dtype, np.floating) else np.float64
    a64 = a.astype(np.float64)
    out = (a64 - low) / scale + lo if inverse else (a64 - lo) * scale + low
    return out.astype(dt)


class Normalizer:
    """Bounds per modality; ``forward(name, x)`` / ``inverse(name, y)``."""

    def __init__(self, bounds: dict[str, ChannelBounds]):
        self.bounds = dict(bounds)

    @classmethod
    def fit(cls, data: dict[str, Iterable[np.ndarray]], min_range: dict[str, float] | None = None) -> "Normalizer":
        """Fit from ``{modality: [array (T_i, C), ...]}`` (training trials only)."""
        mr = dict(DEFAULT_MIN_RANGE)
        mr.update(min_range or {})
        bounds = {}
        for name, arrays in data.items():
            lo = hi = None
            for a in arrays:
                a = np.asarray(a, np.float64)
                a = a.reshape(-1, a.shape[-1])
                if a.shape[0] == 0:
                    continue
                amin, amax = a.min(axis=0), a.max(axis=0)
                lo = amin if lo is None else np.minimum(lo, amin)
                hi = amax if hi is None else np.maximum(hi, amax)
            if lo is None:
                raise ValueError(f"Normalizer.fit: no data for modality '{name}'")
            bounds[name] = cls._widen(lo, hi, float(mr.get(name, 1e-6)))
        return cls(bounds)

    @staticmethod
    def _widen(lo: np.ndarray, hi: np.ndarray, min_range: float) -> ChannelBounds:
        lo, hi = lo.astype(np.float64).copy(), hi.astype(np.float64).copy()
        narrow = (hi - lo) < min_range
        mid = 0.5 * (lo + hi)
        lo[narrow] = mid[narrow] - 0.5 * min_range
        hi[narrow] = mid[narrow] + 0.5 * min_range
        return ChannelBounds(lo, hi)

    def forward(self, name: str, x):
        return self.bounds[name].forward(x)

    def inverse(self, name: str, y):
        return self.bounds[name].inverse(y)

    # --- JSON -------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        return {"schema": "twin.learn.normalizer", "version": 1, "low": LOW, "high": HIGH,
                "bounds": {k: {"lo": b.lo.tolist(), "hi": b.hi.tolist()} for k, b in self.bounds.items()}}

    @classmethod
    def from_dict(cls, d: dict, source: str = "<dict>") -> "Normalizer":
        if d.get("schema") != "twin.learn.normalizer":
            raise ValueError(f"{source}: field 'schema' is {d.get('schema')!r}, expected 'twin.learn.normalizer'")
        bounds = {}
        for k, b in d.get("bounds", {}).items():
            lo, hi = np.asarray(b["lo"], np.float64), np.asarray(b["hi"], np.float64)
            if lo.shape != hi.shape or lo.ndim != 1 or not (hi > lo).all():
                raise ValueError(f"{source}: field 'bounds.{k}': lo/hi must be equal-length with hi > lo")
            bounds[k] = ChannelBounds(lo, hi)
        return cls(bounds)

    def save(self, path: str | os.PathLike) -> Path:
        path = Path(path)
        atomic_write_text(path, json.dumps(self.to_dict(), indent=1))  # repr of floats round-trips exactly
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> "Normalizer":
        path = Path(path)
        try:
            d = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ValueError(f"{path}: cannot read normaliser JSON ({exc})") from exc
        return cls.from_dict(d, str(path))
