"""`twin calibrate --modules`: fit the module model, write the transducer TOML and its report.

Everything is read and fitted before anything is written; the files (``NAME.toml``, its baseline CSV,
``NAME.report.json``, ``NAME.report.md``, ``NAME.report.png``) are each written atomically, and if one
of them fails the ones already written by this run are removed again.
"""
from __future__ import annotations

import io
import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from twin.config import atomic_write_bytes, atomic_write_text, config_to_dict, dumps_toml
from twin.tactile.module_fit import (
    AXES,
    GLOBAL_FIELDS,
    ModuleFitResult,
    apply_fit,
    base_sensitivity,
    expand_sources,
    fit_modules,
    module_geometry,
    read_module_recording,
    split_names,
)
from twin.tactile.transducer import CalibrationError, TransducerParams, fit_baseline, load_baseline


def _plot_png(fit: ModuleFitResult, n_channels: int = 4) -> bytes:
    """Real vs fitted counts (above the baseline) of the most loaded channels of a held-out recording."""
    import matplotlib  # imported on use: matplotlib is heavy to load

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # imported on use: matplotlib is heavy to load

    tr = fit.traces
    real, fitted = np.asarray(tr["real"]), np.asarray(tr["fitted"])
    rng = np.abs(real).max(axis=0)  # (48,)
    chans = [int(np.argmax(rng.reshape(16, 3)[:, 2])) * 3 + 2]  # the most loaded normal channel, its shear
    chans += [chans[0] - 2, chans[0] - 1]
    chans += [c for c in np.argsort(-rng) if c not in chans][: max(0, n_channels - 3)]
    fig, axs = plt.subplots(len(chans), 1, figsize=(8, 2.2 * len(chans)), sharex=True)
    for ax, c in zip(np.atleast_1d(axs), chans):
        ax.plot(tr["frame"], real[:, c], "k-", lw=1.2, label="real")
        ax.plot(tr["frame"], fitted[:, c], "r--", lw=1.0, label="fitted")
        ax.set_ylabel(f"taxel {c // 3 + 1} {AXES[c % 3]}\n(counts)")
        ax.grid(alpha=0.3)
    np.atleast_1d(axs)[0].legend(loc="upper left")
    np.atleast_1d(axs)[0].set_title(f"held-out {tr['recording']}: real vs fitted module model")
    np.atleast_1d(axs)[-1].set_xlabel("frame")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    return buf.getvalue()


def _markdown(name: str, fit: ModuleFitResult, params: TransducerParams, base_name: str) -> str:
    lines = [f"# Module calibration `{name}`", "",
             f"Fitted on {len(fit.train)} training recordings ({fit.n_frames_train} frames), reported on "
             f"{len(fit.test)} held-out recordings ({fit.n_frames_test} frames, per-frame contact state re-fitted, "
             f"global parameters fixed); {fit.seconds:.1f} s. Other fields from `{base_name}`.", "",
             f"- training: {', '.join(fit.train)}", f"- held out: {', '.join(fit.test)}", "",
             "| parameter | fitted |", "|---|---|"]
    for k in GLOBAL_FIELDS + tuple(k for k in fit.params if k.startswith("sensitivity_")):
        lines.append(f"| {k} | {fit.params[k]:.4g} |")
    for kind, v in fit.params.get("module_sensitivity_LSB_per_N", {}).items():
        lines.append(f"| module_sensitivity_LSB_per_N.{kind} | {', '.join(f'{x:.4g}' for x in v)} |")
    lines += ["", "| axis | held-out R² | held-out RMSE (counts) | training R² | signal RMS (counts) |",
              "|---|---|---|---|---|"]
    for ax in AXES:
        te, trn = fit.metrics_test[ax], fit.metrics_train[ax]
        lines.append(f"| {ax} | {te['r2']:.3f} | {te['rmse_LSB']:.1f} | {trn['r2']:.3f} | {te['signal_rms_LSB']:.1f} |")
    lines += ["", "| rest noise (counts) | x | y | z |", "|---|---|---|---|",
              "| fitted (training median) | " + " | ".join(f"{v:.3f}" for v in fit.noise_fitted_LSB) + " |",
              "| measured (held out) | " + " | ".join(f"{v:.3f}" for v in fit.noise_measured_test_LSB) + " |", "",
              "Baselines: per recording, the median of its rest frames "
              f"({min(fit.n_rest.values())}-{max(fit.n_rest.values())} frames).",
              f"Gains: {'fitted to the force labels' if fit.gains_fitted else 'not identifiable without force labels; kept'}"
              f" (x/y/z {' / '.join(f'{v:.1f}' for v in base_sensitivity(params, module_geometry()))} LSB/N).", ""]
    return "\n".join(lines)


