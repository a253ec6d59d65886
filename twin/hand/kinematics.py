"""Forward and inverse kinematics of the hand in numpy (no PyBullet), read from the URDF.

Frames are expressed in the palm frame (``palm_link``). Used by controllers (which must not
import PyBullet) and by tests.
"""
from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from twin.hand.spec import FINGER_JOINTS, HandSpec


def _rpy(r: float, p: float, y: float) -> np.ndarray:
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def _axis_rot(axis: np.ndarray, a: float) -> np.ndarray:
    k = axis
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(a) * K + (1 - math.cos(a)) * (K @ K)


@dataclass(frozen=True)
class _Joint:
    name: str
    parent: str
    child: str
    R0: np.ndarray
    p0: np.ndarray
    axis: np.ndarray | None
    q_index: int | None


@dataclass(frozen=True)
class Kinematics:
    """Kinematic tree of the hand. ``fk(q)`` -> {link: (R (3,3), p (3,))} in the palm frame."""

    joints: tuple[_Joint, ...]  # topologically ordered

    def fk(self, q: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        T: dict[str, tuple[np.ndarray, np.ndarray]] = {"palm_link": (np.eye(3), np.zeros(3))}
        for j in self.joints:
            Rp, pp = T[j.parent]
            R = Rp @ j.R0
            p = pp + Rp @ j.p0
            if j.axis is not None:
                R = R @ _axis_rot(j.axis, float(q[j.q_index]))
            T[j.child] = (R, p)
        return T

    def point(self, q: np.ndarray, link: str, local: np.ndarray | None = None) -> np.ndarray:
        """A point fixed in ``link`` (default its origin) in the palm frame, (3,) m."""
        R, p = self.fk(q)[link]
        return p if local is None else p + R @ np.asarray(local)

    def finger_ik(self, finger: str, target_palm: np.ndarray, q0: np.ndarray, spec: HandSpec, link: str | None = None,
                  local: np.ndarray | None = None, iters: int = 30, damping: float = 1e-3,
                  fixed: tuple[int, ...] = ()) -> np.ndarray:
        """Damped-least-squares IK of one finger's point (default: its tip frame) to ``target_palm``.

        Returns the full (16,) configuration with only that finger's joints changed, within limits;
        joints listed in ``fixed`` (global indices) are held.
        """
        idx = [i for i in FINGER_JOINTS[finger] if i not in fixed]
        link = link or TIP_LINKS[finger]
        q = np.array(q0, dtype=np.float64)
        for _ in range(iters):
            x = self.point(q, link, local)
            e = np.asarray(target_palm) - x
            if np.linalg.norm(e) < 1e-5:
                break
            J = np.zeros((3, len(idx)))
            for c, i in enumerate(idx):
                dq = np.zeros(16)
                dq[i] = 1e-5
                J[:, c] = (self.point(q + dq, link, local) - x) / 1e-5
            step = J.T @ np.linalg.solve(J @ J.T + damping * np.eye(3), e)
            q[idx] = np.clip(q[idx] + step, spec.lower_rad[idx], spec.upper_rad[idx])
        return q


TIP_LINKS = {"index": "link_3.0_tip", "middle": "link_7.0_tip", "ring": "link_11.0_tip", "thumb": "link_15.0_tip"}


@lru_cache(maxsize=4)
def _load(urdf: Path) -> Kinematics:
    root = ET.parse(urdf).getroot()
    rows = []
    for el in root.findall("joint"):
        o = el.find("origin")
        xyz = np.array([float(v) for v in o.get("xyz", "0 0 0").split()]) if o is not None else np.zeros(3)
        rpy = [float(v) for v in o.get("rpy", "0 0 0").split()] if o is not None else [0, 0, 0]
        ax = el.find("axis")
        name = el.get("name")
        movable = el.get("type") in ("revolute", "continuous")
        axis = np.array([float(v) for v in ax.get("xyz").split()]) if (movable and ax is not None) else None
        qi = int(name.split("_")[1].split(".")[0]) if movable else None
        rows.append(_Joint(name, el.find("parent").get("link"), el.find("child").get("link"), _rpy(*rpy), xyz,
                           axis, qi))
    ordered, known = [], {"palm_link"}
    while rows:
        ready = [j for j in rows if j.parent in known]
        if not ready:
            raise ValueError(f"{urdf}: joints not connected to palm_link: {[j.name for j in rows]}")
        for j in ready:
            ordered.append(j)
            known.add(j.child)
            rows.remove(j)
    return Kinematics(tuple(ordered))


def kinematics(spec: HandSpec) -> Kinematics:
    """The hand's kinematic tree (cached per URDF)."""
    return _load(Path(spec.urdf_path))
