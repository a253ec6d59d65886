"""Checkpoints: tensors + plain containers only (``torch.load(weights_only=True)``), with the model
config and the normaliser as JSON files next to them.

A run directory holds::

    config.toml       the TrainConfig used (twin.config.save_config)
    model.json        ModelConfig (kind, sizes, alive mask)
    normalizer.json   per-channel bounds fitted on the training split
    last.pt, best.pt  {"format", "version", "step", "model", "optimizer", "scaler", "rng", "best_val"}

An exported policy (:func:`export_policy`, ``twin export-policy``) is the same format with the model's
tensors in fp16 and no optimiser state (a few MB), beside the same two sidecars and ``card.json``
(where the weights came from: the training config, step, data, wall time, machine).
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import torch

from twin.config import atomic_write_bytes, atomic_write_text, config_from_dict, config_to_dict
from twin.learn.model import ModelConfig, TactileModel
from twin.learn.normalizer import Normalizer

FORMAT = "twin.learn.checkpoint"
VERSION = 1
MODEL_JSON = "model.json"
NORMALIZER_JSON = "normalizer.json"
POLICY_PT = "policy.pt"
CARD_JSON = "card.json"


class CheckpointError(ValueError):
    """A missing or malformed checkpoint / sidecar file; the message names the file and the field."""


def save_model_config(cfg: ModelConfig, run_dir: str | os.PathLike) -> Path:
    p = Path(run_dir) / MODEL_JSON
    atomic_write_text(p, json.dumps(config_to_dict(cfg), indent=1))
    return p


def load_model_config(run_dir: str | os.PathLike) -> ModelConfig:
    p = Path(run_dir) / MODEL_JSON
    try:
        d = json.loads(p.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"{p}: cannot read model config ({exc})") from exc
    return config_from_dict(ModelConfig, d, str(p))


def save_checkpoint(path: str | os.PathLike, *, model: TactileModel, step: int, optimizer=None, scaler=None,
                    rng_state: dict | None = None, best_val: float = float("inf"),
                    extra: dict[str, Any] | None = None, ema: TactileModel | None = None) -> Path:
    """Atomic write of a weights-only-loadable checkpoint (``ema``: averaged weights kept beside the model's,
    key ``ema``; readers that do not know it ignore it)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    blob = {"format": FORMAT, "version": VERSION, "step": int(step), "model": model.state_dict(),
            "optimizer": optimizer.state_dict() if optimizer is not None else {},
            "scaler": scaler.state_dict() if scaler is not None else {},
            "rng": rng_state or {}, "best_val": float(best_val), "extra": extra or {}}
    if ema is not None:
        blob["ema"] = ema.state_dict()
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        torch.save(blob, tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def read_checkpoint(path: str | os.PathLike, map_location="cpu") -> dict:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint")
    try:
        blob = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # noqa: BLE001 - torch raises many types for bad files
        raise CheckpointError(f"{path}: not a readable checkpoint ({exc})") from exc
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        raise CheckpointError(f"{path}: field 'format' is not {FORMAT!r}")
    if int(blob.get("version", -1)) != VERSION:
        raise CheckpointError(f"{path}: field 'version' is {blob.get('version')}, this twin reads {VERSION}")
    return blob


def load_trained(path: str | os.PathLike, device: str | torch.device = "cpu") -> tuple[TactileModel, Normalizer, dict]:
    """Model (eval mode, on ``device``), normaliser and the checkpoint dict from ``path`` (+ sidecars)."""
    path = Path(path)
    blob = read_checkpoint(path)
    cfg = load_model_config(path.parent)
    model = TactileModel(cfg)
    try:
        model.load_state_dict(blob["model"])
    except RuntimeError as exc:
        raise CheckpointError(f"{path}: field 'model' does not match {path.parent / MODEL_JSON} ({exc})") from exc
    norm_path = path.parent / NORMALIZER_JSON
    try:
        norm = Normalizer.load(norm_path)
    except ValueError as exc:
        raise CheckpointError(str(exc)) from exc
    return model.to(device).eval(), norm, blob


def export_policy(checkpoint: str | os.PathLike, out_dir: str | os.PathLike,
                  card: dict[str, Any] | None = None) -> Path:
    """Write ``out_dir/policy.pt`` (the model of ``checkpoint`` in fp16, no optimiser state), its
    model.json and normalizer.json, and ``card.json``: ``card`` plus the source step, the checkpoint's
    ``extra`` and the training config (config.toml beside the checkpoint, as text). Atomic per file.
    The result loads with :func:`load_trained` like any checkpoint (weights cast back to fp32)."""
    src = Path(checkpoint)
    model, _, blob = load_trained(src)  # the sidecars must match the weights before anything is written
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    extra = dict(blob.get("extra") or {})
    save_checkpoint(out / POLICY_PT, model=model.half(), step=int(blob["step"]),
                    best_val=float(blob.get("best_val", "inf")),
                    extra={**extra, "dtype": "float16", "exported_from": src.name})
    for name in (MODEL_JSON, NORMALIZER_JSON):
        atomic_write_bytes(out / name, (src.parent / name).read_bytes())
    cfg_path = src.parent / "config.toml"
    info = {**(card or {}), "step": int(blob["step"]), "source_checkpoint": src.name,
            "checkpoint_extra": {k: v for k, v in extra.items() if isinstance(v, (int, float, str, bool, dict, list))},
            "training_config_toml": cfg_path.read_text() if cfg_path.is_file() else None}
    atomic_write_text(out / CARD_JSON, json.dumps(info, indent=1, default=str))
    return out / POLICY_PT
