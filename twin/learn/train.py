"""Training on mixed real + sim trials: ``twin train --config training/<name>.toml``.

Full BPTT over each (padded) trial, loss eq. 4-5 (``twin.learn.loss``), AdamW (lr 1e-4 by default)
with an optional linear warmup + cosine decay (``optim.lr_schedule``, ``warmup_steps``, ``min_lr``)
and gradient-norm clipping (``optim.grad_clip_norm``).

* Teacher forcing (``optim.closed_loop_ratio = 0``, the default): the encoder runs over all B*T ticks
  in one batch and the LSTM over the whole sequence in one fused call (``TactileModel.forward_sequence``).
* ``optim.closed_loop_ratio = r > 0``: the inputs of tick t are mixed with the model's own prediction
  made at t-1, as the policy does at run time (``TactileModel.forward_sequence_closed_loop``, step-wise).
* Autocast: on CUDA bf16 where supported, else fp16 with a GradScaler (``amp = "auto"``); on CPU off
  unless ``amp = "bf16"``.
* Data parallel: launched by ``torchrun --nproc_per_node N -m twin.learn.train --config ...`` every
  process draws the same global batch of ``batch_size`` trials (same seeded sampler) and trains on its
  contiguous share of ``batch_size / N``; gradients are averaged over the processes (``torch.distributed``,
  gloo on CPU, nccl on CUDA with one GPU per process = ``LOCAL_RANK``), which equals one process on the
  whole batch. Rank 0 alone validates, evaluates in the sim and writes the outputs.
* ``optim.input_noise_joint`` / ``input_noise_tactile`` > 0: Gaussian noise on the model's inputs (not
  on the targets) during training, in normalised units.
* ``optim.ema_decay`` > 0: an exponential moving average of the weights is what is validated, checked in
  the sim and written as ``best.pt`` (``last.pt`` holds the trained weights and the average, for resuming).
* Fine-tuning (``init_from = "CKPT.pt"``, or ``twin train --init CKPT.pt``): the run starts from that
  checkpoint's weights, with its model config and its normaliser (so the weights keep their meaning),
  and a fresh optimiser and schedule; ``model.kind`` must match. E.g. a sim-trained policy tuned on real
  trials, or with the closed-loop ratio.
* Checkpoint selection: ``best.pt`` = lowest validation loss per step, or, with ``eval_every_steps > 0``
  and ``eval_scenes``, the best closed-loop success rate of the policy in the sim on those scenes (ties:
  lowest validation loss), evaluated every ``eval_every_steps`` steps and at the end.

Outputs in ``out_dir``: config.toml, model.json, normalizer.json, last.pt / best.pt (resumable;
``torch.load(weights_only=True)``; ``extra`` holds lr, grad norm, train loss, the optim config, the
best success rate), metrics.csv (step, split, domain, n_seq, loss, joint, leader, tactile, loss_per_step),
sim_eval.csv (step, object, orientation_deg, seed, success, aligned, held, axis_error_deg), tb/
(TensorBoard event files; also train/lr, train/grad_norm, sim_eval/success_rate).
"""
from __future__ import annotations

import copy
import csv
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
import torch.distributed as dist
from tqdm import tqdm

from twin.config import config_to_dict, load_config, save_config
from twin.hand import load_hand
from twin.learn.checkpoint import (NORMALIZER_JSON, load_model_config, load_trained, read_checkpoint,
                                   save_checkpoint, save_model_config)
from twin.learn.data import Batch, DataConfig, MixedDataset, TrialSequence, collate, load_mixed
from twin.learn.loss import MODALITIES, LossTerms, sequence_loss
from twin.learn.model import ModelConfig, TactileModel, parameter_counts
from twin.learn.normalizer import Normalizer
from twin.sim.objects import load_object_spec


LR_SCHEDULES = ("constant", "cosine")


