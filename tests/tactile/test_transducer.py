"""Transducer: rest reading, noise, saturation, hysteresis, calibration seam, config."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from twin.assets import asset_path
from twin.config import ConfigError, load_config
from twin.tactile.transducer import (CalibrationError, Transducer, TransducerParams, fit_baseline, fit_sensitivity,
                                     load_baseline, load_transducer)
from twin.tactile.xela import parse_frame


def test_default_baseline_is_the_real_frame(real_dir):
    real = parse_frame((real_dir / "XR23AHRCPP_frame.json").read_text()).counts
    np.testing.assert_array_equal(load_baseline(asset_path("calibration", "baseline_XR23AHRCPP.csv")), real)


def test_default_toml_loads_with_spec_values():
    prm = load_config(TransducerParams, asset_path("calibration", "uskin_default.toml"))
    assert prm.sensitivity_z_LSB_per_N == pytest.approx(1 / 0.000729)
    assert prm.sensitivity_x_LSB_per_N == pytest.approx(1 / 0.000628)
    assert prm == TransducerParams()  # the TOML documents the dataclass defaults


def test_no_contact_reads_baseline_plus_noise(hand):
    tr = load_transducer(spec=hand, seed=3)
    frames = np.stack([tr.forward(np.zeros((368, 3)), 0.05 * k) for k in range(200)]).astype(float)
    assert frames.dtype == float and frames.shape == (200, 368, 3)
    prm = tr.params
    dev = frames - tr.baseline
    tot = np.sqrt(np.array([prm.noise_std_x_LSB ** 2 + prm.drift_std_x_LSB ** 2,
                            prm.noise_std_y_LSB ** 2 + prm.drift_std_y_LSB ** 2,
                            prm.noise_std_z_LSB ** 2 + prm.drift_std_z_LSB ** 2]))
    assert (np.abs(dev) <= 6 * tot + 1).all()  # every taxel: baseline +- noise
    noise = np.diff(frames, axis=0).std(axis=(0, 1)) / np.sqrt(2)  # drift is slow: differences = noise
    np.testing.assert_allclose(noise, [prm.noise_std_x_LSB, prm.noise_std_y_LSB, prm.noise_std_z_LSB], rtol=0.15)
    # counts -> N at rest: a few mN
    assert np.abs(tr.to_newtons(frames).mean(axis=0)).max() < 0.05


def test_saturation_clamps_to_16_bit(hand):
    tr = Transducer.from_params(spec=hand, seed=0)
    f = np.zeros((368, 3))
    f[:10, 2] = 100.0  # 137k LSB above baseline
    f[10:20, 0] = -100.0
    f[20:30, 1] = 100.0
    c = tr.forward(f, 0.0)
    assert c.dtype == np.uint16 and c.shape == (368, 3)
    assert (c[:10, 2] == 65535).all() and (c[10:20, 0] == 0).all() and (c[20:30, 1] == 65535).all()


def test_response_sign_and_scale(hand):
    prm = dataclasses.replace(TransducerParams(), noise_std_x_LSB=0, noise_std_y_LSB=0, noise_std_z_LSB=0,
                              drift_std_x_LSB=0, drift_std_y_LSB=0, drift_std_z_LSB=0)
    tr = Transducer.from_params(prm, spec=hand, seed=0)
    idx = hand.layout.module_indices["10"]
    f = np.zeros((368, 3))
    f[idx, 2] = 0.5
    f[idx, 0] = 0.1
    c = tr.forward(f, 0.0).astype(float) - tr.baseline
    assert (c[idx, 2] > 0.5 * 0.6 * tr.nominal_sensitivity[idx, 2]).all()  # pressing raises z
    assert (c[idx, 0] > 0).all()
    est = tr.to_newtons(tr.forward(f, 0.0))
    assert est[idx, 2].sum() == pytest.approx(8.0, rel=0.05)


def test_poisson_shear_points_away_from_a_pressed_neighbour(hand):
    prm = dataclasses.replace(TransducerParams(), cross_axis_std=0.0, noise_std_x_LSB=0, noise_std_y_LSB=0,
                              noise_std_z_LSB=0, drift_std_x_LSB=0, drift_std_y_LSB=0, drift_std_z_LSB=0)
    tr = Transducer.from_params(prm, spec=hand, seed=0)
    lay = hand.layout
    idx = lay.module_indices["10"]
    k = idx[(lay.row[idx] == 1) & (lay.col[idx] == 1)][0]
    f = np.zeros((368, 3))
    f[k, 2] = 2.0
    y = tr.transduce(f)
    for j in idx[idx != k]:
        away = lay.pos_m[j] - lay.pos_m[k]
        away_t = np.array([away @ lay.shear_x[j], away @ lay.shear_y[j]])
        assert y[j, :2] @ away_t > 0


def test_hysteresis_unloading_reads_higher(hand):
    prm = dataclasses.replace(TransducerParams(), noise_std_x_LSB=0, noise_std_y_LSB=0, noise_std_z_LSB=0,
                              drift_std_x_LSB=0, drift_std_y_LSB=0, drift_std_z_LSB=0)
    tr = Transducer.from_params(prm, spec=hand, seed=0)
    f = np.zeros((368, 3))
    up = []
    for v in np.linspace(0, 5, 11):
        f[50, 2] = v
        up.append(tr.transduce(f.copy())[50, 2])
    down = []
    for v in np.linspace(5, 0, 11):
        f[50, 2] = v
        down.append(tr.transduce(f.copy())[50, 2])
    up, down = np.array(up), np.array(down)[::-1]
    assert (down[1:-1] > up[1:-1]).all()
    assert down[0] == pytest.approx(0.0, abs=1e-12)  # returns to zero
    assert (down - up).max() <= prm.hysteresis_frac * up.max() * 1.1 + 1e-9  # of the full-scale reading


def test_reset_seed_reproducible(hand):
    tr = Transducer.from_params(spec=hand, seed=7)
    a = [tr.forward(np.zeros((368, 3)), 0.05 * k) for k in range(5)]
    tr.reset(seed=7)
    b = [tr.forward(np.zeros((368, 3)), 0.05 * k) for k in range(5)]
    np.testing.assert_array_equal(np.stack(a), np.stack(b))
    tr.reset(seed=8)
    assert not np.array_equal(tr.forward(np.zeros((368, 3)), 0.0), a[0])


def test_fit_baseline_and_sensitivity_recover_truth(hand):
    tr = Transducer.from_params(spec=hand, seed=1)
    rest = np.stack([tr.forward(np.zeros((368, 3)), 0.0) for _ in range(100)])
    b = fit_baseline(rest)
    assert np.abs(b - (tr.baseline + tr.state.drift)).max() < 2.0
    rng = np.random.default_rng(0)
    prm = dataclasses.replace(tr.params, spread_frac=0, poisson_frac=0, rim_frac=0, cross_axis_std=0,
                              hysteresis_frac=0)
    t2 = Transducer.from_params(prm, spec=hand, seed=2)
    loads = rng.uniform(-0.5, 0.5, size=(60, 368, 3))
    loads[..., 2] = np.abs(loads[..., 2]) * 4
    frames = np.stack([t2.forward(f, 0.0) for f in loads])
    s = fit_sensitivity(frames, loads, t2.baseline + t2.state.drift)
    np.testing.assert_allclose(s, t2.sensitivity, rtol=0.01)
    cal = t2.with_calibration(baseline=b, sensitivity=s)
    assert cal.param_id != t2.param_id
    np.testing.assert_allclose(cal.nominal_sensitivity, s)
    with pytest.raises(CalibrationError):
        fit_baseline(np.zeros((3, 367, 3)))


def test_param_id_tracks_parameters(hand):
    a = Transducer.from_params(spec=hand)
    b = Transducer.from_params(dataclasses.replace(TransducerParams(), noise_std_z_LSB=3.0), spec=hand)
    assert a.param_id.startswith("uskin_default-") and a.param_id != b.param_id
    assert a.param_id == Transducer.from_params(spec=hand, seed=5).param_id  # the seed is not a parameter


def test_bad_config_names_file_and_field(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\nsensitivity_z_LSB_per_N = -1.0\n')
    with pytest.raises(ConfigError, match="bad.toml"):
        load_config(TransducerParams, bad)
    bad.write_text('noise_std_q_LSB = 1.0\n')
    with pytest.raises(ConfigError, match="noise_std_q_LSB"):
        load_config(TransducerParams, bad)
    csvf = tmp_path / "b.csv"
    csvf.write_text("server_index,x,y,z\n0,1,2,3\n")
    with pytest.raises(CalibrationError, match="b.csv"):
        load_baseline(csvf)


def test_forward_matches_per_taxel_reference(hand):
    """The vectorised chain equals a per-taxel loop implementation (noise-free)."""
    prm = dataclasses.replace(TransducerParams(), noise_std_x_LSB=0, noise_std_y_LSB=0, noise_std_z_LSB=0,
                              drift_std_x_LSB=0, drift_std_y_LSB=0, drift_std_z_LSB=0, hysteresis_frac=0)
    tr = Transducer.from_params(prm, spec=hand, seed=0)
    f = np.random.default_rng(1).uniform(0, 1, (368, 3))
    got = tr.transduce(f)
    sp = tr.spread @ f
    ref = np.zeros((368, 3))
    for i in range(368):
        v = sp[i].copy()
        for j in range(368):
            v[:2] += tr.poisson[i, j] * sp[j, 2]
            v[2] += (tr.rim[:, j].sum() if i == j else -tr.rim[i, j]) * f[j, 2]  # zero-sum rim
        ref[i] = tr.coupling[i] @ v
    np.testing.assert_allclose(got, ref, atol=1e-12)


def test_forward_equals_plain_chain_with_noise_and_drift(hand):
    """The fast path (per-size-group linear maps, idle shortcut, random part drawn ahead in blocks) reads
    what the plain chain reads from the same seed: dense spread / Poisson / coupling, play operator,
    then per sample the noise and the drift innovation (drawn for every sample, used only when the time
    advances; steps taken to 1 ns), over more samples than one block, with a change of step length
    inside a block and with alternating steps."""
    from twin.tactile.transducer import AHEAD_SAMPLES, UNIFORM_MID, UNIFORM_SCALE

    tr = Transducer.from_params(spec=hand, seed=11)
    prm = tr.params
    rng = np.random.Generator(np.random.SFC64(11))  # the transducer's generator
    nstd = np.array([prm.noise_std_x_LSB, prm.noise_std_y_LSB, prm.noise_std_z_LSB])
    dstd = np.array([prm.drift_std_x_LSB, prm.drift_std_y_LSB, prm.drift_std_z_LSB])
    drift = rng.standard_normal((368, 3)) * dstd
    hyst, t_last = np.zeros((368, 3)), None
    lay = hand.layout
    press = np.zeros((368, 3))
    for m, (fz, fx) in (("10", (0.8, 0.1)), ("03", (1.5, -0.2)), ("52", (0.3, 0.05))):
        idx = lay.module_indices[m]
        press[idx[: len(idx) // 2], 2], press[idx[: len(idx) // 2], 0] = fz, fx
    zero = np.zeros((368, 3))
    steps = [(zero, 0.0), (press, 0.05), (0.5 * press, 0.05), (press, 0.1), (zero, 0.15), (zero, 0.2),
             (2.0 * press, 0.25), (0.2 * press, 0.3)]
    t = 0.3
    for k in range(AHEAD_SAMPLES + 10):  # into the second block; the step changes to 20 ms and back
        t += 0.02 if 5 <= k < 9 else 0.05
        steps.append((press * (k % 3) / 2, t))
    tick = round(t * 240)
    for k in range(12):  # 83 Hz on 240 Hz physics: steps of 3 and 2 physics steps, alternating
        tick += 3 if k % 2 else 2
        steps.append((press * (k % 2), tick / 240.0))
    for n, (f, t) in enumerate(steps):
        if n % AHEAD_SAMPLES == 0:  # the generator's stream: noise, then 16 innovation bits per value, per block
            noise = rng.standard_normal((AHEAD_SAMPLES, 368, 3))
            bits = rng.bit_generator.random_raw(AHEAD_SAMPLES * 368 * 3 // 4).view(np.uint16)
            innovation = (bits.reshape(AHEAD_SAMPLES, 368, 3) - UNIFORM_MID) * UNIFORM_SCALE
        v = tr.spread @ f
        v[:, :2] += np.einsum("ija,j->ia", tr.poisson, v[:, 2])
        v[:, 2] += tr.rim.sum(axis=0) * f[:, 2] - tr.rim @ f[:, 2]
        v = np.einsum("iab,ib->ia", tr.coupling, v)
        h = prm.hysteresis_frac / 2
        hyst = np.clip(hyst, v - h * np.abs(v), v + h * np.abs(v))
        if t_last is not None and t > t_last:
            a = np.exp(-round(t - t_last, 9) / prm.drift_tau_s)
            drift = a * drift + np.sqrt(1 - a * a) * dstd * innovation[n % AHEAD_SAMPLES]
        t_last = t
        want = np.clip(np.rint(noise[n % AHEAD_SAMPLES] * nstd + tr.baseline + drift + tr.sensitivity * hyst), 0,
                       0xFFFF).astype(np.int64)
        counts, newtons = tr.sample(f, t)
        got = counts.astype(np.int64)
        if not f.any():
            np.testing.assert_array_equal(got, want)
        else:  # the linear maps are summed in another order: at most a rounding flip
            assert np.abs(got - want).max() <= 1 and (got == want).mean() > 0.999
        np.testing.assert_allclose(tr.state.drift, drift, rtol=0, atol=1e-9)
        np.testing.assert_array_equal(newtons, tr.to_newtons(counts))


def test_drift_innovations_have_zero_mean_and_unit_variance():
    """16 uniform bits -> the drift innovation: exactly zero mean and unit variance over all values."""
    from twin.tactile.transducer import UNIFORM_MID, UNIFORM_SCALE

    u = (np.arange(65536) - UNIFORM_MID) * UNIFORM_SCALE
    assert abs(u.mean()) < 1e-12 and u.var() == pytest.approx(1.0, abs=1e-12)


def test_drift_is_an_ou_walk_with_the_configured_std_and_time_constant(hand):
    """Noise-free, the rest reading's drift has the stationary std and the lag correlation exp(-lag / tau)."""
    prm = dataclasses.replace(TransducerParams(), noise_std_x_LSB=0, noise_std_y_LSB=0, noise_std_z_LSB=0,
                              drift_tau_s=1.0)
    tr = Transducer.from_params(prm, spec=hand, seed=4)
    d = []
    for k in range(400):  # 20 s at 20 Hz
        tr.sample(np.zeros((368, 3)), 0.05 * k)
        d.append(tr.state.drift.copy())
    d = np.array(d)  # (400, 368, 3)
    np.testing.assert_allclose(d.std(axis=(0, 1)), [prm.drift_std_x_LSB, prm.drift_std_y_LSB, prm.drift_std_z_LSB],
                               rtol=0.15)
    z = (d / d.std(axis=(0, 1)))
    for lag in (2, 10):
        r = (z[lag:] * z[:-lag]).mean()
        assert r == pytest.approx(np.exp(-0.05 * lag / prm.drift_tau_s), abs=0.08)


