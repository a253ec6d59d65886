"""uSkin magnetic transducer: per-taxel forces (N) -> raw 16-bit counts, and counts -> N.

Signal chain per sample (all vectorised over the 368 taxels, server order):

1. magnetic crosstalk: ``F' = S @ F`` with ``S = (1 - a) I + a K``, K a row-normalised Gaussian
   over neighbouring taxels of the same module (``spread_frac``, ``spread_sigma_m``);
2. Poisson-like shear: a normal load on a neighbour pushes the magnet sideways, away from it:
   ``shear_i += poisson_frac * sum_j N_j g(d_ij) (p_i - p_j)/|p_i - p_j|`` (in taxel i's x/y axes);
3. a 3x3 cross-axis coupling per taxel (identity + ``cross_axis_std`` off-diagonal, fixed by
   ``unit_seed``: it is a property of the sensor unit);
4. hysteresis: a relative play operator (loading reads ``x (1 - h)``, unloading ``x (1 + h)``,
   ``h = hysteresis_frac / 2``; the loading/unloading gap at full scale is ``hysteresis_frac``);
5. counts = baseline + drift + sensitivity (per taxel, per axis; LSB/N) * F + noise, rounded
   and clamped to 0..65535. Drift is an Ornstein-Uhlenbeck walk per taxel/axis.

Steps 1-3 are linear and never mix modules: they run as one precomputed (3 m, 3 m) matrix per
module that carries load (an unloaded skin reads exactly 0 before step 5). Per sample the noise
and the drift innovation come from one draw of the seeded generator (same stream as drawing them
one after the other).

The inverse (``to_newtons``) uses the baseline and sensitivities only (as XELA's calibrated
output does). Calibration against real recordings enters via :func:`fit_baseline` /
:func:`fit_sensitivity` and :meth:`Transducer.with_calibration`.
"""
from __future__ import annotations

import csv
import hashlib
import json
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from twin.assets import asset_dir
from twin.config import config_to_dict, load_config
from twin.hand import HandSpec, load_hand

N_TAXELS = 368
DEFAULT_CONFIG = "uskin_default.toml"


class CalibrationError(ValueError):
    """Bad calibration data; the message names the file and the field."""


@dataclass
class TransducerParams:
    """Transducer parameters (``calibration/uskin_default.toml``)."""

    name: str = "uskin_default"
    baseline_file: str = "baseline_XR23AHRCPP.csv"  # in calibration/; (368, 3) rest counts
    sensitivity_file: str = ""  # optional per-taxel LSB/N CSV (twin calibrate); empty cells keep the default
    sensitivity_x_LSB_per_N: float = 1.0 / 0.000628  # uSPa46 spec, sensitivity H
    sensitivity_y_LSB_per_N: float = 1.0 / 0.000628
    sensitivity_z_LSB_per_N: float = 1.0 / 0.000729
    sensitivity_spread_frac: float = 0.05  # per-taxel sensitivity scatter (std, fraction)
    cross_axis_std: float = 0.02  # std of the off-diagonal cross-axis coupling terms
    spread_frac: float = 0.05  # fraction of a taxel's reading coming from its neighbours
    spread_sigma_m: float = 4.0e-3  # neighbour kernel width (same module only)
    poisson_frac: float = 0.03  # shear (N) per N of neighbouring normal load
    poisson_sigma_m: float = 4.0e-3
    hysteresis_frac: float = 0.0106  # of reading (spec: 1.06 % FS on z, sensitivity H)
    noise_std_x_LSB: float = 2.09  # temporal noise at rest (uSPa44 noise study)
    noise_std_y_LSB: float = 2.10
    noise_std_z_LSB: float = 2.27
    drift_std_x_LSB: float = 2.0  # stationary std of the baseline drift
    drift_std_y_LSB: float = 2.0
    drift_std_z_LSB: float = 5.0
    drift_tau_s: float = 60.0  # drift correlation time
    unit_seed: int = 0  # seeds the per-taxel unit properties (sensitivity scatter, coupling)

    def validate(self) -> None:
        for k in ("sensitivity_x_LSB_per_N", "sensitivity_y_LSB_per_N", "sensitivity_z_LSB_per_N",
                  "spread_sigma_m", "poisson_sigma_m", "drift_tau_s"):
            if getattr(self, k) <= 0:
                raise ValueError(f"field '{k}' must be > 0")
        for k in ("sensitivity_spread_frac", "cross_axis_std", "spread_frac", "poisson_frac", "hysteresis_frac",
                  "noise_std_x_LSB", "noise_std_y_LSB", "noise_std_z_LSB", "drift_std_x_LSB", "drift_std_y_LSB",
                  "drift_std_z_LSB"):
            if getattr(self, k) < 0:
                raise ValueError(f"field '{k}' must be >= 0")
        if self.spread_frac > 1:
            raise ValueError("field 'spread_frac' must be <= 1")


