"""`twin calibrate --modules`: the module model fit to 4x4 module recordings (synthetic and real)."""
from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from twin.tactile.module_fit import (
    ModuleRecording,
    base_sensitivity,
    contact_forces,
    fit_modules,
    module_geometry,
    module_map,
    read_module_recording,
    rest_frames,
    split_names,
    xela_log_columns,
)
from twin.tactile.transducer import CalibrationError, Transducer, TransducerParams, load_transducer
from twin.tactile.xela import serialize_frame

SENS = np.array([1592.36, 1592.36, 1371.74])  # LSB/N of the synthetic module (the spec sheet's)


def _base() -> TransducerParams:
    """Base parameters (the fit's start) whose module-10 sensitivity is SENS (no per-module-type entry)."""
    p = replace(TransducerParams(), sensitivity_x_LSB_per_N=SENS[0], sensitivity_y_LSB_per_N=SENS[1],
                sensitivity_z_LSB_per_N=SENS[2], spread_frac=0.05, spread_sigma_m=4e-3, poisson_frac=0.03,
                poisson_sigma_m=4e-3, rim_frac=0.6, rim_sigma_m=4e-3)
    return replace(p, module_sensitivity_LSB_per_N={}) if hasattr(p, "module_sensitivity_LSB_per_N") else p
# the hidden global parameters of the synthetic module (widths in mm)
TRUTH = {"spread_frac": 0.25, "spread_sigma_m": 4.0, "poisson_frac": 0.15, "poisson_sigma_m": 4.0,
         "rim_frac": 0.45, "rim_sigma_m": 5.0}


@pytest.fixture(scope="module")
def geo(hand):
    return module_geometry(hand)


def _synthetic(geo, n_rec=4, n_frames=70, n_rest=15, gain=1.0, labels=False, seed=0):
    """Recordings of the twin's module model with the hidden TRUTH: rest, then random contacts."""
    rng = np.random.default_rng(seed)
    A = module_map(geo.xy_mm, *TRUTH.values(), sensitivity=SENS * gain)
    recs = []
    for k in range(n_rec):
        st = np.column_stack([rng.uniform(-6, 6, (n_frames, 2)), rng.uniform(0.5, 6.0, n_frames),
                              rng.uniform(-0.3, 0.3, (n_frames, 2)) * 3, rng.uniform(2.0, 9.0, n_frames)])
        st[:n_rest, 2:5] = 0.0
        F = contact_forces(st, geo.xy_mm, geo.pitch_mm)
        base = rng.uniform(20000, 45000, (16, 3))
        counts = base + (F.reshape(n_frames, -1) @ A.T).reshape(n_frames, 16, 3)
        counts = counts + rng.normal(0.0, 2.0, counts.shape)
        recs.append(ModuleRecording(f"syn{k}", f"syn{k}.npz", np.rint(counts), F if labels else None))
    return recs


def test_module_map_is_the_transducer_block(hand, geo):
    """The fit's one-module map is the transducer's own block of module 10 (row-major)."""
    p = replace(TransducerParams(), sensitivity_spread_frac=0.0, cross_axis_std=0.0, spread_frac=0.3,
                spread_sigma_m=5e-3, poisson_frac=0.2, poisson_sigma_m=3e-3, rim_frac=0.5, rim_sigma_m=6e-3)
    t = Transducer.from_params(p, spec=hand, baseline=np.zeros((368, 3)))
    sens = base_sensitivity(p, geo)  # the module type's own entry where the parameters have one
    np.testing.assert_allclose(t.nominal_sensitivity[geo.server_index], np.tile(sens, (16, 1)))
    mine = module_map(geo.xy_mm, 0.3, 5.0, 0.2, 3.0, 0.5, 6.0, sens)
    np.testing.assert_allclose(mine, t.module_block(geo.server_index), rtol=1e-9, atol=1e-9)
    assert geo.pitch_mm == pytest.approx(4.67, abs=0.01)
    with pytest.raises(ValueError):
        t.module_block(geo.server_index[:8])


