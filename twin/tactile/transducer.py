"""uSkin magnetic transducer: per-taxel forces (N) -> raw 16-bit counts, and counts -> N.

Signal chain per sample (all vectorised over the 368 taxels, server order):

1. magnetic crosstalk: ``F' = S @ F`` with ``S = (1 - a) I + a K``, K a row-normalised Gaussian
   over neighbouring taxels of the same module (``spread_frac``, ``spread_sigma_m``);
2. Poisson-like shear: a normal load on a neighbour pushes the magnet sideways, away from it:
   ``shear_i += poisson_frac * sum_j N_j g(d_ij) (p_i - p_j)/|p_i - p_j|`` (in taxel i's x/y axes);
   negative rim: a normal load pulls the skin around it, whose taxels read less normal load:
   ``z_i -= rim_frac * sum_j R_ij N_j`` with R a column-normalised Gaussian ring (``rim_sigma_m``,
   same module, self excluded), and the loaded taxel reads that much more (zero sum: the module's
   summed normal reading is kept);
3. a 3x3 cross-axis coupling per taxel (identity + ``cross_axis_std`` off-diagonal, fixed by
   ``unit_seed``: it is a property of the sensor unit);
4. hysteresis: a relative play operator (loading reads ``x (1 - h)``, unloading ``x (1 + h)``,
   ``h = hysteresis_frac / 2``; the loading/unloading gap at full scale is ``hysteresis_frac``);
5. counts = baseline + drift + sensitivity (per taxel, per axis; LSB/N) * F + noise, rounded
   and clamped to 0..65535. Drift is an Ornstein-Uhlenbeck walk per taxel/axis.

Steps 1-3 are linear and never mix modules: they run as one precomputed (3 m, 3 m) matrix per
module (with the per-taxel sensitivity folded in, so the play operator runs in count units; it
commutes with the positive scaling), stacked per module size and applied to the size groups that
carry load (an unloaded skin reads exactly 0 before step 5).

The random part does not depend on the load and is drawn ahead in blocks of ``AHEAD_SAMPLES``
samples from the seeded generator: per block the noise (B, 368, 3) (standard normals), then the
drift innovations (B, 368, 3) (unused for a sample whose time did not advance). The innovations
(0.04 drift std per 50 ms step) are uniform with zero mean and unit variance, from 16 raw random
bits each (far cheaper than a normal); the drift, a decaying sum of ~tau/dt = 1200 of them, is
Gaussian (central limit) with the exact stationary std and correlation time. The generator is SFC64. The block also holds the drift walk and the rest reading
(noise + baseline + drift) of each sample, computed for the current step length and recomputed from
the current sample on if the step changes (steps are taken to 1 ns), and, once an unloaded sample
asks for it, the unloaded reading (rounded counts and their N). So an unloaded sample costs no
arithmetic, and the stream depends only on the seed and the number of samples.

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
from twin.hand.spec import N_TAXELS
from twin.tactile import kernels

DEFAULT_CONFIG = "uskin_default.toml"
AHEAD_SAMPLES = 32  # samples of noise / drift drawn ahead per block
# drift innovation = (bits - UNIFORM_MID) * UNIFORM_SCALE for 16 uniform random bits: mean 0, variance 1
UNIFORM_MID = 32767.5
UNIFORM_SCALE = float(np.sqrt(12.0 / (65536.0 ** 2 - 1.0)))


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
    # per module type: [x, y, z] LSB/N in place of the three above for its taxels; uSPa44: newtons per
    # count of the uSPa44 noise reports (force noise / raw noise, median over cells and 4 recordings)
    module_sensitivity_LSB_per_N: dict[str, list[float]] = field(
        default_factory=lambda: {"uSPa44": [577.0, 579.3, 893.7]})
    sensitivity_spread_frac: float = 0.05  # per-taxel sensitivity scatter (std, fraction)
    cross_axis_std: float = 0.02  # std of the off-diagonal cross-axis coupling terms
    spread_frac: float = 0.05  # fraction of a taxel's reading coming from its neighbours
    spread_sigma_m: float = 4.0e-3  # neighbour kernel width (same module only)
    poisson_frac: float = 0.03  # shear (N) per N of neighbouring normal load
    poisson_sigma_m: float = 4.0e-3
    rim_frac: float = 0.9  # negative normal reading around a load: N of -z on the ring per N of normal load
    #                        (moved onto the loaded taxel: the summed reading is unchanged)
    rim_sigma_m: float = 5.0e-3  # width of the ring kernel (same module only)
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
                  "spread_sigma_m", "poisson_sigma_m", "rim_sigma_m", "drift_tau_s"):
            if getattr(self, k) <= 0:
                raise ValueError(f"field '{k}' must be > 0")
        for k in ("sensitivity_spread_frac", "cross_axis_std", "spread_frac", "poisson_frac", "rim_frac",
                  "hysteresis_frac",
                  "noise_std_x_LSB", "noise_std_y_LSB", "noise_std_z_LSB", "drift_std_x_LSB", "drift_std_y_LSB",
                  "drift_std_z_LSB"):
            if getattr(self, k) < 0:
                raise ValueError(f"field '{k}' must be >= 0")
        if self.spread_frac > 1:
            raise ValueError("field 'spread_frac' must be <= 1")
        for kind, v in self.module_sensitivity_LSB_per_N.items():
            if len(v) != 3 or not all(np.isfinite(x) and x > 0 for x in v):
                raise ValueError(f"field 'module_sensitivity_LSB_per_N.{kind}' must be 3 numbers > 0 (x, y, z LSB/N)")
        if self.rim_frac > 1:
            raise ValueError("field 'rim_frac' must be <= 1")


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


def _checked_forces(forces_N: np.ndarray) -> np.ndarray:
    """``forces_N`` as a (368, 3) float64 array (no copy if it is one); ValueError otherwise."""
    f = forces_N if type(forces_N) is np.ndarray and forces_N.dtype == np.float64 else np.asarray(forces_N, float)
    if f.shape != (N_TAXELS, 3):
        raise ValueError(f"forces_N must be (368, 3), got {f.shape}")
    return f


def neighbour_maps(diff: np.ndarray, same: np.ndarray, spread_frac: float, spread_sigma: float,
                   poisson_frac: float, poisson_sigma: float, rim_frac: float, rim_sigma: float,
                   axes: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The linear neighbour effects of n taxels (steps 1-2 of the module docstring): ``spread`` (n, n),
    ``poisson`` (n, n, 2) shear x/y of taxel i per N of normal load at j, ``rim`` (n, n) -z of i per N
    at j. ``diff`` (n, n, D) = p_i - p_j, ``same`` (n, n) bool: i and j share a module; sigmas in the
    unit of ``diff``; ``axes`` = (shear_x, shear_y), each (n, D), or None if ``diff`` is already in the
    shear plane (D = 2)."""
    n = len(diff)
    d2 = (diff ** 2).sum(-1)
    off = same & ~np.eye(n, dtype=bool)
    k = np.where(off, np.exp(-d2 / (2 * spread_sigma ** 2)), 0.0)
    rs = k.sum(axis=1, keepdims=True)
    k = np.divide(k, rs, out=np.zeros_like(k), where=rs > 0)
    a = np.where(rs[:, 0] > 0, spread_frac, 0.0)[:, None]
    spread = (1 - a) * np.eye(n) + a * k
    g = np.where(off, np.exp(-d2 / (2 * poisson_sigma ** 2)), 0.0)
    unitv = diff / np.sqrt(np.maximum(d2, 1e-18))[..., None]
    if axes is None:
        comp = unitv[..., :2]
    else:
        comp = np.stack([np.einsum("ijk,ik->ij", unitv, axes[0]), np.einsum("ijk,ik->ij", unitv, axes[1])], axis=-1)
    pois = comp * (poisson_frac * g)[..., None]
    # negative rim: a normal load at j pulls the skin around it, whose taxels read -rim_frac N per N
    # (Gaussian weights over the same module, self excluded) while j reads that much more, so
    # the module's summed normal reading is unchanged (a sharpening, zero-sum kernel)
    ring = np.where(off, np.exp(-d2 / (2 * rim_sigma ** 2)), 0.0)
    cs = ring.sum(axis=0, keepdims=True)
    rim = rim_frac * np.divide(ring, cs, out=np.zeros_like(ring), where=cs > 0)
    return spread, pois, rim


