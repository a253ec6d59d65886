"""Find trial files and index their metadata; deterministic, stratified train/validation splits.

    paths = find_trials(["runs/sim", "runs/real/*.h5"])
    index = TrialIndex.build(paths)                      # reads attributes + headers only
    sim = index.filter(domain="sim", success=True)
    train, val = sim.split(val_fraction=0.2, seed=0)     # by trial, stratified by object x orientation

The torch dataset (``twin.learn``) is built on top of ``TrialIndex.paths``.
"""
from __future__ import annotations

import glob
import math
import os
import sys
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import numpy as np

from twin.core.trial import TrialError, is_temporary, read_info

TRIAL_SUFFIXES = (".h5", ".hdf5")


def _visible(path: Path, root: Path) -> bool:
    """False for anything under a hidden folder/name below ``root`` (.staging/, .corrupt/, temp files)."""
    try:
        parts = path.relative_to(root).parts
    except ValueError:
        parts = path.parts
    return not any(p.startswith(".") for p in parts)


def find_trials(sources: str | os.PathLike | Iterable[str | os.PathLike]) -> list[Path]:
    """Trial files named by ``sources``: files, directories (searched recursively) or glob patterns.

    Hidden files and folders (names starting with '.', e.g. write_trial's temporaries and collect's
    ``.staging``/``.corrupt``) are skipped inside directories. Returns sorted, de-duplicated absolute
    paths. A source that matches nothing raises FileNotFoundError naming it.
    """
    if isinstance(sources, (str, os.PathLike)):
        sources = [sources]
    found: set[Path] = set()
    for src in sources:
        s = os.fspath(src)
        p = Path(s).expanduser()
        if p.is_dir():
            root = p.resolve()
            hits = [q for q in root.rglob("*") if q.suffix.lower() in TRIAL_SUFFIXES and q.is_file()
                    and _visible(q, root)]
        elif p.is_file():
            hits = [p.resolve()]
        elif glob.has_magic(s):
            hits = [Path(q).resolve() for q in glob.glob(os.path.expanduser(s), recursive=True)]
            hits = [q for q in hits if q.is_file() and q.suffix.lower() in TRIAL_SUFFIXES and not is_temporary(q)]
            if not hits:
                raise FileNotFoundError(f"{s}: pattern matches no trial files")
        else:
            raise FileNotFoundError(f"{s}: no such file or directory")
        found.update(hits)
    return sorted(found, key=lambda q: str(q))


@dataclass(frozen=True)
class TrialRecord:
    """Metadata of one trial file (no arrays)."""

    path: Path
    domain: str  # "sim" / "real"
    object: str
    orientation_deg: float
    seed: int
    n_ticks: int
    success: bool | None  # the evaluator's overall flag (meta.success["success"]), None if not evaluated
    controller: str = ""
    control_hz: float = 20.0
    success_flags: dict[str, Any] = field(default_factory=dict, compare=False, hash=False)

    @property
    def stratum(self) -> tuple[str, str, float]:
        """(domain, object, orientation rounded to 0.001 deg): the unit a split keeps proportional."""
        o = self.orientation_deg
        return (self.domain, self.object, round(o, 3) if math.isfinite(o) else float("nan"))

    @property
    def duration_s(self) -> float:
        return self.n_ticks / self.control_hz


def _success_flag(success: dict[str, Any]) -> bool | None:
    v = success.get("success")
    if v is None:
        return None
    return bool(v)


