"""Scripted demonstrator: the paper's human dragging strategy (Sec. IV-A) as a sim controller.

A stand-in for the glove teleoperator. It reads privileged sim state (object pose, size, softness,
FEM nodes) the way the human reads the scene with their eyes, and outputs (16,) LEADER joint
targets in rad; the host PD law (kp 4000 / 1200) turns the leader-follower offset into force.

Phases (20 Hz ticks; the whole trial is 630 ticks = 31.5 s):

1. ``touch``  - lower the index/middle/ring fingertips onto the object's top, hold briefly, and
   lift them again (the paper's "the hand touches the object by lowering its fingers ... then
   moves up").
2. ``align``  - long objects only, closed loop on the object yaw: while |yaw - 90°| > tolerance
   (and at most ``max_align_pulls`` times) one finger reaches over the object, hooks behind its
   far face and pulls it toward the palm. yaw < 90° (far end on the index side, paper: 45°) →
   index finger; yaw > 90° (far end on the ring side, paper: 135°) → ring ("little") finger;
   near 90° → middle finger. A finger that cannot reach behind the face (checked with IK) is
   replaced by the reachable neighbour closest to it.
3. ``drag``   - index + middle + ring hook the far face together and pull the object under the palm
   (``drag_pulls`` times); the three tips form a straight edge, which also squares a long
   object's face to the palm axis.
4. ``grasp``  - all fingers curl under the object and the thumb closes, with a leader overshoot
   that presses the object against the palm; held to the end of the trial.

Soft objects use a smaller leader lead while pulling (weaker force: ``soft_lead_scale``) and slower
motions (``soft_time_scale``), as in the paper ("the dataset for the petbottle bag was collected with
weak force"), but the full grasp squeeze (``soft_grasp_scale``): "in all cases, the object is firmly
grasped by all fingers".

Deterministic: the output is a function of the observation sequence and ``reset(info)`` only.
Never imports PyBullet.
"""
from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from twin.control.evaluate import quat_to_matrix
from twin.backends.base import Observation
from twin.hand.kinematics import TIP_LINKS, kinematics
from twin.hand.spec import FINGER_JOINTS, HandSpec

FINGERS = ("index", "middle", "ring")


