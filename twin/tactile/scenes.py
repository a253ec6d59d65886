"""Small raw-PyBullet scenes for the tactile tests and the ``tactile`` bench section.

They build the hand (fixed base, joints held by stiff position motors) and simple objects
directly on a client, without a ``twin.sim.World``. Every call passes ``physicsClientId``.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pybullet as p

from twin.core.pose import matrix_to_quat, quat_to_matrix
from twin.hand import HandSpec
from twin.sim.world import base_frame_pose


@dataclass(frozen=True)
class HandScene:
    """A hand on a client: ``link_index`` link name -> pybullet link index (palm_link = -1)."""

    client_id: int
    hand_id: int
    link_index: dict[str, int]
    spec: HandSpec


def link_index_map(client_id: int, body_id: int) -> dict[str, int]:
    """Link name -> pybullet link index for ``body_id`` (base = ``palm_link`` = -1)."""
    out = {p.getBodyInfo(body_id, physicsClientId=client_id)[0].decode(): -1}
    for j in range(p.getNumJoints(body_id, physicsClientId=client_id)):
        out[p.getJointInfo(body_id, j, physicsClientId=client_id)[12].decode()] = j
    return out


def make_hand_scene(spec: HandSpec, *, deformable: bool = False, q_rad: np.ndarray | None = None,
                    timestep_s: float = 1.0 / 240.0, gravity: bool = False) -> HandScene:
    """A DIRECT client with the hand at ``q_rad`` (16,) rad (default zeros), held by position motors."""
    cid = p.connect(p.DIRECT)
    if deformable:
        p.resetSimulation(p.RESET_USE_DEFORMABLE_WORLD, physicsClientId=cid)
    p.setTimeStep(timestep_s, physicsClientId=cid)
    p.setGravity(0, 0, -9.81 if gravity else 0.0, physicsClientId=cid)
    hid = p.loadURDF(str(spec.urdf_path), useFixedBase=True, physicsClientId=cid)
    li = link_index_map(cid, hid)
    li["palm_link"] = -1
    q = np.zeros(16) if q_rad is None else np.asarray(q_rad, float)
    set_hand_pose(HandScene(cid, hid, li, spec), q)
    return HandScene(cid, hid, li, spec)


def set_hand_pose(scene: HandScene, q_rad: np.ndarray, force_N: float = 50.0) -> None:
    """Reset the 16 joints to ``q_rad`` and hold them there with stiff position motors."""
    joints = [scene.link_index[f"link_{i}.0"] for i in range(16)]  # joint j drives link j
    for j, q in zip(joints, q_rad):
        p.resetJointState(scene.hand_id, j, float(q), 0.0, physicsClientId=scene.client_id)
    p.setJointMotorControlArray(scene.hand_id, joints, p.POSITION_CONTROL, targetPositions=list(map(float, q_rad)),
                                forces=[force_N] * 16, positionGains=[1.0] * 16, physicsClientId=scene.client_id)


def module_frame(scene: HandScene, module_id: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """World (center (3,) m, normal (3,), shear_x (3,), shear_y (3,)) of one module's taxel grid."""
    lay = scene.spec.layout
    idx = lay.module_indices[module_id]
    link = scene.link_index[str(lay.link[idx[0]])]
    pos, rot = link_pose(scene.client_id, scene.hand_id, link)
    c = rot @ lay.pos_m[idx].mean(axis=0) + pos
    return c, rot @ lay.normal[idx[0]], rot @ lay.shear_x[idx[0]], rot @ lay.shear_y[idx[0]]


def link_pose(client_id: int, body_id: int, link: int) -> tuple[np.ndarray, np.ndarray]:
    """World pose (pos (3,), rot (3, 3)) of a link's URDF frame (link -1 = base link frame, not its COM)."""
    if link == -1:
        pos, orn = base_frame_pose(client_id, body_id)
    else:
        st = p.getLinkState(body_id, link, computeForwardKinematics=1, physicsClientId=client_id)
        pos, orn = st[4], st[5]
    return np.array(pos), quat_to_matrix(orn)


def quat_from_axes(x: np.ndarray, y: np.ndarray, z: np.ndarray) -> tuple[float, float, float, float]:
    """Quaternion (x, y, z, w) of the rotation with columns x, y, z."""
    return tuple(float(v) for v in matrix_to_quat(np.stack([x, y, z], axis=1)))


