"""Small raw-PyBullet scenes for the tactile tests and the ``tactile`` bench section.

They build the hand (fixed base, joints held by stiff position motors) and simple objects
directly on a client, without a ``twin.sim.World``. Every call passes ``physicsClientId``.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pybullet as p

from twin.core.pose import matrix_to_quat, quat_to_matrix
from twin.hand import HandSpec
from twin.sim.world import base_frame_pose
from twin.stdio import redirect_fd
from twin.tactile.field import BodyRef
from twin.tactile.soft import SoftBodyModel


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
                    timestep_s: float = 1.0 / 240.0, gravity: bool = False, soft_substeps: int = 3) -> HandScene:
    """A DIRECT client with the hand at ``q_rad`` (16,) rad (default zeros), held by position motors;
    ``deformable``: a deformable world with the world's FEM settings (``soft_substeps`` engine sub-steps
    per step, as ``WorldConfig.soft_substeps``)."""
    cid = p.connect(p.DIRECT)
    if deformable:  # as the world sets it up (without the SDF voxel size, FEM bodies under load explode)
        p.resetSimulation(p.RESET_USE_DEFORMABLE_WORLD, physicsClientId=cid)
        p.setPhysicsEngineParameter(sparseSdfVoxelSize=0.25, numSubSteps=soft_substeps, numSolverIterations=50,
                                    deterministicOverlappingPairs=1, physicsClientId=cid)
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
                young_Pa: float = 3000.0, friction: float = 0.8) -> tuple[int, SoftBodyModel]:
    """A soft box sponge (Neo-Hookean FEM, Poisson 0.3) from :func:`write_box_vtk`; needs a deformable
    world. Returns its body id and its :class:`SoftBodyModel`."""
    mu = young_Pa / (2 * 1.3)
    lam = young_Pa * 0.3 / (1.3 * 0.4)
    bid = p.loadSoftBody(str(vtk_path), basePosition=list(map(float, pos)), baseOrientation=orn, scale=1.0,
                         mass=mass_kg, useNeoHookean=1, NeoHookeanMu=mu, NeoHookeanLambda=lam,
                         NeoHookeanDamping=0.01, useSelfCollision=0, frictionCoeff=friction,
                         collisionMargin=0.0005, useFaceContact=1, physicsClientId=client_id)
    return bid, SoftBodyModel.from_vtk(vtk_path, mu, lam, mass_kg)


@dataclass
class SoftPress:
    """A soft object pressed onto the palm by a plate on a prismatic joint with a set force (see
    :func:`soft_press_rig`). ``ref``: the object's :class:`BodyRef`; ``normal`` (3,): the palm's outward
    normal (the press acts along ``-normal``)."""

    scene: HandScene
    ref: BodyRef
    indenter_id: int
    normal: np.ndarray
    load_N: float = 0.0

    def set_load(self, load_N: float) -> None:
        """Push the plate towards the palm with ``load_N`` N from the next step on."""
        if not np.isfinite(load_N) or load_N < 0:
            raise ValueError(f"load_N must be a finite force >= 0, got {load_N}")
        self.load_N = float(load_N)

    def step(self, n: int = 1) -> None:
        """``n`` engine steps with the plate's force applied."""
        cid = self.scene.client_id
        for _ in range(n):
            p.setJointMotorControl2(self.indenter_id, 0, p.TORQUE_CONTROL, force=-self.load_N, physicsClientId=cid)
            p.stepSimulation(physicsClientId=cid)


