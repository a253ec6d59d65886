"""The paper's loss (eq. 4-5), masked for padding.

For each sequence b and modality m in {joint, leader, tactile} (N_m = 16, 16, 912)::

    E_m(b, t) = (1 / N_m) * || y_m(b, t) - d_m(b, t + 1) ||^2       (prediction at t vs data at t+1)
    S_m(b)    = sum over valid t of E_m(b, t)                        (valid: tick t+1 is real data)
    loss      = mean over b of  sum_m k_m * S_m(b)                   (k_m = 0.1)

Padding ticks (``mask`` False) never contribute. ``LossTerms.per_seq`` keeps the per-sequence
modality sums so callers can break the loss down by domain.
"""
from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

MODALITIES = ("joint", "leader", "tactile")


class LossTerms(NamedTuple):
    total: Tensor  # () the training loss
    per_modality: dict[str, Tensor]  # () each: mean over b of k_m * S_m(b)
    per_seq: dict[str, Tensor]  # (B,) each: k_m * S_m(b)
    n_steps: Tensor  # (B,) number of valid transitions per sequence


def sequence_loss(pred_joint: Tensor, pred_leader: Tensor, pred_tactile: Tensor,
                  joint: Tensor, leader: Tensor, tactile: Tensor, mask: Tensor,
                  k: dict[str, float] | None = None) -> LossTerms:
    """pred_* (B, T, C) predictions made at t; data joint/leader (B, T, 16), tactile (B, T, 912) or
    (B, T, 19, 48); mask (B, T) bool True at real ticks. Computed in float32."""
    k = {"joint": 0.1, "leader": 0.1, "tactile": 0.1, **(k or {})}
    B, T = mask.shape
    tactile = tactile.reshape(B, T, -1)
    valid = (mask[:, 1:] & mask[:, :-1]).float()  # (B, T-1): transition t -> t+1 is real
    preds = {"joint": pred_joint, "leader": pred_leader, "tactile": pred_tactile}
    data = {"joint": joint, "leader": leader, "tactile": tactile}
    per_seq, per_mod = {}, {}
    total = torch.zeros((), device=mask.device)
    for m in MODALITIES:
        e = (preds[m][:, :-1].float() - data[m][:, 1:].float()).pow(2).mean(dim=-1)  # (B, T-1) E_m(t)
        s = k[m] * (e * valid).sum(dim=1)  # (B,)
        per_seq[m] = s
        per_mod[m] = s.mean()
        total = total + per_mod[m]
    return LossTerms(total, per_mod, per_seq, valid.sum(dim=1))
