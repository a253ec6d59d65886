"""Training on mixed real + sim trials: ``twin train --config training/<name>.toml``.

Teacher-forced, full BPTT over each (padded) trial: the encoder runs over all B*T ticks in one batch,
the LSTM cell is unrolled, the loss is eq. 4-5 (``twin.learn.loss``). AdamW at a constant lr
(1e-4 by default). On CUDA, autocast (bf16 where supported, else fp16 with a GradScaler).

Outputs in ``out_dir``: config.toml, model.json, normalizer.json, last.pt / best.pt (resumable;
``torch.load(weights_only=True)``), metrics.csv (step, split, domain, n_seq, loss, joint, leader,
tactile, loss_per_step), tb/ (TensorBoard event files).
"""
from __future__ import annotations

import csv
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from twin.config import load_config, save_config
from twin.learn.checkpoint import (NORMALIZER_JSON, load_model_config, read_checkpoint, save_checkpoint,
                                   save_model_config)
from twin.learn.data import Batch, DataConfig, MixedDataset, TrialSequence, collate, load_mixed
from twin.learn.loss import MODALITIES, LossTerms, sequence_loss
from twin.learn.model import ModelConfig, TactileModel, parameter_counts
from twin.learn.normalizer import Normalizer


@dataclass
class OptimConfig:
    steps: int = 20000  # optimiser steps (one batch each)
    batch_size: int = 16  # trials per batch
    lr: float = 1e-4
    weight_decay: float = 0.01
    grad_clip_norm: float = 0.0  # 0 = off
    k_joint: float = 0.1
    k_leader: float = 0.1
    k_tactile: float = 0.1
    seed: int = 0
    device: str = "auto"  # "auto" | "cpu" | "cuda" | "cuda:N"
    amp: str = "auto"  # "auto" (bf16/fp16 on CUDA, off on CPU) | "bf16" | "fp16" | "off"
    num_threads: int = 0  # torch CPU threads (0 = torch default)
    log_every: int = 50  # steps between train-metric rows
    val_every: int = 500  # steps between validations (0 = only at the end)
    ckpt_every: int = 500  # steps between last.pt writes (always at the end)
    val_batch_size: int = 16

    def validate(self) -> None:
        if self.steps < 0 or self.batch_size <= 0 or self.val_batch_size <= 0:
            raise ValueError("fields 'steps' >= 0, 'batch_size' > 0 and 'val_batch_size' > 0 are required")
        if self.lr <= 0:
            raise ValueError(f"field 'lr' must be positive, got {self.lr}")
        if self.amp not in ("auto", "bf16", "fp16", "off"):
            raise ValueError(f"field 'amp' must be auto/bf16/fp16/off, got {self.amp!r}")
        if min(self.log_every, self.val_every, self.ckpt_every) < 0:
            raise ValueError("fields 'log_every', 'val_every', 'ckpt_every' must be >= 0")


@dataclass
class TrainConfig:
    """A training experiment (``training/*.toml``)."""

    out_dir: str = "runs/vit_lstm"
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    normalizer_min_range: dict[str, float] = field(default_factory=dict)  # override per modality

    def validate(self) -> None:
        if not self.out_dir:
            raise ValueError("field 'out_dir' is required")


@dataclass
class TrainResult:
    out_dir: Path
    last: Path
    best: Path
    step: int
    train_loss: list[float]  # per logged step, the batch loss
    val: dict[str, dict[str, float]]  # final validation: domain -> metrics
    parameters: dict[str, int]


def resolve_device(device: str) -> torch.device:
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def _amp_dtype(amp: str, device: torch.device) -> torch.dtype | None:
    if device.type != "cuda" or amp == "off":
        return None
    if amp == "bf16" or (amp == "auto" and torch.cuda.is_bf16_supported()):
        return torch.bfloat16
    return torch.float16


def fit_normalizer(seqs: list[TrialSequence], min_range: dict[str, float] | None = None) -> Normalizer:
    """Bounds from the training sequences only."""
    return Normalizer.fit({"joint": [s.joint for s in seqs], "leader": [s.leader for s in seqs],
                           "tactile": [s.tactile for s in seqs]}, min_range)


def batch_to_device(b: Batch, device: torch.device) -> dict[str, torch.Tensor]:
    return {"joint": torch.from_numpy(b.joint).to(device), "leader": torch.from_numpy(b.leader).to(device),
            "tactile": torch.from_numpy(b.tactile).to(device), "mask": torch.from_numpy(b.mask).to(device)}


def compute_loss(model: TactileModel, t: dict[str, torch.Tensor], k: dict[str, float], stepwise: bool = False,
                 amp_dtype: torch.dtype | None = None) -> LossTerms:
    """Teacher-forced loss of one batch (``stepwise``: the per-tick reference loop instead of the batched encoder)."""
    dev = t["joint"].device
    with torch.autocast(dev.type, dtype=amp_dtype, enabled=amp_dtype is not None):
        fn = model.forward_sequence_stepwise if stepwise else model.forward_sequence
        out = fn(t["tactile"], t["joint"])
    return sequence_loss(out.joint, out.leader, out.tactile, t["joint"], t["leader"], t["tactile"], t["mask"], k)