def calibrate_modules(name: str, out: Path, base_path: Path, params: TransducerParams,
                      modules: list, rest: list | None = None, loaded: list | None = None,
                      test: list[str] | None = None, holdout: int | None = None, **fit_kw):
    """The module branch of :func:`twin.tactile.calibrate.calibrate` (same report type)."""
    from twin.tactile.calibrate import MIN_NOISE_FRAMES, CalibrationReport, load_recording, save_baseline

    if loaded:
        raise CalibrationError("--loaded (hand frames with forces) and --modules are separate fits: run them apart")
    geo = module_geometry()
    recs = [read_module_recording(p, geo) for p in expand_sources(modules)]
    rec = load_recording(rest) if rest else None  # every input is read before anything is written
    held = split_names([r.name for r in recs], test, holdout)
    fit = fit_modules(recs, held, params, geometry=geo, **fit_kw)
    if rec is not None:
        baseline = fit_baseline(rec.counts)
        note = f"rest baseline fitted by twin calibrate from {len(rec.counts)} frames:\n" + "\n".join(rec.sources[:20])
    else:
        bp = Path(params.baseline_file)
        baseline = load_baseline(bp if bp.is_absolute() else base_path.parent / bp)
        note = f"rest baseline of {base_path.name} ({params.baseline_file}), kept by twin calibrate"
    params = apply_fit(replace(params, name=name, baseline_file=f"{name}_baseline.csv"), fit)
    if rec is not None and len(rec.counts) >= MIN_NOISE_FRAMES:  # the hand's own rest noise wins over the module's
        sd = np.median(rec.counts.astype(float).std(axis=0), axis=0)
        params = replace(params, noise_std_x_LSB=float(sd[0]), noise_std_y_LSB=float(sd[1]), noise_std_z_LSB=float(sd[2]))
    params.validate()
    toml_path = out / f"{name}.toml"
    header = (f"# Transducer fitted by `twin calibrate --modules` to {len(recs)} module recordings "
              f"({', '.join(fit.params)} and the rest noise); other fields from {base_path.name}.\n")
    b = np.asarray(baseline, float)
    sens = [float(v) for v in base_sensitivity(params, geo)] if fit.gains_fitted else None
    rep = CalibrationReport(name, toml_path, len(rec.counts) if rec is not None else 0, 0,
                            [float(v) for v in b.mean(0)], [float(v) for v in b.std(0)],
                            [params.noise_std_x_LSB, params.noise_std_y_LSB, params.noise_std_z_LSB],
                            sens, 0, modules=fit.report())
    png = _plot_png(fit)
    md = _markdown(name, fit, params, base_path.name)
    writes = [(out / params.baseline_file, lambda p: save_baseline(baseline, p, comment=note)),
              (toml_path, lambda p: atomic_write_text(p, header + dumps_toml(config_to_dict(params)))),
              (out / f"{name}.report.json", lambda p: atomic_write_text(p, json.dumps(rep.to_dict(), indent=2))),
              (out / f"{name}.report.md", lambda p: atomic_write_text(p, md)),
              (out / f"{name}.report.png", lambda p: atomic_write_bytes(p, png))]
    done: list[Path] = []
    try:
        for path, write in writes:
            write(path)
            done.append(path)
    except BaseException:
        for p in done:
            p.unlink(missing_ok=True)
        raise
    return rep
