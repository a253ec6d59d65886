"""The paper's success criteria (Sec. V-A) and success tables shaped like its Tables II–V.

1. After grasping, a long object's axis lies within ±15° of the palm's horizontal axis.
2. The object does not fall when the table moves away (held for ≥ 2 s).

Pure numpy on logged/privileged state; the sim-only act of retracting the table goes through the
backend (``backend.retract_table()``), so this module never imports PyBullet.
"""
from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from twin.config import atomic_write_text
from twin.core.pose import quat_to_matrix, to_frame


@dataclass
class SuccessCriteria:
    max_axis_error_deg: float = 15.0
    hold_s: float = 2.0  # table retracted and the object still held this long
    retract_settle_s: float = 1.0  # time for the table to move away before the hold clock starts
    max_drop_m: float = 0.04  # object centre may sink this much relative to the palm while held
    max_palm_distance_m: float = 0.15  # and must stay this close to the palm origin (a long object: its axis
                                       # segment, so one held near an end is at the hand; see object_palm_distance_m)
    min_table_travel_m: float = 0.10  # the table must really have left (not blocked by the object/hand)

    def validate(self) -> None:
        if not 0 < self.max_axis_error_deg <= 90:
            raise ValueError("max_axis_error_deg must be in (0, 90]")
        if self.hold_s <= 0:
            raise ValueError("hold_s must be > 0")


