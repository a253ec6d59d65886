"""Fit the twin's tactile module model to real uSkin 4x4 module recordings (`twin calibrate --modules`).

The model of one uSPa44 module (16 taxels, pitch 4.67 mm; the geometry of the hand's module
:data:`MODULE_ID` projected onto its own shear axes, taxels row-major over the 4x4 grid):

* a per-frame contact state ``(cx, cy, Fn, Tx, Ty, a)``: a Gaussian pressure patch of radius ``a``
  centred at ``(cx, cy)`` in the module plane that integrates to the normal force ``Fn`` over the
  plane (taxel ``i`` carries ``Fn pitch^2 / (2 pi a^2) exp(-|p_i - c|^2 / (2 a^2))``), the tangential
  force ``(Tx, Ty)`` spread over the same patch: per-taxel forces (16, 3) N;
* the transducer's linear module map (:mod:`twin.tactile.transducer`: crosstalk spread, radial
  Poisson shear, zero-sum negative rim, then the per-axis sensitivity), counts above the baseline.

Global parameters (shared by every recording): ``spread_frac``, ``spread_sigma_m``, ``poisson_frac``,
``poisson_sigma_m``, ``rim_frac``, ``rim_sigma_m`` and, only where some recording carries force labels,
the per-axis sensitivity. Without labels the absolute force scale is not observable (a free ``Fn``
per frame absorbs any gain), so the sensitivities stay those of the base transducer. Per recording:
the baseline, the median of its rest frames (recordings start without contact). The rest noise is the
median over channels of ``std(diff(rest)) / sqrt(2)`` (slow drift removed).

Global parameters are fitted jointly with the per-frame states of the training recordings
(``scipy.optimize.least_squares``, sparse Jacobian); on held-out recordings the per-frame states are
re-fitted with the global parameters fixed, and per-axis R^2 / RMSE (counts) are reported.
"""
from __future__ import annotations

import csv
import fnmatch
import io
import os
import zipfile
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from twin.tactile.transducer import CalibrationError, TransducerParams, block_map, neighbour_maps

MODULE_ID = "10"  # a uSPa44 (4x4) on link_1.0: the geometry of a 4x4 module
N_MOD = 16
AXES = "xyz"
MODULE_SUFFIXES = (".npz", ".csv", ".json", ".jsonl")
REST_THRESHOLD_LSB = 40.0  # a frame departing this far from the first frames' median is in contact
REST_MARGIN = 5  # frames dropped before the detected contact onset
MIN_REST_FRAMES = 10
FRAME_STRIDE = 3  # fit every 3rd frame ...
MAX_FRAMES_PER_RECORDING = 60  # ... and at most this many per recording (a longer one: a wider stride)
# global parameters fitted (mm for the widths inside the fit), their bounds
GLOBAL_FIELDS = ("spread_frac", "spread_sigma_m", "poisson_frac", "poisson_sigma_m", "rim_frac", "rim_sigma_m")
_GLOBAL_BOUNDS = ((0.0, 0.9), (1.0, 12.0), (0.0, 1.5), (1.0, 12.0), (0.0, 0.99), (1.0, 12.0))
# further starting points of the shape parameters (the fit has local optima: spread and rim trade)
EXTRA_STARTS = ((0.05, 4.0, 0.03, 4.0, 0.6, 4.0), (0.3, 6.0, 0.2, 3.0, 0.3, 6.0))
_GAIN_BOUNDS = (0.05, 20.0)  # relative to the base sensitivity, where labels exist
# per-frame state: cx, cy (mm), Fn (N), Tx, Ty (N), a (mm)
_STATE_LO = np.array([-15.0, -15.0, 0.0, -200.0, -200.0, 0.8])
_STATE_HI = np.array([15.0, 15.0, 400.0, 200.0, 200.0, 30.0])


# ---------------------------------------------------------------------------------------- geometry
@dataclass(frozen=True)
class ModuleGeometry:
    """A 4x4 module in its own plane: ``xy_mm`` (16, 2) taxel centres (row-major, module centred),
    ``server_index`` (16,) the hand taxels they are (same order), ``pitch_mm``, ``module_type``."""

    xy_mm: np.ndarray
    server_index: np.ndarray
    pitch_mm: float
    module_type: str = "uSPa44"