def _read_taxel_csv(path: Path, what: str, parse) -> np.ndarray:
    """(368, 3) array from a ``server_index,x,y,z`` CSV (``#`` comments); ``parse(cell)`` converts a value."""
    try:
        with open(path, newline="") as fh:
            rows = list(csv.DictReader(line for line in fh if not line.startswith("#")))
    except OSError as exc:
        raise CalibrationError(f"{path}: cannot read {what}: {exc}") from exc
    if len(rows) != N_TAXELS:
        raise CalibrationError(f"{path}: expected {N_TAXELS} rows, found {len(rows)}")
    out = np.full((N_TAXELS, 3), np.nan)
    seen = set()
    for k, r in enumerate(rows, start=1):
        try:
            i = int(r["server_index"])
            out[i] = [parse(r[a]) for a in "xyz"]
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise CalibrationError(f"{path}: row {k}: bad or missing field ({exc})") from exc
        if i in seen:
            raise CalibrationError(f"{path}: row {k}: duplicate server_index {i}")
        seen.add(i)
    return out


def load_baseline(path: str | Path) -> np.ndarray:
    """(368, 3) int rest counts from a ``server_index,x,y,z`` CSV (``#`` comments allowed)."""
    path = Path(path)
    out = _read_taxel_csv(path, "baseline", int).astype(np.int64)
    if out.min() < 0 or out.max() > 0xFFFF:
        raise CalibrationError(f"{path}: counts outside 0..65535")
    return out


def save_baseline(baseline: np.ndarray, path: str | Path, comment: str = "") -> None:
    """Write (368, 3) counts as a baseline CSV (atomic)."""
    from twin.config import atomic_write_text

    b = np.rint(np.asarray(baseline)).astype(np.int64)
    lines = [f"# {c}" for c in comment.splitlines()] + ["server_index,x,y,z"]
    lines += [f"{i},{x},{y},{z}" for i, (x, y, z) in enumerate(b)]
    atomic_write_text(Path(path), "\n".join(lines) + "\n")


def fit_baseline(frames: np.ndarray) -> np.ndarray:
    """Per-taxel rest baseline (368, 3) float counts from unloaded frames (T, 368, 3): the median."""
    f = np.asarray(frames, float)
    if f.ndim == 2:
        f = f[None]
    if f.shape[1:] != (N_TAXELS, 3) or len(f) == 0:
        raise CalibrationError(f"fit_baseline: expected (T, 368, 3) frames, got {f.shape}")
    return np.median(f, axis=0)


def fit_sensitivity(frames: np.ndarray, forces_N: np.ndarray, baseline: np.ndarray) -> np.ndarray:
    """Per-taxel, per-axis sensitivity (368, 3) LSB/N by least squares through the baseline.

    frames (T, 368, 3) counts recorded under known loads forces_N (T, 368, 3) N (taxel frame).
    Axes never loaded get NaN (keep the default there).
    """
    c = np.asarray(frames, float) - np.asarray(baseline, float)[None]
    f = np.asarray(forces_N, float)
    if c.shape != f.shape or c.shape[1:] != (N_TAXELS, 3):
        raise CalibrationError(f"fit_sensitivity: frames {c.shape} and forces {f.shape} must be (T, 368, 3)")
    den = (f * f).sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 1e-12, (c * f).sum(axis=0) / den, np.nan)


@dataclass
class _State:
    hyst: np.ndarray
    drift: np.ndarray
    t_last: float | None = None