def _accumulate(acc: dict[str, dict[str, float]], seqs, terms) -> None:
    """Add one batch's per-sequence losses to per-domain (and "all") sums: n_seq, steps, loss, modalities."""
    for b, seq in enumerate(seqs):
        for dom in (seq.domain, "all"):
            a = acc.setdefault(dom, {"n_seq": 0, "loss": 0.0, "steps": 0.0, **{m: 0.0 for m in MODALITIES}})
            a["n_seq"] += 1
            a["steps"] += float(terms.n_steps[b])
            for m in MODALITIES:
                v = float(terms.per_seq[m][b].detach())
                a[m] += v
                a["loss"] += v


@torch.no_grad()
def evaluate(model: TactileModel, seqs: list[TrialSequence], norm: Normalizer, device: torch.device,
             k: dict[str, float], batch_size: int = 16, amp_dtype=None) -> dict[str, dict[str, float]]:
    """Per-domain (and "all") validation metrics: loss (eq. 4 per sequence, mean), per modality, per step."""
    model.eval()
    acc: dict[str, dict[str, float]] = {}
    for i in range(0, len(seqs), batch_size):
        chunk = seqs[i:i + batch_size]
        terms = compute_loss(model, batch_to_device(collate(chunk, norm), device), k, amp_dtype=amp_dtype)
        _accumulate(acc, chunk, terms)
    model.train()
    return {d: _finish(a) for d, a in acc.items()}


def _finish(a: dict[str, float]) -> dict[str, float]:
    n = max(a["n_seq"], 1)
    out = {"n_seq": a["n_seq"], "loss": a["loss"] / n, **{m: a[m] / n for m in MODALITIES}}
    out["loss_per_step"] = a["loss"] / max(a["steps"], 1.0)
    return out


class MetricLog:
    """metrics.csv + TensorBoard (``tb/``) writer."""

    FIELDS = ["step", "split", "domain", "n_seq", "loss", *MODALITIES, "loss_per_step"]

    def __init__(self, out_dir: Path, enable_tb: bool = True):
        self.path = out_dir / "metrics.csv"
        new = not self.path.exists()
        self.fh = open(self.path, "a", newline="")
        self.csv = csv.DictWriter(self.fh, fieldnames=self.FIELDS)
        if new:
            self.csv.writeheader()
        self.tb = None
        if enable_tb:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self.tb = SummaryWriter(str(out_dir / "tb"))
            except ImportError:  # tensorboard not installed: CSV only
                print("twin train: tensorboard not installed; logging to metrics.csv only", file=sys.stderr)

    def write(self, step: int, split: str, metrics: dict[str, dict[str, float]]) -> None:
        for dom, m in sorted(metrics.items()):
            self.csv.writerow({"step": step, "split": split, "domain": dom, **{k: m.get(k, "") for k in self.FIELDS[3:]}})
            if self.tb is not None:
                for k in ("loss", *MODALITIES, "loss_per_step"):
                    self.tb.add_scalar(f"{split}/{dom}/{k}", m[k], step)
        self.fh.flush()

    def close(self) -> None:
        self.fh.close()
        if self.tb is not None:
            self.tb.close()


