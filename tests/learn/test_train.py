import csv
import math
from pathlib import Path

import numpy as np
import torch

from twin.config import load_config
from twin.learn.data import SourceConfig
from twin.learn.train import OptimConfig, TrainConfig, fit_normalizer, train

TRAINING = Path(__file__).resolve().parents[2] / "training"


def test_overfits_four_short_sim_trials(tmp_path, hand, trial_dirs):
    """4 structured sim trials, T = 40: the training loss falls >= 10x (lr 1e-3 to stay well under a minute)."""
    cfg = TrainConfig(out_dir=str(tmp_path / "ovf"))
    cfg.data.sources = [SourceConfig(path=str(trial_dirs["sim"] / "sim_00[0-3]_*.h5"), weight=1.0)]
    cfg.data.val_fraction = 0.0
    cfg.optim = OptimConfig(steps=80, batch_size=4, lr=1e-3, log_every=1, val_every=0, ckpt_every=0, device="cpu")
    res = train(cfg, progress=False, tensorboard=False)
    first, last = res.train_loss[0], float(np.mean(res.train_loss[-5:]))
    print(f"overfit: loss {first:.4f} -> {last:.4f} ({first / last:.1f}x)")
    assert first / last >= 10.0


def test_outputs_checkpoint_config_and_per_domain_logs(trained_run, trial_dirs):
    out = trained_run.out_dir
    for name in ("config.toml", "model.json", "normalizer.json", "last.pt", "best.pt", "metrics.csv"):
        assert (out / name).is_file(), name
    assert list((out / "tb").glob("events.out.tfevents.*"))
    blob = torch.load(out / "last.pt", weights_only=True)
    assert blob["step"] == 12 and "head_tactile.weight" in blob["model"]
    cfg = load_config(TrainConfig, out / "config.toml")  # the saved config loads back
    assert cfg.optim.steps == 12 and len(cfg.data.sources) == 2 and cfg.model.kind == "vit_lstm"
    rows = list(csv.DictReader(open(out / "metrics.csv")))
    val_domains = {r["domain"] for r in rows if r["split"] == "val"}
    assert val_domains == {"sim", "real", "all"}
    assert {r["domain"] for r in rows if r["split"] == "train"} >= {"sim", "real", "all"}
    for r in rows:
        assert all(math.isfinite(float(r[k])) for k in ("loss", "joint", "leader", "tactile"))
    assert set(trained_run.val) == {"sim", "real", "all"}


def test_normalizer_fitted_on_training_split_only(trained_run, hand):
    from twin.core.trial import read_trial
    from twin.learn.data import DataConfig, load_mixed, sequence_from_trial
    from twin.learn.normalizer import Normalizer

    cfg = load_config(TrainConfig, trained_run.out_dir / "config.toml")
    ds = load_mixed(cfg.data, hand, progress=False)
    saved = Normalizer.load(trained_run.out_dir / "normalizer.json")
    ref = fit_normalizer(ds.training_sequences())
    for m in ("joint", "leader", "tactile"):
        assert np.array_equal(saved.bounds[m].lo, ref.bounds[m].lo)
        assert np.array_equal(saved.bounds[m].hi, ref.bounds[m].hi)
    with_val = fit_normalizer(ds.training_sequences() + ds.val_sequences())
    assert not np.array_equal(with_val.bounds["tactile"].hi, saved.bounds["tactile"].hi)


def test_resume_continues(trained_run, tmp_path):
    import shutil

    run = tmp_path / "resumed"
    shutil.copytree(trained_run.out_dir, run)
    cfg = load_config(TrainConfig, run / "config.toml")
    res = train(cfg, out_dir=run, steps=14, resume=True, progress=False, tensorboard=False)
    assert res.step == 14
    assert torch.load(run / "last.pt", weights_only=True)["step"] == 14
    try:
        train(cfg, out_dir=run, steps=16, resume=False, progress=False, tensorboard=False)
    except FileExistsError as exc:
        assert "last.pt" in str(exc)
    else:
        raise AssertionError("a fresh run over an existing one must refuse")