@dataclass
class OptimConfig:
    steps: int = 20000  # optimiser steps (one batch each)
    batch_size: int = 16  # trials per batch (global: split over the processes of a torchrun launch)
    lr: float = 1e-4  # peak learning rate
    lr_schedule: str = "constant"  # "constant" | "cosine" (decay to min_lr at the last step)
    warmup_steps: int = 0  # linear warmup from lr / warmup_steps to lr
    min_lr: float = 0.0  # floor of the cosine schedule
    weight_decay: float = 0.01
    grad_clip_norm: float = 0.0  # max global gradient L2 norm (0 = off)
    k_joint: float = 0.1
    k_leader: float = 0.1
    k_tactile: float = 0.1
    seed: int = 0
    device: str = "auto"  # "auto" | "cpu" | "cuda" | "cuda:N"
    amp: str = "auto"  # "auto" (bf16/fp16 on CUDA, off on CPU) | "bf16" (CUDA or CPU) | "fp16" (CUDA) | "off"
    num_threads: int = 0  # torch CPU threads (0 = torch default)
    fast_paths: bool = True  # fused LSTM + CLS-only last encoder layer (exact); false = reference loop
    closed_loop_ratio: float = 0.0  # training-time input mixing with the model's predictions (0 = teacher forcing)
    closed_loop_feedback_grad: bool = False  # back-propagate through the fed-back predictions
    # Gaussian noise added to the model's joint / tactile INPUTS during training (the targets stay clean),
    # std in normalised units (the data span [0.1, 0.9]); 0 = off. It shows the model inputs a little off
    # the demonstrations, as its own predictions are when fed back at run time. Drawn from torch's seeded
    # RNG (saved in last.pt); under torchrun every process draws its own.
    input_noise_joint: float = 0.0
    input_noise_tactile: float = 0.0
    # exponential moving average of the weights (0 = off; e.g. 0.99): validation, the closed-loop checks
    # and best.pt use the averaged weights; last.pt keeps both. The decay ramps up as
    # min(ema_decay, (1 + step) / (10 + step)), so early steps are not averaged with the initialisation.
    ema_decay: float = 0.0
    log_every: int = 50  # steps between train-metric rows
    val_every: int = 500  # steps between validations (0 = only at the end)
    ckpt_every: int = 500  # steps between last.pt writes (always at the end)
    val_batch_size: int = 16

    def validate(self) -> None:
        if self.steps < 0 or self.batch_size <= 0 or self.val_batch_size <= 0:
            raise ValueError("fields 'steps' >= 0, 'batch_size' > 0 and 'val_batch_size' > 0 are required")
        if self.lr <= 0:
            raise ValueError(f"field 'lr' must be positive, got {self.lr}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"field 'lr_schedule' must be one of {LR_SCHEDULES}, got {self.lr_schedule!r}")
        if self.warmup_steps < 0:
            raise ValueError(f"field 'warmup_steps' must be >= 0, got {self.warmup_steps}")
        if not 0.0 <= self.min_lr <= self.lr:
            raise ValueError(f"field 'min_lr' must be in [0, lr], got {self.min_lr}")
        if self.grad_clip_norm < 0:
            raise ValueError(f"field 'grad_clip_norm' must be >= 0 (0 = off), got {self.grad_clip_norm}")
        if not 0.0 <= self.closed_loop_ratio <= 1.0:
            raise ValueError(f"field 'closed_loop_ratio' must be in [0, 1], got {self.closed_loop_ratio}")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"field 'ema_decay' must be in [0, 1), got {self.ema_decay}")
        for name in ("input_noise_joint", "input_noise_tactile"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"field '{name}' must be a finite number >= 0, got {v}")
        if self.amp not in ("auto", "bf16", "fp16", "off"):
            raise ValueError(f"field 'amp' must be auto/bf16/fp16/off, got {self.amp!r}")
        if min(self.log_every, self.val_every, self.ckpt_every) < 0:
            raise ValueError("fields 'log_every', 'val_every', 'ckpt_every' must be >= 0")


