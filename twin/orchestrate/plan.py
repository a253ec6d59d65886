"""What to run: `TrialTask` (one trial), the cartesian plans, and the paper's training and test plans.

The training set (``paper_plan``, Fig. 3 of the paper): the long objects at three orientations,
the short ones at one pose, 60 trials per object. The evaluation conditions (``PAPER_TABLES``):
the objects, orientations and trials per condition of the paper's Tables II-V.
"""
from __future__ import annotations

import json
import math
import os
import re
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

from twin.config import tomllib
from twin.sim.objects import is_object_path

# The paper's trained objects (Fig. 3): long ones at 3 orientations, short ones at one pose.
LONG_OBJECTS = ("corrugated_box", "pet_bottle_bag")
SHORT_OBJECTS = ("stuffed_apple", "sponge")
PAPER_ORIENTATIONS_DEG = (45.0, 90.0, 135.0)
SHORT_POSE_DEG = 90.0  # "always with the same pose"; the nominal pose of the short objects
PAPER_TRIALS_PER_OBJECT = 60

# The paper's evaluation tables: ((object, orientations (deg) or None = the one pose), ...), trials per condition
PAPER_TABLES: dict[str, tuple[tuple[tuple[str, tuple[float, ...] | None], ...], int]] = {
    "II": ((("corrugated_box", PAPER_ORIENTATIONS_DEG), ("pet_bottle_bag", PAPER_ORIENTATIONS_DEG),
            ("stuffed_apple", None), ("sponge", None)), 5),
    "III": ((("corrugated_box", (45.0, 68.0, 90.0, 113.0, 135.0)),), 5),
    "IV": ((("bottle_can", PAPER_ORIENTATIONS_DEG), ("long_sponge", PAPER_ORIENTATIONS_DEG), ("large_ball", None),
            ("stuffed_dice", None)), 4),
    "V": ((("slipper", PAPER_ORIENTATIONS_DEG), ("cup", PAPER_ORIENTATIONS_DEG),
           ("stuffed_animal", PAPER_ORIENTATIONS_DEG), ("duck_figure", PAPER_ORIENTATIONS_DEG)), 4),
}
TRAINED_OBJECTS = LONG_OBJECTS + SHORT_OBJECTS

_NAME_OK = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_\-]*$")


def _deg_tag(o: float) -> str:
    if not math.isfinite(o):
        raise ValueError(f"orientation_deg must be finite, got {o}")
    sign = "m" if o < 0 else ""
    a = abs(o)
    if float(a).is_integer():
        return f"{sign}{int(a):03d}"
    txt = f"{a:.3f}".rstrip("0")
    i, _, frac = txt.partition(".")
    return f"{sign}{int(i):03d}p{frac}"


@dataclass
class TrialTask:
    """One trial to run: which object, at which orientation (deg), with which seed and controller.

    ``options`` are passed through to the runner (e.g. ``{"duration_s": 5.0}``); a non-empty
    ``options`` dict adds a short hash to the file name so different options never collide.

    ``object`` names a shipped object (``objects/NAME.toml``). For an object file of the user's,
    ``object_toml`` holds its text and ``object`` a label for file names and tables (see
    :func:`object_entry`). The text travels with the task, so workers (Ray included) need no copy of
    the file, and a hash of it in the file name keeps the trials of an edited file apart.
    """

    object: str
    orientation_deg: float
    seed: int
    controller: str = "demo"
    options: dict[str, Any] = field(default_factory=dict)
    object_toml: str = ""

    def __post_init__(self) -> None:
        self.orientation_deg = float(self.orientation_deg)
        self.seed = int(self.seed)
        if not _NAME_OK.match(self.object):
            raise ValueError(f"TrialTask.object must be a simple name ([A-Za-z0-9_-]), got {self.object!r}")
        if self.object_toml:
            try:
                tomllib.loads(self.object_toml)
            except tomllib.TOMLDecodeError as exc:
                raise ValueError(f"TrialTask.object_toml of {self.object!r} is not TOML ({exc})") from exc
        if not _NAME_OK.match(self.controller):
            raise ValueError(f"TrialTask.controller must be a simple name, got {self.controller!r}")
        if self.seed < 0:
            raise ValueError(f"TrialTask.seed must be >= 0, got {self.seed}")
        _deg_tag(self.orientation_deg)

    def filename(self) -> str:
        """Deterministic file name, e.g. ``corrugated_box_090deg_s0003.h5`` (``_CONTROLLER`` suffix for
        controllers other than "demo", ``_oXXXXXXXX`` for non-empty options)."""
        name = f"{self.object}_{_deg_tag(self.orientation_deg)}deg_s{self.seed:04d}"
        if self.controller != "demo":
            name += f"_{self.controller}"
        if self.options:
            blob = json.dumps(self.options, sort_keys=True, default=str).encode()
            name += f"_o{zlib.crc32(blob):08x}"
        if self.object_toml:
            name += f"_f{zlib.crc32(self.object_toml.encode()):08x}"
        return name + ".h5"

    def recorded_object(self) -> str:
        """The object name its trial file records: the ``name`` in ``object_toml``, else ``object``."""
        if not self.object_toml:
            return self.object
        return str(tomllib.loads(self.object_toml).get("name", self.object))

    def to_dict(self) -> dict[str, Any]:
        d = {"object": self.object, "orientation_deg": self.orientation_deg, "seed": self.seed,
             "controller": self.controller, "options": dict(self.options)}
        if self.object_toml:
            d["object_toml"] = self.object_toml
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "TrialTask":
        return cls(object=d["object"], orientation_deg=d["orientation_deg"], seed=d["seed"],
                   controller=d.get("controller", "demo"), options=dict(d.get("options", {})),
                   object_toml=d.get("object_toml", ""))