def block_map(spread: np.ndarray, poisson: np.ndarray, rim: np.ndarray | None) -> np.ndarray:
    """(m, 3, m, 3) N-equivalent of reading i, axis a per N of force at k, axis b, for one block of
    :func:`neighbour_maps` (before coupling and sensitivity): the spread on every axis, the Poisson
    shear of the spread normal loads, the zero-sum rim on z."""
    m = len(spread)
    PS = np.einsum("ija,jk->aik", poisson, spread)  # (2, m, m): shear from normals
    V = np.zeros((m, 3, m, 3))
    for ax in range(3):
        V[:, ax, :, ax] = spread
    V[:, 0, :, 2] += PS[0]
    V[:, 1, :, 2] += PS[1]
    if rim is not None:  # zero-sum: the ring's negative reading moves to the loaded taxel
        V[:, 2, :, 2] += np.diag(rim.sum(axis=0)) - rim
    return V


@dataclass
class _State:
    hyst: np.ndarray  # (368, 3) counts (N-equivalent x sensitivity), play-operator state
    drift: np.ndarray  # (368, 3) LSB, drift after the last sample
    t_last: float | None = None  # s, time of the last sample
    hot: np.ndarray | None = None  # (nb,) bool per kernel block: its ``hyst`` may be non-zero (None: unknown)


