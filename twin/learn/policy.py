"""The learned policy as a `Controller` (closed-loop ratio mixing of prediction and observation).

Each tick, in normalised space::

    joint_in   = r * joint_pred(t-1)   + (1 - r) * norm(obs.joint_pos_rad)
    tactile_in = r * tactile_pred(t-1) + (1 - r) * norm(obs.tactile_tokens)     (the first tick: r = 0)
    (joint_pred, leader_pred, tactile_pred), state = model(tactile_in, joint_in, state)
    command    = clip(denorm(leader_pred))   (16,) rad

``r = closed_loop_ratio`` (0.5 in the paper; 0 = fully observed, 1 = free-running). Never imports PyBullet.
Use with any HandBackend::

    pol = load_policy("runs/vit_lstm/best.pt")
    obs = hand.reset(seed=0); pol.reset(hand.metadata())
    for _ in range(630):
        hand.command(pol.act(obs)); obs = hand.step()
"""
from __future__ import annotations

import os
from typing import Any

import numpy as np
import torch

from twin.core.observation import Observation
from twin.hand import load_hand
from twin.learn.checkpoint import load_trained
from twin.learn.model import closed_loop_mix


class PolicyController:
    """ViT-LSTM (or ablation) policy from a checkpoint (``.pt`` + model.json + normalizer.json beside it)."""

    name = "policy"

    def __init__(self, checkpoint_path: str | os.PathLike, closed_loop_ratio: float = 0.5, device: str = "cpu",
                 clip_to_limits: bool = True, num_threads: int | None = 1):
        """``clip_to_limits``: clip the command to the hand's joint limits. ``num_threads``: torch CPU
        threads for this process (batch-1 inference is fastest and has the smallest tail latency with
        1 thread on a loaded machine; None leaves torch's setting alone)."""
        if not 0.0 <= closed_loop_ratio <= 1.0:
            raise ValueError(f"closed_loop_ratio must be in [0, 1], got {closed_loop_ratio}")
        self.checkpoint_path = str(checkpoint_path)
        self.closed_loop_ratio = float(closed_loop_ratio)
        self.device = torch.device(device)
        if num_threads and self.device.type == "cpu":
            torch.set_num_threads(int(num_threads))
        self.model, self.normalizer, blob = load_trained(checkpoint_path, self.device)
        self.step_trained = int(blob.get("step", 0))
        self.clip_to_limits = clip_to_limits
        self._limits = None
        if clip_to_limits:
            spec = load_hand()
            self._limits = (spec.lower_rad, spec.upper_rad)
        self.reset()

    def reset(self, info: dict[str, Any] | None = None) -> None:
        """Forget the recurrent state and the previous prediction (call before each episode)."""
        self.state = None
        self._prev_joint: torch.Tensor | None = None  # (1, 16) normalised
        self._prev_tactile: torch.Tensor | None = None  # (1, 912) normalised
        self.last_prediction: dict[str, np.ndarray] = {}
        self.info = dict(info or {})

    @torch.inference_mode()
    def act(self, obs: Observation) -> np.ndarray:
        """(16,) leader joint targets, rad, for the next tick."""
        dev = self.device
        j_obs = torch.as_tensor(self.normalizer.forward("joint", np.asarray(obs.joint_pos_rad, np.float32)),
                                device=dev).reshape(1, 16)
        tac = np.asarray(obs.tactile_tokens, np.float32).reshape(912)
        t_obs = torch.as_tensor(self.normalizer.forward("tactile", tac), device=dev).reshape(1, 912)
        r = self.closed_loop_ratio
        if self._prev_joint is None or r == 0.0:
            j_in, t_in = j_obs, t_obs
        else:
            j_in = closed_loop_mix(self._prev_joint, j_obs, r)
            t_in = closed_loop_mix(self._prev_tactile, t_obs, r)
        out, self.state = self.model(t_in.reshape(1, 19, 48), j_in, self.state)
        self._prev_joint, self._prev_tactile = out.joint.float(), out.tactile.float()
        leader = self.normalizer.inverse("leader", out.leader.float().cpu().numpy().astype(np.float64)).reshape(16)
        if self._limits is not None:
            leader = np.clip(leader, *self._limits)
        self.last_prediction = {
            "joint_rad": self.normalizer.inverse("joint", out.joint.float().cpu().numpy().astype(np.float64)).reshape(16),
            "leader_rad": leader,
        }
        return leader


def load_policy(path: str | os.PathLike, **kw) -> PolicyController:
    """Factory for ``twin run/eval --controller policy --checkpoint PATH`` (kw: closed_loop_ratio, device)."""
    return PolicyController(path, **kw)