@dataclass
class EvalScene:
    """One validation scene of the closed-loop sim evaluation (``twin.orchestrate.tasks.run_sim_trial``)."""

    object: str = "corrugated_box"  # objects/<name>.toml or an object file
    orientation_deg: float = 90.0  # object yaw relative to the palm axis, deg (short objects: one pose)
    seed: int = 0  # scene seed

    def validate(self) -> None:
        if not self.object:
            raise ValueError("field 'object' is required")
        if self.seed < 0:
            raise ValueError(f"field 'seed' must be >= 0, got {self.seed}")


@dataclass
class TrainConfig:
    """A training experiment (``training/*.toml``)."""

    out_dir: str = "runs/vit_lstm"
    eval_every_steps: int = 0  # closed-loop sim evaluation period, steps (0 = off; best.pt by val loss)
    eval_ticks: int = 630  # control ticks per evaluation episode (31.5 s at 20 Hz)
    eval_closed_loop_ratio: float = 0.5  # the policy's run-time mixing during evaluation (paper: 0.5)
    eval_scenes: list[EvalScene] = field(default_factory=list)  # [[eval_scenes]] object, orientation_deg, seed
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    normalizer_min_range: dict[str, float] = field(default_factory=dict)  # override per modality
    init_from: str = ""  # a checkpoint (.pt with model.json, normalizer.json beside it) to start from ("" = none)

    def validate(self) -> None:
        if not self.out_dir:
            raise ValueError("field 'out_dir' is required")
        if self.eval_every_steps < 0:
            raise ValueError(f"field 'eval_every_steps' must be >= 0, got {self.eval_every_steps}")
        if self.eval_every_steps > 0 and not self.eval_scenes:
            raise ValueError("field 'eval_every_steps' > 0 needs at least one [[eval_scenes]] entry")
        if self.eval_ticks < 1:
            raise ValueError(f"field 'eval_ticks' must be >= 1, got {self.eval_ticks}")
        if not 0.0 <= self.eval_closed_loop_ratio <= 1.0:
            raise ValueError(f"field 'eval_closed_loop_ratio' must be in [0, 1], got {self.eval_closed_loop_ratio}")

    @property
    def sim_eval(self) -> bool:
        """True when best.pt is selected by closed-loop success in the sim."""
        return self.eval_every_steps > 0 and bool(self.eval_scenes)


@dataclass
class TrainResult:
    out_dir: Path
    last: Path
    best: Path
    step: int
    train_loss: list[float]  # per logged step, the batch loss
    val: dict[str, dict[str, float]]  # final validation: domain -> metrics (rank 0; {} on the others)
    parameters: dict[str, int]
    rank: int = 0  # this process in a torchrun launch
    best_success: float | None = None  # closed-loop success rate of best.pt (eval_scenes), else None


def resolve_device(device: str) -> torch.device:
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def _amp_dtype(amp: str, device: torch.device) -> torch.dtype | None:
    """Autocast dtype: CUDA "auto" = bf16 where supported, else fp16; CPU only with an explicit "bf16"."""
    if amp == "off":
        return None
    if device.type != "cuda":
        if amp == "fp16":
            raise ValueError("field 'optim.amp' = 'fp16' needs CUDA; use 'bf16' or 'off' on the CPU")
        return torch.bfloat16 if amp == "bf16" else None
    if amp == "bf16" or (amp == "auto" and torch.cuda.is_bf16_supported()):
        return torch.bfloat16
    return torch.float16


def lr_at(step: int, oc: OptimConfig) -> float:
    """Learning rate of update number ``step`` (0-based): linear warmup over ``warmup_steps`` to ``lr``,
    then constant or a cosine decay that reaches ``min_lr`` at the last step (``steps - 1``)."""
    if oc.warmup_steps and step < oc.warmup_steps:
        return oc.lr * (step + 1) / oc.warmup_steps
    if oc.lr_schedule == "constant":
        return oc.lr
    span = max(oc.steps - 1 - oc.warmup_steps, 1)
    p = min(max(step - oc.warmup_steps, 0) / span, 1.0)
    return oc.min_lr + (oc.lr - oc.min_lr) * 0.5 * (1.0 + math.cos(math.pi * p))


