"""`twin bench --only learn`: training throughput of the previous trainer (LSTMCell loop, full encoder
layers) against the fast paths (fused LSTM + CLS-only last encoder layer, fp32 and bf16 autocast) on
the same batch in the same run, the losses of all three, and policy inference latency per tick.

The full section uses the paper's shape (16 trials x 630 ticks, full BPTT); ``--quick`` a small one
(4 x 40). Synthetic structured trials, untrained weights (speed does not depend on them); torch runs
on ``threads`` CPU threads (1 by default: the timings compare like with like on a shared machine).
"""
from __future__ import annotations

import copy
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

#: (name, fast paths, autocast dtype) of the timed trainers; the first is the reference
VARIANTS = (("reference", False, None), ("fast", True, None), ("fast_bf16", True, torch.bfloat16))


def _time_train(models, t, k, amp_dtypes, reps: int) -> list[float]:
    """Seconds per training step (loss, backward, AdamW) of each model, interleaved and taking the
    minimum over ``reps`` so that load from other processes affects all alike."""
    from twin.learn.train import compute_loss

    opts = [torch.optim.AdamW(m.parameters(), lr=1e-4) for m in models]
    best = [float("inf")] * len(models)
    for r in range(reps + 1):  # the first round is a warm-up
        for i, (m, opt) in enumerate(zip(models, opts)):
            t0 = time.perf_counter()
            loss = compute_loss(m, t, k, amp_dtype=amp_dtypes[i]).total
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if r:
                best[i] = min(best[i], time.perf_counter() - t0)
    return best


def _grad_error(model, ref_grads: dict[str, torch.Tensor], t, k, amp_dtype) -> tuple[float, float]:
    """(loss, global relative L2 error of the gradient against ``ref_grads``) of one backward pass."""
    from twin.learn.train import compute_loss

    model.zero_grad(set_to_none=True)
    terms = compute_loss(model, t, k, amp_dtype=amp_dtype)
    terms.total.backward()
    num = sum(float((p.grad - ref_grads[n]).pow(2).sum()) for n, p in model.named_parameters())
    den = sum(float(g.pow(2).sum()) for g in ref_grads.values())
    model.zero_grad(set_to_none=True)
    return float(terms.total.detach()), (num / den) ** 0.5