def test_init_from_starts_at_the_checkpoint_with_its_normaliser(trained_run, tmp_path, trial_dirs):
    """--init: the run starts from the checkpoint's weights and keeps its model config and normaliser
    (fresh optimiser and schedule); the config records it; a model of another kind is one clear error."""
    from twin.cli import main

    src = trained_run.out_dir / "last.pt"
    cfg = TrainConfig()
    cfg.data.sources = [SourceConfig(path=str(trial_dirs["sim"]), weight=1.0, name="sim")]  # other data
    cfg.data.val_fraction = 0.0
    cfg.model.hidden = 64  # replaced by the checkpoint's model config
    cfg.optim = OptimConfig(steps=1, batch_size=2, lr=1e-30, min_lr=1e-30, warmup_steps=0, log_every=1, val_every=0,
                            ckpt_every=0, device="cpu")
    res = train(cfg, out_dir=tmp_path / "tuned", init_from=src, progress=False, tensorboard=False)
    start = torch.load(src, weights_only=True)["model"]
    tuned = torch.load(res.last, weights_only=True)
    assert tuned["step"] == 1  # a schedule of its own: lr 1e-30 leaves the weights where they started
    for k in start:
        torch.testing.assert_close(tuned["model"][k], start[k], rtol=0, atol=1e-20)
    for name in ("normalizer.json", "model.json"):
        assert (res.out_dir / name).read_text() == (trained_run.out_dir / name).read_text(), name
    assert load_config(TrainConfig, res.out_dir / "config.toml").init_from == str(src)

    cfg.model.kind = "lstm_only"
    try:
        train(cfg, out_dir=tmp_path / "other", init_from=src, progress=False, tensorboard=False)
    except ValueError as exc:
        assert "kind" in str(exc) and str(src) in str(exc)
    else:
        raise AssertionError("a checkpoint of another model kind must be refused")
    assert main(["train", "--config", str(res.out_dir / "config.toml"), "--out", str(tmp_path / "cli"),
                 "--init", str(tmp_path / "missing.pt"), "--no-progress"]) == 2


def test_chunks_until_a_step_equal_one_run(tmp_path, trial_dirs):
    """--until stops a chunk on the full schedule; resumed chunks give the weights of one run."""
    def cfg() -> TrainConfig:
        c = TrainConfig()
        c.data.sources = [SourceConfig(path=str(trial_dirs["sim"]), weight=1.0, name="sim")]
        c.data.val_fraction = 0.25
        c.optim = OptimConfig(steps=6, batch_size=2, lr=1e-3, lr_schedule="cosine", warmup_steps=2,
                              log_every=2, val_every=0, ckpt_every=0, device="cpu")
        return c

    one = train(cfg(), out_dir=tmp_path / "one", progress=False, tensorboard=False)
    part = train(cfg(), out_dir=tmp_path / "chunks", until=4, progress=False, tensorboard=False)
    assert part.step == 4 and torch.load(part.last, weights_only=True)["step"] == 4
    rest = train(cfg(), out_dir=tmp_path / "chunks", resume=True, progress=False, tensorboard=False)
    assert rest.step == 6
    a = torch.load(one.last, weights_only=True)["model"]
    b = torch.load(rest.last, weights_only=True)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_shipped_configs_load_and_smoke_trains(tmp_path, trial_dirs):
    from twin.cli import main
    from twin.config import save_config
    from twin.learn.train import load_train_config

    kinds = {n: load_train_config(TRAINING / f"{n}.toml").model.kind for n in ("vit_lstm", "lstm_only", "vit_only")}
    assert kinds == {"vit_lstm": "vit_lstm", "lstm_only": "lstm_only", "vit_only": "vit_only"}
    cfg = load_train_config(TRAINING / "smoke.toml")
    cfg.data.sources[0].path = str(trial_dirs["sim"])
    cfg.data.sources[1].path = str(trial_dirs["real"])
    cfg.optim.steps = 4
    cfg.optim.device = "cpu"
    save_config(cfg, tmp_path / "smoke.toml")
    assert main(["train", "--config", str(tmp_path / "smoke.toml"), "--out", str(tmp_path / "smoke_run"),
                 "--no-progress"]) == 0
    assert (tmp_path / "smoke_run" / "best.pt").is_file()
    bad = tmp_path / "bad.toml"
    bad.write_text('out_dir = "x"\n[optim]\nlearning_rate = 1.0\n')
    assert main(["train", "--config", str(bad)]) == 2


