"""Training data: trial sources with mixing weights, train/val split, in-memory sequences, batches.

A dataset config lists *sources* (a directory of trial files, or a glob), each with a ``weight``.
Weights are normalised over the sources that have trials (robomimic style): a weight is the
expected share of training samples drawn from that source, whatever its size. Within a source,
trials are drawn uniformly. Endpoints:

* ``weight = 0`` removes the source from TRAINING (never sampled, not used to fit the normaliser);
  its validation trials are still evaluated and reported per domain (e.g. train on sim, watch real).
* a single source with weight > 0 (e.g. ``weight = 1`` and the others 0) = training on that source only.

Each source's trials are split into train / val once with ``twin.data.dataset.TrialIndex.split``
(``val_fraction``, ``split_seed``; deterministic, stratified by domain x object x orientation: a
stratum with a single trial stays in train). Every batch carries its domain tags (``meta.domain``).

Paths are resolved against the current working directory; a directory is searched recursively for
``*.h5`` / ``*.hdf5`` (``twin.data.dataset.find_trials``).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
from tqdm import tqdm

from twin.core.trial import Trial, read_trial
from twin.data.dataset import TrialIndex, find_trials


@dataclass
class SourceConfig:
    """One data source: a directory of trial files or a glob; weight = expected share of samples."""

    path: str = ""
    weight: float = 1.0
    name: str = ""  # label in logs (default: the path)
    # trials the evaluator marked failed (meta.success["success"] false): "drop" them (imitation learns
    # from demonstrations that did the task) or "keep" them; never-evaluated trials (real recordings)
    # are always kept
    failures: str = "drop"

    def validate(self) -> None:
        if not self.path:
            raise ValueError("field 'path' is required")
        if self.weight < 0:
            raise ValueError(f"field 'weight' must be >= 0, got {self.weight}")
        if self.failures not in ("drop", "keep"):
            raise ValueError(f"field 'failures' must be 'drop' or 'keep', got {self.failures!r}")


@dataclass
class DataConfig:
    sources: list[SourceConfig] = field(default_factory=list)
    val_fraction: float = 0.2  # per source and stratum (paper: 48 of 240)
    split_seed: int = 0
    max_ticks: int = 0  # crop trials to the first N ticks (0 = whole trial, full BPTT)

    def validate(self) -> None:
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"field 'val_fraction' must be in [0, 1), got {self.val_fraction}")
        if self.max_ticks < 0 or self.max_ticks == 1:
            raise ValueError(f"field 'max_ticks' must be 0 or >= 2, got {self.max_ticks}")


def find_trial_files(path: str | Path) -> list[Path]:
    """Trial files of one source (a file, a directory searched recursively, or a glob), sorted.

    Thin wrapper of ``twin.data.dataset.find_trials`` (the one way to find trials) that returns []
    instead of raising when nothing matches, so callers can name the config field.
    """
    try:
        return find_trials(path)
    except FileNotFoundError:
        return []


def drop_failures(paths: Sequence[Path]) -> tuple[list[Path], int]:
    """The trials of ``paths`` that were not evaluated as failed, and how many were dropped."""
    index = TrialIndex.build(list(paths), verify=False)
    kept = index.filter(where=lambda r: r.success is not False).paths
    return kept, len(index) - len(kept)


def split_train_val(paths: Sequence[Path], val_fraction: float, seed: int) -> tuple[list[Path], list[Path]]:
    """Deterministic split of one source's trials by ``twin.data.dataset.TrialIndex.split``
    (stratified by domain x object x orientation; a single-trial stratum stays in train)."""
    train, val = TrialIndex.build(list(paths)).split(val_fraction, seed=seed)
    return train.paths, val.paths


def normalized_weights(weights: Sequence[float], sizes: Sequence[int]) -> np.ndarray:
    """Source shares: weight / sum over sources that have trials (a 0 weight or an empty source -> 0)."""
    w = np.asarray(weights, np.float64) * (np.asarray(sizes) > 0)
    if w.sum() <= 0:
        raise ValueError("mixing weights: no source with weight > 0 has training trials")
    return w / w.sum()


class MixingSampler:
    """Seeded weighted sampler over sources: draw -> (source index, trial index within the source).

    ``P(source i) = weights[i] / sum(weights)`` (sources with no trials or weight 0 are never drawn);
    the trial is uniform within the source.
    """

    def __init__(self, sizes: Sequence[int], weights: Sequence[float], rng: np.random.Generator):
        if len(sizes) != len(weights):
            raise ValueError("MixingSampler: sizes and weights differ in length")
        self.sizes = np.asarray(sizes, np.int64)
        self.probs = normalized_weights(weights, sizes)
        self.rng = rng

    def draw(self, n: int) -> list[tuple[int, int]]:
        src = self.rng.choice(len(self.sizes), size=n, p=self.probs)
        idx = (self.rng.random(n) * self.sizes[src]).astype(np.int64)
        return [(int(s), int(i)) for s, i in zip(src, idx)]


@dataclass
class TrialSequence:
    """One trial in memory, physical units: joint/leader (T, 16) rad float32, tactile (T, 912) counts float32.
    ``leader`` is the imitation target, ``Trial.leader_target_rad`` (the label of a noise-injected demonstration)."""

    joint: np.ndarray
    leader: np.ndarray
    tactile: np.ndarray
    domain: str
    object: str
    orientation_deg: float
    path: str
    source: int = -1

    @property
    def n_ticks(self) -> int:
        return int(self.joint.shape[0])


def sequence_from_trial(trial: Trial, spec, max_ticks: int = 0, source: int = -1) -> TrialSequence:
    """Token-flat tactile (dead modules zeroed, as in ``Observation.tactile_tokens``) and joints."""
    T = trial.n_ticks if max_ticks <= 0 else min(trial.n_ticks, max_ticks)
    if T < 2:
        raise ValueError(f"{trial.path}: field 'time_s': a training trial needs >= 2 ticks, got {T}")
    tac = spec.token_flat(np.asarray(trial.tactile_counts[:T])).astype(np.float32)
    leader = np.asarray(trial.leader_target_rad[:T], np.float32)
    return TrialSequence(np.asarray(trial.joint_pos_rad[:T], np.float32), leader, tac, trial.meta.domain,
                         trial.meta.object, float(trial.meta.orientation_deg), str(trial.path or ""), source)


@dataclass
class Batch:
    """Padded, normalised batch. joint/leader (B, T, 16), tactile (B, T, 19, 48) float32;
    mask (B, T) bool True at real ticks; lengths (B,); domains, objects, orientations (B,) lists."""

    joint: np.ndarray
    leader: np.ndarray
    tactile: np.ndarray
    mask: np.ndarray
    lengths: np.ndarray
    domains: list[str]
    objects: list[str]
    orientations: list[float]


def collate(seqs: Sequence[TrialSequence], normalizer) -> Batch:
    """Pad to the longest sequence with zeros; padding is masked (``mask``), never repeated."""
    B = len(seqs)
    T = max(s.n_ticks for s in seqs)
    joint = np.zeros((B, T, 16), np.float32)
    leader = np.zeros((B, T, 16), np.float32)
    tac = np.zeros((B, T, 912), np.float32)
    mask = np.zeros((B, T), bool)
    for b, s in enumerate(seqs):
        n = s.n_ticks
        joint[b, :n] = normalizer.forward("joint", s.joint)
        leader[b, :n] = normalizer.forward("leader", s.leader)
        tac[b, :n] = normalizer.forward("tactile", s.tactile)
        mask[b, :n] = True
    return Batch(joint, leader, tac.reshape(B, T, 19, 48), mask, mask.sum(1),
                 [s.domain for s in seqs], [s.object for s in seqs], [s.orientation_deg for s in seqs])


@dataclass
class MixedDataset:
    """Loaded sources: ``train[i]`` / ``val[i]`` lists of sequences per source, and the sampler weights."""

    sources: list[SourceConfig]
    train: list[list[TrialSequence]]
    val: list[list[TrialSequence]]
    dropped_failures: list[int] = field(default_factory=list)  # per source: failed trials left out

    @property
    def train_sizes(self) -> list[int]:
        return [len(t) for t in self.train]

    @property
    def weights(self) -> list[float]:
        return [s.weight for s in self.sources]

    def training_sequences(self) -> list[TrialSequence]:
        """Sequences the model trains on (sources with weight > 0) — the normaliser is fitted on these."""
        return [s for src, seqs in zip(self.sources, self.train) if src.weight > 0 for s in seqs]

    def val_sequences(self) -> list[TrialSequence]:
        return [s for seqs in self.val for s in seqs]

    def sampler(self, rng: np.random.Generator) -> MixingSampler:
        return MixingSampler(self.train_sizes, self.weights, rng)

    def summary(self) -> list[dict]:
        probs = normalized_weights(self.weights, self.train_sizes)
        dropped = self.dropped_failures or [0] * len(self.sources)
        return [{"source": s.name or s.path, "weight": s.weight, "share": round(float(p), 4),
                 "train": len(tr), "val": len(va), "failed_dropped": n, "domains": sorted({q.domain for q in tr + va})}
                for s, p, tr, va, n in zip(self.sources, probs, self.train, self.val, dropped)]


def load_mixed(cfg: DataConfig, spec, progress: bool = True) -> MixedDataset:
    """Find, split and read every source's trials (weight-0 sources: validation part only is read)."""
    if not cfg.sources:
        raise ValueError("data.sources: no sources configured")
    plan = []
    dropped: list[int] = []
    for i, src in enumerate(cfg.sources):
        files = find_trial_files(src.path)
        if not files:
            raise FileNotFoundError(f"data.sources[{i}].path: no trial files match {src.path!r}")
        n_failed = 0
        if src.failures == "drop":
            files, n_failed = drop_failures(files)
            if not files:
                raise ValueError(f"data.sources[{i}]: all {n_failed} trials of {src.path!r} failed; "
                                 "set failures = \"keep\" to train on them")
        dropped.append(n_failed)
        tr, va = split_train_val(files, cfg.val_fraction, cfg.split_seed)
        if src.weight == 0:
            tr = []
        plan.append((tr, va))
    total = sum(len(a) + len(b) for a, b in plan)
    bar = tqdm(total=total, desc="reading trials", unit="trial", disable=not progress, leave=False)
    train, val = [], []
    for i, (tr, va) in enumerate(plan):
        lists = []
        for paths in (tr, va):
            seqs = []
            for p in paths:
                seqs.append(sequence_from_trial(read_trial(p, load_sim=False), spec, cfg.max_ticks, source=i))
                bar.update(1)
            lists.append(seqs)
        train.append(lists[0])
        val.append(lists[1])
    bar.close()
    ds = MixedDataset(list(cfg.sources), train, val, dropped_failures=dropped)
    normalized_weights(ds.weights, ds.train_sizes)  # raises if nothing to train on
    return ds