def test_synthetic_recovery_of_hidden_parameters(geo):
    """Fitted on 3 recordings made with hidden parameters (2-count noise, continuous contacts, the fit
    searches a patch grid, then refines it): poisson_frac and rim_frac within 25 %, poisson_sigma_m within
    15 %, rim_sigma_m within 25 %, spread_frac within 0.15 (it trades against the patch radius), the
    held-out R^2 above 0.99 on every axis."""
    recs = _synthetic(geo)
    fit = fit_modules(recs, ["syn3"], _base(), geometry=geo, stride=1, max_nfev=25, starts=())
    p = fit.params
    assert p["poisson_frac"] == pytest.approx(TRUTH["poisson_frac"], rel=0.25)
    assert p["rim_frac"] == pytest.approx(TRUTH["rim_frac"], rel=0.25)
    assert p["poisson_sigma_m"] * 1e3 == pytest.approx(TRUTH["poisson_sigma_m"], rel=0.15)
    assert p["rim_sigma_m"] * 1e3 == pytest.approx(TRUTH["rim_sigma_m"], rel=0.25)
    assert abs(p["spread_frac"] - TRUTH["spread_frac"]) < 0.15
    assert min(m["r2"] for m in fit.metrics_test.values()) > 0.99
    assert not fit.gains_fitted and not any("sensitivity" in k for k in p)
    assert fit.n_rest == {f"syn{k}": 10 for k in range(4)}  # 15 rest frames less the 5-frame margin
    np.testing.assert_array_equal(fit.baselines["syn0"], np.round(np.median(recs[0].counts[:10], axis=0), 4))


def test_force_labels_make_the_gains_identifiable(geo):
    """With force labels the per-axis sensitivity is fitted: a unit 30 % more sensitive than the base."""
    recs = _synthetic(geo, n_rec=2, n_frames=30, gain=1.3, labels=True, seed=1)
    fit = fit_modules(recs, ["syn1"], _base(), geometry=geo, stride=1, max_nfev=8, starts=())
    assert fit.gains_fitted
    per_type = fit.params.get("module_sensitivity_LSB_per_N", {})
    got = np.array(per_type[geo.module_type] if geo.module_type in per_type
                   else [fit.params[f"sensitivity_{a}_LSB_per_N"] for a in "xyz"])
    np.testing.assert_allclose(got, 1.3 * SENS, rtol=0.1)


def test_taxel_order_is_checked(geo):
    recs = _synthetic(geo, n_rec=2, n_frames=20)
    with pytest.raises(CalibrationError, match="permutation of 0..15"):
        fit_modules(recs, ["syn1"], TransducerParams(), geometry=geo, taxel_order=[0] * 16)


def test_readers_npz_csv_jsonl(tmp_path, geo):
    rng = np.random.default_rng(0)
    counts = rng.integers(30000, 40000, (20, 16, 3)).astype(float)
    force = rng.normal(0, 0.1, (20, 16, 3))
    np.savez(tmp_path / "a.npz", counts=counts, force_N=force)
    r = read_module_recording(tmp_path / "a.npz")
    np.testing.assert_array_equal(r.counts, counts)
    np.testing.assert_allclose(r.force_N, force)
    assert r.name == "a"
    # xela_log CSV: receive/send time, message number, 1X..16Z raw, Force 1X..16Z newtons
    header = ["Receive time", "Send time", "Message number"] + xela_log_columns() + xela_log_columns("Force ")
    rows = [",".join(map(str, [1.0 + k, 0.9 + k, 100 + k] + counts[k].astype(int).ravel().tolist()
                          + np.round(force[k].ravel(), 5).tolist())) for k in range(20)]
    (tmp_path / "log.csv").write_text(",".join(header) + "\n" + "\n".join(rows) + "\n")
    r = read_module_recording(tmp_path / "log.csv")
    np.testing.assert_array_equal(r.counts, counts)
    np.testing.assert_allclose(r.force_N, force, atol=1e-5)
    (tmp_path / "raw.csv").write_text(",".join(header[:51]) + "\n" + "\n".join(",".join(x.split(",")[:51]) for x in rows))
    assert read_module_recording(tmp_path / "raw.csv").force_N is None
    # xela_server JSON-lines of the hand: module 10's taxels, row-major
    hand_counts = rng.integers(30000, 40000, (5, 368, 3)).astype(np.uint16)
    (tmp_path / "hand.jsonl").write_text("\n".join(serialize_frame(c, message=k) for k, c in enumerate(hand_counts)))
    r = read_module_recording(tmp_path / "hand.jsonl", geo)
    np.testing.assert_array_equal(r.counts, hand_counts[:, geo.server_index])
    assert r.force_N is None
    hand_f = rng.normal(0, 0.5, (5, 368, 3))
    (tmp_path / "cal.jsonl").write_text("\n".join(serialize_frame(c, message=k, forces_N=f)
                                                  for k, (c, f) in enumerate(zip(hand_counts, hand_f))))
    r = read_module_recording(tmp_path / "cal.jsonl", geo)
    np.testing.assert_allclose(r.force_N, hand_f[:, geo.server_index], atol=1e-3)