def train(cfg: TrainConfig, *, out_dir: str | os.PathLike | None = None, device: str | None = None,
          steps: int | None = None, resume: bool = False, progress: bool = True, tensorboard: bool = True,
          config_path: str | None = None) -> TrainResult:
    """Train ``cfg`` (overrides: ``out_dir``, ``device``, ``steps``); ``resume`` continues from last.pt."""
    from tqdm import tqdm

    from twin.hand import load_hand

    oc = cfg.optim
    if out_dir is not None:
        cfg.out_dir = str(out_dir)
    if steps is not None:
        oc.steps = int(steps)
    if device is not None:
        oc.device = device
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    dev = resolve_device(oc.device)
    if oc.num_threads > 0:
        torch.set_num_threads(oc.num_threads)
    amp_dtype = _amp_dtype(oc.amp, dev)
    k = {"joint": oc.k_joint, "leader": oc.k_leader, "tactile": oc.k_tactile}

    spec = load_hand()
    ds: MixedDataset = load_mixed(cfg.data, spec, progress=progress)
    last_path = out / "last.pt"
    blob = None
    if not resume and last_path.exists():
        raise FileExistsError(f"{last_path}: a run already exists here; pass resume=True (--resume) or another out_dir")
    if resume and last_path.exists():
        blob = read_checkpoint(last_path)
        norm = Normalizer.load(out / NORMALIZER_JSON)
        cfg.model = load_model_config(out)
    else:
        norm = fit_normalizer(ds.training_sequences(), cfg.normalizer_min_range)
        cfg.model.alive = [bool(a) for a in spec.tokens.alive]
    save_config(cfg, out / "config.toml")
    save_model_config(cfg.model, out)
    norm.save(out / NORMALIZER_JSON)

    torch.manual_seed(oc.seed)
    model = TactileModel(cfg.model).to(dev)
    opt = torch.optim.AdamW(model.parameters(), lr=oc.lr, weight_decay=oc.weight_decay)
    scaler = torch.amp.GradScaler("cuda", enabled=amp_dtype == torch.float16)
    rng = np.random.default_rng(oc.seed)
    step, best_val = 0, math.inf
    if blob is not None:
        model.load_state_dict(blob["model"])
        if blob["optimizer"]:
            opt.load_state_dict(blob["optimizer"])
        if blob["scaler"]:
            scaler.load_state_dict(blob["scaler"])
        if blob["rng"].get("numpy"):
            rng.bit_generator.state = blob["rng"]["numpy"]
        if "torch" in blob["rng"]:
            torch.set_rng_state(blob["rng"]["torch"])
        step, best_val = int(blob["step"]), float(blob["best_val"])
    sampler = ds.sampler(rng)
    val_seqs = ds.val_sequences()
    counts = parameter_counts(model)
    if progress:
        print(f"twin train: {cfg.model.kind} {counts['total']:,} parameters on {dev}"
              f"{' amp ' + str(amp_dtype).split('.')[-1] if amp_dtype else ''}; sources:", file=sys.stderr)
        for s in ds.summary():
            print(f"  {s}", file=sys.stderr)

    log = MetricLog(out, enable_tb=tensorboard)
    train_hist: list[float] = []
    window: dict[str, dict[str, float]] = {}
    val_metrics: dict[str, dict[str, float]] = {}

    def rng_state() -> dict:
        return {"numpy": rng.bit_generator.state, "torch": torch.get_rng_state()}

    def validate_now() -> None:
        nonlocal best_val, val_metrics
        if not val_seqs:
            return
        val_metrics = evaluate(model, val_seqs, norm, dev, k, oc.val_batch_size, amp_dtype)
        log.write(step, "val", val_metrics)
        v = val_metrics["all"]["loss_per_step"]
        if v < best_val:
            best_val = v
            save_checkpoint(out / "best.pt", model=model, step=step, rng_state=rng_state(), best_val=best_val)

    model.train()
    bar = tqdm(total=oc.steps, initial=step, desc=f"train {cfg.model.kind}", unit="step", disable=not progress,
               file=sys.stderr, dynamic_ncols=True)
    t0, n_seq = time.perf_counter(), 0
    while step < oc.steps:
        draws = sampler.draw(oc.batch_size)
        seqs = [ds.train[s][i] for s, i in draws]
        batch = collate(seqs, norm)
        terms = compute_loss(model, batch_to_device(batch, dev), k, amp_dtype=amp_dtype)
        opt.zero_grad(set_to_none=True)
        scaler.scale(terms.total).backward()
        if oc.grad_clip_norm > 0:
            scaler.unscale_(opt)
            torch.nn.utils.clip_grad_norm_(model.parameters(), oc.grad_clip_norm)
        scaler.step(opt)
        scaler.update()
        step += 1
        n_seq += len(seqs)
        loss = float(terms.total.detach())
        if not math.isfinite(loss):
            raise FloatingPointError(f"twin train: loss is {loss} at step {step} (lr {oc.lr}); stopping")
        _accumulate(window, seqs, terms)
        bar.update(1)
        if oc.log_every and (step % oc.log_every == 0 or step == oc.steps):
            train_hist.append(loss)
            log.write(step, "train", {d: _finish(a) for d, a in window.items()})
            window = {}
            bar.set_postfix(loss=f"{loss:.4g}", seq_s=f"{n_seq / (time.perf_counter() - t0):.1f}")
        if oc.val_every and step % oc.val_every == 0 and step < oc.steps:
            validate_now()
        if oc.ckpt_every and step % oc.ckpt_every == 0 and step < oc.steps:
            save_checkpoint(last_path, model=model, step=step, optimizer=opt, scaler=scaler, rng_state=rng_state(),
                            best_val=best_val)
    bar.close()
    validate_now()
    save_checkpoint(last_path, model=model, step=step, optimizer=opt, scaler=scaler, rng_state=rng_state(),
                    best_val=best_val)
    best_path = out / "best.pt"
    if not val_seqs or not best_path.exists():  # no validation split: best = last
        save_checkpoint(best_path, model=model, step=step, rng_state=rng_state(), best_val=best_val)
    log.close()
    return TrainResult(out, last_path, best_path, step, train_hist, val_metrics, counts)


def load_train_config(path: str | os.PathLike) -> TrainConfig:
    return load_config(TrainConfig, path)