def module_geometry(spec=None, module: str = MODULE_ID) -> ModuleGeometry:
    """The hand module ``module``'s taxels, row-major, projected onto its shear_x / shear_y axes."""
    from twin.hand import load_hand

    lay = (spec or load_hand()).layout
    if module not in lay.module_indices:
        raise CalibrationError(f"module {module!r}: not a module of the hand (known: {sorted(lay.module_indices)})")
    idx = np.asarray(lay.module_indices[module])
    if len(idx) != N_MOD:
        raise CalibrationError(f"module {module!r}: has {len(idx)} taxels, a 4x4 module has {N_MOD}")
    idx = idx[np.lexsort((lay.col[idx], lay.row[idx]))]
    p = lay.pos_m[idx] - lay.pos_m[idx].mean(axis=0)
    xy = np.stack([(p * lay.shear_x[idx]).sum(1), (p * lay.shear_y[idx]).sum(1)], axis=1) * 1e3
    d = np.sqrt(((xy[:, None] - xy[None]) ** 2).sum(-1))
    pitch = float(np.median(np.where(d > 1e-6, d, np.inf).min(axis=1)))
    return ModuleGeometry(xy, idx, pitch, str(np.asarray(lay.module_type)[idx[0]]))


def base_sensitivity(params: TransducerParams, geo: ModuleGeometry) -> np.ndarray:
    """The (3,) LSB/N the transducer gives this module's taxels: its module type's entry of
    ``module_sensitivity_LSB_per_N`` where the parameters have one, else the per-axis fields."""
    per_type = params.module_sensitivity_LSB_per_N
    if geo.module_type in per_type:
        return np.asarray(per_type[geo.module_type], float)
    return np.array([params.sensitivity_x_LSB_per_N, params.sensitivity_y_LSB_per_N, params.sensitivity_z_LSB_per_N])


def module_map(xy_mm: np.ndarray, spread_frac: float, spread_sigma_mm: float, poisson_frac: float,
               poisson_sigma_mm: float, rim_frac: float, rim_sigma_mm: float,
               sensitivity: np.ndarray) -> np.ndarray:
    """The transducer's linear map of one flat module (48, 48) LSB/N, flattened ``(taxel, axis)``:
    crosstalk spread, Poisson shear from the spread normal loads, the zero-sum negative rim, then the
    per-axis ``sensitivity`` (3,) (unit scatter and cross-axis coupling left out: identity).

    The transducer's own :func:`~twin.tactile.transducer.neighbour_maps` and
    :func:`~twin.tactile.transducer.block_map` for one module whose shear axes are the plane's x / y
    (checked against :meth:`~twin.tactile.transducer.Transducer.module_block` in the tests)."""
    m = len(xy_mm)
    S, P, R = neighbour_maps(xy_mm[:, None, :] - xy_mm[None, :, :], np.ones((m, m), bool), spread_frac,
                             spread_sigma_mm, poisson_frac, poisson_sigma_mm, rim_frac, rim_sigma_mm)
    V = block_map(S, P, R)
    V *= np.asarray(sensitivity, float)[None, :, None, None]
    return V.reshape(3 * m, 3 * m)


def contact_forces(states: np.ndarray, xy_mm: np.ndarray, pitch_mm: float) -> np.ndarray:
    """Per-taxel forces (N, 16, 3) of per-frame contact states (N, 6) ``cx, cy [mm], Fn, Tx, Ty [N],
    a [mm]``: a Gaussian pressure patch integrating to Fn (and the tangential force on the same patch)."""
    s = np.atleast_2d(states)
    a2 = s[:, 5:6] ** 2
    r2 = (xy_mm[None, :, 0] - s[:, 0:1]) ** 2 + (xy_mm[None, :, 1] - s[:, 1:2]) ** 2
    w = pitch_mm ** 2 / (2 * np.pi * a2) * np.exp(-r2 / (2 * a2))  # (N, 16) share of the patch per taxel
    return np.stack([s[:, 3:4] * w, s[:, 4:5] * w, s[:, 2:3] * w], axis=-1)


# ------------------------------------------------------------------------------------------ readers
@dataclass
class ModuleRecording:
    """One module recording: ``counts`` (T, 16, 3) raw counts (row-major taxels, axes x, y, z),
    ``force_N`` (T, 16, 3) newton labels or None."""

    name: str
    source: str
    counts: np.ndarray
    force_N: np.ndarray | None = None