@pytest.mark.parametrize("name, content, match", [
    ("nocounts.npz", {"force_N": np.zeros((4, 16, 3))}, r"nocounts\.npz: field 'counts' missing"),
    ("shape.npz", {"counts": np.zeros((4, 24, 3))}, r"shape\.npz: field 'counts': expected shape \(T, 16, 3\)"),
    ("nan.npz", {"counts": np.full((4, 16, 3), np.nan)}, r"nan\.npz: field 'counts': non-finite value at frame 0"),
    ("frames.npz", {"counts": np.zeros((4, 16, 3)), "force_N": np.zeros((3, 16, 3))},
     r"frames\.npz: field 'force_N': 3 frames"),
    ("cols.csv", "Receive time,Send time,Message number,1X,1Y\n1,1,1,2,3\n", r"cols\.csv: column '1Z' missing"),
    ("value.csv", None, r"value\.csv: line 3: field '1Y': 'abc' is not a number"),
    ("junk.npz", b"not a zip", r"junk\.npz: not a readable \.npz"),
    ("binary.csv", b"\xff\xfe\x00", r"binary\.csv: not UTF-8"),
    ("trace.txt", "x", r"trace\.txt: unsupported module recording format '\.txt'"),
])
def test_bad_module_files_fail_with_one_error(tmp_path, name, content, match):
    path = tmp_path / name
    if isinstance(content, dict):
        np.savez(path, **content)
        if name != path.name:
            path = tmp_path / name
    elif isinstance(content, bytes):
        path.write_bytes(content)
    elif content is None:
        header = ["Receive time", "Send time", "Message number"] + xela_log_columns()
        good = ",".join(["1"] * len(header))
        path.write_text(",".join(header) + "\n" + good + "\n" + good.replace("1,1,1,1,1", "1,1,1,1,abc", 1)[:] + "\n")
    else:
        path.write_text(content)
    with pytest.raises(CalibrationError, match=match) as exc:
        read_module_recording(path)
    assert "\n" not in str(exc.value)


def test_split_by_name_is_fixed():
    names = [f"box{b}_trial{t:02d}" for b, t in ((11, 2), (11, 8), (11, 18), (11, 20), (7, 4), (7, 6), (7, 10),
                                                   (7, 12), (7, 14), (9, 0), (9, 16), (9, 22))]
    assert split_names(names[::-1]) == ["box11_trial18", "box7_trial04", "box7_trial12", "box9_trial00"]
    assert split_names(names, ["box9*"]) == ["box9_trial00", "box9_trial16", "box9_trial22"]
    assert split_names(names, holdout=1) == ["box7_trial10"]
    with pytest.raises(CalibrationError, match="matches none"):
        split_names(names, ["nope*"])
    with pytest.raises(CalibrationError, match="--holdout 12"):
        split_names(names, holdout=12)
    with pytest.raises(CalibrationError, match="need at least 2"):
        split_names(names[:1])


