"""Calibrate the simulated taxels against recorded real uSkin data (`twin calibrate`).

Inputs are what a lab already has:

* xela_server frames — one frame per ``.json`` file (as the server sends it) or a JSON-lines
  recording (one frame per line, e.g. logged from the WebSocket);
* real trial files (``.h5``, any domain) — their ``tactile_counts``.

From **unloaded** recordings it fits the per-taxel rest baseline (median) and, with ≥ 10 frames,
the temporal noise per axis; from **loaded** xela frames that carry ``calibrated`` forces (server
``calibration=on``) it fits a per-taxel, per-axis sensitivity (LSB/N, least squares through the
baseline). The result is a transducer TOML next to its data files, usable as
``SimBackendConfig(transducer=...)`` / ``twin run --transducer``.
"""
from __future__ import annotations

import glob
import json
import os
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from twin.assets import asset_dir
from twin.config import atomic_write_text, config_to_dict, dumps_toml, load_config
from twin.core.trial import TrialError, read_trial
from twin.hand.spec import N_TAXELS
from twin.tactile.transducer import (
    DEFAULT_CONFIG,
    CalibrationError,
    TransducerParams,
    fit_baseline,
    fit_sensitivity,
    save_baseline,
)
from twin.tactile.xela import FrameError, parse_frame

MIN_NOISE_FRAMES = 10
FRAME_SUFFIXES = (".json", ".jsonl")  # xela_server frames, one per file or one per line
TRIAL_SUFFIXES = (".h5",)


@dataclass
class Recording:
    """Frames from one or more sources: counts (T, 368, 3) uint16, forces_N (T, 368, 3) or None."""

    counts: np.ndarray
    forces_N: np.ndarray | None
    sources: list[str]
    models: dict[str, str]  # sensor model per source (xela_server "model"; trials: their transducer id)


def _read_text(path: Path) -> str:
    try:
        return path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as exc:
        raise CalibrationError(f"{path}: not UTF-8 text (byte {exc.start}): expected xela_server JSON frames "
                               f"({', '.join(FRAME_SUFFIXES)}) or trial files ({', '.join(TRIAL_SUFFIXES)})") from None
    except OSError as exc:
        raise CalibrationError(f"{path}: cannot read: {exc}") from None


def _frames_from_json(path: Path) -> tuple[list[np.ndarray], list[np.ndarray | None], set[str]]:
    """(counts, forces or None, sensor models) of every frame in a frame file or JSON-lines log."""
    text = _read_text(path)
    try:
        f = parse_frame(text, source=str(path))
        return [f.counts], [f.forces_N], {f.model}
    except FrameError as whole_err:
        lines = [ln for ln in text.splitlines() if ln.strip()]
        if len(lines) < 2:
            raise CalibrationError(str(whole_err)) from whole_err
        counts, forces, models = [], [], set()
        for k, ln in enumerate(lines, start=1):
            try:
                f = parse_frame(ln, source=f"{path}:{k}")
            except FrameError as exc:
                if '"Welcome"' in ln:
                    continue
                raise CalibrationError(str(exc)) from exc
            counts.append(f.counts)
            forces.append(f.forces_N)
            models.add(f.model)
        return counts, forces, models


def expand_paths(sources: list[str | os.PathLike], suffixes: tuple[str, ...], what: str = "recordings") -> list[Path]:
    """The files named, found below folders (by suffix) or matched by globs, sorted per source."""
    paths: list[Path] = []
    for s in sources:
        p = Path(s)
        if p.is_dir():
            paths += sorted(q for q in p.rglob("*") if q.suffix in suffixes)
        elif any(ch in str(s) for ch in "*?["):
            paths += sorted(Path(q) for q in glob.glob(str(s)))
        elif p.is_file():
            paths.append(p)
        else:
            raise CalibrationError(f"{s}: no such file, directory or glob match")
    if not paths:
        raise CalibrationError(f"no {what} found in {list(map(str, sources))}")
    return paths


def load_recording(sources: list[str | os.PathLike]) -> Recording:
    """Read xela JSON frames / JSON-lines recordings / trial files (files, directories or globs)."""
    paths = expand_paths(sources, (".json", ".jsonl", ".h5"))
    counts: list[np.ndarray] = []
    forces: list[np.ndarray | None] = []
    models: dict[str, str] = {}
    for p in paths:
        if p.suffix in TRIAL_SUFFIXES:
            try:
                tr = read_trial(p, load_sim=False)
            except TrialError as exc:
                raise CalibrationError(str(exc)) from None
            counts += list(tr.tactile_counts)
            forces += [None] * tr.n_ticks
            tid = tr.meta.transducer_id
            if tid.startswith("xela:"):  # a real recording names the server's sensor model
                models[str(p)] = tid[len("xela:"):]
        elif p.suffix in FRAME_SUFFIXES:
            c, f, m = _frames_from_json(p)
            if len(m) > 1:
                raise CalibrationError(f"{p}: frames of several sensor models {sorted(m)}: one hand per calibration")
            counts += c
            forces += f
            models.update({str(p): mm for mm in m})
        else:
            raise CalibrationError(f"{p}: unsupported recording format {p.suffix or '(no suffix)'!r}: expected "
                                   f"xela_server JSON frames ({', '.join(FRAME_SUFFIXES)}) or trial files "
                                   f"({', '.join(TRIAL_SUFFIXES)})")
    distinct = sorted(set(models.values()))
    if len(distinct) > 1:
        by_model = {m: [src for src, mm in models.items() if mm == m] for m in distinct}
        raise CalibrationError("recordings of several sensor models, one hand per calibration: "
                               + "; ".join(f"{m}: {', '.join(srcs[:3])}{' ...' if len(srcs) > 3 else ''}"
                                           for m, srcs in by_model.items()))
    C = np.stack(counts).astype(np.uint16)
    F = np.stack(forces) if all(f is not None for f in forces) else None
    return Recording(C, F, [str(p) for p in paths], models)