def _two_trial_batch(hand):
    """A normalised batch of two 16-tick synthetic trials, a seeded untrained ViT-LSTM and the paper's k."""
    from twin.data.synthetic import synthetic_trial
    from twin.learn.data import collate, sequence_from_trial
    from twin.learn.model import build_model
    from twin.learn.train import batch_to_device

    seqs = [sequence_from_trial(synthetic_trial(16, spec=hand, seed=i), hand) for i in range(2)]
    t = batch_to_device(collate(seqs, fit_normalizer(seqs)), torch.device("cpu"))
    torch.manual_seed(0)
    return t, build_model(), {"joint": 0.1, "leader": 0.1, "tactile": 0.1}


def test_autocast_path_matches_fp32(hand):
    """The mixed-precision code path (bf16 autocast, as on CUDA; exercised here on CPU) is finite and close."""
    from twin.learn.train import compute_loss

    t, m, k = _two_trial_batch(hand)
    a = compute_loss(m, t, k).total
    b = compute_loss(m, t, k, amp_dtype=torch.bfloat16).total
    assert b.dtype == torch.float32 and abs(float(a.detach()) - float(b.detach())) < 1e-2 * float(a.detach())
    b.backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in m.parameters())


def test_a_demonstration_with_a_label_trains_toward_the_label(hand):
    from twin.data.synthetic import synthetic_trial
    from twin.learn.data import sequence_from_trial

    t = synthetic_trial(16, spec=hand, seed=3)
    np.testing.assert_array_equal(sequence_from_trial(t, hand).leader, t.leader_rad)
    t.leader_label_rad = t.leader_rad + np.float32(0.02)
    np.testing.assert_array_equal(sequence_from_trial(t, hand).leader, t.leader_label_rad)


def test_every_shipped_experiment_config_loads():
    from twin.config import load_config
    from twin.control.demo import DemoConfig
    from twin.learn.train import load_train_config

    demo = load_config(DemoConfig, TRAINING / "demo_recovery.toml")  # the demonstrator settings of a dataset
    assert demo.leader.noise_rad > 0
    first = load_config(DemoConfig, TRAINING / "demo_first.toml")
    first_rec = load_config(DemoConfig, TRAINING / "demo_first_recovery.toml")
    assert first_rec.leader.noise_rad == demo.leader.noise_rad and first_rec.grasp == first.grasp
    causal, causal_rec = (load_config(DemoConfig, TRAINING / f"{n}.toml") for n in ("demo_causal", "demo_causal_recovery"))
    assert not causal.thumb.near_end_first and DemoConfig().thumb.near_end_first
    assert causal_rec.leader == demo.leader and causal_rec.thumb == causal.thumb
    kinds = {}
    for f in sorted(TRAINING.glob("*.toml")):
        if not f.name.startswith("demo_"):  # demo_*.toml: demonstrator settings, the rest training configs
            kinds[f.stem] = load_train_config(f).model.kind
    assert {kinds[f"sim_recovery_{k}"] for k in ("vit_lstm", "lstm_only", "vit_only")} == {"vit_lstm", "lstm_only",
                                                                                          "vit_only"}