@dataclass
class DistInfo:
    """This process in a data-parallel launch (``torchrun`` environment); world 1 = a single process."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0
    initialized_here: bool = False  # this module opened the process group (and closes it)

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def init_distributed(device: str) -> tuple[DistInfo, torch.device]:
    """Join the process group of a ``torchrun`` launch (``WORLD_SIZE`` > 1 in the environment) and pick
    this process's device: ``cuda:LOCAL_RANK`` with nccl when ``device`` resolves to CUDA, else the CPU
    with gloo. Without a launch (or a group already open): (rank 0 of 1 or the open group, the device)."""
    dev = resolve_device(device)
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if dist.is_available() and dist.is_initialized():
        info = DistInfo(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")))
    elif world > 1:
        local = int(os.environ.get("LOCAL_RANK", "0"))
        if dev.type == "cuda":
            dev = torch.device("cuda", local)
            torch.cuda.set_device(dev)
        dist.init_process_group("nccl" if dev.type == "cuda" else "gloo")
        info = DistInfo(dist.get_rank(), dist.get_world_size(), local, initialized_here=True)
    else:
        return DistInfo(), dev
    if dev.type == "cuda" and dev.index is None:
        dev = torch.device("cuda", info.local_rank)
    return info, dev


def shard(items: list, rank: int, world: int) -> list:
    """This rank's contiguous share of a global batch (``len(items)`` must be a multiple of ``world``)."""
    if len(items) % world:
        raise ValueError(f"field 'optim.batch_size' ({len(items)}) must be a multiple of the {world} processes")
    n = len(items) // world
    return items[rank * n:(rank + 1) * n]


def allreduce_gradients(params, world: int) -> None:
    """Average the ``.grad`` of ``params`` over the ``world`` processes (one flat all-reduce; a missing
    gradient counts as zeros). With equal shares of a batch and a per-sequence mean loss this gives the
    gradient of the whole batch."""
    params = [p for p in params if p.requires_grad]
    for p in params:
        if p.grad is None:
            p.grad = torch.zeros_like(p)
    flat = torch.cat([p.grad.reshape(-1) for p in params])
    dist.all_reduce(flat, op=dist.ReduceOp.SUM)
    flat /= world
    offset = 0
    for p in params:
        n = p.numel()
        p.grad.copy_(flat[offset:offset + n].view_as(p.grad))
        offset += n


def _allreduce_mean(x: float, world: int, device: torch.device) -> float:
    """Mean of a float over the processes (the float itself when world is 1)."""
    if world == 1:
        return x

    t = torch.tensor([x], dtype=torch.float64, device=device)
    dist.all_reduce(t, op=dist.ReduceOp.SUM)
    return float(t) / world


def fit_normalizer(seqs: list[TrialSequence], min_range: dict[str, float] | None = None) -> Normalizer:
    """Bounds from the training sequences only."""
    return Normalizer.fit({"joint": [s.joint for s in seqs], "leader": [s.leader for s in seqs],
                           "tactile": [s.tactile for s in seqs]}, min_range)


def ema_update(ema: TactileModel, model: TactileModel, decay: float, step: int) -> None:
    """``ema <- d * ema + (1 - d) * model`` for every floating parameter and buffer, with
    ``d = min(decay, (1 + step) / (10 + step))`` (``step``: optimiser steps taken before this one)."""
    d = min(float(decay), (1.0 + step) / (10.0 + step))
    with torch.no_grad():
        src = model.state_dict()
        for name, v in ema.state_dict().items():
            if v.is_floating_point():
                v.lerp_(src[name].to(v.dtype), 1.0 - d)
            else:
                v.copy_(src[name])