def test_samples_do_not_share_memory(hand):
    """Readings handed out are independent arrays: later samples never change an earlier one."""
    tr = Transducer.from_params(spec=hand, seed=2)
    f = np.zeros((368, 3))
    f[hand.layout.module_indices["10"], 2] = 0.5
    outs = [tr.sample(f if k % 2 else np.zeros((368, 3)), 0.05 * k) for k in range(40)]
    copies = [(c.copy(), n.copy()) for c, n in outs]
    for k in range(40):
        tr.sample(f, 2.0 + 0.05 * k)
    for (c, n), (c0, n0) in zip(outs, copies):
        np.testing.assert_array_equal(c, c0)
        np.testing.assert_array_equal(n, n0)


def test_uspa44_rest_noise_in_newtons_matches_the_real_noise_reports(hand, real_dir):
    """The 4x4 modules read their rest noise in newtons as the real uSPa44 noise reports do (the
    server's force noise per cell; median over cells and recordings), within 30 %."""
    import csv

    real = {ax: [] for ax in "XYZ"}
    for f in sorted((real_dir / "uskin_noise").glob("*.csv")):
        for r in csv.DictReader(f.open()):
            if r["Cell"] != "GLOBAL" and r["Type"] == "Force":
                real[r["Axis"]].append(float(r["Std (Noise)"]))
    tr = load_transducer(spec=hand, seed=3)
    zero = np.zeros((368, 3))
    newtons = np.array([tr.sample(zero, 0.05 * k)[1] for k in range(400)])
    sd = newtons.std(axis=0)[hand.layout.module_type == "uSPa44"]  # (n, 3) N
    for a, ax in enumerate("XYZ"):
        assert np.median(sd[:, a]) == pytest.approx(np.median(real[ax]), rel=0.3), ax