def soft_press_rig(spec: HandSpec, obj, vtk_dir: str | Path, *, refine: int = 1, timestep_s: float = 1.0 / 240.0,
                   soft_substeps: int = 3, plate_mass_kg: float = 0.05) -> SoftPress:
    """A zero-gravity deformable scene: the soft ``obj`` (``twin.sim.objects.ObjectSpec``; its mesh with
    ``refine`` times as many cells per axis) lies on the palm, its thinnest axis along the palm normal,
    under a rigid plate wider than the object on a prismatic joint along the normal (the plate does not
    collide with the hand). Every force on the hand then comes through the object, so at rest the hand
    carries the plate's force. Fingers straight, thumb at its lower limit."""
    from dataclasses import replace

    from twin.sim.softmesh import write_vtk

    if not obj.soft:
        raise ValueError(f"{obj.name}: not a soft object")
    q = np.zeros(16)
    q[12] = 0.263  # the thumb's lower limit, beside the palm
    scene = make_hand_scene(spec, deformable=True, q_rad=q, timestep_s=timestep_s, soft_substeps=soft_substeps)
    cid = scene.client_id
    sp = obj.soft_params
    grid = tuple(int((g - 1) * refine + 1) for g in sp.grid)
    mesh = replace(obj, soft_params=replace(sp, grid=grid)).tet_mesh()  # the world's mesh, refined
    vtk = write_vtk(Path(vtk_dir) / f"{obj.name}_{'x'.join(map(str, grid))}.vtk", mesh)
    lay = spec.layout
    idx = np.flatnonzero(lay.link == "palm_link")
    bp, bo = base_frame_pose(cid, scene.hand_id)
    R = quat_to_matrix(np.asarray(bo))
    c = R @ lay.pos_m[idx].mean(axis=0) + bp
    n = R @ lay.normal[idx].mean(axis=0)
    n /= np.linalg.norm(n)
    sx = R @ lay.shear_x[idx[0]]
    sx -= (sx @ n) * n
    sx /= np.linalg.norm(sx)
    thin = int(np.argmin(obj.size_m))
    a1, a2 = [k for k in range(3) if k != thin]
    axes = np.zeros((3, 3))
    axes[:, thin], axes[:, a1] = n, sx
    axes[:, a2] = np.cross(axes[:, (a2 + 1) % 3], axes[:, (a2 + 2) % 3])  # right-handed
    qo = tuple(matrix_to_quat(axes))
    h = float(obj.size_m[thin])
    pos = c + n * (h / 2 + sp.collision_margin_m + 1e-3)
    with redirect_fd(1, os.devnull):  # loadSoftBody prints mesh statistics from C
        bid = p.loadSoftBody(str(vtk), basePosition=pos.tolist(), baseOrientation=qo, scale=1.0, mass=obj.mass_kg,
                             useNeoHookean=1, NeoHookeanMu=sp.mu_Pa, NeoHookeanLambda=sp.lambda_Pa,
                             NeoHookeanDamping=max(sp.damping, 0.01), collisionMargin=sp.collision_margin_m,
                             useSelfCollision=0, useFaceContact=int(sp.use_face_contact), frictionCoeff=obj.friction,
                             physicsClientId=cid)
    model = SoftBodyModel.from_mesh(mesh.nodes, mesh.tets, sp.mu_Pa, sp.lambda_Pa, obj.mass_kg)
    nodes = np.asarray(p.getMeshData(bid, -1, flags=p.MESH_DATA_SIMULATION_MESH, physicsClientId=cid)[1])
    top = float(((nodes - c) @ n).max())
    half = [float(s) / 2 + 0.01 for s in obj.size_m]
    half[thin] = 0.003
    plate = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=cid)
    axis = [0.0, 0.0, 0.0]
    axis[thin] = 1.0
    base = c + n * (top + 0.003 + sp.collision_margin_m + 5e-4)
    ind = p.createMultiBody(0, -1, basePosition=base.tolist(), baseOrientation=qo,
                            linkMasses=[plate_mass_kg], linkCollisionShapeIndices=[plate], linkVisualShapeIndices=[-1],
                            linkPositions=[[0, 0, 0]], linkOrientations=[[0, 0, 0, 1]],
                            linkInertialFramePositions=[[0, 0, 0]], linkInertialFrameOrientations=[[0, 0, 0, 1]],
                            linkParentIndices=[0], linkJointTypes=[p.JOINT_PRISMATIC], linkJointAxis=[axis],
                            physicsClientId=cid)
    p.setJointMotorControl2(ind, 0, p.VELOCITY_CONTROL, force=0, physicsClientId=cid)
    for link in scene.link_index.values():
        for il in (-1, 0):
            p.setCollisionFilterPair(ind, scene.hand_id, il, link, 0, physicsClientId=cid)
    return SoftPress(scene, BodyRef(bid, True, float(obj.friction), model), ind, n)


def measure_soft_press(spec: HandSpec, obj, vtk_dir: str | Path, loads_N=(1.0, 3.0, 5.0), *, refine: int = 1,
                       samples: int = 60) -> dict[str, np.ndarray]:
    """``obj`` (an ``ObjectSpec``) pressed onto the hand by :func:`soft_press_rig` with each load in turn:
    120 engine steps at rest, then per load 240 steps to settle and ``samples`` field samples 5 steps
    apart. Per load (arrays (len(loads_N),)): the mean and standard deviation of the summed taxel normal
    (``taxels_N``, ``taxels_sd_N``), the mean force the hand receives along the press (``hand_N``) and the
    normal force on its sensored links (``sensored_N``), both from the mesh, the lit taxels (> 0.01 N,
    ``lit``) and the peak taxel (``peak_N``)."""
    from twin.tactile.field import ContactField

    rig = soft_press_rig(spec, obj, vtk_dir, refine=refine)
    sc = rig.scene
    field = ContactField(sc.client_id, sc.hand_id, sc.link_index, spec)
    rig.step(120)
    keys = ("taxels_N", "taxels_sd_N", "hand_N", "sensored_N", "lit", "peak_N")
    out: dict[str, list] = {k: [] for k in keys}
    try:
        for load in loads_N:
            rig.set_load(load)
            rig.step(240)
            rows = []
            for _ in range(samples):
                rig.step(5)
                f = field.compute([rig.ref])
                cf = [c for c in field.soft_contact_forces(rig.ref) if c[0] == sc.hand_id]
                rows.append((f[:, 2].sum(), sum(c[4] @ rig.normal for c in cf),
                             sum(c[4] @ c[3] for c in cf if c[1] in field.link_taxels), (f[:, 2] > 0.01).sum(),
                             f[:, 2].max()))
            r = np.array(rows)
            mean = r.mean(axis=0)
            for k, v in zip(keys, (mean[0], r[:, 0].std(), *mean[1:])):
                out[k].append(float(v))
    finally:
        p.disconnect(physicsClientId=sc.client_id)
    return {k: np.array(v) for k, v in out.items()}