def batch_to_device(b: Batch, device: torch.device) -> dict[str, torch.Tensor]:
    return {"joint": torch.from_numpy(b.joint).to(device), "leader": torch.from_numpy(b.leader).to(device),
            "tactile": torch.from_numpy(b.tactile).to(device), "mask": torch.from_numpy(b.mask).to(device)}


def compute_loss(model: TactileModel, t: dict[str, torch.Tensor], k: dict[str, float], stepwise: bool = False,
                 amp_dtype: torch.dtype | None = None, closed_loop_ratio: float = 0.0,
                 feedback_grad: bool = False, input_noise: tuple[float, float] = (0.0, 0.0)) -> LossTerms:
    """Loss of one batch ``t`` (``batch_to_device``). Teacher-forced by default (``forward_sequence``:
    fused or reference loop per ``model.use_fast_paths``); ``stepwise``: the per-tick reference;
    ``closed_loop_ratio`` > 0: inputs mixed with the previous prediction (``forward_sequence_closed_loop``).
    ``input_noise`` (joint, tactile) std, normalised units: Gaussian noise on the inputs only (torch's
    RNG); the loss compares with the clean data."""
    dev = t["joint"].device
    x_joint, x_tactile = t["joint"], t["tactile"]
    if input_noise[0] > 0.0:
        x_joint = x_joint + input_noise[0] * torch.randn_like(x_joint)
    if input_noise[1] > 0.0:
        x_tactile = x_tactile + input_noise[1] * torch.randn_like(x_tactile)
    with torch.autocast(dev.type, dtype=amp_dtype, enabled=amp_dtype is not None):
        if closed_loop_ratio > 0.0:
            out = model.forward_sequence_closed_loop(x_tactile, x_joint, closed_loop_ratio,
                                                     feedback_grad=feedback_grad)
        else:
            fn = model.forward_sequence_stepwise if stepwise else model.forward_sequence
            out = fn(x_tactile, x_joint)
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
                from torch.utils.tensorboard import SummaryWriter  # imported on use: torch is heavy to load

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

    def scalars(self, step: int, values: dict[str, float]) -> None:
        """TensorBoard-only scalars (lr, gradient norm, ...)."""
        if self.tb is not None:
            for k, v in values.items():
                if math.isfinite(v):
                    self.tb.add_scalar(k, v, step)

    def write_sim_eval(self, step: int, rows: list[dict[str, Any]], rate: float) -> None:
        """sim_eval.csv: one row per scene (``SIM_EVAL_FIELDS``); TensorBoard sim_eval/success_rate."""
        path = self.path.with_name("sim_eval.csv")
        new = not path.exists()
        with open(path, "a", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=SIM_EVAL_FIELDS)
            if new:
                w.writeheader()
            for r in rows:
                w.writerow({"step": step, **{f: r[f] for f in SIM_EVAL_FIELDS[1:]}})
        if self.tb is not None:
            self.tb.add_scalar("sim_eval/success_rate", rate, step)

    def close(self) -> None:
        self.fh.close()
        if self.tb is not None:
            self.tb.close()


SIM_EVAL_FIELDS = ["step", "object", "orientation_deg", "seed", "success", "aligned", "held", "axis_error_deg"]


SimEvaluator = Callable[[Path, list[EvalScene], int, float], list[dict[str, Any]]]
"""``(checkpoint, scenes, ticks, closed_loop_ratio) -> rows``: the policy of ``checkpoint`` run closed loop in the
sim on each scene, one row per scene with the keys of ``SIM_EVAL_FIELDS`` but ``step``
(``twin.orchestrate.campaigns.evaluate_in_sim``; ``twin train`` passes it)."""


def _check_eval_scenes(scenes: list[EvalScene]) -> None:
    for i, sc in enumerate(scenes):
        try:
            load_object_spec(sc.object)
        except (OSError, ValueError) as exc:
            raise ValueError(f"eval_scenes[{i}].object: {exc}") from exc