def object_entry(entry: str | os.PathLike) -> tuple[str, str]:
    """``(label, object_toml)`` for one ``--objects`` entry: a shipped name -> ``(name, "")``; a path to
    an object file (``*.toml``) -> (its stem, made a simple name; its text). ValueError names a missing
    file. Its fields are checked by ``twin.sim.objects.load_object_spec`` (the CLIs call it before planning;
    the trial's world calls it again)."""
    s = str(entry)
    if not is_object_path(s):
        return s, ""
    path = Path(s).expanduser()
    if not path.is_file():
        raise ValueError(f"{path}: object file not found")
    label = re.sub(r"[^A-Za-z0-9_\-]", "_", path.stem).lstrip("_-") or "object"
    return label, path.read_text(encoding="utf-8")


def _seed_list(seeds: int | Iterable[int]) -> list[int]:
    if isinstance(seeds, int):
        if seeds < 1:
            raise ValueError(f"seeds must be >= 1 (a count) or a list of seeds, got {seeds}")
        return list(range(seeds))
    out = [int(s) for s in seeds]
    if not out:
        raise ValueError("seeds: empty list")
    return out


def plan_tasks(objects: Iterable[str] | str, orientations: Iterable[float] | float, seeds: int | Iterable[int], *,
               controller: str = "demo", options: dict[str, Any] | None = None) -> list[TrialTask]:
    """The cartesian product objects x orientations x seeds (``seeds`` = a count N -> 0..N-1, or a list).

    ``objects``: shipped names or paths to object files (see :func:`object_entry`). Ordered by object,
    orientation, seed. Raises ValueError on duplicates.
    """
    objs = [objects] if isinstance(objects, str) else list(objects)
    oris = [float(orientations)] if isinstance(orientations, (int, float)) else [float(o) for o in orientations]
    if not objs or not oris:
        raise ValueError("plan_tasks: need at least one object and one orientation")
    entries = [object_entry(o) for o in objs]
    tasks = [TrialTask(o, a, s, controller, dict(options or {}), text)
             for o, text in entries for a in oris for s in _seed_list(seeds)]
    check_plan(tasks)
    return tasks


def paper_plan(*, controller: str = "demo", options: dict[str, Any] | None = None,
               trials_per_object: int = PAPER_TRIALS_PER_OBJECT) -> list[TrialTask]:
    """The paper's training set shape: 60 trials per trained object, 240 in all.

    Long objects (corrugated_box, pet_bottle_bag): 20 trials at each of 45/90/135 deg (seeds 0-19,
    20-39, 40-59, so every trial of an object has its own seed). Short objects (stuffed_apple,
    sponge): 60 trials at one pose (``SHORT_POSE_DEG``), seeds 0-59.
    """
    per = trials_per_object // len(PAPER_ORIENTATIONS_DEG)
    if per * len(PAPER_ORIENTATIONS_DEG) != trials_per_object:
        raise ValueError(f"trials_per_object must be a multiple of {len(PAPER_ORIENTATIONS_DEG)}")
    tasks: list[TrialTask] = []
    for obj in LONG_OBJECTS:
        for k, o in enumerate(PAPER_ORIENTATIONS_DEG):
            tasks += plan_tasks(obj, o, range(k * per, (k + 1) * per), controller=controller, options=options)
    for obj in SHORT_OBJECTS:
        tasks += plan_tasks(obj, SHORT_POSE_DEG, trials_per_object, controller=controller, options=options)
    return tasks


def check_plan(tasks: list[TrialTask]) -> None:
    """Raise ValueError if two tasks would write the same file."""
    seen: dict[str, TrialTask] = {}
    for t in tasks:
        n = t.filename()
        if n in seen:
            raise ValueError(f"plan has two tasks for {n}: {seen[n]} and {t}")
        seen[n] = t
