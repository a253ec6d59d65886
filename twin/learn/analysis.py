"""What the network looks at and what it remembers (the paper's Figs. 5-7), as PNG files.

* Attention: the CLS attention of every encoder layer over the 19 tokens, summed per finger/palm
  (module id first digit: 0 thumb, 1 index, 2 middle, 3 ring, 5 palm), relative to its value at
  the trial's first tick (Fig. 6). One figure per trial: ``attention_<trial>.png`` (+ ``.csv``).
* PCA of the recurrent state h (500,) of many trials, coloured by orientation (Fig. 5/7) and by
  object: ``pca_orientation.png``, ``pca_object.png``; ``pca.json`` holds the explained variance.

Teacher-forced on the recorded data (the same inputs the network saw in training).
"""
from __future__ import annotations

import csv
import json
import os
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from twin.core.trial import read_trial
from twin.data.dataset import find_trials
from twin.hand import load_hand
from twin.learn.checkpoint import load_trained
from twin.learn.data import TrialSequence, collate, sequence_from_trial

GROUPS = {"0": "thumb", "1": "index", "2": "middle", "3": "ring", "5": "palm"}
GROUP_ORDER = ("thumb", "index", "middle", "ring", "palm")


def token_groups(module_ids) -> dict[str, np.ndarray]:
    """Finger/palm name -> token indices, from ``spec.tokens.module_ids`` (first digit)."""
    out: dict[str, list[int]] = {}
    for i, m in enumerate(module_ids):
        out.setdefault(GROUPS.get(str(m)[0], f"module_{str(m)[0]}"), []).append(i)
    return {k: np.asarray(v) for k, v in out.items()}


@torch.no_grad()
def run_teacher_forced(model, norm, seq: TrialSequence, device="cpu"):
    """(hidden (T, H), attention (T, L, 19) or None) of one trial."""
    b = collate([seq], norm)
    tac = torch.from_numpy(b.tactile).to(device)
    jnt = torch.from_numpy(b.joint).to(device)
    want_att = model.cfg.kind != "lstm_only"
    out = model.forward_sequence(tac, jnt, return_hidden=True, return_attention=want_att)
    att = out.attention[0].float().cpu().numpy() if out.attention is not None else None
    return out.hidden[0].float().cpu().numpy(), att


