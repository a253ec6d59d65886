"""Replay one trial tick in a PyBullet DIRECT client (no stepping) and take camera images.

Placement (what the trial's ``meta.params`` records, in the layout of ``SimBackend.metadata()``, else
documented defaults):

* hand base pose (world): ``params["hand_base_pos_m"]`` (3,) m + ``params["hand_base_quat_xyzw"]`` (4,).
  Otherwise the ``twin.sim.world.hand_mount`` convention of ``WorldConfig`` (palm down, palm pad centre
  at (0, 0, ``palm_height_m``) above the rest table top at z = 0, pitched by ``hand_pitch_deg``), with
  those two values taken from ``params["world"]`` (the trial's WorldConfig) when present and the
  WorldConfig defaults otherwise (if those values are rejected, ``DEFAULT_HAND_POS_M`` /
  ``DEFAULT_HAND_QUAT_XYZW``, the WorldConfig defaults: 0.105 m, 5 deg). Real trials use the same
  default pose.
* table: top centre ``sim.table_pos_m[t]`` (so a retracting table moves); size
  ``params["table_size_m"]`` (3,) m full extents, else ``DEFAULT_TABLE_SIZE_M``. Real trials: no table.
* object: ``twin.sim.objects.load_object_spec(meta.object)``: rigid -> ``visual_mesh()`` at
  ``sim.object_pose[t]``; soft -> a mesh over ``sim.object_nodes_m[t]`` with ``render_faces()``
  (rebuilt every tick). No spec: rigid -> a neutral box of ``DEFAULT_BOX_SIZE_M`` (or the size of a spec
  whose mesh failed) at the pose; soft ->
  the convex hull of the tick-0 nodes, reused as the triangle list for every tick.

A value of the wrong shape or not finite counts as not recorded.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import pybullet as p

from twin.core.pose import quat_to_matrix
from twin.render.config import CameraConfig
from twin.sim.config import WorldConfig
from twin.sim.objects import load_object_spec, object_file
from twin.sim.world import base_frame_pose, hand_mount
from twin.stdio import redirect_fd

# hand_mount(WorldConfig()): palm down (palm +x = world -z, fingers along +x), pitched 5 deg
DEFAULT_HAND_POS_M = (0.03792990985, 0.0, 0.119750319955)
DEFAULT_HAND_QUAT_XYZW = (0.0, 0.73727733681, 0.0, 0.675590207616)
DEFAULT_TABLE_SIZE_M = (0.50, 0.50, 0.04)
DEFAULT_BOX_SIZE_M = (0.05, 0.05, 0.05)
LIGHT_DIRECTION = (0.4, -0.35, 1.0)
BG_RGB = (235, 235, 235)
TABLE_RGBA = (0.62, 0.52, 0.40, 1.0)
OBJECT_RGBA = (0.25, 0.55, 0.90, 1.0)
SOFT_RGBA = (0.95, 0.45, 0.30, 1.0)


class CameraImage(NamedTuple):
    """rgb (h, w, 3) uint8; depth (h, w) float32 linear metres from the camera plane; matrices (16,)."""

    rgb: np.ndarray
    depth_m: np.ndarray
    view: tuple
    proj: tuple


@dataclass(frozen=True)
class ScenePlacement:
    """World poses of the static parts; ``*_source`` says "params" or "default"."""

    hand_pos_m: tuple[float, float, float]
    hand_quat_xyzw: tuple[float, float, float, float]
    table_size_m: tuple[float, float, float]
    hand_source: str
    table_source: str


def _world_mount(world: Any) -> tuple[tuple, tuple] | None:
    """Pose from ``twin.sim.world.hand_mount`` with ``palm_height_m`` (m) / ``hand_pitch_deg`` (deg) from
    ``world`` (a trial's recorded WorldConfig, ``params["world"]``) where it has them."""
    world = world if isinstance(world, dict) else {}
    over = {}
    for k in ("palm_height_m", "hand_pitch_deg"):
        v = world.get(k)
        if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
            over[k] = float(v)
    try:
        pos, quat = hand_mount(WorldConfig(**over))
    except Exception:  # noqa: BLE001 - another package's API changed: use the built-in default
        return None
    return tuple(float(x) for x in pos), tuple(float(x) for x in quat)


def _vec(v: Any, n: int) -> tuple[float, ...] | None:
    try:
        a = np.asarray(v, float).reshape(-1)
    except (TypeError, ValueError):
        return None
    if a.shape != (n,) or not np.isfinite(a).all():
        return None
    return tuple(float(x) for x in a)


def scene_placement(params: dict) -> ScenePlacement:
    """Hand base pose and table size from a trial's ``meta.params`` (see the module docstring), with defaults."""
    params = params or {}
    pos = _vec(params.get("hand_base_pos_m"), 3)
    quat = _vec(params.get("hand_base_quat_xyzw"), 4)
    src = "params"
    if pos is None:
        mount = _world_mount(params.get("world"))
        pos, quat = mount if mount is not None else (DEFAULT_HAND_POS_M, DEFAULT_HAND_QUAT_XYZW)
        src = "default"
    if quat is None or np.linalg.norm(quat) < 1e-9:
        quat = DEFAULT_HAND_QUAT_XYZW
    table = _vec(params.get("table_size_m"), 3)
    return ScenePlacement(hand_pos_m=tuple(pos), hand_quat_xyzw=tuple(quat), table_size_m=table or DEFAULT_TABLE_SIZE_M,
                          hand_source=src,
                          table_source="params" if table else "default")


def _oriented_hull(points: np.ndarray) -> np.ndarray:
    """Triangles (F, 3) over ``points`` (N, 3): their convex hull, wound outward."""
    from scipy.spatial import ConvexHull  # imported on use: scipy is heavy to load

    hull = ConvexHull(points)
    faces = hull.simplices.copy()
    c = points.mean(axis=0)
    a, b, d = points[faces[:, 0]], points[faces[:, 1]], points[faces[:, 2]]
    n = np.cross(b - a, d - a)
    flip = np.einsum("ij,ij->i", n, (a + b + d) / 3 - c) < 0
    faces[flip] = faces[flip][:, [0, 2, 1]]
    return faces


def load_object_visual(name: str, object_toml: str = "") -> tuple[Any, str | None]:
    """``(ObjectSpec | None, warning | None)`` via ``twin.sim.objects.load_object_spec``: the object file
    text a trial carries (``meta.extra["object_toml"]``, from ``twin collect``/``twin eval`` with an object
    file) if any, else the shipped object ``name``."""
    if not name and not object_toml:
        return None, None
    try:
        if object_toml:
            with object_file(object_toml, name) as path:
                return load_object_spec(path), None
        return load_object_spec(name), None
    except Exception as exc:  # noqa: BLE001 - any failure of another package's loader -> neutral box
        return None, f"object spec {name!r} not loaded ({type(exc).__name__}: {exc}); drawing a neutral shape"


class Scene:
    """The hand (+ table + object) of one trial in its own DIRECT client; ``set_tick`` then ``render``."""

    def __init__(self, trial, hand, *, egl: bool = False, shadows: bool = True) -> None:
        self.p = p
        self.trial = trial
        self.hand = hand
        self.shadows = shadows
        self.warnings: list[str] = []
        self.cid = p.connect(p.DIRECT)
        cid = self.cid
        self.renderer = "tiny"
        self._tmp = None
        self._n_obj = 0
        if egl:
            self._try_egl()
        sim = trial.sim
        self.placement = scene_placement(trial.meta.params or {})
        pl = self.placement
        self.hand_id = p.loadURDF(str(hand.urdf_path), pl.hand_pos_m, pl.hand_quat_xyzw, useFixedBase=True,
                                  physicsClientId=cid)
        names = {p.getJointInfo(self.hand_id, j, physicsClientId=cid)[1].decode(): j
                 for j in range(p.getNumJoints(self.hand_id, physicsClientId=cid))}
        self.joint_index = [names[n] for n in hand.joint_names]
        self.link_index = {p.getJointInfo(self.hand_id, j, physicsClientId=cid)[12].decode(): j
                           for j in range(p.getNumJoints(self.hand_id, physicsClientId=cid))}
        self.table_id = None
        self.object_id = None
        self.object_kind = "none"
        self._soft_faces: np.ndarray | None = None
        if sim is not None:
            half = [s / 2 for s in pl.table_size_m]
            vs = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=TABLE_RGBA, physicsClientId=cid)
            self.table_id = p.createMultiBody(0, -1, vs, [0, 0, 0], physicsClientId=cid)
            self._setup_object()

    # ------------------------------------------------------------------ setup
    def _try_egl(self) -> None:
        p = self.p
        try:
            import pkgutil

            egl = pkgutil.get_loader("eglRenderer")
            plugin = -1
            if egl is not None:
                with redirect_fd(1, 2):  # C writes to stdout (plugin logs) -> stderr
                    plugin = p.loadPlugin(egl.get_filename(), "_eglRendererPlugin", physicsClientId=self.cid)
            if plugin < 0:
                raise RuntimeError("eglRenderer plugin did not load")
            self.renderer = "egl"
        except Exception as exc:  # noqa: BLE001
            self.warnings.append(f"EGL renderer unavailable ({exc}); using the CPU tiny renderer")

    def _setup_object(self) -> None:
        p, cid, sim, meta = self.p, self.cid, self.trial.sim, self.trial.meta
        spec, warn = load_object_visual(meta.object, str((meta.extra or {}).get("object_toml", "")))
        if warn:
            self.warnings.append(warn)
        if sim.object_nodes_m is not None:
            self.object_kind = "soft_hull"
            faces = None
            if spec is not None and getattr(spec, "soft", False):
                try:
                    faces = np.asarray(spec.render_faces(), int).reshape(-1, 3)
                    if faces.size == 0 or faces.max() >= sim.object_nodes_m.shape[1] or faces.min() < 0:
                        raise ValueError(f"render_faces() indices outside the {sim.object_nodes_m.shape[1]} nodes")
                    self.object_kind = "soft_spec"
                except Exception as exc:  # noqa: BLE001
                    self.warnings.append(f"object {meta.object!r}: render_faces() failed ({exc}); using the hull")
                    faces = None
            if faces is None:
                faces = _oriented_hull(np.asarray(sim.object_nodes_m[0], float))
            self._soft_faces = faces
            return
        vs = -1
        if spec is not None:
            try:
                mesh = spec.visual_mesh()
                vs = self._mesh_visual(np.asarray(mesh.vertices, float), np.asarray(mesh.faces, int), OBJECT_RGBA)
                self.object_kind = "spec_mesh"
            except Exception as exc:  # noqa: BLE001
                self.warnings.append(f"object {meta.object!r}: visual mesh failed ({exc}); drawing a neutral box")
                vs = -1
        if vs < 0:
            size = DEFAULT_BOX_SIZE_M  # (3,) m
            if spec is not None and _vec(getattr(spec, "size_m", None), 3) is not None:
                size = _vec(spec.size_m, 3)
            half = [s / 2 for s in size]
            vs = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=OBJECT_RGBA, physicsClientId=cid)
            self.object_kind = "box"
        self.object_id = p.createMultiBody(0, -1, vs, [0, 0, 0], physicsClientId=cid)

    def _mesh_visual(self, vertices: np.ndarray, faces: np.ndarray, rgba) -> int:
        """A visual shape from (V, 3) m vertices and (F, 3) triangles.

        The tiny renderer takes the arrays directly; the EGL plugin only draws meshes it loads from a
        file, so there each mesh goes through a fresh OBJ in a private temporary folder.
        """
        p, cid = self.p, self.cid
        if self.renderer != "egl":
            return p.createVisualShape(p.GEOM_MESH, vertices=vertices.tolist(), indices=faces.reshape(-1).tolist(),
                                       rgbaColor=rgba, physicsClientId=cid)
        import tempfile
        from pathlib import Path

        if self._tmp is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="twin_render_")
        self._n_obj += 1
        path = Path(self._tmp.name) / f"mesh_{self._n_obj}.obj"
        lines = [f"v {x:.7f} {y:.7f} {z:.7f}" for x, y, z in vertices]
        lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
        path.write_text("\n".join(lines) + "\n")
        return p.createVisualShape(p.GEOM_MESH, fileName=str(path), rgbaColor=rgba, physicsClientId=cid)

    # ------------------------------------------------------------------ per tick
    def set_tick(self, t: int) -> None:
        """Pose everything as logged at tick ``t`` (resetJointState; no stepping)."""
        p, cid, tr = self.p, self.cid, self.trial
        q = np.asarray(tr.joint_pos_rad[t], float)
        for j, qj in zip(self.joint_index, q):
            p.resetJointState(self.hand_id, j, float(qj), 0.0, physicsClientId=cid)
        sim = tr.sim
        if sim is None:
            return
        top = np.asarray(sim.table_pos_m[t], float)
        centre = top - np.array([0.0, 0.0, self.placement.table_size_m[2] / 2])
        p.resetBasePositionAndOrientation(self.table_id, centre.tolist(), [0, 0, 0, 1], physicsClientId=cid)
        if self._soft_faces is not None:
            if self.object_id is not None:
                p.removeBody(self.object_id, physicsClientId=cid)
            nodes = np.asarray(sim.object_nodes_m[t], float)
            vs = self._mesh_visual(nodes, self._soft_faces, SOFT_RGBA)
            self.object_id = p.createMultiBody(0, -1, vs, [0, 0, 0], physicsClientId=cid)
        elif self.object_id is not None:
            pose = np.asarray(sim.object_pose[t], float)
            p.resetBasePositionAndOrientation(self.object_id, pose[:3].tolist(), pose[3:].tolist(), physicsClientId=cid)

    def auto_target(self) -> tuple[float, float, float]:
        """Default look-at point: 6 cm along the fingers from the hand base, 4 cm lower (world)."""
        R = quat_to_matrix(self.placement.hand_quat_xyzw)
        pt = np.asarray(self.placement.hand_pos_m) + R @ np.array([0.0, 0.0, 0.06]) + np.array([0.0, 0.0, -0.04])
        return tuple(float(x) for x in pt)

    def render(self, cam: CameraConfig, width: int, height: int) -> CameraImage:
        """One camera image of the current state (CPU tiny renderer, or EGL when loaded)."""
        p, cid = self.p, self.cid
        target = cam.target_m if cam.target_m is not None else self.auto_target()
        view = p.computeViewMatrixFromYawPitchRoll(list(target), cam.distance_m, cam.yaw_deg, cam.pitch_deg,
                                                   cam.roll_deg, 2, physicsClientId=cid)
        proj = p.computeProjectionMatrixFOV(cam.fov_deg, width / height, cam.near_m, cam.far_m, physicsClientId=cid)
        renderer = p.ER_BULLET_HARDWARE_OPENGL if self.renderer == "egl" else p.ER_TINY_RENDERER
        w, h, rgba, depth, _ = p.getCameraImage(width, height, view, proj, renderer=renderer,
                                                shadow=int(self.shadows), lightDirection=list(LIGHT_DIRECTION),
                                                flags=p.ER_NO_SEGMENTATION_MASK, physicsClientId=cid)
        rgba = np.asarray(rgba, np.uint8).reshape(h, w, 4)
        d = np.asarray(depth, np.float32).reshape(h, w)
        n, f = cam.near_m, cam.far_m
        depth_m = (f * n / (f - (f - n) * d)).astype(np.float32)
        rgb = rgba[:, :, :3].copy()
        bg = d >= 0.99999
        rgb[bg] = BG_RGB
        return CameraImage(rgb=rgb, depth_m=depth_m, view=tuple(view), proj=tuple(proj))

    def taxel_world_m(self) -> np.ndarray:
        """(368, 3) world positions of the taxels at the current joint state."""
        p, cid, lay = self.p, self.cid, self.hand.layout
        out = np.zeros((len(lay.link), 3))
        poses: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        for link in np.unique(lay.link):
            link = str(link)
            if link in self.link_index:
                st = p.getLinkState(self.hand_id, self.link_index[link], computeForwardKinematics=True,
                                    physicsClientId=cid)
                pos, orn = st[4], st[5]
            else:  # the base (palm_link): its URDF frame, not the engine's centre-of-mass frame
                pos, orn = base_frame_pose(cid, self.hand_id)
            poses[link] = (np.asarray(pos), quat_to_matrix(orn))
        for link, (pos, R) in poses.items():
            m = lay.link == link
            out[m] = pos + lay.pos_m[m] @ R.T
        return out

    def close(self) -> None:
        try:
            with redirect_fd(1, 2):  # C writes to stdout (plugin logs) -> stderr
                self.p.disconnect(physicsClientId=self.cid)
        except Exception:  # noqa: BLE001 - already gone
            pass
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None


def project_points(points_m: np.ndarray, view: tuple, proj: tuple, width: int, height: int,
                   near_m: float, far_m: float) -> tuple[np.ndarray, np.ndarray]:
    """World points (N, 3) -> pixel xy (N, 2) float and linear depth (N,) m (OpenGL column-major matrices)."""
    V = np.asarray(view, float).reshape(4, 4).T
    P = np.asarray(proj, float).reshape(4, 4).T
    hom = np.c_[points_m, np.ones(len(points_m))]
    eye = hom @ V.T
    clip = eye @ P.T
    w = clip[:, 3:4]
    ndc = clip[:, :3] / np.where(np.abs(w) < 1e-12, 1e-12, w)
    px = np.c_[(ndc[:, 0] + 1) * 0.5 * width, (1 - ndc[:, 1]) * 0.5 * height]
    return px, -eye[:, 2]