def training_bench(batch: int, ticks: int, reps: int, threads: int = 1, seed: int = 0) -> dict:
    """Train-step timings and losses of ``VARIANTS`` on one synthetic batch of ``batch`` x ``ticks``.

    Keys: ``loss_<variant>``, ``grad_rel_err_<variant>`` (global L2, vs the reference),
    ``step_s_<variant>``, ``train_seq_per_s_<variant>``, ``speedup_<variant>`` (reference time /
    variant time), ``losses_match`` (fast fp32 equals the reference to rtol 1e-6), ``bf16_loss_3_sig``
    (the bf16 loss equals the reference to 3 significant digits).
    """
    from twin.data.synthetic import synthetic_trial
    from twin.hand import load_hand
    from twin.learn.data import collate, sequence_from_trial
    from twin.learn.model import ModelConfig, TactileModel
    from twin.learn.synthetic import OBJECTS
    from twin.learn.train import batch_to_device, compute_loss, fit_normalizer

    prev_threads = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        spec = load_hand()
        seqs = [sequence_from_trial(synthetic_trial(ticks, spec=spec, object=OBJECTS[i % 4],
                                                    orientation_deg=45.0 * (1 + i % 3), seed=seed + i), spec)
                for i in range(batch)]
        norm = fit_normalizer(seqs)
        t = batch_to_device(collate(seqs, norm), torch.device("cpu"))
        k = {"joint": 0.1, "leader": 0.1, "tactile": 0.1}
        torch.manual_seed(seed)
        model = TactileModel(ModelConfig(kind="vit_lstm", alive=[bool(a) for a in spec.tokens.alive]))
        models = [copy.deepcopy(model).use_fast_paths(fast) for _, fast, _ in VARIANTS]
        amps = [a for _, _, a in VARIANTS]

        ref = models[0]
        ref.zero_grad(set_to_none=True)
        ref_terms = compute_loss(ref, t, k)
        ref_terms.total.backward()
        ref_grads = {n: p.grad.detach().clone() for n, p in ref.named_parameters()}
        ref.zero_grad(set_to_none=True)
        res: dict = {"batch_B_x_T": f"{batch}x{ticks}", "torch_threads_training": threads,
                     "loss_reference": float(ref_terms.total.detach()), "grad_rel_err_reference": 0.0}
        for (name, _, amp), m in zip(VARIANTS[1:], models[1:]):
            loss, err = _grad_error(m, ref_grads, t, k, amp)
            res[f"loss_{name}"] = loss
            res[f"grad_rel_err_{name}"] = float(f"{err:.3g}")
        lr = res["loss_reference"]
        res["losses_match"] = bool(abs(res["loss_fast"] - lr) <= 1e-6 * abs(lr))
        res["bf16_loss_3_sig"] = f"{res['loss_fast_bf16']:.3g}" == f"{lr:.3g}"

        dts = _time_train(models, t, k, amps, reps)
        res["timing"] = f"min over {reps} interleaved reps (after 1 warm-up)"
        for (name, _, _), dt in zip(VARIANTS, dts):
            res[f"step_s_{name}"] = round(dt, 3)
            res[f"train_seq_per_s_{name}"] = round(batch / dt, 3)
        for (name, _, _), dt in zip(VARIANTS[1:], dts[1:]):
            res[f"speedup_{name}"] = round(dts[0] / dt, 2)
        return res
    finally:
        torch.set_num_threads(prev_threads)


def policy_latency(quick: bool) -> dict:
    """Per-tick latency of ``PolicyController.act`` (closed-loop ratio 0.5, 1 thread), untrained weights."""
    from twin.core.observation import Observation
    from twin.data.synthetic import synthetic_trial
    from twin.hand import load_hand
    from twin.learn.checkpoint import save_checkpoint, save_model_config
    from twin.learn.data import sequence_from_trial
    from twin.learn.model import ModelConfig, TactileModel
    from twin.learn.policy import PolicyController
    from twin.learn.train import fit_normalizer

    spec = load_hand()
    threads = torch.get_num_threads()
    torch.manual_seed(0)
    cfg = ModelConfig(kind="vit_lstm", alive=[bool(a) for a in spec.tokens.alive])
    model = TactileModel(cfg)
    tr = synthetic_trial(60 if quick else 200, spec=spec, seed=99)
    norm = fit_normalizer([sequence_from_trial(tr, spec)])
    with tempfile.TemporaryDirectory() as td:
        ck = Path(td) / "bench.pt"
        save_checkpoint(ck, model=model, step=0)
        save_model_config(cfg, td)
        norm.save(Path(td) / "normalizer.json")
        pol = PolicyController(ck, closed_loop_ratio=0.5, device="cpu")  # (sets 1 torch thread)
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
    return {"policy_torch_threads": 1, "policy_tick_ms_mean": round(float(lat_ms.mean()), 3),
            "policy_tick_ms_p95": round(float(np.percentile(lat_ms, 95)), 3), "policy_budget_ms_20hz": 50.0}


def bench(quick: bool = False, *, batch: int | None = None, ticks: int | None = None, reps: int | None = None,
          threads: int = 1) -> dict:
    """The ``learn`` section: paper shape 16 x 630 (``quick``: 4 x 40; ``batch``/``ticks`` override)."""
    from twin.learn.model import parameter_counts, build_model

    B = batch or (4 if quick else 16)
    T = ticks or (40 if quick else 630)
    res = {"params_vit_lstm": parameter_counts(build_model())["total"]}
    res.update(training_bench(B, T, reps if reps is not None else (2 if quick else 2), threads=threads))
    res.update(policy_latency(quick))
    return res