@dataclass
class CalibrationReport:
    name: str
    toml_path: Path
    n_rest_frames: int
    n_loaded_frames: int
    baseline_mean: list[float]  # x, y, z counts
    baseline_sd: list[float]
    noise_std_LSB: list[float] | None  # fitted per axis (median over taxels), None if too few frames
    sensitivity_LSB_per_N: list[float] | None  # median fitted per axis
    sensitivity_fitted_taxels: int
    modules: dict | None = None  # the module model fit (twin.tactile.module_fit), if module recordings were given

    def to_dict(self) -> dict:
        d = config_to_dict(self)
        d["toml_path"] = str(self.toml_path)
        return d


def calibrate(name: str, rest: list[str | os.PathLike] | None, out_dir: str | os.PathLike,
              loaded: list[str | os.PathLike] | None = None,
              base: str | os.PathLike | None = None, modules: list[str | os.PathLike] | None = None,
              test: list[str] | None = None, holdout: int | None = None,
              taxel_order: list[int] | None = None, fit_options: dict | None = None) -> CalibrationReport:
    """Fit a transducer from real recordings; writes ``<out>/<name>.toml`` and its CSV files (atomic).

    ``modules``: 4x4 module recordings (see :mod:`twin.tactile.module_fit`); the module model's global
    parameters are fitted on them (held out: ``test`` name globs, else ``holdout`` of them) and a
    report ``<name>.report.{json,md,png}`` is written. Without ``rest`` the base baseline is kept.
    ``fit_options``: keyword arguments of :func:`twin.tactile.module_fit.fit_modules` (``cap``, ``max_nfev``)."""
    if not name or any(c in name for c in "/\\ "):
        raise CalibrationError(f"calibration name {name!r} must be a plain file stem")
    out = Path(out_dir)
    base_path = Path(base) if base else asset_dir("calibration") / DEFAULT_CONFIG
    params = load_config(TransducerParams, base_path)
    if modules:
        from twin.tactile.module_report import calibrate_modules  # matplotlib: only when modules are fitted

        return calibrate_modules(name, out, base_path, params, modules, rest=rest, loaded=loaded, test=test,
                                 holdout=holdout, taxel_order=taxel_order, **(fit_options or {}))
    if not rest:
        raise CalibrationError("nothing to fit: give rest recordings and/or module recordings")
    rec = load_recording(rest)
    lrec = load_recording(loaded) if loaded else None  # every input is read before anything is written
    if lrec is not None:
        both = sorted(set(rec.models.values()) | set(lrec.models.values()))
        if len(both) > 1:
            raise CalibrationError(f"--rest and --loaded recordings are of different sensor models {both}")
        if lrec.forces_N is None:
            raise CalibrationError("loaded recordings must carry 'calibrated' forces (xela_server calibration=on)")
    baseline = fit_baseline(rec.counts)
    noise = None
    if len(rec.counts) >= MIN_NOISE_FRAMES:
        sd = rec.counts.astype(float).std(axis=0)  # (368, 3) temporal std per taxel
        noise = [float(v) for v in np.median(sd, axis=0)]
        params = replace(params, noise_std_x_LSB=noise[0], noise_std_y_LSB=noise[1], noise_std_z_LSB=noise[2])
    params = replace(params, name=name, baseline_file=f"{name}_baseline.csv")
    sens_med = None
    n_fit = 0
    n_loaded = 0
    sens_text = None
    if lrec is not None:
        n_loaded = len(lrec.counts)
        sens = fit_sensitivity(lrec.counts, lrec.forces_N, baseline)
        ok = np.isfinite(sens) & (sens > 0)
        n_fit = int(ok.all(axis=1).sum())
        sens = np.where(ok, sens, np.nan)
        sens_med = [float(np.nanmedian(sens[:, a])) if ok[:, a].any() else None for a in range(3)]
        params = replace(params, sensitivity_file=f"{name}_sensitivity.csv",
                         sensitivity_spread_frac=0.0,
                         **{f"sensitivity_{ax}_LSB_per_N": v for ax, v in zip("xyz", sens_med) if v is not None})
        lines = ["# per-taxel sensitivity (LSB/N) fitted by twin calibrate; empty = not loaded on that axis",
                 "server_index,x,y,z"]
        lines += [f"{i}," + ",".join("" if not np.isfinite(v) else f"{v:.4f}" for v in row)
                  for i, row in enumerate(sens)]
        sens_text = "\n".join(lines) + "\n"
    save_baseline(baseline, out / params.baseline_file,
                  comment=f"rest baseline fitted by twin calibrate from {len(rec.counts)} frames:\n"
                          + "\n".join(rec.sources[:20]))
    if sens_text is not None:
        atomic_write_text(out / params.sensitivity_file, sens_text)
    toml_path = out / f"{name}.toml"
    header = (f"# Transducer fitted by `twin calibrate` from {len(rec.counts)} rest frames"
              f"{f' and {n_loaded} loaded frames' if n_loaded else ''}; other fields from {base_path.name}.\n")
    atomic_write_text(toml_path, header + dumps_toml(config_to_dict(params)))
    b = baseline
    rep = CalibrationReport(name, toml_path, len(rec.counts), n_loaded, [float(v) for v in b.mean(0)],
                            [float(v) for v in b.std(0)], noise, sens_med, n_fit)
    atomic_write_text(out / f"{name}.report.json", json.dumps(rep.to_dict(), indent=2))
    return rep
