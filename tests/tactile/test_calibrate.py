"""`twin calibrate` recovers a known transducer from recordings in the real xela_server format."""
from __future__ import annotations

import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from twin.tactile.calibrate import calibrate, load_recording
from twin.tactile.transducer import CalibrationError, Transducer, TransducerParams, load_transducer
from twin.tactile.xela import parse_frame, serialize_frame


def _truth(hand, real_dir):
    base = parse_frame((real_dir / "XR23AHRCPP_frame.json").read_text()).counts.astype(float) + 123.0
    p = replace(TransducerParams(), cross_axis_std=0.0, spread_frac=0.0, poisson_frac=0.0, rim_frac=0.0, hysteresis_frac=0.0,
                drift_std_x_LSB=0.0, drift_std_y_LSB=0.0, drift_std_z_LSB=0.0, noise_std_x_LSB=3.0,
                noise_std_y_LSB=3.0, noise_std_z_LSB=4.0, sensitivity_spread_frac=0.1, unit_seed=7)
    return Transducer.from_params(p, spec=hand, baseline=base, seed=1)


def test_calibrate_recovers_baseline_noise_and_sensitivity(tmp_path, hand, real_dir):
    tr = _truth(hand, real_dir)
    rng = np.random.default_rng(0)
    rest = [serialize_frame(tr.forward(np.zeros((368, 3)), 0.05 * k), message=k) for k in range(60)]
    (tmp_path / "rest.jsonl").write_text('{"message":"Welcome"}\n' + "\n".join(rest) + "\n")
    loaded = []
    for k in range(80):
        f = np.zeros((368, 3))
        f[:, 2] = rng.uniform(0.0, 3.0, 368)
        f[:, :2] = rng.uniform(-0.3, 0.3, (368, 2))
        loaded.append(serialize_frame(tr.forward(f, 0.0), message=k, forces_N=f))
    (tmp_path / "loaded.jsonl").write_text("\n".join(loaded) + "\n")
    rep = calibrate("unit7", [tmp_path / "rest.jsonl"], tmp_path / "cal", loaded=[tmp_path / "loaded.jsonl"])
    assert rep.n_rest_frames == 60 and rep.n_loaded_frames == 80 and rep.sensitivity_fitted_taxels == 368
    fitted = load_transducer(rep.toml_path, spec=hand, seed=0)
    assert np.abs(fitted.baseline - tr.baseline).max() <= 2.0  # median of 60 noisy frames
    assert rep.noise_std_LSB == pytest.approx([3.0, 3.0, 4.0], rel=0.15)
    np.testing.assert_allclose(fitted.nominal_sensitivity, tr.sensitivity, rtol=0.03)
    # the fitted model inverts the truth's counts to the applied forces
    f = np.zeros((368, 3))
    f[:, 2] = 1.0
    counts = tr.forward(f, 0.0)
    np.testing.assert_allclose(fitted.to_newtons(counts)[:, 2], 1.0, atol=0.02)


def test_calibrate_cli_and_sim_uses_it(tmp_path, real_dir):
    out = subprocess.run([sys.executable, "-m", "twin", "calibrate", "--name", "right", "--rest",
                          str(real_dir / "XR23AHRCPP_frame.json"), "--out", str(tmp_path)],
                         capture_output=True, text=True, check=True)
    assert "right.toml" in out.stdout
    from twin.backends import make_backend

    frame = parse_frame((real_dir / "XR23AHRCPP_frame.json").read_text()).counts.astype(int)
    with make_backend("sim", transducer=str(tmp_path / "right.toml")) as b:
        obs = b.reset(seed=0, scene="stuffed_apple")
        assert b.sensor.param_id.startswith("right-")
        assert np.abs(obs.tactile_counts.astype(int) - frame).max() < 60  # baseline + drift + noise


def test_bad_recordings_fail_clearly(tmp_path):
    (tmp_path / "bad.json").write_text('{"message": 3, "1": {"data": "80,zz"}}')
    with pytest.raises(CalibrationError, match="bad.json"):
        load_recording([tmp_path / "bad.json"])
    with pytest.raises(CalibrationError, match="no such file"):
        load_recording([tmp_path / "missing.json"])


def test_calibration_inputs_fail_with_one_error_and_write_nothing(tmp_path, real_dir):
    right = (real_dir / "XR23AHRCPP_frame.json").read_text()
    left = (real_dir / "XR23AHLCPP_frame.json").read_text()
    (tmp_path / "binary.json").write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe")
    with pytest.raises(CalibrationError, match=r"binary\.json: not UTF-8"):
        load_recording([tmp_path / "binary.json"])
    (tmp_path / "trace.csv").write_text("time,Force 1X\n0.0,0.01\n")
    with pytest.raises(CalibrationError, match=r"trace\.csv: unsupported recording format '\.csv'"):
        load_recording([tmp_path / "trace.csv"])
    (tmp_path / "both").mkdir()
    (tmp_path / "both" / "r.json").write_text(right)
    (tmp_path / "both" / "l.json").write_text(left)
    with pytest.raises(CalibrationError, match=r"several sensor models.*XR23AHLCPP: .*l\.json.*XR23AHRCPP: .*r\.json"):
        load_recording([tmp_path / "both"])
    assert load_recording([tmp_path / "both" / "r.json"]).models == {str(tmp_path / "both" / "r.json"): "XR23AHRCPP"}
    # loaded frames without 'calibrated' forces, or of the other hand: nothing is written
    out = tmp_path / "cal"
    with pytest.raises(CalibrationError, match="calibrated"):
        calibrate("r", [tmp_path / "both" / "r.json"], out, loaded=[tmp_path / "both" / "r.json"])
    with pytest.raises(CalibrationError, match="different sensor models"):
        calibrate("r", [tmp_path / "both" / "r.json"], out, loaded=[tmp_path / "both" / "l.json"])
    assert not out.exists() or not any(out.iterdir())