def finger_attention(att: np.ndarray, groups: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """(T, L, 19) -> {group: (T, L) summed attention}."""
    return {g: att[:, :, idx].sum(-1) for g, idx in groups.items()}


def pca(X: np.ndarray, n: int = 3) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N, D) -> (scores (N, n), components (n, D), explained variance ratio (n,)); centred SVD."""
    mu = X.mean(0)
    U, S, Vt = np.linalg.svd(X - mu, full_matrices=False)
    var = S ** 2
    ratio = var / max(var.sum(), 1e-30)
    n = min(n, Vt.shape[0])
    return (X - mu) @ Vt[:n].T, Vt[:n], ratio[:n]


def analyze(checkpoint: str | os.PathLike, trials: list[str | os.PathLike], out_dir: str | os.PathLike,
            device: str = "cpu", max_attention_plots: int = 12, progress: bool = True) -> dict:
    """Write the attention and PCA figures for ``trials`` into ``out_dir``; returns a summary dict."""
    import matplotlib  # imported on use: matplotlib is heavy to load

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # imported on use: matplotlib is heavy to load
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    spec = load_hand()
    model, norm, _ = load_trained(checkpoint, device)
    groups = token_groups(spec.tokens.module_ids)
    alive = np.asarray(model.cfg.alive, bool)
    groups = {g: idx[alive[idx]] for g, idx in groups.items() if alive[idx].any()}
    files = find_trials(list(trials))
    if not files:
        raise FileNotFoundError(f"twin analyze: no trial files in {[str(t) for t in trials]}")
    summary: dict = {"checkpoint": str(checkpoint), "kind": model.cfg.kind, "trials": len(files), "figures": []}
    hidden, labels = [], []
    for k, f in enumerate(tqdm(files, desc="analyze", unit="trial", disable=not progress, leave=False)):
        seq = sequence_from_trial(read_trial(f, load_sim=False), spec)
        h, att = run_teacher_forced(model, norm, seq, device)
        hidden.append(h)
        labels.append((seq.object, seq.orientation_deg, Path(f).stem))
        if att is not None and k < max_attention_plots:
            fa = finger_attention(att, groups)
            L = att.shape[1]
            t = np.arange(att.shape[0])
            fig, axes = plt.subplots(1, L, figsize=(4.2 * L, 3.2), squeeze=False, sharey=True)
            for layer in range(L):
                ax = axes[0, layer]
                for g in GROUP_ORDER:
                    if g in fa:
                        ax.plot(t, fa[g][:, layer] - fa[g][0, layer], label=g)
                ax.axhline(0, color="k", lw=0.5)
                ax.set_title(f"layer {layer + 1}")
                ax.set_xlabel("tick")
            axes[0, 0].set_ylabel("CLS attention − first tick")
            axes[0, -1].legend(fontsize=7)
            fig.suptitle(f"{Path(f).stem}: {seq.object} {seq.orientation_deg:g}°", fontsize=9)
            fig.tight_layout()
            png = out / f"attention_{Path(f).stem}.png"
            fig.savefig(png, dpi=100)
            plt.close(fig)
            with open(out / f"attention_{Path(f).stem}.csv", "w", newline="") as fh:
                w = csv.writer(fh)
                w.writerow(["tick", "layer", *[g for g in GROUP_ORDER if g in fa]])
                for ti in range(len(t)):
                    for layer in range(L):
                        w.writerow([ti, layer + 1, *[f"{fa[g][ti, layer]:.6g}" for g in GROUP_ORDER if g in fa]])
            summary["figures"].append(str(png))

    X = np.concatenate(hidden, 0)
    scores, _, ratio = pca(X.astype(np.float64), 2)
    splits = np.cumsum([len(h) for h in hidden])[:-1]
    per_trial = np.split(scores, splits)
    oris = np.array([lab[1] for lab in labels], float)
    objs = sorted({lab[0] for lab in labels})
    # by orientation
    fig, ax = plt.subplots(figsize=(5.5, 4.5))
    finite = np.isfinite(oris)
    lo, hi = (np.nanmin(oris), np.nanmax(oris)) if finite.any() else (0.0, 1.0)
    cmap = plt.get_cmap("viridis")
    for s, o in zip(per_trial, oris):
        c = cmap((o - lo) / (hi - lo) if finite.any() and hi > lo and np.isfinite(o) else 0.5)
        ax.plot(s[:, 0], s[:, 1], color=c, lw=0.8, alpha=0.8)
        ax.scatter(s[-1:, 0], s[-1:, 1], color=c, s=10)
    sm = plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(lo, hi if hi > lo else lo + 1))
    fig.colorbar(sm, ax=ax, label="orientation (deg)")
    ax.set_xlabel(f"PC1 ({100 * ratio[0]:.1f} %)")
    ax.set_ylabel(f"PC2 ({100 * ratio[1]:.1f} %)" if len(ratio) > 1 else "PC2")
    ax.set_title("recurrent state h, by orientation")
    fig.tight_layout()
    fig.savefig(out / "pca_orientation.png", dpi=100)
    plt.close(fig)
    # by object
    fig, ax = plt.subplots(figsize=(5.5, 4.5))
    colors = plt.get_cmap("tab10")
    for s, lab in zip(per_trial, labels):
        ax.plot(s[:, 0], s[:, 1], color=colors(objs.index(lab[0]) % 10), lw=0.8, alpha=0.8)
    for i, o in enumerate(objs):
        ax.plot([], [], color=colors(i % 10), label=o or "(unnamed)")
    ax.legend(fontsize=7)
    ax.set_xlabel("PC1")
    ax.set_ylabel("PC2")
    ax.set_title("recurrent state h, by object")
    fig.tight_layout()
    fig.savefig(out / "pca_object.png", dpi=100)
    plt.close(fig)
    summary["figures"] += [str(out / "pca_orientation.png"), str(out / "pca_object.png")]
    summary["pca_explained_variance_ratio"] = [float(r) for r in ratio]
    (out / "pca.json").write_text(json.dumps({"explained_variance_ratio": summary["pca_explained_variance_ratio"],
                                              "trials": [{"name": n, "object": o, "orientation_deg": d}
                                                         for o, d, n in labels]}, indent=1))
    return summary


def plot_loss_curves(run_dirs: list[str | os.PathLike], out_png: str | os.PathLike) -> dict[str, dict]:
    """Training and validation loss (eq. 4–5, per trial) over steps of one or more ``twin train`` runs.

    Reads each run's ``metrics.csv`` (domain ``all``); one panel for the total loss, one per modality.
    Returns {run name: {"steps": [...], "train": [...], "val_steps": [...], "val": [...]}}.
    """
    import matplotlib  # imported on use: matplotlib is heavy to load

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # imported on use: matplotlib is heavy to load

    curves: dict[str, dict] = {}
    for d in run_dirs:
        d = Path(d)
        path = d / "metrics.csv"
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no metrics.csv (not a twin train output directory)")
        with open(path, newline="") as fh:
            rows = [r for r in csv.DictReader(fh) if r["domain"] == "all"]
        c: dict[str, list] = {k: [] for k in ("steps", "train", "val_steps", "val")}
        for mod in ("joint", "leader", "tactile"):
            c[f"train_{mod}"], c[f"val_{mod}"] = [], []
        for r in rows:
            pre = "" if r["split"] == "train" else "val_"
            c["steps" if not pre else "val_steps"].append(int(r["step"]))
            c["train" if not pre else "val"].append(float(r["loss"]))
            for mod in ("joint", "leader", "tactile"):
                c[("train_" if not pre else "val_") + mod].append(float(r[mod]))
        curves[d.name] = c
    fig, axes = plt.subplots(1, 4, figsize=(16, 3.6))
    for k, (key, title) in enumerate((("", "total"), ("_joint", "joint"), ("_leader", "leader"),
                                      ("_tactile", "tactile"))):
        ax = axes[k]
        for name, c in curves.items():
            tr = c["train" + key] if key else c["train"]
            va = c["val" + key] if key else c["val"]
            line, = ax.plot(c["steps"], tr, lw=1, alpha=0.8, label=f"{name} train")
            if va:
                ax.plot(c["val_steps"], va, "o--", color=line.get_color(), ms=3, label=f"{name} val")
        ax.set_yscale("log")
        ax.set_title(f"{title} loss (per trial, eq. 4-5)")
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
    return curves