# held-out floors measured on the 12 real recordings with this subsample (8 train / 4 held out, see
# docs/results/calibration.md: 0.04 / 0.07 / 0.45 measured with cap=30)
REAL_FLOOR = {"x": 0.0, "y": 0.03, "z": 0.40}


def test_real_module_logs_fit_and_report(real_dir):
    logs = real_dir / "uskin_module_logs"
    recs = [read_module_recording(p) for p in sorted(logs.glob("*.npz"))]
    assert len(recs) == 12
    test = split_names([r.name for r in recs])
    fit = fit_modules(recs, test, _base(), cap=30, max_nfev=8, starts=())
    for ax, floor in REAL_FLOOR.items():
        assert fit.metrics_test[ax]["r2"] > floor, (ax, fit.metrics_test)
    # baselines exact: the median of each recording's rest frames
    for r in recs:
        n = rest_frames(r.counts)
        assert n == fit.n_rest[r.name] >= 40
        np.testing.assert_array_equal(fit.baselines[r.name], np.round(np.median(r.counts[:n], axis=0), 4))
    # the rest noise fitted on the training recordings is that of the held-out ones within 20 %
    np.testing.assert_allclose(fit.noise_fitted_LSB, fit.noise_measured_test_LSB, rtol=0.2)


def test_cli_end_to_end_writes_loadable_toml_and_report(tmp_path, real_dir, hand):
    logs = real_dir / "uskin_module_logs"
    for n in ("box7_trial04", "box9_trial16", "box11_trial20"):  # their first 150 frames
        np.savez(tmp_path / f"{n}.npz", counts=np.load(logs / f"{n}.npz")["counts"][:150])
    out = tmp_path / "cal"
    res = subprocess.run([sys.executable, "-m", "twin", "calibrate", "--name", "mod3", "--modules",
                          *map(str, sorted(tmp_path.glob("*.npz"))), "--test", "box9*", "--frames", "20",
                          "--max-evaluations", "3", "--out", str(out)],
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert "held out box9_trial16" in res.stdout
    rep = json.loads((out / "mod3.report.json").read_text())
    m = rep["modules"]
    assert m["test"] == ["box9_trial16"] and len(m["train"]) == 2
    t = load_transducer(out / "mod3.toml", spec=hand, seed=0)
    assert t.params.name == "mod3"
    for k, v in m["params"].items():
        assert getattr(t.params, k) == pytest.approx(v)
    assert t.params.noise_std_z_LSB == pytest.approx(m["noise_fitted_LSB"][2])
    assert (out / "mod3.report.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "held-out R²" in (out / "mod3.report.md").read_text()
    # a bad module file: one line naming it, exit 2, nothing written
    np.savez(tmp_path / "bad.npz", counts=np.zeros((5, 4, 3)))
    out2 = tmp_path / "cal2"
    res = subprocess.run([sys.executable, "-m", "twin", "calibrate", "--name", "x", "--modules",
                          str(tmp_path / "bad.npz"), str(tmp_path / "box7_trial04.npz"), "--out", str(out2)],
                         capture_output=True, text=True)
    assert res.returncode == 2
    assert res.stderr.strip().count("\n") == 0
    assert res.stderr.startswith(f"twin calibrate: {tmp_path / 'bad.npz'}: field 'counts'")
    assert not out2.exists()


def test_failed_write_leaves_no_partial_outputs(tmp_path, geo):
    """If the last output cannot be written, the files this run wrote before it are removed."""
    from twin.tactile.calibrate import calibrate

    for r in _synthetic(geo, n_rec=2, n_frames=25):
        np.savez(tmp_path / f"{r.name}.npz", counts=r.counts)
    out = tmp_path / "cal"
    (out / "m.report.png").mkdir(parents=True)  # a folder where the plot goes: its write fails
    with pytest.raises(OSError):
        calibrate("m", None, out, modules=[tmp_path / "syn0.npz", tmp_path / "syn1.npz"],
                  fit_options={"cap": 10, "max_nfev": 2, "starts": ()})
    assert sorted(p.name for p in out.iterdir()) == ["m.report.png"]