@dataclass
class Transducer:
    """The 368-taxel transducer. ``forward(forces_N, t_s) -> (368, 3) uint16``; ``to_newtons(counts)``."""

    params: TransducerParams
    spec: HandSpec
    baseline: np.ndarray  # (368, 3) float counts
    sensitivity: np.ndarray  # (368, 3) LSB/N actually applied (unit scatter included)
    nominal_sensitivity: np.ndarray  # (368, 3) LSB/N used by to_newtons
    coupling: np.ndarray  # (368, 3, 3)
    spread: np.ndarray  # (368, 368)
    poisson: np.ndarray  # (368, 368, 2): shear_x/y per N of neighbour normal load
    rng: np.random.Generator = field(default_factory=lambda: np.random.default_rng(0))
    state: _State | None = None

    @classmethod
    def from_params(cls, params: TransducerParams | None = None, spec: HandSpec | None = None,
                    baseline: np.ndarray | None = None, seed: int | None = None) -> Transducer:
        params = params or TransducerParams()
        spec = spec or load_hand()
        lay = spec.layout
        if baseline is None:
            baseline = load_baseline(asset_dir("calibration") / params.baseline_file)
        baseline = np.asarray(baseline, float)
        unit = np.random.default_rng(params.unit_seed)
        nom = np.tile([params.sensitivity_x_LSB_per_N, params.sensitivity_y_LSB_per_N,
                       params.sensitivity_z_LSB_per_N], (N_TAXELS, 1))
        sens = nom * np.clip(1.0 + params.sensitivity_spread_frac * unit.standard_normal((N_TAXELS, 3)), 0.5, 1.5)
        coup = np.eye(3)[None] + params.cross_axis_std * unit.standard_normal((N_TAXELS, 3, 3)) * (1 - np.eye(3))
        same = lay.module_id[:, None] == lay.module_id[None, :]
        diff = lay.pos_m[:, None, :] - lay.pos_m[None, :, :]  # p_i - p_j, link frame (same module = same link)
        d2 = (diff ** 2).sum(-1)
        off = same & ~np.eye(N_TAXELS, dtype=bool)
        k = np.where(off, np.exp(-d2 / (2 * params.spread_sigma_m ** 2)), 0.0)
        rs = k.sum(axis=1, keepdims=True)
        k = np.divide(k, rs, out=np.zeros_like(k), where=rs > 0)
        a = np.where(rs[:, 0] > 0, params.spread_frac, 0.0)[:, None]
        spread = (1 - a) * np.eye(N_TAXELS) + a * k
        g = np.where(off, np.exp(-d2 / (2 * params.poisson_sigma_m ** 2)), 0.0)
        unitv = diff / np.sqrt(np.maximum(d2, 1e-18))[..., None]
        pois = np.stack([np.einsum("ijk,ik->ij", unitv, lay.shear_x), np.einsum("ijk,ik->ij", unitv, lay.shear_y)],
                        axis=-1) * (params.poisson_frac * g)[..., None]
        t = cls(params=params, spec=spec, baseline=baseline, sensitivity=sens, nominal_sensitivity=nom,
                coupling=coup, spread=spread, poisson=pois)
        t.reset(seed=seed)
        return t

    # ------------------------------------------------------------------ identity
    @property
    def param_id(self) -> str:
        """``name-<sha1[:12]>`` of the parameters and the baseline: goes into trial files."""
        h = hashlib.sha1(json.dumps(config_to_dict(self.params), sort_keys=True).encode())
        h.update(np.ascontiguousarray(np.rint(self.baseline).astype(np.int64)).tobytes())
        h.update(np.ascontiguousarray(np.round(self.nominal_sensitivity, 6)).tobytes())
        return f"{self.params.name}-{h.hexdigest()[:12]}"

    def with_calibration(self, *, baseline: np.ndarray | None = None,
                         sensitivity: np.ndarray | None = None) -> Transducer:
        """A copy using fitted per-taxel ``baseline`` (368, 3) counts / ``sensitivity`` (368, 3) LSB/N.

        NaN entries of ``sensitivity`` keep the current value. Both forward and inverse use them.
        """
        b = self.baseline if baseline is None else np.asarray(baseline, float)
        if b.shape != (N_TAXELS, 3):
            raise CalibrationError(f"with_calibration: baseline must be (368, 3), got {b.shape}")
        s, nom = self.sensitivity, self.nominal_sensitivity
        if sensitivity is not None:
            s_in = np.asarray(sensitivity, float)
            if s_in.shape != (N_TAXELS, 3):
                raise CalibrationError(f"with_calibration: sensitivity must be (368, 3), got {s_in.shape}")
            s = np.where(np.isfinite(s_in), s_in, s)
            nom = s
        t = replace(self, baseline=b, sensitivity=s, nominal_sensitivity=nom, state=None)
        t._blk_cache = None
        t.reset(seed=None)
        return t

    # ------------------------------------------------------------------ run
    def reset(self, *, seed: int | None = None) -> None:
        """Clear hysteresis, draw a fresh drift state from ``seed`` (and build the per-module maps once)."""
        self._blocks()
        self._scale_cache: dict[tuple, tuple[float, np.ndarray]] = {}
        self.rng = np.random.default_rng(seed)
        dstd = np.array([self.params.drift_std_x_LSB, self.params.drift_std_y_LSB, self.params.drift_std_z_LSB])
        self.state = _State(hyst=np.zeros((N_TAXELS, 3)), drift=self.rng.standard_normal((N_TAXELS, 3)) * dstd)

    def transduce(self, forces_N: np.ndarray) -> np.ndarray:
        """Deterministic part: (368, 3) N -> (368, 3) float N-equivalent after spread/Poisson/coupling/hysteresis."""
        return self._transduce(forces_N)[0]

    def _transduce(self, forces_N: np.ndarray) -> tuple[np.ndarray, bool]:
        """:meth:`transduce` and whether any reading is non-zero (False: the result is all zeros).

        Spread, Poisson shear and coupling are one linear map per module (they never mix modules),
        applied only to the modules that carry load; an unloaded taxel reads exactly 0 (the play
        operator clips its state to the band ``[0, 0]``), so an idle skin costs no arithmetic.
        """
        f = np.asarray(forces_N, float)
        if f.shape != (N_TAXELS, 3):
            raise ValueError(f"forces_N must be (368, 3), got {f.shape}")
        if not f.any():
            self.state.hyst = np.zeros((N_TAXELS, 3))
            return self.state.hyst, False
        perm, inv, module_of3, bounds, blocks = self._blocks()
        fp = f[perm]  # taxels grouped by module: each module is one contiguous slice
        lin = np.zeros((N_TAXELS, 3))
        for m in np.flatnonzero(np.bincount(module_of3, weights=np.abs(fp.ravel()))).tolist():  # loaded modules
            s, e = bounds[m]
            lin[s:e] = (blocks[m] @ fp[s:e].ravel()).reshape(e - s, 3)
        lin = lin[inv]  # back to server order
        band = (self.params.hysteresis_frac / 2) * np.abs(lin)
        y = np.minimum(np.maximum(self.state.hyst, lin - band), lin + band)  # = clip (band >= 0)
        self.state.hyst = y
        return y, True

    def _blocks(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[tuple[int, int]], list[np.ndarray]]:
        """Per-module linear maps (cached), with the taxels grouped by module: ``perm`` (368,) server
        index of each grouped position, ``inv`` (368,) its inverse, the module of each grouped force
        component (1104,), each module's slice ``(start, end)`` and its (3 m, 3 m) map of the module's
        flattened (m, 3) forces (spread, then Poisson shear from the spread normal loads, then the
        per-taxel 3x3 coupling). Entries of ``spread`` / ``poisson`` across modules (none for
        :meth:`from_params`) merge those modules into one block."""
        if getattr(self, "_blk_cache", None) is None:
            from scipy.sparse.csgraph import connected_components

            link = (self.spread != 0) | (self.poisson != 0).any(axis=-1)
            same = self.spec.layout.module_id[:, None] == self.spec.layout.module_id[None, :]
            _, module_of = connected_components(link | link.T | same, directed=False)
            perm = np.argsort(module_of, kind="stable")
            counts = np.bincount(module_of)
            ends = np.cumsum(counts)
            bounds = [(int(e - c), int(e)) for c, e in zip(counts, ends)]
            blocks = []
            for s, e in bounds:
                idx = perm[s:e]
                S = self.spread[np.ix_(idx, idx)]  # (m, m)
                PS = np.einsum("ija,jk->aik", self.poisson[np.ix_(idx, idx)], S)  # (2, m, m): shear from normals
                V = np.zeros((len(idx), 3, len(idx), 3))  # V[i, a, k, b]: reading i, axis a per force k, axis b
                for ax in range(3):
                    V[:, ax, :, ax] = S
                V[:, 0, :, 2] += PS[0]
                V[:, 1, :, 2] += PS[1]
                A = np.einsum("ica,iakb->ickb", self.coupling[idx], V)
                blocks.append(np.ascontiguousarray(A.reshape(3 * len(idx), 3 * len(idx))))
            self._blk_cache = (perm, np.argsort(perm), np.repeat(module_of[perm], 3), bounds, blocks)
        return self._blk_cache

    def forward(self, forces_N: np.ndarray, t_s: float = 0.0) -> np.ndarray:
        """(368, 3) N in taxel frames -> (368, 3) uint16 raw counts (server order) at time ``t_s``.

        Random numbers per sample: the noise (368, 3), then, if ``t_s`` advanced, the innovation of
        the Ornstein-Uhlenbeck drift (368, 3), in one draw.
        """
        y, nonzero = self._transduce(forces_N)
        st = self.state
        if st.t_last is not None and t_s > st.t_last:
            a, scale = self._step_scale(t_s - st.t_last)
            z = self.rng.standard_normal((2, N_TAXELS, 3))
            z *= scale  # noise std; drift innovation std
            st.drift *= a
            st.drift += z[1]
        else:
            z = self.rng.standard_normal((1, N_TAXELS, 3))
            z *= self._step_scale(0.0)[1][:1]
        st.t_last = t_s
        c = self.baseline + st.drift
        if nonzero:  # y == 0 adds nothing
            c += self.sensitivity * y
        c += z[0]
        np.rint(c, out=c)
        np.maximum(c, 0, out=c)
        np.minimum(c, 0xFFFF, out=c)
        return c.astype(np.uint16)

    def _step_scale(self, dt_s: float) -> tuple[float, np.ndarray]:
        """Drift decay ``a = exp(-dt / tau)`` and the (2, 1, 3) std of the sample's normals: noise, then
        the drift innovation ``sqrt(1 - a^2) drift_std`` (cached per step length and parameters)."""
        prm = self.params
        key = (dt_s, prm.noise_std_x_LSB, prm.noise_std_y_LSB, prm.noise_std_z_LSB, prm.drift_std_x_LSB,
               prm.drift_std_y_LSB, prm.drift_std_z_LSB, prm.drift_tau_s)
        cache = self._scale_cache
        hit = cache.get(key)
        if hit is None:
            a = np.exp(-dt_s / prm.drift_tau_s)
            s = np.sqrt(1 - a * a)
            scale = np.array([key[1:4], (s * prm.drift_std_x_LSB, s * prm.drift_std_y_LSB, s * prm.drift_std_z_LSB)])
            if len(cache) > 256:
                cache.clear()
            hit = cache[key] = (a, scale[:, None, :])
        return hit

    def to_newtons(self, counts: np.ndarray) -> np.ndarray:
        """(..., 368, 3) counts -> (..., 368, 3) float N via baseline and nominal sensitivity."""
        return (np.asarray(counts, float) - self.baseline) / self.nominal_sensitivity


def load_transducer(path: str | Path | None = None, spec: HandSpec | None = None,
                    seed: int | None = None) -> Transducer:
    """The transducer from a TOML (default ``calibration/uskin_default.toml``)."""
    path = Path(path) if path is not None else asset_dir("calibration") / DEFAULT_CONFIG
    params = load_config(TransducerParams, path)
    base_path = Path(params.baseline_file)
    if not base_path.is_absolute():
        base_path = path.parent / base_path
    t = Transducer.from_params(params, spec=spec, baseline=load_baseline(base_path), seed=seed)
    if params.sensitivity_file:
        sp = Path(params.sensitivity_file)
        t = t.with_calibration(sensitivity=load_sensitivity(sp if sp.is_absolute() else path.parent / sp))
        t.reset(seed=seed)
    return t


def load_sensitivity(path: str | Path) -> np.ndarray:
    """(368, 3) float LSB/N from a ``server_index,x,y,z`` CSV; empty cells are NaN (keep the default)."""
    path = Path(path)
    out = _read_taxel_csv(path, "sensitivity", lambda v: float(v) if v not in ("", None) else np.nan)
    if (out[np.isfinite(out)] <= 0).any():
        raise CalibrationError(f"{path}: sensitivities must be > 0")
    return out