def train(cfg: TrainConfig, *, out_dir: str | os.PathLike | None = None, device: str | None = None,
          steps: int | None = None, resume: bool = False, progress: bool = True, tensorboard: bool = True,
          config_path: str | None = None, sim_evaluator: SimEvaluator | None = None,
          until: int | None = None, init_from: str | os.PathLike | None = None) -> TrainResult:
    """Train ``cfg`` (overrides: ``out_dir``, ``device``, ``steps``); ``resume`` continues from last.pt.

    ``until``: stop after this step of the ``steps``-long schedule (one chunk of a long run: the
    learning rate follows the whole schedule, the chunk ends with a validation, or the sim evaluation,
    and last.pt; a later call with ``resume`` continues it).

    ``init_from`` (overrides ``cfg.init_from``): start from this checkpoint's weights, model config and
    normaliser, with a fresh optimiser and schedule (ignored when resuming: last.pt has the weights).

    ``sim_evaluator`` runs the closed-loop evaluation on ``cfg.eval_scenes`` (needed when the config has
    eval scenes; the training loop itself never runs the sim).

    Inside a ``torchrun`` launch each process trains on its share of every batch (see the module
    docstring); the returned TrainResult is the same on every rank (``rank`` tells which one this is).
    """
    oc = cfg.optim
    if out_dir is not None:
        cfg.out_dir = str(out_dir)
    if steps is not None:
        oc.steps = int(steps)
    if device is not None:
        oc.device = device
    if init_from is not None:
        cfg.init_from = str(init_from)
    out = Path(cfg.out_dir)
    dist_info, dev = init_distributed(oc.device)
    try:
        return _train(cfg, out, dev, dist_info, resume, progress and dist_info.is_main,
                      tensorboard and dist_info.is_main, sim_evaluator, until)
    finally:
        if dist_info.initialized_here:
            dist.destroy_process_group()