def make_box(client_id: int, half_extents_m, pos, orn=(0, 0, 0, 1), mass_kg: float = 0.05,
             friction: float = 0.8) -> int:
    """A dynamic box (mass 0 = static)."""
    col = p.createCollisionShape(p.GEOM_BOX, halfExtents=list(map(float, half_extents_m)), physicsClientId=client_id)
    bid = p.createMultiBody(mass_kg, col, basePosition=list(map(float, pos)), baseOrientation=orn,
                            physicsClientId=client_id)
    p.changeDynamics(bid, -1, lateralFriction=friction, physicsClientId=client_id)
    return bid


def make_sphere(client_id: int, radius_m: float, pos, mass_kg: float = 0.02, friction: float = 0.8) -> int:
    """A dynamic sphere."""
    col = p.createCollisionShape(p.GEOM_SPHERE, radius=float(radius_m), physicsClientId=client_id)
    bid = p.createMultiBody(mass_kg, col, basePosition=list(map(float, pos)), physicsClientId=client_id)
    p.changeDynamics(bid, -1, lateralFriction=friction, physicsClientId=client_id)
    return bid


def only_collide_with(scene: HandScene, body_id: int, link_names: list[str]) -> None:
    """Disable collisions between ``body_id`` and every hand link except ``link_names``."""
    keep = {scene.link_index[n] for n in link_names}
    for link in set(scene.link_index.values()):
        p.setCollisionFilterPair(scene.hand_id, body_id, link, -1, int(link in keep),
                                 physicsClientId=scene.client_id)


def write_box_vtk(path: str | Path, size_m, divisions=(6, 6, 4)) -> Path:
    """Write a tetrahedral box (centered at the origin) as legacy ASCII VTK for ``loadSoftBody``.

    Each grid cell is split into 6 tetrahedra (Kuhn triangulation, conforming across cells).
    """
    sx, sy, sz = (float(v) for v in size_m)
    nx, ny, nz = (int(v) for v in divisions)
    xs, ys, zs = (np.linspace(-s / 2, s / 2, n + 1) for s, n in ((sx, nx), (sy, ny), (sz, nz)))
    pts = np.stack(np.meshgrid(xs, ys, zs, indexing="ij"), axis=-1).reshape(-1, 3)

    def vid(i, j, k):
        return (i * (ny + 1) + j) * (nz + 1) + k

    kuhn = [(0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0)]
    tets = []
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                for perm in kuhn:
                    cur = [0, 0, 0]
                    verts = [vid(i, j, k)]
                    for ax in perm:
                        cur[ax] = 1
                        verts.append(vid(i + cur[0], j + cur[1], k + cur[2]))
                    a, b, c, d = (pts[v] for v in verts)
                    if np.dot(np.cross(b - a, c - a), d - a) < 0:
                        verts[2], verts[3] = verts[3], verts[2]
                    tets.append(verts)
    lines = ["# vtk DataFile Version 2.0", "twin box sponge", "ASCII", "DATASET UNSTRUCTURED_GRID",
             f"POINTS {len(pts)} double"]
    lines += [f"{x:.6f} {y:.6f} {z:.6f}" for x, y, z in pts]
    lines.append(f"CELLS {len(tets)} {5 * len(tets)}")
    lines += [f"4 {a} {b} {c} {d}" for a, b, c, d in tets]
    lines.append(f"CELL_TYPES {len(tets)}")
    lines += ["10"] * len(tets)
    path = Path(path)
    path.write_text("\n".join(lines) + "\n")
    return path


def make_sponge(client_id: int, vtk_path: str | Path, pos, orn=(0, 0, 0, 1), mass_kg: float = 0.02,
                young_Pa: float = 3000.0, friction: float = 0.8) -> int:
    """A soft box sponge (Neo-Hookean FEM) from :func:`write_box_vtk`; needs a deformable world."""
    mu = young_Pa / (2 * 1.3)
    lam = young_Pa * 0.3 / (1.3 * 0.4)
    return p.loadSoftBody(str(vtk_path), basePosition=list(map(float, pos)), baseOrientation=orn, scale=1.0,
                          mass=mass_kg, useNeoHookean=1, NeoHookeanMu=mu, NeoHookeanLambda=lam,
                          NeoHookeanDamping=0.01, useSelfCollision=0, frictionCoeff=friction,
                          collisionMargin=0.0005, useFaceContact=1, physicsClientId=client_id)