class _Ahead:
    """The random part of the next ``B`` samples (see the module docstring), in buffers that are
    reused block after block (fresh large arrays per block would cost page faults), except ``idle``
    and ``idle_N``: the compiled path hands out their rows as the samples' arrays, so each block
    gets new ones.

    ``noise`` (B, 368, 3) standard normals; ``bits`` (B, 368, 3) uint16 the drift innovations'
    random bits; ``i`` the next sample (B: the block is used up); for the samples ``i..B-1``,
    assuming each advances the time by ``dt`` s (0: none): ``drift`` (B, 368, 3) LSB after the
    sample, ``rest`` (B, 368, 3) float counts noise + baseline + drift (only sample ``i`` if ``dt``
    is None: an irregular step); for the samples ``idle_at..idle_end-1``: ``idle`` (B, 368, 3)
    uint16 the unloaded reading and ``idle_N`` (B, 368, 3) its N; ``tmp`` (B, 368, 3) scratch.
    """

    def __init__(self, b: int):
        shape = (b, N_TAXELS, 3)
        self.noise, self.drift, self.rest, self.idle_N, self.tmp = (np.empty(shape) for _ in range(5))
        self.idle = np.empty(shape, np.uint16)
        self.bits = np.empty(shape, np.uint16)
        self.i, self.idle_at, self.idle_end = b, 0, 0  # idle readings valid for idle_at..idle_end-1
        self.dt: float | None = None

    def refill(self, rng: np.random.Generator) -> None:
        """Draw the next block: the noise normals, then the innovations' bits (4 per raw 64-bit draw)."""
        rng.standard_normal(out=self.noise)
        self.bits.reshape(-1)[:] = rng.bit_generator.random_raw(self.bits.size // 4).view(np.uint16)
        self.idle, self.idle_N = np.empty_like(self.idle), np.empty_like(self.idle_N)
        self.i, self.idle_at, self.idle_end, self.dt = 0, 0, 0, None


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
    rim: np.ndarray | None = None  # (368, 368): -z reading per N of neighbour normal load (>= 0 entries)
    rng: np.random.Generator = field(default_factory=lambda: np.random.Generator(np.random.SFC64(0)))
    state: _State | None = None
    compiled: bool | None = None  # the compiled sample kernel (None: where available; False: NumPy reference)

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
        kinds = np.asarray(lay.module_type).astype(str)
        for kind, v in params.module_sensitivity_LSB_per_N.items():
            if kind not in set(kinds):
                raise ValueError(f"module_sensitivity_LSB_per_N: no module of type {kind!r} on this hand "
                                 f"(types: {', '.join(sorted(set(kinds)))})")
            nom[kinds == kind] = np.asarray(v, float)
        sens = nom * np.clip(1.0 + params.sensitivity_spread_frac * unit.standard_normal((N_TAXELS, 3)), 0.5, 1.5)
        coup = np.eye(3)[None] + params.cross_axis_std * unit.standard_normal((N_TAXELS, 3, 3)) * (1 - np.eye(3))
        same = lay.module_id[:, None] == lay.module_id[None, :]
        diff = lay.pos_m[:, None, :] - lay.pos_m[None, :, :]  # p_i - p_j, link frame (same module = same link)
        spread, pois, rim = neighbour_maps(diff, same, params.spread_frac, params.spread_sigma_m,
                                           params.poisson_frac, params.poisson_sigma_m, params.rim_frac,
                                           params.rim_sigma_m, axes=(lay.shear_x, lay.shear_y))
        t = cls(params=params, spec=spec, baseline=baseline, sensitivity=sens, nominal_sensitivity=nom,
                coupling=coup, spread=spread, poisson=pois, rim=rim)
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
        t._blk_cache = t._kern_cache = None
        t.reset(seed=None)
        return t

    # ------------------------------------------------------------------ run
    def reset(self, *, seed: int | None = None) -> None:
        """Clear hysteresis, draw a fresh drift state from ``seed`` (and build the per-module maps once).

        The generator is NumPy's SFC64 (the fastest of its bit generators) seeded with ``seed`` (None:
        fresh entropy); the same seed gives the same readings for the same calls."""
        self._blocks()
        self._drift_cache: dict[tuple, tuple[float, np.ndarray]] = {}
        self.rng = np.random.Generator(np.random.SFC64(seed))
        dstd = np.array([self.params.drift_std_x_LSB, self.params.drift_std_y_LSB, self.params.drift_std_z_LSB])
        self.state = _State(hyst=np.zeros((N_TAXELS, 3)), drift=self.rng.standard_normal((N_TAXELS, 3)) * dstd)
        self._ahead = _Ahead(AHEAD_SAMPLES)
        self._last_dt: float | None = None  # s, the step of the last sample

    def transduce(self, forces_N: np.ndarray) -> np.ndarray:
        """Deterministic part: (368, 3) N -> (368, 3) float N-equivalent after spread/Poisson/coupling/hysteresis."""
        return self._transduce(forces_N)[0] / self.sensitivity

    def _transduce(self, forces_N: np.ndarray) -> tuple[np.ndarray, bool]:
        """:meth:`transduce` times the sensitivity, (368, 3) float counts above the rest reading, and
        whether any reading is non-zero (False: the result is all zeros).

        Spread, Poisson shear and coupling are one linear map per module (they never mix modules),
        stacked per module size and applied to the size groups that carry load; an unloaded taxel
        reads exactly 0 (the play operator clips its state to the band ``[0, 0]``), so an idle skin
        costs no arithmetic.
        """
        f = _checked_forces(forces_N)
        self.state.hot = None
        if not f.any():
            self.state.hyst = np.zeros((N_TAXELS, 3))
            return self.state.hyst, False
        perm3, inv3, groups = self._blk_cache or self._blocks()
        fp = f.reshape(-1)[perm3]  # (1104,) taxels grouped by module size, then module
        lin = np.zeros(3 * N_TAXELS)
        for s, e, n, d, maps in groups:
            x = fp[s:e]
            if x.any():  # the group's modules at once: (n, 3 m, 3 m) @ (n, 3 m, 1)
                np.matmul(maps, x.reshape(n, d, 1), out=lin[s:e].reshape(n, d, 1))
        lin = lin[inv3].reshape(N_TAXELS, 3)  # back to server order
        band = np.abs(lin)
        band *= 0.5 * self.params.hysteresis_frac
        y = np.maximum(self.state.hyst, lin - band)
        lin += band
        np.minimum(y, lin, out=y)  # = clip (band >= 0)
        self.state.hyst = y
        return y, True

    def _blocks(self) -> tuple[np.ndarray, np.ndarray, list[tuple[int, int, int, int, np.ndarray]]]:
        """Per-module linear maps (cached), grouped by module size: ``perm3`` (1104,) flat server index
        (3 taxel + axis) of each grouped component (the modules of one size contiguous, module after
        module), ``inv3`` (1104,) its inverse, and per size group ``(start, end, n, 3 m, maps)``: its
        slice of the grouped flat (1104,) force vector and the n stacked (3 m, 3 m) maps (LSB/N) of each
        module's flattened (m, 3) forces to counts (spread, then Poisson shear from the spread normal
        loads, then the per-taxel 3x3 coupling, then the sensitivity). Entries of ``spread`` /
        ``poisson`` across modules (none for :meth:`from_params`) merge those modules into one block."""
        if getattr(self, "_blk_cache", None) is None:
            from scipy.sparse.csgraph import connected_components  # imported on use: scipy is heavy to load

            link = (self.spread != 0) | (self.poisson != 0).any(axis=-1)
            if self.rim is not None:
                link |= self.rim != 0
            same = self.spec.layout.module_id[:, None] == self.spec.layout.module_id[None, :]
            _, module_of = connected_components(link | link.T | same, directed=False)
            sizes = np.bincount(module_of)
            order = sorted(range(len(sizes)), key=lambda m: (sizes[m], m))
            members = [np.flatnonzero(module_of == m) for m in order]
            perm = np.concatenate(members)
            groups, start = [], 0
            for size in sorted(set(sizes.tolist())):
                maps = []
                for idx in (idx for idx in members if len(idx) == size):
                    V = block_map(self.spread[np.ix_(idx, idx)], self.poisson[np.ix_(idx, idx)],
                                  None if self.rim is None else self.rim[np.ix_(idx, idx)])
                    A = np.einsum("ica,iakb->ickb", self.coupling[idx], V) * self.sensitivity[idx][:, :, None, None]
                    maps.append(A.reshape(3 * size, 3 * size))
                end = start + 3 * size * len(maps)
                groups.append((start, end, len(maps), 3 * size, np.ascontiguousarray(np.stack(maps))))
                start = end
            perm3 = (3 * perm[:, None] + np.arange(3)).ravel()
            self._blk_cache = (perm3, np.argsort(perm3), groups)
        return self._blk_cache

    def module_block(self, taxels: np.ndarray) -> np.ndarray:
        """The linear map (3 m, 3 m) LSB/N of the block holding the server taxels ``taxels`` (m,), rows
        and columns flattened ``(taxel, axis)`` in the given taxel order (spread, Poisson shear, rim,
        coupling and sensitivity, as :meth:`_blocks` applies them). ValueError if the taxels are not
        exactly one block."""
        perm3, _, groups = self._blk_cache or self._blocks()
        want = np.asarray(taxels)
        for s, _, n, d, maps in groups:
            for b in range(n):
                tax = perm3[s + b * d:s + (b + 1) * d:3] // 3
                if len(tax) == len(want) and set(tax.tolist()) == set(want.tolist()):
                    pos = {int(t): k for k, t in enumerate(tax)}
                    order = (3 * np.array([pos[int(t)] for t in want])[:, None] + np.arange(3)).ravel()
                    return maps[b][np.ix_(order, order)]
        raise ValueError("taxels are not exactly one block of the transducer")

    def _kernel_maps(self) -> tuple[np.ndarray, ...]:
        """:meth:`_blocks` for :func:`kernels.transduce_sample`: ``perm3`` (1104,), ``blocks`` (nb, 3)
        int64 (start in the grouped order, 3 m, start in ``maps``), the block of each taxel (368,), the
        flat maps (each block's column-major), and the flat baseline and nominal sensitivity (1104,)
        (cached with them)."""
        blk = self._blk_cache or self._blocks()
        hit = getattr(self, "_kern_cache", None)
        if hit is None or hit[0] is not blk:
            perm3, _, groups = blk
            rows, flat, off = [], [], 0
            for s, _, n, d, maps in groups:
                for b in range(n):
                    rows.append((s + b * d, d, off))
                    off += d * d
                flat.append(maps.transpose(0, 2, 1).reshape(-1))
            tblock = np.empty(N_TAXELS, np.int64)
            for b, (s, d, _) in enumerate(rows):
                tblock[perm3[s:s + d:3] // 3] = b
            hit = self._kern_cache = (blk, np.ascontiguousarray(perm3, dtype=np.int64),
                                      np.array(rows, np.int64).reshape(-1, 3), tblock,
                                      np.ascontiguousarray(np.concatenate(flat)),
                                      np.ascontiguousarray(self.baseline, dtype=float).reshape(-1),
                                      np.ascontiguousarray(self.nominal_sensitivity, dtype=float).reshape(-1))
        return hit[1:]

    def forward(self, forces_N: np.ndarray, t_s: float = 0.0) -> np.ndarray:
        """(368, 3) N in taxel frames -> (368, 3) uint16 raw counts (server order) at time ``t_s`` s
        (:meth:`sample` without the N)."""
        return self.sample(forces_N, t_s)[0]

    def sample(self, forces_N: np.ndarray, t_s: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """One sample at ``t_s`` s: raw counts (368, 3) uint16 and their reading in N (368, 3) float
        (= ``to_newtons(counts)``).

        counts = clamp(rint(noise + baseline + drift + sensitivity * transduce(F))); the drift takes an
        Ornstein-Uhlenbeck step over the time since the last sample (taken to 1 ns; none at the first
        sample or if the time did not advance). The returned arrays are the caller's (never reused).
        """
        if self._use_kernels():  # the array work is one compiled call (an unloaded skin included)
            f = np.ascontiguousarray(_checked_forces(forces_N))
            return kernels.transduce_sample(f, *self.kernel_args(t_s))
        y, loaded = self._transduce(forces_N)
        ah = self._ahead
        if not loaded:  # y == 0: the unloaded reading
            i = self._advance_idle(t_s)
            return ah.idle[i], ah.idle_N[i]  # rows of this block's own buffers: never written again
        i = self._advance(t_s)
        c = y + ah.rest[i]
        np.rint(c, out=c)
        np.clip(c, 0, 0xFFFF, out=c)
        counts = c.astype(np.uint16)
        c -= self.baseline
        c /= self.nominal_sensitivity
        return counts, c

    def sample_unloaded(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`sample` of an all-zero field (the same readings and state), without its arithmetic:
        the play operator's state becomes zero and the sample is the rest reading drawn ahead."""
        st = self.state
        if st.hot is None or st.hot.any():
            st.hyst = np.zeros((N_TAXELS, 3))
            if st.hot is not None:
                st.hot[:] = False
        ah, i = self._ahead, self._advance_idle(t_s)
        return ah.idle[i], ah.idle_N[i]

    def _advance_idle(self, t_s: float) -> int:
        """:meth:`_advance`, with that sample's unloaded reading made ready (``_ahead.idle[i]``)."""
        i = self._advance(t_s)
        ah = self._ahead
        if not ah.idle_at <= i < ah.idle_end:
            self._idle(ah, i)
        return i

    def kernel_args(self, t_s: float) -> tuple | None:
        """The transducer's arguments of :func:`kernels.transduce_sample` (after the forces) and
        :func:`kernels.rigid_sample` for a sample at ``t_s`` s, the clock and the random part advanced as
        :meth:`sample` does (the caller runs the kernel at once: it updates the play operator's state
        in place); None (nothing advanced) where the compiled kernels are not used."""
        if not self._use_kernels():
            return None
        i = self._advance_idle(t_s)
        ah, st = self._ahead, self.state
        perm3, blocks, tblock, maps, base, nom = self._kernel_maps()
        if st.hot is None or len(st.hot) != len(blocks):
            st.hot = np.ones(len(blocks), np.bool_)
        return (perm3, blocks, tblock, maps, st.hyst, 0.5 * self.params.hysteresis_frac, ah.rest, i, base, nom, st.hot,
                ah.idle[i], ah.idle_N[i])

    def _advance(self, t_s: float) -> int:
        """Take the sample at ``t_s`` s: the time step since the last one (to 1 ns), the next row of the
        block drawn ahead (a new block once it is used up) with its drift and rest reading predicted
        for that step; returns the row."""
        st = self.state
        dt = round(t_s - st.t_last, 9) if st.t_last is not None and t_s > st.t_last else 0.0
        st.t_last = t_s
        ah = self._ahead
        if ah.i >= len(ah.noise):
            st.drift = st.drift.copy()  # it may be a row of the buffers about to be refilled
            ah.refill(self.rng)
        i = ah.i
        if ah.dt != dt:
            if dt == self._last_dt:  # a new steady step: predict the rest of the block with it
                self._predict(ah, dt)
            else:  # an irregular step: this sample alone
                self._step_one(ah, dt)
        self._last_dt = dt
        ah.i = i + 1
        st.drift = ah.drift[i]
        return i

    def _use_kernels(self) -> bool:
        return kernels.enabled() if self.compiled is None else bool(self.compiled) and kernels.enabled()

    def _predict(self, ah: _Ahead, dt_s: float) -> None:
        """Fill the drift walk and the rest readings of the block's samples ``ah.i..`` assuming each
        advances the time by ``dt_s`` s (from the current drift state)."""
        i, prm = ah.i, self.params
        if self._use_kernels():
            a, s = self._drift_step(dt_s) if dt_s > 0 else (1.0, np.zeros(3))
            B = len(ah.noise)
            maps = self._kernel_maps()
            kernels.predict_block(ah.bits.reshape(B, -1), ah.noise.reshape(B, -1), ah.drift.reshape(B, -1),
                                  ah.rest.reshape(B, -1), i, np.ascontiguousarray(self.state.drift).reshape(-1), a,
                                  s * UNIFORM_SCALE, s * (UNIFORM_SCALE * UNIFORM_MID),
                                  np.array([prm.noise_std_x_LSB, prm.noise_std_y_LSB, prm.noise_std_z_LSB]),
                                  maps[4], dt_s > 0, ah.idle.reshape(B, -1), ah.idle_N.reshape(B, -1), maps[5])
            ah.dt, ah.idle_at, ah.idle_end = dt_s, i, B  # the unloaded readings too
            return
        if dt_s > 0:
            a, s = self._drift_step(dt_s)
            step = np.multiply(ah.bits[i:], s * UNIFORM_SCALE, out=ah.tmp[i:])  # innovations x their std
            step -= s * (UNIFORM_SCALE * UNIFORM_MID)
            d = self.state.drift
            for k in range(i, len(ah.noise)):
                d = np.multiply(d, a, out=ah.drift[k])
                d += step[k - i]
        else:
            ah.drift[i:] = self.state.drift
        rest = ah.rest[i:]
        np.multiply(ah.noise[i:], [prm.noise_std_x_LSB, prm.noise_std_y_LSB, prm.noise_std_z_LSB], out=rest)
        rest += self.baseline
        rest += ah.drift[i:]
        ah.dt, ah.idle_at, ah.idle_end = dt_s, 0, 0

    def _step_one(self, ah: _Ahead, dt_s: float) -> None:
        """The drift and rest reading of the block's sample ``ah.i`` alone, after a step of ``dt_s`` s;
        the block's later samples are predicted again when the step is steady."""
        i, prm = ah.i, self.params
        d = ah.drift[i]
        if dt_s > 0:
            a, s = self._drift_step(dt_s)
            np.multiply(ah.bits[i], s * UNIFORM_SCALE, out=d)
            d -= s * (UNIFORM_SCALE * UNIFORM_MID)
            d += a * self.state.drift
        else:
            d[:] = self.state.drift
        rest = np.multiply(ah.noise[i], [prm.noise_std_x_LSB, prm.noise_std_y_LSB, prm.noise_std_z_LSB], out=ah.rest[i])
        rest += self.baseline
        rest += d
        ah.dt, ah.idle_at, ah.idle_end = None, 0, 0

    def _idle(self, ah: _Ahead, i: int) -> None:
        """The unloaded readings (counts and N) of the block's sample ``i`` and, if they are predicted,
        its later ones, from their rest readings."""
        e = len(ah.noise) if ah.dt is not None else i + 1
        c = np.rint(ah.rest[i:e], out=ah.tmp[i:e])
        np.clip(c, 0, 0xFFFF, out=c)
        ah.idle[i:e] = c
        c -= self.baseline
        np.divide(c, self.nominal_sensitivity, out=ah.idle_N[i:e])
        ah.idle_at, ah.idle_end = i, e

    def _drift_step(self, dt_s: float) -> tuple[float, np.ndarray]:
        """Drift decay ``a = exp(-dt / tau)`` and the (3,) std of the drift innovation ``sqrt(1 - a^2)
        drift_std`` per axis (cached per step length and parameters)."""
        prm = self.params
        key = (dt_s, prm.drift_std_x_LSB, prm.drift_std_y_LSB, prm.drift_std_z_LSB, prm.drift_tau_s)
        hit = self._drift_cache.get(key)
        if hit is None:
            a = float(np.exp(-dt_s / prm.drift_tau_s))
            if len(self._drift_cache) > 256:
                self._drift_cache.clear()
            hit = self._drift_cache[key] = (a, np.sqrt(1 - a * a) * np.array(key[1:4]))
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
