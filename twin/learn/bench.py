"""`twin bench --only learn`: training sequences/s (batched encoder vs per-step loop, same loss) and
policy inference latency per tick. Synthetic data, untrained weights (speed does not depend on them)."""
from __future__ import annotations

import copy
import tempfile
import time
from pathlib import Path

import numpy as np
import torch


def _time_train(models, t, k, reps: int) -> list[float]:
    """Seconds per training step (loss, backward, AdamW) for (batched, per-step loop), interleaved and
    taking the minimum over ``reps`` so that load from other processes affects both alike."""
    from twin.learn.train import compute_loss

    opts = [torch.optim.AdamW(m.parameters(), lr=1e-4) for m in models]
    best = [float("inf")] * len(models)
    for r in range(reps + 1):  # the first round is a warm-up
        for i, (m, opt) in enumerate(zip(models, opts)):
            t0 = time.perf_counter()
            loss = compute_loss(m, t, k, stepwise=i == 1).total
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if r:
                best[i] = min(best[i], time.perf_counter() - t0)
    return best


def bench(quick: bool = False) -> dict:
    from twin.backends.base import Observation
    from twin.hand import load_hand
    from twin.learn.checkpoint import save_checkpoint, save_model_config
    from twin.learn.data import collate, sequence_from_trial
    from twin.learn.model import ModelConfig, TactileModel, parameter_counts
    from twin.learn.policy import PolicyController
    from twin.learn.synthetic import OBJECTS, synthetic_trial
    from twin.learn.train import batch_to_device, compute_loss, fit_normalizer

    spec = load_hand()
    threads = torch.get_num_threads()
    B, T = (4, 40) if quick else (8, 100)
    reps = 2 if quick else 5
    seqs = [sequence_from_trial(synthetic_trial(spec, n_ticks=T, object=OBJECTS[i % 4], orientation_deg=45.0 * (1 + i % 3),
                                                seed=i), spec) for i in range(B)]
    norm = fit_normalizer(seqs)
    t = batch_to_device(collate(seqs, norm), torch.device("cpu"))
    k = {"joint": 0.1, "leader": 0.1, "tactile": 0.1}
    torch.manual_seed(0)
    cfg = ModelConfig(kind="vit_lstm", alive=[bool(a) for a in spec.tokens.alive])
    model = TactileModel(cfg)
    with torch.no_grad():
        lb = float(compute_loss(model, t, k).total)
        ls = float(compute_loss(model, t, k, stepwise=True).total)
    equal = abs(lb - ls) <= 1e-5 * max(1.0, abs(lb))
    assert equal, f"batched loss {lb} != per-step loss {ls}"
    dt_b, dt_s = _time_train([copy.deepcopy(model), copy.deepcopy(model)], t, k, reps)

    with tempfile.TemporaryDirectory() as td:
        ck = Path(td) / "bench.pt"
        save_checkpoint(ck, model=model, step=0)
        save_model_config(cfg, td)
        norm.save(Path(td) / "normalizer.json")
        pol = PolicyController(ck, closed_loop_ratio=0.5, device="cpu")  # (sets 1 torch thread)
        tr = synthetic_trial(spec, n_ticks=60 if quick else 200, seed=99)
        obs = [Observation.build(spec, tr.time_s[i], tr.joint_pos_rad[i], tr.joint_vel_rad_s[i], tr.tactile_counts[i])
               for i in range(tr.n_ticks)]
        pol.reset()
        for o in obs[:5]:
            pol.act(o)
        lat = []
        for o in obs:
            t0 = time.perf_counter()
            pol.act(o)
            lat.append(time.perf_counter() - t0)
        torch.set_num_threads(threads)
    lat_ms = 1e3 * np.asarray(lat)
    return {
        "params_vit_lstm": parameter_counts(model)["total"],
        "batch_B_x_T": f"{B}x{T}",
        "torch_threads_training": threads,
        "policy_torch_threads": 1,
        "loss_batched": round(lb, 7),
        "loss_per_step_loop": round(ls, 7),
        "losses_equal": bool(equal),
        "timing": "min over interleaved reps",
        "train_seq_per_s_batched": round(B / dt_b, 2),
        "train_seq_per_s_per_step_loop": round(B / dt_s, 2),
        "batched_speedup": round(dt_s / dt_b, 2),
        "policy_tick_ms_mean": round(float(lat_ms.mean()), 3),
        "policy_tick_ms_p95": round(float(np.percentile(lat_ms, 95)), 3),
        "policy_budget_ms_20hz": 50.0,
    }