def test_input_noise_perturbs_the_inputs_and_not_the_targets(hand):
    """``input_noise``: the model sees noisy joints and taxels, the loss compares with the clean data."""
    import pytest
    from twin.learn.loss import sequence_loss
    from twin.learn.train import compute_loss

    t, m, k = _two_trial_batch(hand)
    clean = float(compute_loss(m, t, k).total)
    torch.manual_seed(5)
    noisy = compute_loss(m, t, k, input_noise=(0.05, 0.05))
    torch.manual_seed(5)  # the same draws by hand: noisy inputs, clean targets
    xj = t["joint"] + 0.05 * torch.randn_like(t["joint"])
    xt = t["tactile"] + 0.05 * torch.randn_like(t["tactile"])
    out = m.forward_sequence(xt, xj)
    ref = sequence_loss(out.joint, out.leader, out.tactile, t["joint"], t["leader"], t["tactile"], t["mask"], k)
    assert float(noisy.total) == pytest.approx(float(ref.total), rel=1e-6)
    assert float(noisy.total) != clean
    assert float((out.leader - m.forward_sequence(t["tactile"], t["joint"]).leader).abs().max()) > 1e-4
    for name in ("input_noise_joint", "input_noise_tactile"):
        for bad in (-0.1, float("nan")):
            with pytest.raises(ValueError, match=name):
                OptimConfig(**{name: bad}).validate()


def test_ema_update_follows_its_formula():
    from twin.learn.model import build_model
    from twin.learn.train import ema_update

    torch.manual_seed(0)
    a, b = build_model(), build_model()
    before = {k: v.clone() for k, v in a.state_dict().items()}
    ema_update(a, b, decay=0.99, step=0)  # d = min(0.99, 1/10) = 0.1 on the first step
    for k, v in a.state_dict().items():
        if v.is_floating_point():
            assert torch.allclose(v, 0.1 * before[k] + 0.9 * b.state_dict()[k], atol=1e-6)
    ema_update(a, b, decay=0.5, step=1000)  # the ramp is past: d = 0.5
    w = next(iter(a.state_dict()))
    assert torch.allclose(a.state_dict()[w], 0.5 * (0.1 * before[w] + 0.9 * b.state_dict()[w]) + 0.5 * b.state_dict()[w],
                          atol=1e-6)


def test_ema_weights_are_judged_kept_as_best_and_resumed(tmp_path, trial_dirs):
    """With ema_decay, best.pt holds the averaged weights, last.pt both, and chunks equal one run."""
    def cfg() -> TrainConfig:
        c = TrainConfig()
        c.data.sources = [SourceConfig(path=str(trial_dirs["sim"]), weight=1.0, name="sim")]
        c.data.val_fraction = 0.25
        c.optim = OptimConfig(steps=6, batch_size=2, lr=1e-3, log_every=2, val_every=0, ckpt_every=0,
                              device="cpu", ema_decay=0.9)
        return c

    one = train(cfg(), out_dir=tmp_path / "one", progress=False, tensorboard=False)
    last, best = torch.load(one.last, weights_only=True), torch.load(one.best, weights_only=True)
    assert set(last["ema"]) == set(last["model"])
    assert all(torch.equal(best["model"][k], last["ema"][k]) for k in last["ema"])
    assert any(not torch.equal(last["model"][k], last["ema"][k]) for k in last["ema"])
    train(cfg(), out_dir=tmp_path / "chunks", until=3, progress=False, tensorboard=False)
    rest = torch.load(train(cfg(), out_dir=tmp_path / "chunks", resume=True, progress=False,
                            tensorboard=False).last, weights_only=True)
    for key in ("model", "ema"):
        assert all(torch.equal(last[key][k], rest[key][k]) for k in last[key]), key
    with __import__("pytest").raises(ValueError, match="ema_decay"):
        OptimConfig(ema_decay=1.0).validate()
