"""Fast training paths (fused LSTM, CLS-only last layer, bf16), closed-loop training, lr schedule,
checkpoint compatibility and selection by closed-loop success in the sim."""
import csv
import math

import numpy as np
import pytest
import torch

from twin.learn.loss import sequence_loss
from twin.learn.model import MODEL_KINDS, build_model
from twin.learn.train import OptimConfig, TrainConfig, lr_at

ALIVE = [True] * 15 + [False] * 4  # some dead modules, so the key mask is exercised


def _batch(B=3, T=12, seed=0):
    g = torch.Generator().manual_seed(seed)
    t = {"tactile": torch.rand(B, T, 19, 48, generator=g), "joint": torch.rand(B, T, 16, generator=g),
         "leader": torch.rand(B, T, 16, generator=g), "mask": torch.ones(B, T, dtype=torch.bool)}
    t["mask"][1, T // 2:] = False  # a padded sequence
    return t


def _loss_and_grads(model, t, fast: bool, amp_dtype=None):
    from twin.learn.train import compute_loss

    model.use_fast_paths(fast)
    model.zero_grad(set_to_none=True)
    terms = compute_loss(model, t, {"joint": 0.1, "leader": 0.1, "tactile": 0.1}, amp_dtype=amp_dtype)
    terms.total.backward()
    grads = {n: p.grad.detach().clone() for n, p in model.named_parameters()}
    model.zero_grad(set_to_none=True)
    return float(terms.total.detach()), grads


@pytest.mark.parametrize("kind", MODEL_KINDS)
def test_fast_paths_equal_reference_loss_and_gradients(kind):
    torch.manual_seed(0)
    m = build_model(kind, alive=ALIVE)
    t = _batch()
    ref_loss, ref = _loss_and_grads(m, t, fast=False)
    loss, fast = _loss_and_grads(m, t, fast=True)
    assert loss == pytest.approx(ref_loss, rel=1e-6, abs=0)
    for n, g in ref.items():
        scale = float(g.abs().max())
        err = float((fast[n] - g).abs().max())
        assert err <= 1e-5 * scale or (scale == 0.0 and err == 0.0), (n, err, scale)


def test_fast_paths_equal_per_tick_reference_outputs():
    torch.manual_seed(1)
    m = build_model("vit_lstm", alive=ALIVE)
    t = _batch(B=2, T=9)
    with torch.no_grad():
        fast = m.use_fast_paths(True).forward_sequence(t["tactile"], t["joint"], return_hidden=True,
                                                       return_attention=True)
        ref = m.use_fast_paths(False).forward_sequence_stepwise(t["tactile"], t["joint"], return_hidden=True,
                                                                return_attention=True)
    for a, b in zip(fast, ref):
        if isinstance(a, torch.Tensor):
            assert torch.allclose(a, b, atol=1e-6, rtol=1e-5), float((a - b).abs().max())
    for a, b in zip(fast.state, ref.state):
        assert torch.allclose(a, b, atol=1e-6, rtol=1e-5)


def test_cls_only_last_layer_equals_full_layer():
    """The last layer's non-CLS rows are unused: the feature and the CLS attention are unchanged."""
    torch.manual_seed(2)
    m = build_model("vit_lstm", alive=ALIVE)
    tac = torch.rand(5, 19, 48)
    with torch.no_grad():
        m.encoder.cls_only_last = False
        f_full, a_full = m.encode(tac, return_attention=True)
        m.encoder.cls_only_last = True
        f_cls, a_cls = m.encode(tac, return_attention=True)
        z = torch.rand(5, 20, 20)
        full, _ = m.encoder.layers[-1](z, m.encoder.key_mask)
        cls, _ = m.encoder.layers[-1](z, m.encoder.key_mask, cls_only=True)
    assert cls.shape == (5, 1, 20) and torch.allclose(cls[:, 0], full[:, 0], atol=1e-6)
    assert torch.allclose(f_cls, f_full, atol=1e-6) and torch.allclose(a_cls, a_full, atol=1e-6)


def test_bf16_autocast_on_fast_path_close_to_fp32():
    torch.manual_seed(3)
    m = build_model("vit_lstm", alive=ALIVE)
    t = _batch(B=4, T=20)
    ref_loss, ref = _loss_and_grads(m, t, fast=True)
    loss, g = _loss_and_grads(m, t, fast=True, amp_dtype=torch.bfloat16)
    assert f"{loss:.3g}" == f"{ref_loss:.3g}"
    num = sum(float((g[n] - r).pow(2).sum()) for n, r in ref.items())
    den = sum(float(r.pow(2).sum()) for r in ref.values())
    assert math.sqrt(num / den) < 2e-2


def test_amp_field_on_cpu():
    from twin.learn.train import _amp_dtype

    cpu = torch.device("cpu")
    assert _amp_dtype("auto", cpu) is None and _amp_dtype("off", cpu) is None
    assert _amp_dtype("bf16", cpu) is torch.bfloat16
    with pytest.raises(ValueError, match="fp16"):
        _amp_dtype("fp16", cpu)


def test_old_format_checkpoint_loads_and_round_trips(tmp_path):
    """A checkpoint written as before (VERSION 1, LSTMCell key names ``cell.weight_ih`` ...) loads; the
    fused path then computes the same as an independent LSTMCell with those tensors."""
    from twin.config import config_to_dict
    from twin.learn.checkpoint import FORMAT, load_trained, save_checkpoint
    from twin.learn.model import ModelConfig, TactileModel
    from twin.learn.normalizer import Normalizer

    torch.manual_seed(4)
    cfg = ModelConfig(alive=ALIVE)
    src = TactileModel(cfg)
    sd = {k: v.clone() for k, v in src.state_dict().items()}
    assert {"cell.weight_ih", "cell.weight_hh", "cell.bias_ih", "cell.bias_hh"} <= set(sd)
    assert sd["cell.weight_ih"].shape == (2000, 36) and sd["cell.weight_hh"].shape == (2000, 500)
    old_blob = {"format": FORMAT, "version": 1, "step": 7, "model": sd, "optimizer": {}, "scaler": {}, "rng": {},
                "best_val": 1.5}  # no "extra": as the earliest checkpoints
    torch.save(old_blob, tmp_path / "old.pt")
    import json

    (tmp_path / "model.json").write_text(json.dumps(config_to_dict(cfg)))
    Normalizer.fit({"joint": [np.zeros((2, 16), np.float32), np.ones((2, 16), np.float32)],
                    "leader": [np.zeros((2, 16), np.float32), np.ones((2, 16), np.float32)],
                    "tactile": [np.zeros((2, 912), np.float32), np.ones((2, 912), np.float32)]}).save(
        tmp_path / "normalizer.json")
    model, _, blob = load_trained(tmp_path / "old.pt")
    assert blob["step"] == 7
    t = _batch(B=2, T=6)
    cell = torch.nn.LSTMCell(36, 500)
    cell.load_state_dict({k[5:]: v for k, v in sd.items() if k.startswith("cell.")})
    with torch.no_grad():
        out = model.forward_sequence(t["tactile"], t["joint"], return_hidden=True)
        feats, _ = model.encode(t["tactile"])
        h = c = torch.zeros(2, 500)
        for k in range(6):
            h, c = cell(torch.cat([feats[:, k], t["joint"][:, k]], -1), (h, c))
            assert torch.allclose(out.hidden[:, k], h, atol=1e-6)
    save_checkpoint(tmp_path / "new.pt", model=model, step=8)
    again, _, blob2 = load_trained(tmp_path / "new.pt")
    assert blob2["step"] == 8
    for k, v in again.state_dict().items():
        assert torch.equal(v, sd[k]), k


def test_closed_loop_unroll_equals_policy_at_run_time(trained_run, trial_dirs, hand):
    """Training-time mixing is the policy's run-time mixing (same predictions tick by tick)."""
    from twin.core.trial import read_trial
    from twin.learn.checkpoint import load_trained
    from twin.learn.data import collate, sequence_from_trial
    from twin.backends.replay import ReplayBackend
    from twin.learn.policy import PolicyController

    trial = read_trial(sorted(trial_dirs["sim"].glob("*.h5"))[0])
    pol = PolicyController(trained_run.best, closed_loop_ratio=0.5, clip_to_limits=False)
    hand_ = ReplayBackend(trial, hand)
    obs = hand_.reset(seed=0)
    pol.reset()
    cmds = []
    for _ in range(15):
        cmds.append(pol.act(obs))
        obs = hand_.step()
    model, norm, _ = load_trained(trained_run.best)
    b = collate([sequence_from_trial(trial, hand)], norm)
    with torch.no_grad():
        out = model.forward_sequence_closed_loop(torch.from_numpy(b.tactile), torch.from_numpy(b.joint), 0.5)
        tf = model.forward_sequence(torch.from_numpy(b.tactile), torch.from_numpy(b.joint))
        zero = model.forward_sequence_closed_loop(torch.from_numpy(b.tactile), torch.from_numpy(b.joint), 0.0)
    ref = norm.inverse("leader", out.leader[0, :15].double().numpy())
    assert np.allclose(np.array(cmds), ref, atol=1e-4)
    assert torch.allclose(zero.leader, tf.leader, atol=1e-5)  # ratio 0 = teacher forcing
    assert not torch.allclose(out.leader[:, 5:], tf.leader[:, 5:], atol=1e-4)


def test_closed_loop_feedback_gradient_option():
    torch.manual_seed(5)
    m = build_model("vit_lstm", alive=ALIVE)
    t = _batch(B=2, T=6)
    grads = []
    for fb in (False, True):
        m.zero_grad(set_to_none=True)
        o = m.forward_sequence_closed_loop(t["tactile"], t["joint"], 0.5, feedback_grad=fb)
        sequence_loss(o.joint, o.leader, o.tactile, t["joint"], t["leader"], t["tactile"], t["mask"]).total.backward()
        grads.append(m.head_tactile.weight.grad.clone())
    assert not torch.allclose(grads[0], grads[1])  # the feedback path carries gradient only when asked


def test_lr_schedule_warmup_cosine_and_validation():
    oc = OptimConfig(steps=111, lr=1e-3, lr_schedule="cosine", warmup_steps=10, min_lr=1e-5)
    lrs = [lr_at(s, oc) for s in range(oc.steps)]
    assert lrs[0] == pytest.approx(1e-4) and lrs[9] == pytest.approx(1e-3)
    assert all(a < b for a, b in zip(lrs[:10], lrs[1:10]))  # linear warmup
    assert all(a >= b for a, b in zip(lrs[10:], lrs[11:]))  # then monotone decay
    assert lrs[60] == pytest.approx(1e-5 + (1e-3 - 1e-5) * 0.5, rel=1e-9)  # half way: mean of lr and min_lr
    assert lrs[-1] == pytest.approx(1e-5)
    assert lr_at(50, OptimConfig(lr=2e-4)) == 2e-4  # constant
    for bad in ({"lr_schedule": "step"}, {"warmup_steps": -1}, {"min_lr": 1.0}, {"grad_clip_norm": -1.0},
                {"closed_loop_ratio": 1.5}):
        with pytest.raises(ValueError):
            OptimConfig(**bad).validate()
    with pytest.raises(ValueError, match="eval_scenes"):
        TrainConfig(eval_every_steps=5).validate()


def _tiny_cfg(tmp_path, trial_dirs, name, steps=6, **optim):
    from twin.learn.data import SourceConfig

    cfg = TrainConfig(out_dir=str(tmp_path / name))
    cfg.data.sources = [SourceConfig(path=str(trial_dirs["sim"]), weight=1.0, name="sim")]
    cfg.data.val_fraction = 0.34
    cfg.data.max_ticks = 16
    cfg.optim = OptimConfig(steps=steps, batch_size=2, lr=1e-3, log_every=1, val_every=0, ckpt_every=0,
                            device="cpu", **optim)
    return cfg


def test_schedule_clipping_and_closed_loop_training_recorded(tmp_path, trial_dirs):
    from twin.config import load_config
    from twin.learn.train import train

    cfg = _tiny_cfg(tmp_path, trial_dirs, "sched", lr_schedule="cosine", warmup_steps=2, min_lr=1e-4,
                    grad_clip_norm=0.5, closed_loop_ratio=0.5)
    res = train(cfg, progress=False, tensorboard=False)
    assert res.step == 6 and all(math.isfinite(x) for x in res.train_loss)
    blob = torch.load(res.last, weights_only=True)
    ex = blob["extra"]
    assert ex["lr"] == pytest.approx(1e-4)  # the cosine floor at the last step
    assert ex["optim"]["lr_schedule"] == "cosine" and ex["optim"]["grad_clip_norm"] == 0.5
    assert ex["optim"]["closed_loop_ratio"] == 0.5 and ex["world_size"] == 1
    assert math.isfinite(ex["grad_norm"]) and ex["grad_norm"] > 0  # the norm before clipping
    saved = load_config(TrainConfig, res.out_dir / "config.toml")
    assert saved.optim.warmup_steps == 2 and saved.optim.closed_loop_ratio == 0.5


def test_best_checkpoint_by_closed_loop_success(tmp_path, trial_dirs):
    """best.pt = the highest success rate on eval_scenes (ties: lower val loss), whatever the val loss."""
    from twin.learn.train import EvalScene, train

    rates = iter([0.0, 1.0, 0.5])  # evaluations at steps 2, 4 and 6 (the end)
    calls = []

    def fake_eval(checkpoint, scenes, ticks, closed_loop_ratio=0.5):
        calls.append((torch.load(checkpoint, weights_only=True)["step"], len(scenes), ticks, closed_loop_ratio))
        r = next(rates)
        return [{"object": s.object, "orientation_deg": s.orientation_deg, "seed": s.seed, "success": i < r * len(scenes),
                 "aligned": True, "held": False, "axis_error_deg": 1.0} for i, s in enumerate(scenes)]

    cfg = _tiny_cfg(tmp_path, trial_dirs, "sel")
    cfg.eval_every_steps, cfg.eval_ticks, cfg.eval_closed_loop_ratio = 2, 25, 0.5
    cfg.eval_scenes = [EvalScene("corrugated_box", 90.0, 0), EvalScene("sponge", 90.0, 1)]
    res = train(cfg, progress=False, tensorboard=False, sim_evaluator=fake_eval)
    assert [c[0] for c in calls] == [2, 4, 6] and calls[0][1:] == (2, 25, 0.5)
    best = torch.load(res.best, weights_only=True)
    assert best["step"] == 4 and best["extra"]["best_success"] == 1.0 and res.best_success == 1.0
    assert not (res.out_dir / "eval_candidate.pt").exists()
    rows = list(csv.DictReader(open(res.out_dir / "sim_eval.csv")))
    assert [int(r["step"]) for r in rows] == [2, 2, 4, 4, 6, 6]
    assert sum(r["success"] == "True" for r in rows) == 0 + 2 + 1


def test_sim_eval_runs_the_policy_in_the_sim(tmp_path, trial_dirs):
    """The real closed-loop evaluation through the sim backend at a tiny episode length."""
    from twin.learn.train import EvalScene, train
    from twin.orchestrate.campaigns import evaluate_in_sim

    cfg = _tiny_cfg(tmp_path, trial_dirs, "sim", steps=2)
    cfg.eval_every_steps, cfg.eval_ticks = 2, 10
    cfg.eval_scenes = [EvalScene("corrugated_box", 90.0, 0)]
    res = train(cfg, progress=False, tensorboard=False, sim_evaluator=evaluate_in_sim)
    rows = list(csv.DictReader(open(res.out_dir / "sim_eval.csv")))
    assert len(rows) == 1 and rows[0]["object"] == "corrugated_box" and rows[0]["success"] in ("True", "False")
    assert float(rows[0]["axis_error_deg"]) >= 0.0
    best = torch.load(res.best, weights_only=True)
    assert best["extra"]["sim_eval"][0]["object"] == "corrugated_box"
    assert res.best_success in (0.0, 1.0)
    assert torch.get_num_threads() == 1  # the trainer's thread count survives the policy's own setting


def test_a_diverged_eval_scene_is_a_failure_not_a_crash(tmp_path, trial_dirs, monkeypatch):
    """A soft object that explodes during the closed-loop check fails its scene; training goes on."""
    from twin.learn.train import EvalScene, train
    from twin.orchestrate import campaigns
    from twin.sim.world import SimulationDiverged

    real = campaigns.run_sim_trial

    def run(obj, *a, **kw):
        if obj == "pet_bottle_bag":
            raise SimulationDiverged(obj, 1012, 24.55, "a node is 1.02 m from the workspace centre (limit 1.0 m)")
        return real(obj, *a, **kw)

    monkeypatch.setattr(campaigns, "run_sim_trial", run)
    cfg = _tiny_cfg(tmp_path, trial_dirs, "sim", steps=2)
    cfg.eval_every_steps, cfg.eval_ticks = 2, 10
    cfg.eval_scenes = [EvalScene("pet_bottle_bag", 90.0, 1012), EvalScene("corrugated_box", 90.0, 0)]
    res = train(cfg, progress=False, tensorboard=False, sim_evaluator=campaigns.evaluate_in_sim)
    rows = list(csv.DictReader(open(res.out_dir / "sim_eval.csv")))
    assert [r["object"] for r in rows] == ["pet_bottle_bag", "corrugated_box"]
    assert rows[0]["success"] == "False" and rows[0]["axis_error_deg"] == ""
