"""The ViT-LSTM of the paper (Table I) and its two ablations, one control tick per call.

All tensors are in *normalised* space (per-channel [0.1, 0.9], see ``twin.learn.normalizer``)::

    tactile (B, 19, 48)  -> per-token unshared Linear 48->20 (a (19, 48, 20) weight, einsum)
                         -> [CLS; tokens] + sinusoidal positional encoding (20 positions)
                         -> 3 pre-LN Transformer encoder layers (1 head, MLP 64, GELU) -> final LN
                         -> CLS feature (B, 20)
    [feature (20); follower joints (16)] (B, 36) -> LSTMCell(36, 500) -> h (B, 500)
    h -> three heads, each Linear + LeakyReLU: next follower joints (16), next leader joints (16),
         next tactile (912, token-flat order = HandSpec.token_flat)

``ModelConfig.residual_outputs`` (off by default: Table I as published) makes the three heads predict
the change from this tick's input instead of the next value: joint = joint_in + Linear(h), leader =
joint_in + Linear(h), tactile = tactile_in + Linear(h), without the LeakyReLU (a rectified change could
not be negative). Same layers and parameters; "nothing changes" is then the zero output, which a
randomly initialised network is close to, instead of an identity the LSTM has to learn first.

Ablations (``ModelConfig.kind``): ``"lstm_only"`` replaces the ViT by one Linear 912 -> 20;
``"vit_only"`` replaces the LSTMCell by a Linear 36 -> 500 followed by tanh (no recurrence; the
returned "state" is (h, zeros) so analysis code treats all three alike).

Because the encoder does not depend on the recurrent state, :meth:`TactileModel.encode` runs it over
all (B, T) steps in one batch; :meth:`TactileModel.forward_sequence` then runs the recurrence over the
whole sequence in one fused ``nn.LSTM`` kernel call that uses the LSTMCell's own parameters (the same
layout: ``weight_ih`` (2000, 36), ``weight_hh`` (2000, 500), ``bias_ih``/``bias_hh`` (2000,), gates
i, f, g, o), so checkpoints keep the ``cell.*`` keys. This is exact only when every tick's input is
known in advance (teacher forcing). :meth:`TactileModel.forward` is the one-tick call used by the
policy, by the closed-loop unroll :meth:`TactileModel.forward_sequence_closed_loop` (inputs mixed with
the previous prediction, as the policy does at run time) and by the per-step reference
:meth:`TactileModel.forward_sequence_stepwise`; all agree with the fused path to 1e-5.

The last encoder layer computes only the CLS row (its query, attention and MLP): the other 19 rows of
that layer's output are never read (the feature is ``LN(z[:, 0])`` and the returned attention is the
CLS row), so the result is the same as the full layer. ``TactileModel.use_fast_paths(False)`` switches
both shortcuts off (the reference used by the tests and ``twin bench``).

Dead sensor modules (``HandSpec.tokens.alive``) are excluded from attention as padded keys when
``ModelConfig.mask_dead_tokens`` is true (their embedding is still computed; it is just never attended).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from twin.hand.spec import N_JOINTS, N_TOKENS

TOKEN_DIM = 48
N_TACTILE = N_TOKENS * TOKEN_DIM  # 912

MODEL_KINDS = ("vit_lstm", "lstm_only", "vit_only")

State = tuple[Tensor, Tensor]  # (h, c), each (B, hidden)


@dataclass
class ModelConfig:
    """Network sizes (defaults = Table I of the paper)."""

    kind: str = "vit_lstm"  # "vit_lstm" | "lstm_only" | "vit_only"
    d_model: int = 20  # ViT width = tactile feature size
    n_layers: int = 3
    n_heads: int = 1
    mlp_dim: int = 64
    hidden: int = 500  # LSTM (or FC for vit_only) output size
    leaky_slope: float = 0.01  # LeakyReLU negative slope of the output heads
    mask_dead_tokens: bool = True  # dead modules are padded keys in attention
    residual_outputs: bool = False  # heads predict the change from the input (no LeakyReLU); False = Table I
    alive: list[bool] = field(default_factory=lambda: [True] * N_TOKENS)  # (19,) from HandSpec.tokens.alive

    def validate(self) -> None:
        if self.kind not in MODEL_KINDS:
            raise ValueError(f"field 'kind' must be one of {MODEL_KINDS}, got {self.kind!r}")
        if self.d_model % self.n_heads:
            raise ValueError(f"field 'd_model' ({self.d_model}) must be divisible by 'n_heads' ({self.n_heads})")
        if len(self.alive) != N_TOKENS:
            raise ValueError(f"field 'alive' must have {N_TOKENS} entries, got {len(self.alive)}")
        if not any(self.alive):
            raise ValueError("field 'alive': at least one token must be alive")
        for name in ("d_model", "n_layers", "n_heads", "mlp_dim", "hidden"):
            if getattr(self, name) <= 0:
                raise ValueError(f"field '{name}' must be positive")


class StepOutput(NamedTuple):
    """Predictions for the next tick (normalised): joint (..., 16), leader (..., 16), tactile (..., 912)."""

    joint: Tensor
    leader: Tensor
    tactile: Tensor


class SequenceOutput(NamedTuple):
    """Teacher-forced predictions over a sequence; prediction at t is for tick t+1.

    joint/leader (B, T, 16), tactile (B, T, 912), hidden (B, T, hidden) recurrent h after each step
    (None unless requested), attention (B, T, n_layers, 19) CLS attention over the tokens (None
    unless requested; ViT models only), state: the final (h, c).
    """

    joint: Tensor
    leader: Tensor
    tactile: Tensor
    hidden: Tensor | None
    attention: Tensor | None
    state: State


def closed_loop_mix(pred: Tensor, obs: Tensor, ratio: float) -> Tensor:
    """The run-time input of one tick: ``ratio * pred + (1 - ratio) * obs`` (normalised, same shape)."""
    return ratio * pred + (1.0 - ratio) * obs


def sinusoidal_encoding(n_pos: int, dim: int) -> Tensor:
    """(n_pos, dim) fixed sin/cos positional encoding (Vaswani et al.)."""
    pos = torch.arange(n_pos, dtype=torch.float64)[:, None]
    i = torch.arange(0, dim, 2, dtype=torch.float64)
    div = torch.exp(-math.log(10000.0) * i / dim)
    pe = torch.zeros(n_pos, dim, dtype=torch.float64)
    pe[:, 0::2] = torch.sin(pos * div)
    pe[:, 1::2] = torch.cos(pos * div[: dim // 2])
    return pe.float()


class EncoderLayer(nn.Module):
    """Pre-LN Transformer encoder layer: x + Attn(LN(x)); x + MLP(LN(x)) (GELU)."""

    def __init__(self, d: int, n_heads: int, mlp_dim: int):
        super().__init__()
        self.n_heads = n_heads
        self.ln1 = nn.LayerNorm(d)
        self.qkv = nn.Linear(d, 3 * d)
        self.proj = nn.Linear(d, d)
        self.ln2 = nn.LayerNorm(d)
        self.fc1 = nn.Linear(d, mlp_dim)
        self.fc2 = nn.Linear(mlp_dim, d)

    def forward(self, x: Tensor, key_mask: Tensor | None = None, cls_only: bool = False) -> tuple[Tensor, Tensor]:
        """x (N, S, d); key_mask (S,) bool True = attend. Returns (x', CLS attention (N, S) head-mean).

        ``cls_only``: compute only row 0 (CLS) of the output, x' (N, 1, d); keys and values still come
        from all S rows, so that row equals row 0 of the full layer.
        """
        N, S, d = x.shape
        h = self.n_heads
        q, k, v = self.qkv(self.ln1(x)).reshape(N, S, 3, h, d // h).permute(2, 0, 3, 1, 4)  # (N, h, S, dh)
        if cls_only:
            q, x = q[:, :, :1], x[:, :1]
        scores = (q @ k.transpose(-1, -2)) / math.sqrt(d // h)  # (N, h, Sq, S), Sq = 1 or S
        if key_mask is not None:
            scores = scores.masked_fill(~key_mask, float("-inf"))
        attn = scores.softmax(dim=-1)
        z = (attn @ v).transpose(1, 2).reshape(N, q.shape[2], d)
        x = x + self.proj(z)
        x = x + self.fc2(F.gelu(self.fc1(self.ln2(x))))
        return x, attn[:, :, 0, :].mean(dim=1)


class TactileViT(nn.Module):
    """(…, 19, 48) tactile tokens -> (…, d) CLS feature [+ (…, L, 19) CLS attention over tokens]."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        d = cfg.d_model
        self.embed_weight = nn.Parameter(torch.empty(N_TOKENS, TOKEN_DIM, d))  # one Linear per token
        self.embed_bias = nn.Parameter(torch.zeros(N_TOKENS, d))
        bound = 1.0 / math.sqrt(TOKEN_DIM)
        nn.init.uniform_(self.embed_weight, -bound, bound)
        nn.init.uniform_(self.embed_bias, -bound, bound)
        self.cls = nn.Parameter(torch.zeros(1, 1, d))
        nn.init.normal_(self.cls, std=0.02)
        self.register_buffer("pos", sinusoidal_encoding(N_TOKENS + 1, d), persistent=False)
        self.layers = nn.ModuleList(EncoderLayer(d, cfg.n_heads, cfg.mlp_dim) for _ in range(cfg.n_layers))
        self.ln_out = nn.LayerNorm(d)
        mask = torch.tensor([True] + [bool(a) for a in cfg.alive]) if cfg.mask_dead_tokens else None
        self.register_buffer("key_mask", mask, persistent=False)
        self.cls_only_last = True  # the last layer computes the CLS row only (same result, less work)

    def forward(self, tokens: Tensor, return_attention: bool = False) -> tuple[Tensor, Tensor | None]:
        lead = tokens.shape[:-2]
        x = tokens.reshape(-1, N_TOKENS, TOKEN_DIM)
        e = torch.einsum("nkf,kfd->nkd", x, self.embed_weight) + self.embed_bias
        z = torch.cat([self.cls.expand(e.shape[0], -1, -1), e], dim=1) + self.pos
        mask = None if self.key_mask is None or bool(self.key_mask.all()) else self.key_mask
        atts = []
        last = len(self.layers) - 1
        for i, layer in enumerate(self.layers):
            z, a = layer(z, mask, cls_only=self.cls_only_last and i == last)
            atts.append(a[:, 1:])
        feat = self.ln_out(z[:, 0]).reshape(*lead, -1)
        att = torch.stack(atts, dim=1).reshape(*lead, len(self.layers), N_TOKENS) if return_attention else None
        return feat, att


class FlatEncoder(nn.Module):
    """LSTM-only ablation: one Linear 912 -> d over the flattened tokens."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.fc = nn.Linear(N_TACTILE, cfg.d_model)

    def forward(self, tokens: Tensor, return_attention: bool = False) -> tuple[Tensor, None]:
        return self.fc(tokens.reshape(*tokens.shape[:-2], N_TACTILE)), None


class TactileModel(nn.Module):
    """ViT-LSTM / LSTM-only / ViT-only (``cfg.kind``); see the module docstring for shapes."""

    def __init__(self, cfg: ModelConfig | None = None):
        super().__init__()
        cfg = cfg or ModelConfig()
        cfg.validate()
        self.cfg = cfg
        self.encoder: nn.Module = FlatEncoder(cfg) if cfg.kind == "lstm_only" else TactileViT(cfg)
        n_in = cfg.d_model + N_JOINTS
        if cfg.kind == "vit_only":
            self.cell: nn.Module = nn.Linear(n_in, cfg.hidden)
        else:
            self.cell = nn.LSTMCell(n_in, cfg.hidden)
        self.head_joint = nn.Linear(cfg.hidden, N_JOINTS)
        self.head_leader = nn.Linear(cfg.hidden, N_JOINTS)
        self.head_tactile = nn.Linear(cfg.hidden, N_TACTILE)
        self.fused_lstm = True  # forward_sequence: one nn.LSTM call instead of the LSTMCell loop

    @property
    def recurrent(self) -> bool:
        return self.cfg.kind != "vit_only"

    def use_fast_paths(self, enabled: bool = True) -> "TactileModel":
        """Fused LSTM in :meth:`forward_sequence` and the CLS-only last encoder layer (both exact; on by
        default). ``False`` gives the reference computation: the LSTMCell loop and full encoder layers."""
        self.fused_lstm = bool(enabled)
        if isinstance(self.encoder, TactileViT):
            self.encoder.cls_only_last = bool(enabled)
        return self

    def _lstm_template(self) -> nn.LSTM:
        """A parameterless (meta-device) ``nn.LSTM`` of the cell's sizes, called with the cell's tensors."""
        lstm = self.__dict__.get("_lstm")
        if lstm is None:  # kept out of the module tree: no parameters, no state-dict keys of its own
            lstm = nn.LSTM(self.cell.input_size, self.cell.hidden_size, batch_first=True, device="meta")
            self.__dict__["_lstm"] = lstm
        return lstm

    def _unroll(self, x: Tensor, state: State) -> tuple[Tensor, State]:
        """x (B, T, d+16), state (h, c) each (B, hidden) -> (H (B, T, hidden), final (h, c))."""
        if self.fused_lstm:
            c = self.cell
            params = {"weight_ih_l0": c.weight_ih, "weight_hh_l0": c.weight_hh,
                      "bias_ih_l0": c.bias_ih, "bias_hh_l0": c.bias_hh}
            h0, c0 = (s.to(x.dtype)[None] for s in state)  # (1, B, hidden): nn.LSTM's layers-first layout
            H, (hT, cT) = torch.func.functional_call(self._lstm_template(), params, (x, (h0, c0)))
            return H, (hT[0], cT[0])
        hs = []
        h, c = state
        for t in range(x.shape[1]):
            h, c = self.cell(x[:, t], (h, c))
            hs.append(h)
        return torch.stack(hs, dim=1), (h, c)

    def initial_state(self, batch: int, device=None, dtype=torch.float32) -> State:
        z = torch.zeros(batch, self.cfg.hidden, device=device, dtype=dtype)
        return z, z.clone()

    def encode(self, tactile: Tensor, return_attention: bool = False) -> tuple[Tensor, Tensor | None]:
        """tactile (…, 19, 48) -> features (…, d_model) [, attention (…, n_layers, 19) or None].

        Any leading shape, e.g. (B, T, 19, 48) for a whole batch of sequences in one call.
        """
        return self.encoder(tactile, return_attention)

    def step(self, features: Tensor, joints: Tensor, state: State | None = None,
             tactile: Tensor | None = None) -> tuple[StepOutput, State]:
        """One recurrent step: features (B, d), joints (B, 16), state (h, c) or None -> (StepOutput, state).
        ``tactile`` (B, 19, 48): the tick's tactile input (needed with ``cfg.residual_outputs``)."""
        x = torch.cat([features, joints.to(features.dtype)], dim=-1)
        if self.recurrent:
            if state is None:
                state = self.initial_state(x.shape[0], x.device, x.dtype)
            h, c = self.cell(x, state)
        else:
            h = torch.tanh(self.cell(x))
            c = torch.zeros_like(h)
        return self.heads(h, joints, tactile), (h, c)

    def heads(self, h: Tensor, joints: Tensor | None = None, tactile: Tensor | None = None) -> StepOutput:
        """h (..., hidden) -> StepOutput. ``joints`` (..., 16) and ``tactile`` (..., 19, 48) or (..., 912)
        are this tick's inputs, needed only with ``cfg.residual_outputs``."""
        if self.cfg.residual_outputs:
            if joints is None or tactile is None:
                raise ValueError("residual_outputs: heads() needs this tick's joints and tactile inputs")
            j = joints.to(h.dtype)
            tac = tactile.reshape(*h.shape[:-1], N_TACTILE).to(h.dtype)
            return StepOutput(j + self.head_joint(h), j + self.head_leader(h), tac + self.head_tactile(h))
        s = self.cfg.leaky_slope
        return StepOutput(F.leaky_relu(self.head_joint(h), s), F.leaky_relu(self.head_leader(h), s),
                          F.leaky_relu(self.head_tactile(h), s))

    def forward(self, tactile: Tensor, joints: Tensor, state: State | None = None,
                return_attention: bool = False):
        """One tick: tactile (B, 19, 48), joints (B, 16) -> (StepOutput, state[, attention (B, L, 19)])."""
        feat, att = self.encode(tactile, return_attention)
        out, state = self.step(feat, joints, state, tactile)
        return (out, state, att) if return_attention else (out, state)

    def forward_sequence(self, tactile: Tensor, joints: Tensor, state: State | None = None,
                         return_hidden: bool = False, return_attention: bool = False) -> SequenceOutput:
        """Teacher-forced unroll: tactile (B, T, 19, 48), joints (B, T, 16).

        The encoder runs over all B*T steps in one batch; the recurrence runs in one fused LSTM call
        (``fused_lstm``; else the LSTMCell loop). The heads run once over the stacked hidden states.
        """
        feats, att = self.encode(tactile, return_attention)  # (B, T, d)
        B = feats.shape[0]
        x = torch.cat([feats, joints.to(feats.dtype)], dim=-1)  # (B, T, d+16)
        if self.recurrent:
            if state is None:
                state = self.initial_state(B, x.device, x.dtype)
            H, state = self._unroll(x, state)
        else:
            H = torch.tanh(self.cell(x))
            state = (H[:, -1], torch.zeros_like(H[:, -1]))
        out = self.heads(H, joints, tactile)
        return SequenceOutput(out.joint, out.leader, out.tactile, H if return_hidden else None, att, state)

    def forward_sequence_stepwise(self, tactile: Tensor, joints: Tensor, state: State | None = None,
                                  return_hidden: bool = False, return_attention: bool = False) -> SequenceOutput:
        """Reference: the same unroll as :meth:`forward_sequence` by calling :meth:`forward` per tick."""
        outs, hs, atts = [], [], []
        for t in range(tactile.shape[1]):
            if return_attention:
                o, state, a = self.forward(tactile[:, t], joints[:, t], state, return_attention=True)
                atts.append(a)
            else:
                o, state = self.forward(tactile[:, t], joints[:, t], state)
            outs.append(o)
            hs.append(state[0])
        cat = [torch.stack([getattr(o, k) for o in outs], dim=1) for k in StepOutput._fields]
        att = torch.stack(atts, dim=1) if return_attention and atts[0] is not None else None
        return SequenceOutput(*cat, torch.stack(hs, dim=1) if return_hidden else None, att, state)

    def forward_sequence_closed_loop(self, tactile: Tensor, joints: Tensor, ratio: float,
                                     state: State | None = None, feedback_grad: bool = False,
                                     return_hidden: bool = False) -> SequenceOutput:
        """Unroll with the run-time input mixing of ``twin.learn.policy``: tactile (B, T, 19, 48) and
        joints (B, T, 16) observed (normalised); at tick t > 0 the model sees
        ``closed_loop_mix(prediction made at t-1, observation at t, ratio)`` for both (tick 0: the
        observation). ``ratio = 0`` is teacher forcing. ``feedback_grad``: back-propagate through the
        fed-back predictions (default: they enter as constants). Step-wise (the inputs are not known
        in advance); attention is not returned.
        """
        B, T = joints.shape[:2]
        outs, hs = [], []
        prev: StepOutput | None = None
        for t in range(T):
            tac_t, j_t = tactile[:, t], joints[:, t].to(tactile.dtype)
            if prev is not None and ratio > 0.0:
                pj, pt = (prev.joint, prev.tactile) if feedback_grad else (prev.joint.detach(), prev.tactile.detach())
                j_t = closed_loop_mix(pj.to(j_t.dtype), j_t, ratio)
                tac_t = closed_loop_mix(pt.to(tac_t.dtype).reshape(B, N_TOKENS, TOKEN_DIM), tac_t, ratio)
            prev, state = self.forward(tac_t, j_t, state)
            outs.append(prev)
            hs.append(state[0])
        cat = [torch.stack([getattr(o, k) for o in outs], dim=1) for k in StepOutput._fields]
        return SequenceOutput(*cat, torch.stack(hs, dim=1) if return_hidden else None, None, state)


def parameter_counts(model: nn.Module) -> dict[str, int]:
    """Trainable parameters per top-level block and in total."""
    counts: dict[str, int] = {}
    for name, p in model.named_parameters():
        if p.requires_grad:
            top = name.split(".")[0]
            counts[top] = counts.get(top, 0) + p.numel()
    counts["total"] = sum(counts.values())
    return counts


def build_model(kind: str = "vit_lstm", alive: Sequence[bool] | None = None, **overrides) -> TactileModel:
    """Convenience: a :class:`TactileModel` of ``kind`` with Table-I sizes (``overrides`` change them)."""
    cfg = ModelConfig(kind=kind, **overrides)
    if alive is not None:
        cfg.alive = [bool(a) for a in alive]
    return TactileModel(cfg)