class TrialIndex:
    """An ordered collection of ``TrialRecord`` with filtering and splitting (immutable)."""

    def __init__(self, records: Iterable[TrialRecord], errors: Iterable[tuple[Path, str]] = ()):
        self.records: tuple[TrialRecord, ...] = tuple(sorted(records, key=lambda r: str(r.path)))
        self.errors: tuple[tuple[Path, str], ...] = tuple(errors)  # files skipped by build(on_error="skip")

    # -- construction -------------------------------------------------------------------------
    @classmethod
    def build(cls, sources: str | os.PathLike | Iterable[str | os.PathLike], *, verify: bool = True,
              on_error: str = "raise", progress: bool = False) -> "TrialIndex":
        """Index the trials in ``sources`` (see ``find_trials``), reading only attributes and headers.

        ``verify`` checks each file's seal (size + CRC32, one sequential read). ``on_error``:
        "raise" (the first bad file raises its TrialError) or "skip" (bad files go to ``errors``).
        """
        if on_error not in ("raise", "skip"):
            raise ValueError(f"on_error must be 'raise' or 'skip', got {on_error!r}")
        paths = find_trials(sources)
        records, errors = [], []
        it: Iterable[Path] = paths
        if progress:
            from tqdm import tqdm  # imported on use: tqdm is heavy to load

            it = tqdm(paths, desc="index", unit="trial", file=sys.stderr)
        for p in it:
            try:
                info = read_info(p, verify=verify)
            except TrialError as exc:
                if on_error == "raise":
                    raise
                errors.append((p, str(exc)))
                continue
            m = info.meta
            records.append(TrialRecord(path=p, domain=m.domain, object=m.object, orientation_deg=m.orientation_deg,
                                       seed=m.seed, n_ticks=info.n_ticks, success=_success_flag(m.success),
                                       controller=m.controller, control_hz=m.control_hz,
                                       success_flags=dict(m.success)))
        return cls(records, errors)

    # -- container protocol ---------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.records)

    def __iter__(self) -> Iterator[TrialRecord]:
        return iter(self.records)

    def __getitem__(self, i: int) -> TrialRecord:
        return self.records[i]

    def __repr__(self) -> str:
        return f"TrialIndex({len(self)} trials, {self.n_frames} frames)"

    @property
    def paths(self) -> list[Path]:
        return [r.path for r in self.records]

    @property
    def n_frames(self) -> int:
        return sum(r.n_ticks for r in self.records)

    # -- selection ------------------------------------------------------------------------------
    def filter(self, *, domain: str | None = None, objects: Iterable[str] | str | None = None,
               orientations: Iterable[float] | float | None = None, success: bool | None = None,
               controller: str | None = None, min_ticks: int | None = None,
               where: Callable[[TrialRecord], bool] | None = None) -> "TrialIndex":
        """Records matching every given criterion (orientations compare to within 1e-3 deg)."""
        objs = {objects} if isinstance(objects, str) else (set(objects) if objects is not None else None)
        oris = ([float(orientations)] if isinstance(orientations, (int, float)) else
                [float(o) for o in orientations] if orientations is not None else None)

        def keep(r: TrialRecord) -> bool:
            if domain is not None and r.domain != domain:
                return False
            if objs is not None and r.object not in objs:
                return False
            if oris is not None and not any(abs(r.orientation_deg - o) < 1e-3 for o in oris):
                return False
            if success is not None and r.success is not success:
                return False
            if controller is not None and r.controller != controller:
                return False
            if min_ticks is not None and r.n_ticks < min_ticks:
                return False
            return where(r) if where is not None else True

        return TrialIndex([r for r in self.records if keep(r)], self.errors)

    def groups(self) -> dict[tuple[str, str, float], list[TrialRecord]]:
        """Records by stratum (domain, object, orientation), keys sorted."""
        out: dict[tuple[str, str, float], list[TrialRecord]] = {}
        for r in self.records:
            out.setdefault(r.stratum, []).append(r)
        return dict(sorted(out.items(), key=lambda kv: tuple(map(str, kv[0]))))

    def split(self, val_fraction: float = 0.2, *, seed: int = 0, stratify: bool = True
              ) -> tuple["TrialIndex", "TrialIndex"]:
        """Deterministic (train, validation) split by trial.

        Stratified by (domain, object, orientation) where possible: each stratum of n trials gives
        round(n * val_fraction) to validation (at least 1 when n >= 2 and val_fraction > 0, never all
        of a stratum with n >= 2; a single-trial stratum stays in train). The assignment depends only
        on ``seed`` and each file's name and metadata — not on the order or location the files were
        found in, nor on the other strata — so adding an object leaves the others' split unchanged.
        The paper's 240 trials at 0.2 give 192 / 48.
        """
        if not 0.0 <= val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
        strata = self.groups() if stratify else {("all", "", 0.0): list(self.records)}
        train: list[TrialRecord] = []
        val: list[TrialRecord] = []
        for key, recs in strata.items():
            recs = sorted(recs, key=lambda r: (r.seed, r.path.name, str(r.path)))
            n = len(recs)
            k = int(math.floor(n * val_fraction + 0.5))
            if n >= 2 and val_fraction > 0:
                k = min(max(k, 1), n - 1)
            elif n < 2:
                k = 0
            h = zlib.crc32(repr(key).encode())
            rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, h])
            order = rng.permutation(n)
            chosen = set(order[:k].tolist())
            for i, r in enumerate(recs):
                (val if i in chosen else train).append(r)
        return TrialIndex(train, self.errors), TrialIndex(val, self.errors)

    def summary(self) -> dict[str, Any]:
        """Counts per domain, per stratum and of successes (for reports and CLIs)."""
        per = {f"{d}/{o}/{a:g}": len(v) for (d, o, a), v in self.groups().items()}
        return {
            "trials": len(self), "frames": self.n_frames,
            "domains": {d: sum(1 for r in self.records if r.domain == d) for d in sorted({r.domain for r in self.records})},
            "strata": per,
            "success": sum(1 for r in self.records if r.success),
            "evaluated": sum(1 for r in self.records if r.success is not None),
            "errors": len(self.errors),
        }