def _check_module_array(path: Path, key: str, a) -> np.ndarray:
    try:
        a = np.asarray(a, dtype=float)
    except (TypeError, ValueError) as exc:
        raise CalibrationError(f"{path}: field '{key}': not numeric ({exc})") from None
    if a.ndim != 3 or a.shape[1:] != (N_MOD, 3) or len(a) == 0:
        raise CalibrationError(f"{path}: field '{key}': expected shape (T, 16, 3), got {a.shape}")
    if not np.isfinite(a).all():
        t = int(np.argwhere(~np.isfinite(a))[0][0])
        raise CalibrationError(f"{path}: field '{key}': non-finite value at frame {t}")
    return a


def _read_npz(path: Path) -> ModuleRecording:
    try:
        with np.load(path, allow_pickle=False) as z:
            keys = set(z.files)
            counts = z["counts"] if "counts" in keys else None
            force = z["force_N"] if "force_N" in keys else None
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise CalibrationError(f"{path}: not a readable .npz archive ({exc})") from None
    if counts is None:
        raise CalibrationError(f"{path}: field 'counts' missing (T, 16, 3 raw counts; a module fit needs "
                               f"counts{', force_N alone is not enough' if force is not None else ''})")
    c = _check_module_array(path, "counts", counts)
    f = None if force is None else _check_module_array(path, "force_N", force)
    if f is not None and len(f) != len(c):
        raise CalibrationError(f"{path}: field 'force_N': {len(f)} frames, 'counts' has {len(c)}")
    return ModuleRecording(path.stem, str(path), c, f)


def xela_log_columns(prefix: str = "") -> list[str]:
    """xela_log CSV column names of a 4x4 module: ``1X, 1Y, 1Z, ..., 16Z`` (``prefix`` "Force ")."""
    return [f"{prefix}{i}{a}" for i in range(1, N_MOD + 1) for a in "XYZ"]


def _read_xela_log(path: Path) -> ModuleRecording:
    from twin.tactile.calibrate import _read_text

    text = _read_text(path)
    rows = csv.reader(io.StringIO(text))
    try:
        header = [h.strip() for h in next(rows)]
    except StopIteration:
        raise CalibrationError(f"{path}: empty file: expected a xela_log CSV header") from None
    col = {h: k for k, h in enumerate(header)}
    raw = xela_log_columns()
    missing = [c for c in raw if c not in col]
    if missing:
        raise CalibrationError(f"{path}: column '{missing[0]}' missing: expected xela_log columns "
                               f"'Receive time, Send time, Message number, 1X ... 16Z[, Force 1X ... Force 16Z]'")
    forces = xela_log_columns("Force ")
    has_f = [c in col for c in forces]
    if any(has_f) and not all(has_f):
        raise CalibrationError(f"{path}: column '{forces[has_f.index(False)]}' missing (some 'Force' columns present)")
    want = [col[c] for c in raw] + ([col[c] for c in forces] if all(has_f) else [])
    vals = []
    for line, r in enumerate(rows, start=2):
        if not r or all(not v.strip() for v in r):
            continue
        try:
            vals.append([float(r[k]) for k in want])
        except (IndexError, ValueError):
            bad = next(k for k in want if k >= len(r) or not _is_float(r[k]))
            raise CalibrationError(f"{path}: line {line}: field '{header[bad]}': "
                                   f"{'missing' if bad >= len(r) else repr(r[bad][:20])} is not a number") from None
    if not vals:
        raise CalibrationError(f"{path}: no data rows after the header")
    a = np.asarray(vals)
    c = _check_module_array(path, "1X..16Z", a[:, :48].reshape(-1, N_MOD, 3))
    f = _check_module_array(path, "Force 1X..16Z", a[:, 48:].reshape(-1, N_MOD, 3)) if a.shape[1] > 48 else None
    return ModuleRecording(path.stem, str(path), c, f)


def _is_float(v: str) -> bool:
    try:
        float(v)
        return True
    except ValueError:
        return False


def _read_hand_frames(path: Path, geometry: ModuleGeometry) -> ModuleRecording:
    from twin.tactile.calibrate import _frames_from_json

    counts, forces, _ = _frames_from_json(path)
    idx = geometry.server_index
    c = np.stack(counts)[:, idx].astype(float)
    f = np.stack(forces)[:, idx].astype(float) if all(x is not None for x in forces) else None
    return ModuleRecording(path.stem, str(path), c, f)