def _train(cfg: TrainConfig, out: Path, dev: torch.device, dist_info: DistInfo, resume: bool, progress: bool,
           tensorboard: bool, sim_evaluator: SimEvaluator | None, until: int | None = None) -> TrainResult:
    oc = cfg.optim
    if until is not None and until < 1:
        raise ValueError(f"until must be >= 1, got {until}")
    stop = oc.steps if until is None else min(int(until), oc.steps)
    rank, world, main = dist_info.rank, dist_info.world, dist_info.is_main
    shard([None] * oc.batch_size, 0, world)  # raises unless batch_size is a multiple of the processes
    if oc.num_threads > 0:
        torch.set_num_threads(oc.num_threads)
    amp_dtype = _amp_dtype(oc.amp, dev)
    k = {"joint": oc.k_joint, "leader": oc.k_leader, "tactile": oc.k_tactile}
    if cfg.sim_eval:
        _check_eval_scenes(cfg.eval_scenes)
        if sim_evaluator is None:
            raise ValueError("eval_scenes: closed-loop evaluation needs a sim_evaluator "
                             "(twin.orchestrate.campaigns.evaluate_in_sim)")

    spec = load_hand()
    ds: MixedDataset = load_mixed(cfg.data, spec, progress=progress)
    last_path = out / "last.pt"
    best_path = out / "best.pt"
    blob = None
    if not resume and last_path.exists():
        raise FileExistsError(f"{last_path}: a run already exists here; pass resume=True (--resume) or another out_dir")
    if resume and last_path.exists():
        blob = read_checkpoint(last_path)
        norm = Normalizer.load(out / NORMALIZER_JSON)
        cfg.model = load_model_config(out)
    elif cfg.init_from:
        init_model, norm, _ = load_trained(cfg.init_from)
        if init_model.cfg.kind != cfg.model.kind:
            raise ValueError(f"{cfg.init_from}: field 'kind' is {init_model.cfg.kind!r}, the config's model.kind "
                             f"is {cfg.model.kind!r}")
        cfg.model = init_model.cfg
    else:
        norm = fit_normalizer(ds.training_sequences(), cfg.normalizer_min_range)
        cfg.model.alive = [bool(a) for a in spec.tokens.alive]
    if main:
        out.mkdir(parents=True, exist_ok=True)
        save_config(cfg, out / "config.toml")
        save_model_config(cfg.model, out)
        norm.save(out / NORMALIZER_JSON)

    torch.manual_seed(oc.seed)
    model = TactileModel(cfg.model).to(dev)
    model.use_fast_paths(oc.fast_paths)
    opt = torch.optim.AdamW(model.parameters(), lr=lr_at(0, oc), weight_decay=oc.weight_decay)
    scaler = torch.amp.GradScaler("cuda", enabled=amp_dtype == torch.float16)
    rng = np.random.default_rng(oc.seed)
    step, best_val, best_success = 0, math.inf, -1.0
    if blob is None and cfg.init_from:
        model.load_state_dict(init_model.state_dict())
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
        best_success = float((blob.get("extra") or {}).get("best_success", -1.0))
    if world > 1:  # the same start on every rank (the seed already makes it so; this makes it certain)

        for p in model.parameters():
            dist.broadcast(p.data, src=0)
    ema: TactileModel | None = None  # the averaged weights (identical on every rank, like the model)
    if oc.ema_decay > 0.0:
        ema = copy.deepcopy(model)
        ema.requires_grad_(False)
        if blob is not None and blob.get("ema"):
            ema.load_state_dict(blob["ema"])
    judged = ema if ema is not None else model  # the weights that are validated, checked and kept as best
    sampler = ds.sampler(rng)
    val_seqs = ds.val_sequences()
    counts = parameter_counts(model)
    if progress:
        mode = f"closed-loop ratio {oc.closed_loop_ratio:g}" if oc.closed_loop_ratio > 0 else "teacher forcing"
        print(f"twin train: {cfg.model.kind} {counts['total']:,} parameters on {dev}"
              f"{' amp ' + str(amp_dtype).split('.')[-1] if amp_dtype else ''}, {mode}"
              f"{f', {world} processes' if world > 1 else ''}; sources:", file=sys.stderr)
        for s in ds.summary():
            print(f"  {s}", file=sys.stderr)

    log = MetricLog(out, enable_tb=tensorboard) if main else None
    train_hist: list[float] = []
    window: dict[str, dict[str, float]] = {}
    val_metrics: dict[str, dict[str, float]] = {}
    sim_rows: list[dict[str, Any]] = []
    lr, grad_norm, loss = lr_at(max(step - 1, 0), oc), float("nan"), float("nan")

    def rng_state() -> dict:
        return {"numpy": rng.bit_generator.state, "torch": torch.get_rng_state()}

    def extra() -> dict[str, Any]:
        return {"lr": float(lr), "grad_norm": float(grad_norm), "loss": float(loss),
                "best_success": float(best_success), "world_size": world, "optim": config_to_dict(oc),
                "sim_eval": [dict(r) for r in sim_rows]}

    def save_best() -> None:
        save_checkpoint(best_path, model=judged, step=step, rng_state=rng_state(), best_val=best_val, extra=extra())

    def save_last() -> None:
        save_checkpoint(last_path, model=model, step=step, optimizer=opt, scaler=scaler, rng_state=rng_state(),
                        best_val=best_val, extra=extra(), ema=ema)

    def validate_now() -> float:
        """Validation metrics (logged); returns the loss per step (inf without a validation split)."""
        nonlocal best_val, val_metrics
        if not val_seqs:
            return math.inf
        val_metrics = evaluate(judged, val_seqs, norm, dev, k, oc.val_batch_size, amp_dtype)
        log.write(step, "val", val_metrics)
        v = val_metrics["all"]["loss_per_step"]
        if not cfg.sim_eval and v < best_val:
            best_val = v
            save_best()
        return v

    def sim_eval_now() -> None:
        """Closed-loop success on eval_scenes; best.pt = the highest (success rate, -val loss)."""
        nonlocal best_val, best_success, sim_rows
        v = validate_now()
        cand = out / "eval_candidate.pt"
        save_checkpoint(cand, model=judged, step=step)
        try:
            sim_rows = sim_evaluator(cand, cfg.eval_scenes, cfg.eval_ticks, cfg.eval_closed_loop_ratio)
        finally:
            cand.unlink(missing_ok=True)
        rate = sum(r["success"] for r in sim_rows) / len(sim_rows)
        log.write_sim_eval(step, sim_rows, rate)
        if (rate, -v) > (best_success, -best_val) or not best_path.exists():
            best_success, best_val = rate, v
            save_best()

    model.train()
    bar = tqdm(total=oc.steps, initial=step, desc=f"train {cfg.model.kind}", unit="step", disable=not progress,
               file=sys.stderr, dynamic_ncols=True)
    t0, n_seq = time.perf_counter(), 0
    while step < stop:
        draws = sampler.draw(oc.batch_size)  # the same global batch on every rank
        seqs = shard([ds.train[s][i] for s, i in draws], rank, world)
        batch = collate(seqs, norm)
        lr = lr_at(step, oc)
        for g in opt.param_groups:
            g["lr"] = lr
        terms = compute_loss(model, batch_to_device(batch, dev), k, amp_dtype=amp_dtype,
                             closed_loop_ratio=oc.closed_loop_ratio, feedback_grad=oc.closed_loop_feedback_grad,
                             input_noise=(oc.input_noise_joint, oc.input_noise_tactile))
        opt.zero_grad(set_to_none=True)
        scaler.scale(terms.total).backward()
        if world > 1:
            allreduce_gradients(model.parameters(), world)
        scaler.unscale_(opt)
        max_norm = oc.grad_clip_norm if oc.grad_clip_norm > 0 else math.inf
        grad_norm = float(torch.nn.utils.clip_grad_norm_(model.parameters(), max_norm))
        scaler.step(opt)
        scaler.update()
        if ema is not None:
            ema_update(ema, model, oc.ema_decay, step)
        step += 1
        n_seq += len(seqs) * world
        loss = _allreduce_mean(float(terms.total.detach()), world, dev)
        if not math.isfinite(loss):
            raise FloatingPointError(f"twin train: loss is {loss} at step {step} (lr {lr:.3g}); stopping")
        _accumulate(window, seqs, terms)
        bar.update(1)
        if oc.log_every and (step % oc.log_every == 0 or step == oc.steps):
            train_hist.append(loss)
            if main:
                log.write(step, "train", {d: _finish(a) for d, a in window.items()})
                log.scalars(step, {"train/lr": lr, "train/grad_norm": grad_norm, "train/loss_global": loss})
            window = {}
            bar.set_postfix(loss=f"{loss:.4g}", lr=f"{lr:.2g}", seq_s=f"{n_seq / (time.perf_counter() - t0):.1f}")
        sim_eval_due = cfg.sim_eval and step % cfg.eval_every_steps == 0 and step < stop
        if main and sim_eval_due:
            sim_eval_now()  # validates too
        elif main and oc.val_every and step % oc.val_every == 0 and step < stop:
            validate_now()
        if main and oc.ckpt_every and step % oc.ckpt_every == 0 and step < stop:
            save_last()
    bar.close()
    if main:
        if cfg.sim_eval:
            sim_eval_now()
        else:
            validate_now()
        save_last()
        if not best_path.exists():  # no validation split: best = last
            save_best()
        log.close()
    if world > 1:
        dist.barrier()
    return TrainResult(out, last_path, best_path, step, train_hist, val_metrics, counts, rank,
                       best_success if cfg.sim_eval else None)


def load_train_config(path: str | os.PathLike) -> TrainConfig:
    return load_config(TrainConfig, path)


if __name__ == "__main__":  # `torchrun ... -m twin.learn.train --config ...` = `twin train --config ...`
    from twin.cli import main

    raise SystemExit(main(["train", *sys.argv[1:]]))