@dataclass
class DemoConfig:
    """Phase timings (ticks at 20 Hz), geometry (m) and gains (rad) of the scripted demonstrator.

    TOML-loadable with ``twin.config.load_config(DemoConfig, path)``.
    """

    # --- touch (phase 1)
    touch_start_tick: int = 4
    touch_lower_ticks: int = 16
    touch_hold_ticks: int = 8
    touch_lift_ticks: int = 12
    touch_finger_rad: tuple[float, float, float] = (0.95, 0.25, 0.15)  # j1..j3 target (stops on the object)
    touch_lead_rad: float = 0.05         # leader lead while touching (light: ~0.17 Nm per joint)
    # --- one pull (phases 2 and 3)
    reach_ticks: int = 10                # straight finger -> above the hook point
    lower_ticks: int = 8                 # -> hook point behind the far face
    drag_ticks: int = 24                 # hook point -> drag end, along -x
    release_ticks: int = 10              # lift the tip and straighten again
    hook_clearance_m: float = 0.014      # fingertip-frame x behind the far face
    hook_height_m: float = 0.03         # fingertip-frame z above the table top during the pull
    approach_height_m: float = 0.03      # extra height above the hook before lowering onto it
    drag_end_x_m: float = 0.035          # fingertip x at the end of a pull (world, m), at the latest
    object_stop_x_m: float = -0.005      # a drag pull ends when the object's near (-x) side would be here
    thumb_wall_during_drag: bool = True  # True: the thumb hangs at the wrist as a stop during the drag
    align_pull_length_m: float = 0.04    # an alignment pull drags the far face this far
    max_reach_error_m: float = 0.006     # IK residual above which a hook is "not reachable"
    # --- align (phase 2)
    align_tol_deg: float = 6.0           # stop aligning when |yaw - 90°| <= this
    middle_band_deg: float = 10.0        # |yaw - 90°| below this: middle finger pulls
    max_align_pulls: int = 6
    # --- drag (phase 3)
    drag_pulls: int = 2
    # --- grasp (phase 4)
    grasp_deadline_tick: int = 470       # the grasp starts at the latest here
    grasp_close_ticks: int = 40
    thumb_close_ticks: int = 20
    thumb_pre_rad: tuple[float, float, float, float] = (1.0, 0.6, 0.8, 0.8)  # swung in, tip clear of the lawn
    thumb_wall_rad: tuple[float, float, float, float] = (1.25, 0.6, 0.0, 0.7)  # hangs at the wrist: a stop
    grasp_tip_shift_m: tuple[float, float] = (-0.01, 0.02)  # grasp: tips move this (dx, dz) from the drag end
    grasp_squeeze_rad: tuple[float, float, float] = (0.3, 0.6, 0.6)  # leader overshoot j1..j3 (hard objects)
    grasp_thumb_squeeze_rad: tuple[float, float, float, float] = (0.0, 0.3, 0.4, 0.4)  # thumb presses too (box 90°: 2/5 -> 4/5)
    # --- force / speed
    lead_rad: float = 0.35               # max leader-follower lead per joint during pulls (hard)
    soft_lead_scale: float = 0.45        # soft objects: lead and squeeze scaled by this
    soft_time_scale: float = 1.4         # soft objects: pull segment durations scaled by this
    soft_grasp_scale: float = 1.0        # soft objects: grasp squeeze scaled by this. Paper: weak force for the
                                         # DRAG, but "firmly grasped by all fingers" (sponge 3/5 -> 4/5 at 1.0 vs 0.45)
    palm_pose_is_inertial: bool = False  # observation palm_pose is the palm's COM frame (see report)

    def validate(self) -> None:
        for name in ("touch_lower_ticks", "touch_hold_ticks", "touch_lift_ticks", "reach_ticks", "lower_ticks",
                     "drag_ticks", "release_ticks", "grasp_close_ticks"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1")
        if self.max_align_pulls < 0 or self.drag_pulls < 0:
            raise ValueError("max_align_pulls and drag_pulls must be >= 0")
        if not 0 < self.align_tol_deg < 45:
            raise ValueError("align_tol_deg must be in (0, 45)")
        if not 0 < self.soft_grasp_scale <= 2:
            raise ValueError("soft_grasp_scale must be in (0, 2]")
        if self.lead_rad <= 0 or not 0 < self.soft_lead_scale <= 1:
            raise ValueError("lead_rad must be > 0 and soft_lead_scale in (0, 1]")
        if self.soft_time_scale < 1:
            raise ValueError("soft_time_scale must be >= 1")


@dataclass
class _Segment:
    """Joint-space motion: q0 -> q1 (16,) rad over ticks [t0, t1), smoothstep; lead caps the leader lead."""

    t0: int
    t1: int
    q0: np.ndarray
    q1: np.ndarray
    lead_rad: float
    tag: str
    squeeze: np.ndarray | None = None  # (16,) extra leader offset added on top (grasp)

    def at(self, t: int) -> np.ndarray:
        s = 1.0 if self.t1 <= self.t0 else min(1.0, max(0.0, (t - self.t0) / (self.t1 - self.t0)))
        s = s * s * (3 - 2 * s)
        return self.q0 + s * (self.q1 - self.q0)


@lru_cache(maxsize=4)
def _palm_inertial_offset(urdf: str) -> np.ndarray:
    """palm_link's inertial origin (3,) m in the palm frame (from the URDF)."""
    root = ET.parse(urdf).getroot()
    for link in root.findall("link"):
        if link.get("name") == "palm_link":
            o = link.find("inertial/origin")
            if o is not None:
                return np.array([float(v) for v in o.get("xyz", "0 0 0").split()])
    return np.zeros(3)


def object_yaw_deg(object_quat: np.ndarray) -> float:
    """Yaw (deg, [0, 180)) of the object's long axis (object x) about +z from world +x, undirected."""
    a = quat_to_matrix(object_quat)[:, 0]
    return float(math.degrees(math.atan2(a[1], a[0])) % 180.0)


class ScriptedDemonstrator:
    """The scripted human (see module doc). ``act(obs)`` needs ``obs.privileged`` (sim)."""

    name = "demo"

    def __init__(self, spec: HandSpec, config: DemoConfig | None = None) -> None:
        self.spec = spec
        self.config = config or DemoConfig()
        self.config.validate()
        self.kin = kinematics(spec)
        self._com_offset = _palm_inertial_offset(str(spec.urdf_path))
        self.reset()

    # ------------------------------------------------------------------ protocol
    def reset(self, info: dict[str, Any] | None = None) -> None:
        self.info = dict(info or {})
        self.tick = 0
        self.phase = "touch"
        self.segments: list[_Segment] = []
        self.align_pulls = 0
        self.drag_pulls_done = 0
        self.log: list[tuple[int, str, str]] = []  # (tick, phase, note): what the human decided
        self._q_rest: np.ndarray | None = None
        self._last_cmd: np.ndarray | None = None

    def act(self, obs: Observation) -> np.ndarray:
        if obs.privileged is None:
            raise ValueError("ScriptedDemonstrator needs privileged sim state (obs.privileged)")
        t = self.tick
        q = np.asarray(obs.joint_pos_rad, dtype=np.float64)
        if self._q_rest is None:
            self._q_rest = self._straight(q)
            self._last_cmd = q.copy()
        self._read_scene(obs)
        if not self.segments or t >= self.segments[-1].t1:
            self._plan(t, q, obs)
        seg = self._current(t)
        target = seg.at(t)
        lead = seg.lead_rad * (self.config.soft_lead_scale if self.soft else 1.0)
        cmd = q + np.clip(target - q, -lead, lead)
        if seg.squeeze is not None:
            cmd = target + seg.squeeze * (self.config.soft_grasp_scale if self.soft else 1.0)
        cmd = self.spec.clip_joints(cmd)
        self._last_cmd = cmd
        self.tick += 1
        return cmd

    # ------------------------------------------------------------------ scene
    def _read_scene(self, obs: Observation) -> None:
        pr = obs.privileged
        ex = pr.extra
        pose = np.asarray(ex["palm_pose"], dtype=np.float64)
        self.R_palm = quat_to_matrix(pose[3:])
        self.p_palm = pose[:3] - (self.R_palm @ self._com_offset if self.config.palm_pose_is_inertial else 0.0)
        self.long = bool(ex.get("object_long", False))
        self.soft = bool(ex.get("object_soft", False))
        self.size = np.asarray(ex.get("object_size_m", (0.05, 0.05, 0.05)), dtype=np.float64)
        self.obj_pose = np.asarray(pr.object_pose, dtype=np.float64)
        self.yaw = object_yaw_deg(self.obj_pose[3:])
        self.table_z = float(np.asarray(pr.table_pos_m)[2])
        self.nodes = None if pr.object_nodes_m is None else np.asarray(pr.object_nodes_m, dtype=np.float64)

    def _footprint(self) -> np.ndarray:
        """(N, 3) points of the object's surface (world m): FEM nodes, or a sampled box/sphere."""
        if self.nodes is not None:
            return self.nodes
        R = quat_to_matrix(self.obj_pose[3:])
        h = self.size / 2
        g = np.linspace(-1, 1, 9)
        if abs(self.size[0] - self.size[1]) < 1e-6 and abs(self.size[1] - self.size[2]) < 1e-6:
            th = np.linspace(0, 2 * np.pi, 48, endpoint=False)
            ring = np.stack([np.cos(th), np.sin(th), np.zeros_like(th)], 1) * h[0]
            pts = ring
        else:
            xx, yy, zz = np.meshgrid(g, g, np.array([-1.0, 0.0, 1.0]), indexing="ij")
            pts = np.stack([xx.ravel(), yy.ravel(), zz.ravel()], 1) * h
        return self.obj_pose[:3] + pts @ R.T

    def _top_z(self) -> float:
        pts = self._footprint()
        return float(pts[:, 2].max())

    def far_face_x(self, y: float, band_m: float = 0.008) -> float | None:
        """World x of the object's far (+x) boundary along the line y = ``y`` (None: the line misses it)."""
        pts = self._footprint()
        sel = np.abs(pts[:, 1] - y) <= band_m
        if not sel.any():
            return None
        return float(pts[sel, 0].max())

    # ------------------------------------------------------------------ kinematics
    def to_palm(self, p_world: np.ndarray) -> np.ndarray:
        return self.R_palm.T @ (np.asarray(p_world, dtype=np.float64) - self.p_palm)

    def tip_world(self, q: np.ndarray, finger: str) -> np.ndarray:
        return self.p_palm + self.R_palm @ self.kin.point(q, TIP_LINKS[finger])

    def ik(self, finger: str, p_world: np.ndarray, q0: np.ndarray) -> tuple[np.ndarray, float]:
        """Joint config with ``finger``'s tip at ``p_world`` (others = q0) and the residual (m)."""
        qq = self.kin.finger_ik(finger, self.to_palm(p_world), q0, self.spec, iters=40)
        return qq, float(np.linalg.norm(self.tip_world(qq, finger) - np.asarray(p_world)))

    def _straight(self, q: np.ndarray) -> np.ndarray:
        """Fingers straight and slightly raised (above every object), thumb where it is."""
        r = np.array(q, dtype=np.float64)
        for f in FINGERS:
            i = FINGER_JOINTS[f]
            r[list(i)] = [0.0, -0.15, 0.0, 0.0]
        return self.spec.clip_joints(r)

    # ------------------------------------------------------------------ planning
    def _current(self, t: int) -> _Segment:
        for s in self.segments:
            if s.t0 <= t < s.t1:
                return s
        return self.segments[-1]

    def _add(self, t0: int, dur: int, q0: np.ndarray, q1: np.ndarray, tag: str, lead: float | None = None,
             squeeze: np.ndarray | None = None) -> int:
        dur = max(1, int(dur))
        self.segments.append(_Segment(t0, t0 + dur, np.array(q0, float), np.array(q1, float),
                                      self.config.lead_rad if lead is None else lead, tag, squeeze))
        return t0 + dur

    def _ticks(self, n: int) -> int:
        return int(round(n * (self.config.soft_time_scale if self.soft else 1.0)))

    def _note(self, t: int, note: str) -> None:
        self.log.append((t, self.phase, note))

    def _plan(self, t: int, q: np.ndarray, obs: Observation) -> None:
        c = self.config
        last = self.segments[-1].q1 if self.segments else q
        if self.phase == "touch":
            if not self.segments:
                t = self._add(t, c.touch_start_tick, q, self._q_rest, "settle", lead=1.0)
                qt = self._q_rest.copy()
                for f in FINGERS:  # lower the (almost straight) fingers about their base joints
                    qt[list(FINGER_JOINTS[f][1:])] = c.touch_finger_rad
                t = self._add(t, c.touch_lower_ticks, self._q_rest, qt, "touch", lead=c.touch_lead_rad)
                t = self._add(t, c.touch_hold_ticks, qt, qt, "touch-hold", lead=c.touch_lead_rad)
                if c.thumb_wall_during_drag:
                    self._q_rest[12:16] = c.thumb_pre_rad  # the thumb swings in (tip high) while the fingers lift
                self._add(t, c.touch_lift_ticks, qt, self._q_rest, "lift", lead=1.0)
                return
            self.phase = "align" if self.long else "drag"
            self._note(t, f"touched; yaw {self.yaw:.1f}°, long={self.long}, soft={self.soft}")
        if t >= c.grasp_deadline_tick and self.phase in ("align", "drag"):
            self._note(t, "grasp deadline")
            self.phase = "grasp"
        if self.phase == "align":
            err = self.yaw - 90.0
            if abs(err) <= c.align_tol_deg or self.align_pulls >= c.max_align_pulls:
                self._note(t, f"aligned at yaw {self.yaw:.1f}° after {self.align_pulls} pulls")
                self.phase = "drag"
            else:
                pref = "middle" if abs(err) < c.middle_band_deg else ("index" if err < 0 else "ring")
                if self._plan_pull(t, last, self._finger_order(pref), c.align_pull_length_m):
                    self.align_pulls += 1
                    return
                self._note(t, "no finger reaches behind the far face; dragging")
                self.phase = "drag"
        if self.phase == "drag":
            final = self.drag_pulls_done == c.drag_pulls - 1
            if self.drag_pulls_done < c.drag_pulls and self._plan_pull(t, last, FINGERS, None, final=final):
                self.drag_pulls_done += 1
                return
            self.phase = "grasp"
        if self.phase == "grasp":
            self._plan_grasp(t, last)
            self.phase = "hold"
            return
        # hold: keep the last segment (squeeze) forever
        s = self.segments[-1]
        self.segments.append(_Segment(t, t + 10_000, s.q1, s.q1, s.lead_rad, "hold", s.squeeze))

    @staticmethod
    def _finger_order(pref: str) -> tuple[str, ...]:
        return {"index": ("index", "middle"), "ring": ("ring", "middle"), "middle": ("middle",)}[pref]

    def _hook(self, finger: str, q0: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """(q above the hook, q at the hook, hook point) for ``finger`` or None if not reachable."""
        c = self.config
        tip = self.tip_world(q0, finger)
        ys = [tip[1]]
        # lateral shift toward the object's centre line if the finger's own line misses or is out of reach
        ys += [tip[1] + s * (self.obj_pose[1] - tip[1]) for s in (0.35, 0.7)]
        for y in ys:
            xf = self.far_face_x(y)
            if xf is None:
                continue
            hook = np.array([xf + c.hook_clearance_m, y, self.table_z + c.hook_height_m])
            q_hook, err = self.ik(finger, hook, q0)
            if err > c.max_reach_error_m:
                continue
            above = hook + np.array([0.0, 0.0, max(c.approach_height_m, self._top_z() - hook[2] + 0.012)])
            q_above, _ = self.ik(finger, above, q0)
            return q_above, q_hook, hook
        return None

    def _plan_pull(self, t: int, q_from: np.ndarray, fingers: tuple[str, ...], length_m: float | None,
                   final: bool = False) -> bool:
        c = self.config
        q_rest = self._q_rest.copy()
        q_rest[12:16] = c.thumb_wall_rad if c.thumb_wall_during_drag else q_from[12:16]
        hooks = {}
        for f in fingers:
            h = self._hook(f, q_rest)
            if h is not None:
                hooks[f] = h
                if length_m is not None:
                    break  # an alignment pull uses one finger
        if not hooks:
            return False
        q_above, q_hook = q_rest.copy(), q_rest.copy()
        for f, (qa, qh, _) in hooks.items():
            idx = list(FINGER_JOINTS[f])
            q_above[idx], q_hook[idx] = qa[idx], qh[idx]
        # drag waypoints (IK chain, seeded with the previous one)
        n_way = 4
        ways = []
        qw = q_hook.copy()
        for k in range(1, n_way + 1):
            for f, (_, _, hook) in hooks.items():
                near = float(self._footprint()[:, 0].min())
                x_end = max(c.drag_end_x_m, hook[0] - max(0.0, near - c.object_stop_x_m))
                if length_m is not None:
                    x_end = max(x_end, hook[0] - length_m)
                p = hook.copy()
                p[0] = hook[0] + (x_end - hook[0]) * k / n_way
                qf, _ = self.ik(f, p, qw)
                idx = list(FINGER_JOINTS[f])
                qw[idx] = qf[idx]
            ways.append(qw.copy())
        q_up = qw.copy()
        for f in hooks:
            p = self.tip_world(qw, f) + np.array([0.0, 0.0, 0.03])
            qf, _ = self.ik(f, p, qw)
            idx = list(FINGER_JOINTS[f])
            q_up[idx] = qf[idx]
        self._note(t, f"pull with {'+'.join(hooks)} at yaw {self.yaw:.1f}°")
        t = self._add(t, self._ticks(c.reach_ticks), q_from, q_above, "reach", lead=1.0)
        t = self._add(t, self._ticks(c.lower_ticks), q_above, q_hook, "lower", lead=0.2)
        prev = q_hook
        for w in ways:
            t = self._add(t, self._ticks(c.drag_ticks / n_way), prev, w, "pull")
            prev = w
        self._pull_fingers = tuple(hooks)
        if final:
            return True  # the grasp starts from the hooked pose
        t = self._add(t, self._ticks(c.release_ticks // 2), prev, q_up, "release", lead=1.0)
        self._add(t, self._ticks(c.release_ticks - c.release_ticks // 2), q_up, q_rest, "straighten", lead=1.0)
        return True

    def _plan_grasp(self, t: int, q_from: np.ndarray) -> None:
        """Curl the fingers from where they are toward the palm/thumb and squeeze (leader overshoot)."""
        c = self.config
        q1 = np.array(q_from, dtype=np.float64)
        dx, dz = c.grasp_tip_shift_m
        for f in FINGERS:
            p = self.tip_world(q_from, f) + np.array([dx, 0.0, dz])
            qf, _ = self.ik(f, p, q_from)
            idx = list(FINGER_JOINTS[f])
            q1[idx] = qf[idx]
        q1[12:16] = c.thumb_wall_rad
        q1 = self.spec.clip_joints(q1)
        sq = np.zeros(16)
        for f in FINGERS:
            sq[list(FINGER_JOINTS[f][1:])] = c.grasp_squeeze_rad
        sq[12:16] = c.grasp_thumb_squeeze_rad
        self._note(t, f"grasp at yaw {self.yaw:.1f}°, object x {self.obj_pose[0]:.3f} m")
        qa = q1.copy()
        qa[12:16] = c.thumb_pre_rad if not c.thumb_wall_during_drag else c.thumb_wall_rad
        t = self._add(t, self._ticks(c.grasp_close_ticks), q_from, qa, "close", lead=0.3)
        t = self._add(t, self._ticks(c.thumb_close_ticks), qa, q1, "thumb", lead=0.3)
        self._add(t, 10_000, q1, q1, "hold", squeeze=sq)