def read_module_recording(path: str | os.PathLike, geometry: ModuleGeometry | None = None) -> ModuleRecording:
    """One module recording: ``.npz`` (``counts`` and optionally ``force_N``, (T, 16, 3)), xela_log
    ``.csv`` (``1X..16Z`` raw counts, optionally ``Force 1X..16Z``) or xela_server frames
    (``.json`` / ``.jsonl``: hand frames, the taxels of ``geometry``'s module). CalibrationError
    names the file and the field for anything else."""
    p = Path(path)
    if not p.is_file():
        raise CalibrationError(f"{p}: no such file")
    if p.suffix == ".npz":
        return _read_npz(p)
    if p.suffix == ".csv":
        return _read_xela_log(p)
    if p.suffix in (".json", ".jsonl"):
        return _read_hand_frames(p, geometry or module_geometry())
    raise CalibrationError(f"{p}: unsupported module recording format {p.suffix or '(no suffix)'!r}: expected "
                           f"{', '.join(MODULE_SUFFIXES)}")


def expand_sources(sources: list[str | os.PathLike]) -> list[Path]:
    """Module recording files: named, found below folders (by suffix) or matched by globs."""
    from twin.tactile.calibrate import expand_paths

    return expand_paths(sources, MODULE_SUFFIXES, "module recordings")


# ------------------------------------------------------------------------------------ rest frames
def rest_frames(counts: np.ndarray, threshold_lsb: float = REST_THRESHOLD_LSB) -> int:
    """How many leading frames are at rest: those before the first frame that departs more than
    ``threshold_lsb`` on any channel from the median of the first 5, less a margin of 5 frames."""
    c = np.asarray(counts, float).reshape(len(counts), -1)
    b = np.median(c[:5], axis=0)
    dev = np.abs(c - b).max(axis=1) > threshold_lsb
    onset = int(np.argmax(dev)) if dev.any() else len(c)
    return max(0, onset - REST_MARGIN) if dev.any() else len(c)


def rest_noise(counts: np.ndarray) -> np.ndarray:
    """Temporal noise per axis (3,) of rest frames (T, 16, 3): median over taxels of
    ``std(diff) / sqrt(2)`` (white noise, the slow drift removed)."""
    d = np.diff(np.asarray(counts, float), axis=0)
    return np.median(d.std(axis=0) / np.sqrt(2.0), axis=0)


# ---------------------------------------------------------------------------------------- the fit
@dataclass
class _Frames:
    """Frames of several recordings stacked for the fit: ``delta`` (N, 48) counts above the baseline,
    ``labels`` (N, 48) N or None, ``rec`` (N,) recording index, ``t`` (N,) frame index."""

    delta: np.ndarray
    labels: np.ndarray | None
    rec: np.ndarray
    t: np.ndarray


def _pick_frames(n: int, stride: int, cap: int) -> np.ndarray:
    step = max(stride, int(np.ceil(n / cap))) if cap else stride
    return np.arange(0, n, step)


def _stack(recs: list[ModuleRecording], baselines: list[np.ndarray], stride: int, cap: int,
           with_labels: bool) -> _Frames:
    d, lab, ri, ti = [], [], [], []
    for k, (r, b) in enumerate(zip(recs, baselines)):
        sel = _pick_frames(len(r.counts), stride, cap)
        d.append((r.counts[sel] - b).reshape(len(sel), -1))
        lab.append(r.force_N[sel].reshape(len(sel), -1) if r.force_N is not None
                   else np.full((len(sel), 3 * N_MOD), np.nan))
        ri.append(np.full(len(sel), k))
        ti.append(sel)
    labels = np.concatenate(lab) if with_labels else None
    return _Frames(np.concatenate(d), labels, np.concatenate(ri), np.concatenate(ti))


@dataclass
class ModuleFitResult:
    """The fitted globals and what they explain."""

    params: dict  # TransducerParams fields fitted (SI units)
    gains_fitted: bool
    train: list[str]
    test: list[str]
    baselines: dict[str, list[list[float]]]  # per recording (16, 3) counts
    n_rest: dict[str, int]
    noise_fitted_LSB: list[float]  # median of the training recordings' rest noise, per axis
    noise_measured_test_LSB: list[float]  # the same on the held-out recordings
    metrics_train: dict
    metrics_test: dict
    n_frames_train: int
    n_frames_test: int
    seconds: float
    n_evaluations: int = 0
    taxel_order: list[int] | None = None  # grid cell of each recorded taxel (None: row-major)
    traces: dict = field(default_factory=dict)  # a held-out recording's real vs fitted counts, for the plot

    def report(self) -> dict:
        d = {k: v for k, v in self.__dict__.items() if k != "traces"}
        return d