def axis_error_deg(object_quat: np.ndarray, palm_quat: np.ndarray, object_axis=(1.0, 0.0, 0.0),
                   palm_axis=(0.0, 1.0, 0.0), palm_normal=None) -> float:
    """Angle (deg, 0..90) between the object's long axis and the palm's horizontal axis.

    Both axes are given in their own frames (object: long axis; palm: across the palm, y), mapped
    to the world and compared as undirected lines (an axis flipped by 180° is aligned). With
    ``palm_normal`` (palm frame; the palm surface normal is palm +x) the object axis is first
    projected onto the palm plane, so the angle is the in-plane yaw error of twin/sim/README.md
    (|yaw - 90°|), not polluted by the object's tilt; an axis (nearly) along the normal is 90°.
    """
    Rp = quat_to_matrix(palm_quat)
    a = quat_to_matrix(object_quat) @ np.asarray(object_axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    b = Rp @ np.asarray(palm_axis, dtype=np.float64)
    if palm_normal is not None:
        n = Rp @ np.asarray(palm_normal, dtype=np.float64)
        n = n / np.linalg.norm(n)
        a = a - np.dot(a, n) * n
        if np.linalg.norm(a) < 0.5:  # more than 60° out of the palm plane: no meaningful in-plane yaw
            return 90.0
    c = abs(float(np.dot(a, b)) / (np.linalg.norm(a) * np.linalg.norm(b)))
    return math.degrees(math.acos(min(1.0, c)))


def evaluate_sim_grasp(backend: Any, criteria: SuccessCriteria | None = None, *, long_object: bool,
                       object_axis=(1.0, 0.0, 0.0)) -> dict[str, Any]:
    """Evaluate a finished sim episode: axis check, then retract the table and hold.

    ``backend`` must be a sim backend (``observe()``, ``step()``, ``retract_table()``,
    ``palm_pose()``); the last command stays applied while the table moves away.
    """
    c = criteria or SuccessCriteria()
    obs = backend.observe()
    if obs.privileged is None:
        raise ValueError("evaluate_sim_grasp needs privileged sim state")
    palm_pos, palm_quat = backend.palm_pose()
    # object frame x = the long axis (objects/*.toml); palm +y = the palm's horizontal axis; the angle
    # is measured in the palm plane (normal = palm +x), like the scene's yaw convention
    err = axis_error_deg(obs.privileged.object_pose[3:], palm_quat, object_axis, (0.0, 1.0, 0.0), (1.0, 0.0, 0.0))
    aligned = (err <= c.max_axis_error_deg) if long_object else True
    p0 = np.asarray(obs.privileged.object_pose[:3], dtype=np.float64)
    rel0 = to_frame(p0, palm_pos, palm_quat)
    size = np.zeros(3) if obs.privileged.object_size_m is None else np.asarray(obs.privileged.object_size_m, dtype=np.float64)
    axis = np.asarray(object_axis, dtype=np.float64)
    length = float(np.abs(size) @ (np.abs(axis) / np.linalg.norm(axis))) if size.shape == (3,) else 0.0

    def palm_distance(pose: np.ndarray) -> float:
        return object_palm_distance_m(pose, palm_pos, long_object=long_object, length_m=length, object_axis=axis)

    # an object that is not at the hand when the evaluation starts (fell with an early table, pushed
    # away) is not held, whatever it does afterwards
    dist0 = palm_distance(obs.privileged.object_pose)  # inf for a NaN pose
    held = bool(dist0 <= c.max_palm_distance_m)
    backend.retract_table()
    n = int(round((c.retract_settle_s + c.hold_s) * backend.control_hz))
    worst_drop = 0.0
    worst_dist = dist0
    for k in range(n if held else 0):
        obs = backend.step()
        p = obs.privileged.object_pose[:3]
        rel = to_frame(p, palm_pos, palm_quat)
        drop = float(np.linalg.norm(rel - rel0))
        dist = palm_distance(obs.privileged.object_pose)
        worst_drop, worst_dist = max(worst_drop, drop), max(worst_dist, dist)
        if not np.isfinite(p).all() or drop > c.max_drop_m or dist > c.max_palm_distance_m:
            held = False
            break
    table_moved = float(np.linalg.norm(obs.privileged.table_pos_m - backend.table_rest_pos()))
    if held and table_moved < c.min_table_travel_m:
        held = False  # the table never got away: the object was still standing on it
    return {
        "success": bool(aligned and held), "aligned": bool(aligned), "held": bool(held),
        "axis_error_deg": round(err, 2), "long_object": bool(long_object), "object_shift_m": round(worst_drop, 4),
        "object_palm_distance_m": round(worst_dist, 4), "table_moved_m": round(table_moved, 4),
        "criteria": {"max_axis_error_deg": c.max_axis_error_deg, "hold_s": c.hold_s, "max_drop_m": c.max_drop_m},
    }


def object_palm_distance_m(object_pose: np.ndarray, palm_pos: np.ndarray, *, long_object: bool,
                           length_m: float = 0.0, object_axis=(1.0, 0.0, 0.0)) -> float:
    """Distance (m) from the palm origin (3,) to the object: for a long object to the nearest point of its
    axis segment (``length_m`` long along ``object_axis`` in the object frame, through the centre of
    ``object_pose`` (7,)), else to its centre. A 0.22 m bag held near one end has its centre ~0.16 m from the
    palm origin although it hangs in the hand. NaN in, inf out."""
    pose = np.asarray(object_pose, dtype=np.float64)
    p = pose[:3]
    if not np.isfinite(pose).all():
        return float("inf")
    d = np.asarray(palm_pos, dtype=np.float64) - p
    if long_object and length_m > 0:
        a = quat_to_matrix(pose[3:]) @ np.asarray(object_axis, dtype=np.float64)
        a = a / np.linalg.norm(a)
        s = float(np.clip(np.dot(d, a), -length_m / 2, length_m / 2))
        d = d - s * a
    return float(np.linalg.norm(d))


# ------------------------------------------------------------------ tables (Tables II–V)
@dataclass(frozen=True)
class EvalRecord:
    controller: str
    object: str
    orientation_deg: float | None  # None for short objects (one pose)
    success: bool


def success_table(records: Iterable[EvalRecord]) -> tuple[list[str], list[list[str]]]:
    """Rows = controllers, columns = object × orientation (k/n), last column = overall %."""
    recs = list(records)
    cols: list[tuple[str, float | None]] = sorted({(r.object, r.orientation_deg) for r in recs},
                                                  key=lambda c: (c[0], -1 if c[1] is None else c[1]))
    header = ["controller"] + [f"{o} {int(round(a))}°" if a is not None else o for o, a in cols] + ["Success Rate"]
    rows = []
    for ctrl in sorted({r.controller for r in recs}):
        row = [ctrl]
        k_all = n_all = 0
        for col in cols:
            sel = [r for r in recs if r.controller == ctrl and (r.object, r.orientation_deg) == col]
            k = sum(r.success for r in sel)
            row.append(f"{k}/{len(sel)}" if sel else "–")
            k_all += k
            n_all += len(sel)
        row.append(f"{100.0 * k_all / n_all:.0f}%" if n_all else "–")
        rows.append(row)
    return header, rows


def table_markdown(header: list[str], rows: list[list[str]]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(out) + "\n"


def write_tables(records: Iterable[EvalRecord], out_dir: Path, stem: str = "success") -> tuple[Path, Path]:
    """Write ``<stem>.csv`` (one row per trial) and ``<stem>.md`` (the table); returns both paths."""
    recs = list(records)
    out_dir = Path(out_dir)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["controller", "object", "orientation_deg", "success"])
    for r in recs:
        w.writerow([r.controller, r.object, "" if r.orientation_deg is None else r.orientation_deg, int(r.success)])
    csv_path, md_path = out_dir / f"{stem}.csv", out_dir / f"{stem}.md"
    atomic_write_text(csv_path, buf.getvalue())
    header, rows = success_table(recs)
    atomic_write_text(md_path, table_markdown(header, rows))
    return csv_path, md_path