def _axis_metrics(delta: np.ndarray, pred: np.ndarray) -> dict:
    D = delta.reshape(len(delta), N_MOD, 3)
    P = pred.reshape(len(pred), N_MOD, 3)
    out = {}
    for a, ax in enumerate(AXES):
        res = D[:, :, a] - P[:, :, a]
        tot = D[:, :, a] - D[:, :, a].mean()
        out[ax] = {"r2": float(1 - (res ** 2).sum() / max((tot ** 2).sum(), 1e-12)),
                   "rmse_LSB": float(np.sqrt((res ** 2).mean())),
                   "signal_rms_LSB": float(np.sqrt((tot ** 2).mean()))}
    return out


def _candidates(geo: ModuleGeometry) -> np.ndarray:
    """The patch centres and radii (C, 3) ``cx, cy, a`` (mm) searched per frame: centres on a grid
    over and beyond the module (half a pitch past its edge), radii from a third of a pitch to 20 mm."""
    ext = np.abs(geo.xy_mm).max() + 0.5 * geo.pitch_mm
    c = np.linspace(-ext, ext, 11)
    a = np.geomspace(geo.pitch_mm / 3, 20.0, 8)
    return np.array([(x, y, r) for x in c for y in c for r in a])


def _solve3(G: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Batched 3x3 solves ``G x = b`` (..., 3, 3), (..., 3) by Cramer's rule (G broadcast over b)."""
    c0, c1, c2 = G[..., :, 0], G[..., :, 1], G[..., :, 2]
    det = (c0 * np.cross(c1, c2)).sum(-1)
    x0 = (b * np.cross(c1, c2)).sum(-1)
    x1 = (c0 * np.cross(b, c2)).sum(-1)
    x2 = (c0 * np.cross(c1, b)).sum(-1)
    return np.stack([x0, x1, x2], -1) / det[..., None]


class _Model:
    """The per-frame solve and the residuals of the global fit.

    For given globals, each frame's contact state is its best patch (centre and radius from
    :func:`_candidates`) with the forces ``(Tx, Ty, Fn)`` solved exactly by weighted linear least
    squares for that patch (``Fn >= 0``; with force labels the labels join the same least squares), so
    the global fit only varies the few global parameters (a variable-projection fit)."""

    def __init__(self, geo: ModuleGeometry, base_sens: np.ndarray, axis_w: np.ndarray, fit_gains: bool):
        self.geo, self.base_sens, self.fit_gains = geo, base_sens, fit_gains
        self.w = np.tile(axis_w, N_MOD)  # (48,) residual weight per (taxel, axis)
        self.lw = np.tile(base_sens, N_MOD) * self.w  # labels in count units, the same weights
        self.cand = _candidates(geo)
        st = np.zeros((len(self.cand), 6))
        st[:, [0, 1, 5]] = self.cand
        st[:, 2:5] = 1.0
        self.patch = contact_forces(st, geo.xy_mm, geo.pitch_mm)[:, :, 2]  # (C, 16) unit patch per candidate
        self.n_glob = len(GLOBAL_FIELDS) + (3 if fit_gains else 0)

    def sens(self, theta: np.ndarray) -> np.ndarray:
        return self.base_sens * (theta[6:9] if self.fit_gains else 1.0)

    def A(self, theta: np.ndarray) -> np.ndarray:
        return module_map(self.geo.xy_mm, *theta[:6], sensitivity=self.sens(theta))

    def _best(self, B: np.ndarray, dw: np.ndarray, patch: np.ndarray, fr: _Frames) -> tuple[np.ndarray, np.ndarray]:
        """The best candidate per frame and its forces ``(Tx, Ty, Fn)``: ``B`` (C, 48, 3) shared or
        (n, C, 48, 3) per frame, the weighted readings ``dw`` (n, 48), the unit patches (C or n x C, 16)."""
        n = len(dw)
        if B.ndim == 3:
            C = len(B)
            G = (B.transpose(0, 2, 1) @ B)[None]
            rhs = (dw @ B.transpose(1, 0, 2).reshape(3 * N_MOD, -1)).reshape(n, C, 3)
        else:
            C = B.shape[1]
            G = B.transpose(0, 1, 3, 2) @ B
            rhs = (dw[:, None, None, :] @ B)[:, :, 0, :]
        ss0 = (dw ** 2).sum(1)
        if fr.labels is not None:
            has = np.isfinite(fr.labels).all(axis=1)
            L = np.nan_to_num(fr.labels).reshape(n, N_MOD, 3)
            lw2 = (self.lw ** 2).reshape(N_MOD, 3)
            pt = np.broadcast_to(patch, (n, C, N_MOD))
            H = (pt ** 2 @ lw2) * has[:, None, None]  # diagonal of E^T diag(lw^2) E
            rhs = rhs + np.einsum("nci,nib->ncb", pt, L * lw2[None]) * has[:, None, None]
            ss0 = ss0 + ((L * lw2[None]) * L).sum((1, 2)) * has
            G = G + H[..., None] * np.eye(3)
        G = G + (1e-9 * np.trace(G, axis1=-2, axis2=-1) + 1e-12)[..., None, None] * np.eye(3)  # never singular
        coef = _solve3(G, rhs)  # (n, C, 3)
        ss = ss0[:, None] - (rhs * coef).sum(-1)
        neg = coef[..., 2] < 0  # Fn < 0: the best with Fn = 0
        if neg.any():
            g = G[..., :2, :2]
            det = g[..., 0, 0] * g[..., 1, 1] - g[..., 0, 1] * g[..., 1, 0]
            c2 = np.stack([(g[..., 1, 1] * rhs[..., 0] - g[..., 0, 1] * rhs[..., 1]) / det,
                           (g[..., 0, 0] * rhs[..., 1] - g[..., 1, 0] * rhs[..., 0]) / det], -1)
            ss2 = ss0[:, None] - (rhs[..., :2] * c2).sum(-1)
            coef = np.where(neg[..., None], np.concatenate([c2, np.zeros((n, C, 1))], -1), coef)
            ss = np.where(neg, ss2, ss)
        best = np.argmin(ss, axis=1)
        return best, coef[np.arange(n), best]

    def solve(self, theta: np.ndarray, fr: _Frames) -> tuple[np.ndarray, np.ndarray]:
        """Per-frame states (N, 6) and the weighted residuals (N, 48) (labels: (N, 96)): the best patch
        of the candidate grid, then three local refinements (centre +- h, radius x/÷ r, h and r shrinking)."""
        A3 = self.A(theta).reshape(3 * N_MOD, N_MOD, 3)
        n = len(fr.delta)
        dw = fr.delta * self.w
        At = A3.transpose(1, 0, 2).reshape(N_MOD, -1)  # (16, 48 x 3): a unit load on a taxel -> readings
        B = (self.patch @ At).reshape(-1, 3 * N_MOD, 3) * self.w[None, :, None]  # (C, 48, 3) per unit Tx, Ty, Fn
        best, cb = self._best(B, dw, self.patch, fr)
        cur = self.cand[best].copy()  # (n, 3) cx, cy, a
        step = np.array([np.diff(np.unique(self.cand[:, 0]))[0] / 2, 0.0, 0.0])
        ratio = np.exp(np.diff(np.log(np.unique(self.cand[:, 2])))[0] / 2)
        off = np.array([(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)], float)
        for _ in range(3):
            h, lr = step[0], np.log(ratio)
            cand = np.stack([cur[:, None, 0] + h * off[None, :, 0], cur[:, None, 1] + h * off[None, :, 1],
                             cur[:, None, 2] * np.exp(lr * off[None, :, 2])], -1)  # (n, 27, 3)
            st = np.zeros((n * len(off), 6))
            st[:, [0, 1, 5]] = cand.reshape(-1, 3)
            st[:, 5] = np.clip(st[:, 5], _STATE_LO[5], _STATE_HI[5])
            st[:, 2] = 1.0
            patch = contact_forces(st, self.geo.xy_mm, self.geo.pitch_mm)[:, :, 2].reshape(n, len(off), N_MOD)
            Bn = (patch @ At).reshape(n, len(off), 3 * N_MOD, 3) * self.w[None, None, :, None]
            k, cb = self._best(Bn, dw, patch, fr)
            cur = cand[np.arange(n), k]
            cur[:, 2] = np.clip(cur[:, 2], _STATE_LO[5], _STATE_HI[5])
            step, ratio = step / 2, np.sqrt(ratio)
        states = np.column_stack([cur[:, :2], cb[:, 2], cb[:, 0], cb[:, 1], cur[:, 2]])
        F = contact_forces(states, self.geo.xy_mm, self.geo.pitch_mm).reshape(n, -1)
        res = F @ self.A(theta).T * self.w - dw
        if fr.labels is not None:
            has = np.isfinite(fr.labels).all(axis=1)
            res = np.concatenate([res, np.where(has[:, None], (F - np.nan_to_num(fr.labels)) * self.lw, 0.0)], 1)
        return states, res

    def predict(self, theta: np.ndarray, states: np.ndarray) -> np.ndarray:
        F = contact_forces(states, self.geo.xy_mm, self.geo.pitch_mm).reshape(len(states), -1)
        return F @ self.A(theta).T


def fit_modules(recordings: list[ModuleRecording], test: list[str], base: TransducerParams,
                geometry: ModuleGeometry | None = None, stride: int = FRAME_STRIDE,
                cap: int = MAX_FRAMES_PER_RECORDING, max_nfev: int = 15,
                rest_threshold_lsb: float = REST_THRESHOLD_LSB,
                taxel_order: list[int] | None = None, starts=EXTRA_STARTS) -> ModuleFitResult:
    """Fit the global module parameters on the recordings not named in ``test``; report on ``test``.

    ``taxel_order``: the row-major grid cell (0..15) of each recorded taxel (default: the recorded
    order is row-major); the reported baselines and traces are in grid order then. The fit starts from
    the base parameters and from each of ``starts`` (shape parameters, widths in mm) and keeps the best."""
    import time

    from scipy.optimize import least_squares  # imported on use: scipy is heavy to load

    t0 = time.perf_counter()
    geo = geometry or module_geometry()
    if taxel_order is not None:
        order = np.asarray(taxel_order, int)
        if sorted(order.tolist()) != list(range(N_MOD)):
            raise CalibrationError(f"taxel order {order.tolist()}: must be a permutation of 0..15")
        inv = np.argsort(order)  # grid cell -> recorded taxel
        recordings = [replace(r, counts=r.counts[:, inv], force_N=None if r.force_N is None else r.force_N[:, inv])
                      for r in recordings]
    names = [r.name for r in recordings]
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise CalibrationError(f"two module recordings are named {dup!r}: names must be distinct")
    tr = [r for r in recordings if r.name not in test]
    te = [r for r in recordings if r.name in test]
    if not tr or not te:
        raise CalibrationError(f"module recordings {names}: need at least one training and one held-out "
                               f"recording (held out: {sorted(test)})")
    baselines, n_rest, noise = {}, {}, {}
    for r in recordings:
        n = rest_frames(r.counts, rest_threshold_lsb)
        if n < MIN_REST_FRAMES:
            raise CalibrationError(f"{r.source}: field 'counts': only {n} rest frames before the first contact "
                                   f"(need {MIN_REST_FRAMES}: recordings must start without contact)")
        n_rest[r.name] = n
        baselines[r.name] = np.median(r.counts[:n], axis=0)
        noise[r.name] = rest_noise(r.counts[:n])
    fit_gains = any(r.force_N is not None for r in tr)
    base_sens = base_sensitivity(base, geo)
    ftr = _stack(tr, [baselines[r.name] for r in tr], stride, cap, fit_gains)
    fte = _stack(te, [baselines[r.name] for r in te], stride, cap, False)
    axis_w = 1.0 / np.maximum(ftr.delta.reshape(-1, N_MOD, 3).std(axis=(0, 1)), 1.0)
    model = _Model(geo, base_sens, axis_w, fit_gains)
    theta0 = np.array([base.spread_frac, base.spread_sigma_m * 1e3, base.poisson_frac, base.poisson_sigma_m * 1e3,
                       base.rim_frac, base.rim_sigma_m * 1e3] + ([1.0, 1.0, 1.0] if fit_gains else []))
    lo = np.array([b[0] for b in _GLOBAL_BOUNDS] + [_GAIN_BOUNDS[0]] * (3 if fit_gains else 0))
    hi = np.array([b[1] for b in _GLOBAL_BOUNDS] + [_GAIN_BOUNDS[1]] * (3 if fit_gains else 0))
    sol, nfev = None, 0
    for start in [theta0] + [np.concatenate([s, theta0[6:]]) for s in starts]:  # keep the best training cost
        start = np.clip(start, lo + 1e-3, hi - 1e-3)
        cand = least_squares(lambda th: model.solve(th, ftr)[1].ravel(), start, bounds=(lo, hi), method="trf",
                             diff_step=1e-3, x_scale=np.maximum(np.abs(start), 0.1), max_nfev=max_nfev,
                             xtol=1e-4, ftol=1e-5)
        nfev += cand.nfev
        if sol is None or cand.cost < sol.cost:
            sol = cand
    theta = sol.x
    sens = model.sens(theta)
    s_tr, _ = model.solve(theta, ftr)
    s_te, _ = model.solve(theta, fte)
    pred_te = model.predict(theta, s_te)
    params = {"spread_frac": float(theta[0]), "spread_sigma_m": float(theta[1] * 1e-3),
              "poisson_frac": float(theta[2]), "poisson_sigma_m": float(theta[3] * 1e-3),
              "rim_frac": float(theta[4]), "rim_sigma_m": float(theta[5] * 1e-3)}
    if fit_gains:
        per_type = getattr(base, "module_sensitivity_LSB_per_N", None)
        if per_type is not None and geo.module_type in per_type:  # the module type's own entry
            params["module_sensitivity_LSB_per_N"] = {**per_type, geo.module_type: [float(v) for v in sens]}
        else:
            params.update({f"sensitivity_{ax}_LSB_per_N": float(v) for ax, v in zip(AXES, sens)})
    nf = np.median([noise[r.name] for r in tr], axis=0)
    nm = np.median([noise[r.name] for r in te], axis=0)
    # traces of the held-out recording with the largest signal, for the plot
    k = int(np.argmax([np.abs(fte.delta[fte.rec == i]).max() for i in range(len(te))]))
    sel = fte.rec == k
    traces = {"recording": te[k].name, "frame": fte.t[sel].tolist(), "real": fte.delta[sel], "fitted": pred_te[sel]}
    return ModuleFitResult(
        params=params, gains_fitted=fit_gains, train=[r.name for r in tr], test=[r.name for r in te],
        baselines={k: np.round(v, 4).tolist() for k, v in baselines.items()}, n_rest=n_rest,
        noise_fitted_LSB=[float(v) for v in nf], noise_measured_test_LSB=[float(v) for v in nm],
        metrics_train=_axis_metrics(ftr.delta, model.predict(theta, s_tr)), metrics_test=_axis_metrics(fte.delta, pred_te),
        n_frames_train=len(ftr.delta), n_frames_test=len(fte.delta), seconds=time.perf_counter() - t0, traces=traces,
        n_evaluations=int(nfev), taxel_order=None if taxel_order is None else [int(v) for v in taxel_order])


def split_names(names: list[str], test_globs: list[str] | None = None, holdout: int | None = None) -> list[str]:
    """Held-out recording names: those matching ``test_globs`` (fnmatch on the name), else ``holdout``
    of them evenly spaced in sorted name order (default a third, at least one)."""
    names = sorted(names)
    if len(names) < 2:
        raise CalibrationError(f"module recordings {names}: need at least 2 (one to train on, one held out)")
    if test_globs:
        out = [n for n in names if any(fnmatch.fnmatch(n, g) or fnmatch.fnmatch(n + ".npz", g) for g in test_globs)]
        if not out:
            raise CalibrationError(f"--test {test_globs}: matches none of the module recordings {names}")
        return out
    h = max(1, len(names) // 3) if holdout is None else holdout
    if not 1 <= h < len(names):
        raise CalibrationError(f"--holdout {h}: must be 1..{len(names) - 1} for {len(names)} module recordings")
    idx = np.rint(np.linspace(0, len(names) - 1, h + 2)[1:-1]).astype(int)
    return [names[i] for i in sorted(set(idx.tolist()))]


def apply_fit(params: TransducerParams, fit: ModuleFitResult) -> TransducerParams:
    """``params`` with the fitted module fields and the rest noise replaced."""
    noise = {f"noise_std_{ax}_LSB": v for ax, v in zip(AXES, fit.noise_fitted_LSB)}
    return replace(params, **fit.params, **noise)
