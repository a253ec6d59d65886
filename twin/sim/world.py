"""`World`: the dragging scene in one PyBullet client (hand, lawn table on a prismatic joint, object).

Every pybullet call passes ``physicsClientId``. Joint control is the real hand's host PD law at the
physics rate: tau = (kp (q_des - q) - kd dq) / 1200, clipped to the torque limits, TORQUE_CONTROL.

Deviation (measured, see docs in twin/sim/README.md): with the URDF link inertias (~1e-5 kg m²) the
explicit kd term is unstable at 240 Hz (kd/1200 · dt / I ≫ 2: the fingers chatter with 0.2-0.5 rad
amplitude). Each finger link gets ``armature_kgm2`` (default 3e-3 kg m², a stand-in for the geared
motor's reflected rotor inertia) added to its inertia diagonal; the loop is then well damped.

Soft (FEM) objects: the engine sub-steps each physics step ``WorldConfig.soft_substeps`` times
(``numSubSteps``; the PD torque is held over the sub-steps, so the law still runs at ``physics_hz``).
At one engine step per 1/240 s the sponges blew up when pressed against the lawn. A soft body
that diverges anyway raises :class:`SimulationDiverged` at the end of the control tick.
"""
from __future__ import annotations

import math
import os
import tempfile
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pybullet as p

from twin.core.observation import Contact, PrivilegedState
from twin.core.pose import matrix_to_quat, rotation_about
from twin.hand import HandSpec, load_hand
from twin.hand.spec import PD_DIVISOR
from twin.sim.config import SceneConfig, WorldConfig
from twin.sim.objects import ObjectSpec, load_object_spec
from twin.sim.softmesh import tet_volume, write_vtk
from twin.stdio import redirect_fd

PALM_PAD_LOCAL = np.array([0.018, 0.0, -0.0365])  # palm pad surface centre, palm frame (m)


class SimulationDiverged(RuntimeError):
    """The soft object's FEM nodes became non-finite or left the workspace (the body exploded).

    Attributes: ``object_name``, ``seed``, ``time_s`` (sim time of the check), ``detail``."""

    def __init__(self, object_name: str, seed: int, time_s: float, detail: str) -> None:
        self.object_name, self.seed, self.time_s, self.detail = object_name, seed, time_s, detail
        super().__init__(f"soft object {object_name!r} diverged (seed {seed}, t = {time_s:.4f} s): {detail}")


def start_pose(spec: HandSpec) -> np.ndarray:
    """(16,) rad: the pose the hand starts each trial in: fingers straight, thumb swung away from the
    table, so that no object of the set overlaps the hand at spawn."""
    q = np.zeros(16)
    q[[1, 5, 9]] = -0.1
    q[12:16] = [0.3, 0.0, 0.0, 0.0]
    return spec.clip_joints(q)


class ObjectBody(NamedTuple):
    """The scene's object: pybullet body id, its spec (after randomisation) and whether it is an FEM body."""

    body_id: int
    spec: ObjectSpec
    is_soft: bool


def base_frame_pose(client_id: int, body_id: int, inertial_inverse: tuple | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
    """World pose (position (3,) m, quaternion xyzw (4,)) of a body's base URDF link frame.

    PyBullet reports the base pose of its inertial (centre-of-mass) frame; the URDF link frame is
    that pose times the inverse of the local inertial offset (PyBullet's own transform calls).
    ``inertial_inverse``: that inverse, :func:`base_inertial_inverse` of the body (read if None; a
    caller that asks every sample reads it once)."""
    pos, quat = p.getBasePositionAndOrientation(body_id, physicsClientId=client_id)
    inv_pos, inv_orn = inertial_inverse if inertial_inverse is not None else base_inertial_inverse(client_id, body_id)
    pos, quat = p.multiplyTransforms(pos, quat, inv_pos, inv_orn)
    return np.asarray(pos), np.asarray(quat)


def base_inertial_inverse(client_id: int, body_id: int) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """The inverse (position (3,) m, quaternion xyzw (4,)) of a body's local base inertial frame, as
    PyBullet's ``invertTransform`` gives it (fixed for a loaded body)."""
    local_pos, local_orn = p.getDynamicsInfo(body_id, -1, physicsClientId=client_id)[3:5]
    return p.invertTransform(local_pos, local_orn)


def hand_mount(config: WorldConfig) -> tuple[np.ndarray, np.ndarray]:
    """Palm base pose (position (3,), quaternion xyzw (4,)) for ``config`` (palm down, pitched)."""
    r0 = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])  # columns: palm x, y, z in world
    rot = rotation_about("y", config.hand_pitch_deg) @ r0
    pad = np.array([0.0, 0.0, config.palm_height_m])
    pos = pad - rot @ PALM_PAD_LOCAL
    return pos, matrix_to_quat(rot)


class World:
    """The twin world. See module doc; public attributes are documented in DESIGN-level terms:

    client_id, hand_id, table_id, spec, link_index (hand link name -> pybullet link index,
    palm_link = -1), joint_index (16,), physics_hz, control_hz, substeps_per_tick, time_s,
    object (ObjectBody | None), table_retracted.
    """

    def __init__(self, config: WorldConfig | None = None, spec: HandSpec | None = None) -> None:
        self.config = config or WorldConfig()
        self.config.validate()
        self.spec = spec or load_hand()
        self.physics_hz = float(self.config.physics_hz)
        self.control_hz = float(self.config.control_hz)
        self.substeps_per_tick = int(round(self.physics_hz / self.control_hz))
        self.dt = 1.0 / self.physics_hz
        self.client_id = p.connect(p.GUI if self.config.gui else p.DIRECT)
        self._tmp = tempfile.TemporaryDirectory(prefix="twin_sim_")
        self.hand_id = self.table_id = -1
        self.object: ObjectBody | None = None
        self.link_index: dict[str, int] = {}
        self.joint_index = np.zeros(16, dtype=int)
        self.scene: SceneConfig | None = None
        self._params: dict = {}
        self.start_pose_rad = start_pose(self.spec)
        self.reset()

    # ------------------------------------------------------------------ build
    def reset(self, *, seed: int | None = None, scene: SceneConfig | None = None) -> None:
        """Rebuild the world from scratch (deterministic given seed + scene); seed overrides scene.seed."""
        scene = scene if scene is not None else (self.scene or SceneConfig())
        seed = scene.seed if seed is None else int(seed)
        self.scene, self.seed = scene, seed
        rng = np.random.default_rng(seed)
        obj = load_object_spec(scene.object)
        obj, params = self._randomize(obj, scene, rng)
        cid = self.client_id
        p.resetSimulation(p.RESET_USE_DEFORMABLE_WORLD if obj.soft else 0, physicsClientId=cid)
        p.setGravity(0, 0, -self.config.gravity_m_s2, physicsClientId=cid)
        p.setTimeStep(self.dt, physicsClientId=cid)
        p.setPhysicsEngineParameter(numSolverIterations=self.config.solver_iterations, deterministicOverlappingPairs=1,
                                    physicsClientId=cid)
        # numSubSteps survives resetSimulation: set it on every reset (0 = one engine step per step)
        n_sub = int(self.config.soft_substeps) if obj.soft and self.config.soft_substeps > 1 else 0
        p.setPhysicsEngineParameter(numSubSteps=n_sub, physicsClientId=cid)
        if obj.soft:
            p.setPhysicsEngineParameter(sparseSdfVoxelSize=0.25, physicsClientId=cid)
        self._build_table(params["lawn_friction"])
        self._build_hand()
        self.object = self._build_object(obj, params)
        self._params = params
        self.time_s = 0.0
        self.table_retracted = False
        self._q_des = self.start_pose_rad.copy()
        self._qf = self.start_pose_rad.copy()
        self._dqf = np.zeros(16)
        self._q_prev = self.start_pose_rad.copy()
        self._dq_prev = np.zeros(16)
        self.last_torque_Nm = np.zeros(16)
        self._n_steps = 0

    def _randomize(self, obj: ObjectSpec, scene: SceneConfig, rng: np.random.Generator):
        r = scene.randomization
        u = (lambda lo_hi: float(rng.uniform(*lo_hi))) if r.enabled else (lambda lo_hi: 1.0)
        fs, ms, ks, ls = u(r.friction_scale), u(r.mass_scale), u(r.stiffness_scale), u(r.lawn_friction_scale)
        dyaw = float(rng.uniform(-r.yaw_jitter_deg, r.yaw_jitter_deg)) if r.enabled else 0.0
        dxy = rng.uniform(-r.position_jitter_m, r.position_jitter_m, 2) if r.enabled else np.zeros(2)
        changes = {"friction": obj.friction * fs, "mass_kg": obj.mass_kg * ms}
        if obj.soft and obj.soft_params is not None:
            sp = obj.soft_params
            changes["soft_params"] = type(sp)(**{**sp.__dict__, "mu_Pa": sp.mu_Pa * ks, "lambda_Pa": sp.lambda_Pa * ks})
        obj = ObjectSpec(**{**obj.__dict__, **changes})
        yaw = scene.yaw_deg + dyaw
        xy = np.array([scene.object_distance_m + scene.offset_m[0], scene.offset_m[1]]) + dxy
        params = {"object": obj.name, "category": obj.category, "long": obj.long, "soft": obj.soft, "seed": scene.seed
                  if scene is None else int(self.seed), "yaw_deg_nominal": float(scene.yaw_deg), "yaw_deg": yaw,
                  "position_m": [float(xy[0]), float(xy[1])], "friction": obj.friction, "mass_kg": obj.mass_kg,
                  "friction_scale": fs, "mass_scale": ms, "stiffness_scale": ks if obj.soft else 1.0,
                  "lawn_friction": self.config.lawn_friction * ls, "randomized": bool(r.enabled)}
        if obj.soft and obj.soft_params is not None:
            params.update(mu_Pa=obj.soft_params.mu_Pa, lambda_Pa=obj.soft_params.lambda_Pa)
        return obj, params

    def _build_table(self, friction: float) -> None:
        c, cid = self.config, self.client_id
        half = np.asarray(c.table_size_m) / 2
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half.tolist(), physicsClientId=cid)
        vis = p.createVisualShape(p.GEOM_BOX, halfExtents=half.tolist(), rgbaColor=[0.2, 0.6, 0.2, 1],
                                  physicsClientId=cid)
        # fixed invisible base + one prismatic link (the lawn top) moving along -z
        self.table_id = p.createMultiBody(
            baseMass=0, basePosition=[c.table_center_x_m, 0, 0], linkMasses=[c.table_mass_kg],
            linkCollisionShapeIndices=[col], linkVisualShapeIndices=[vis], linkPositions=[[0, 0, -half[2]]],
            linkOrientations=[[0, 0, 0, 1]], linkInertialFramePositions=[[0, 0, 0]],
            linkInertialFrameOrientations=[[0, 0, 0, 1]], linkParentIndices=[0], linkJointTypes=[p.JOINT_PRISMATIC],
            linkJointAxis=[[0, 0, 1]], useMaximalCoordinates=False, physicsClientId=cid)
        p.changeDynamics(self.table_id, 0, lateralFriction=friction, spinningFriction=0.01, rollingFriction=0.005,
                         contactStiffness=c.lawn_contact_stiffness, contactDamping=c.lawn_contact_damping,
                         physicsClientId=cid)
        self._table_half = half
        self._table_target = 0.0
        p.setJointMotorControl2(self.table_id, 0, p.POSITION_CONTROL, targetPosition=0.0, force=c.retract_force_N * 10,
                                maxVelocity=c.retract_speed_m_s, physicsClientId=cid)

    def _build_hand(self) -> None:
        cid = self.client_id
        pos, quat = hand_mount(self.config)
        flags = p.URDF_USE_SELF_COLLISION | p.URDF_USE_SELF_COLLISION_EXCLUDE_ALL_PARENTS | p.URDF_USE_INERTIA_FROM_FILE
        self.hand_id = p.loadURDF(str(self.spec.urdf_path), pos.tolist(), quat.tolist(), useFixedBase=True,
                                  flags=flags, physicsClientId=cid)
        self.link_index = {"palm_link": -1}
        names = {}
        for j in range(p.getNumJoints(self.hand_id, physicsClientId=cid)):
            info = p.getJointInfo(self.hand_id, j, physicsClientId=cid)
            names[info[1].decode()] = j
            self.link_index[info[12].decode()] = j
            p.setJointMotorControl2(self.hand_id, j, p.VELOCITY_CONTROL, force=0, physicsClientId=cid)
            if info[2] == p.JOINT_REVOLUTE and self.config.armature_kgm2 > 0:
                inertia = np.asarray(p.getDynamicsInfo(self.hand_id, j, physicsClientId=cid)[2])
                p.changeDynamics(self.hand_id, j, localInertiaDiagonal=(inertia + self.config.armature_kgm2).tolist(),
                                 physicsClientId=cid)
            p.changeDynamics(self.hand_id, j, lateralFriction=1.0, physicsClientId=cid)
        self.joint_index = np.array([names[n] for n in self.spec.joint_names], dtype=int)
        for k, j in enumerate(self.joint_index):
            p.resetJointState(self.hand_id, int(j), float(self.start_pose_rad[k]), 0.0, physicsClientId=cid)

    def _vtk_path(self, obj: ObjectSpec) -> Path:
        path = Path(self._tmp.name) / f"{obj.name}_{'x'.join(map(str, obj.soft_params.grid))}.vtk"
        if not path.exists():
            write_vtk(path, obj.tet_mesh())
        return path

    def _build_object(self, obj: ObjectSpec, params: dict) -> ObjectBody:
        cid = self.client_id
        z = obj.rest_bottom_m() + (obj.soft_params.collision_margin_m if obj.soft else 0.0) + 1e-3
        pos = [params["position_m"][0], params["position_m"][1], z]
        quat = p.getQuaternionFromEuler([0, 0, math.radians(params["yaw_deg"])])
        if obj.soft:
            sp = obj.soft_params
            with redirect_fd(1, os.devnull):  # loadSoftBody prints mesh statistics from C
                bid = p.loadSoftBody(str(self._vtk_path(obj)), basePosition=pos, baseOrientation=quat, scale=1.0,
                                 mass=obj.mass_kg, useNeoHookean=1, NeoHookeanMu=sp.mu_Pa, NeoHookeanLambda=sp.lambda_Pa,
                                 NeoHookeanDamping=sp.damping, collisionMargin=sp.collision_margin_m,
                                 useSelfCollision=0, useFaceContact=int(sp.use_face_contact),
                                 frictionCoeff=obj.friction, physicsClientId=cid)
            self._rest_volume = obj.tet_mesh().volume_m3()
            return ObjectBody(bid, obj, True)
        col = self._rigid_collision(obj)
        bid = p.createMultiBody(baseMass=obj.mass_kg, baseCollisionShapeIndex=col, basePosition=pos,
                                baseOrientation=quat, physicsClientId=cid)
        p.changeDynamics(bid, -1, lateralFriction=obj.friction, spinningFriction=obj.spinning_friction,
                         rollingFriction=obj.rolling_friction, physicsClientId=cid)
        self._rest_volume = None
        return ObjectBody(bid, obj, False)

    def _rigid_collision(self, obj: ObjectSpec) -> int:
        cid = self.client_id
        parts = obj.parts if obj.shape == "compound" else [obj]
        types, kw = [], {"halfExtents": [], "radii": [], "lengths": [], "fileNames": [], "meshScales": [],
                         "positions": [], "orients": []}
        for k, part in enumerate(parts):
            size = np.asarray(part.size_m, dtype=float)
            pos = list(getattr(part, "pos_m", (0, 0, 0)))
            orn = [0, 0, 0, 1]
            fname, scale = "", [1, 1, 1]
            if part.shape == "box":
                t = p.GEOM_BOX
            elif part.shape == "sphere":
                t = p.GEOM_SPHERE
            elif part.shape == "cylinder":
                t = p.GEOM_CYLINDER
                if part.axis == "x":
                    orn = list(p.getQuaternionFromEuler([0, math.pi / 2, 0]))
            else:  # ellipsoid -> convex mesh
                import trimesh  # imported on use: trimesh is heavy to load

                t = p.GEOM_MESH
                m = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
                m.apply_scale(size / 2)
                fname = str(Path(self._tmp.name) / f"{obj.name}_part{k}.obj")
                m.export(fname)
            types.append(t)
            kw["halfExtents"].append((size / 2).tolist())
            kw["radii"].append(float(size[1] / 2 if part.shape == "cylinder" and part.axis == "x" else size[0] / 2))
            kw["lengths"].append(float(size[0] if part.axis == "x" else size[2]))
            kw["fileNames"].append(fname)
            kw["meshScales"].append(scale)
            kw["positions"].append(pos)
            kw["orients"].append(orn)
        if len(types) == 1:
            t = types[0]
            if t == p.GEOM_BOX:
                return p.createCollisionShape(t, halfExtents=kw["halfExtents"][0], physicsClientId=cid)
            if t == p.GEOM_SPHERE:
                return p.createCollisionShape(t, radius=kw["radii"][0], physicsClientId=cid)
            if t == p.GEOM_CYLINDER:
                return p.createCollisionShape(t, radius=kw["radii"][0], height=kw["lengths"][0],
                                              collisionFrameOrientation=kw["orients"][0], physicsClientId=cid)
            return p.createCollisionShape(t, fileName=kw["fileNames"][0], physicsClientId=cid)
        return p.createCollisionShapeArray(types, radii=kw["radii"], halfExtents=kw["halfExtents"],
                                           lengths=kw["lengths"], fileNames=kw["fileNames"],
                                           meshScales=kw["meshScales"], collisionFramePositions=kw["positions"],
                                           collisionFrameOrientations=kw["orients"], physicsClientId=cid)

    # ------------------------------------------------------------------ control
    def set_leader_targets(self, q_rad: np.ndarray) -> None:
        """Set the (16,) desired joint angles (rad, spec order), clipped to the joint limits."""
        q = np.asarray(q_rad, dtype=float).reshape(16)
        if not np.isfinite(q).all():
            raise ValueError("leader targets contain NaN/inf")
        self._q_des = self.spec.clip_joints(q)

    def _raw_joint_state(self) -> tuple[np.ndarray, np.ndarray]:
        st = p.getJointStates(self.hand_id, self.joint_index.tolist(), physicsClientId=self.client_id)
        return np.array([s[0] for s in st]), np.array([s[1] for s in st])

    def step_physics(self) -> None:
        """One physics step: PD torque (host law, clipped) with TORQUE_CONTROL, then stepSimulation."""
        q, dq = self._raw_joint_state()
        if self.config.joint_filter:  # allegro_node.cpp: x_f = 0.6 x_f + 0.198 x_prev + 0.198 x
            self._qf = 0.6 * self._qf + 0.198 * self._q_prev + 0.198 * q
            self._dqf = 0.6 * self._dqf + 0.198 * self._dq_prev + 0.198 * dq
            self._q_prev, self._dq_prev = q, dq
            q, dq = self._qf, self._dqf
        tau = (self.spec.kp * (self._q_des - q) - self.spec.kd * dq) / PD_DIVISOR
        tau = np.clip(tau, -self.spec.torque_limit_Nm, self.spec.torque_limit_Nm)
        self.last_torque_Nm = tau
        p.setJointMotorControlArray(self.hand_id, self.joint_index.tolist(), p.TORQUE_CONTROL, forces=tau.tolist(),
                                    physicsClientId=self.client_id)
        p.stepSimulation(physicsClientId=self.client_id)
        self.time_s += self.dt
        self._n_steps += 1
        if self._n_steps % self.substeps_per_tick == 0:
            self.check_divergence()

    def step_control(self) -> None:
        """One control tick = ``substeps_per_tick`` physics steps (12 at 240/20 Hz).

        Raises :class:`SimulationDiverged` if the soft object exploded (checked once per tick)."""
        for _ in range(self.substeps_per_tick):
            self.step_physics()

    def check_divergence(self) -> None:
        """Raise :class:`SimulationDiverged` if the soft object's nodes are non-finite, beyond
        ``divergence_limit_m`` in |x|, |y| or z, or spread over a box side > ``divergence_limit_m``.
        Rigid objects: no check (no-op)."""
        if self.object is None or not self.object.is_soft:
            return
        nodes, lim = self.soft_nodes(), self.config.divergence_limit_m
        detail = ""
        if not np.isfinite(nodes).all():
            detail = "non-finite node coordinates"
        else:
            far = max(np.abs(nodes[:, :2]).max(), nodes[:, 2].max())
            spread = float((nodes.max(axis=0) - nodes.min(axis=0)).max())
            if far > lim:
                detail = f"a node is {far:.3g} m from the workspace centre (limit {lim} m)"
            elif spread > lim:
                detail = f"nodes spread over {spread:.3g} m (limit {lim} m)"
        if detail:
            raise SimulationDiverged(self.object.spec.name, self.seed, self.time_s, detail)

    def joint_state(self) -> tuple[np.ndarray, np.ndarray]:
        """(q (16,) rad, dq (16,) rad/s) in spec order."""
        return self._raw_joint_state()

    # ------------------------------------------------------------------ table
    def retract_table(self, distance_m: float | None = None, speed_m_s: float | None = None) -> None:
        """Start moving the table down by ``distance_m`` at ``speed_m_s``; it moves over the next steps."""
        c = self.config
        d = c.retract_distance_m if distance_m is None else float(distance_m)
        v = c.retract_speed_m_s if speed_m_s is None else float(speed_m_s)
        self._table_target = -abs(d)
        p.setJointMotorControl2(self.table_id, 0, p.POSITION_CONTROL, targetPosition=self._table_target,
                                force=c.retract_force_N, maxVelocity=v, physicsClientId=self.client_id)
        self.table_retracted = True

    def table_position(self) -> np.ndarray:
        """(3,) table top centre, world frame (m)."""
        ls = p.getLinkState(self.table_id, 0, physicsClientId=self.client_id)
        return np.asarray(ls[0]) + np.array([0, 0, self._table_half[2]])

    # ------------------------------------------------------------------ state
    def object_pose(self) -> np.ndarray:
        """(7,) object position m + quaternion xyzw; soft bodies: node centroid + the initial yaw."""
        if self.object is None:
            return np.r_[np.zeros(3), 0, 0, 0, 1.0]
        if self.object.is_soft:
            nodes = self.soft_nodes()
            return np.r_[nodes.mean(axis=0), self._soft_orientation(nodes)]
        pos, orn = p.getBasePositionAndOrientation(self.object.body_id, physicsClientId=self.client_id)
        return np.r_[pos, orn]

    def _soft_orientation(self, nodes: np.ndarray) -> np.ndarray:
        rest = self.object.spec.tet_mesh().nodes
        a, b = rest - rest.mean(0), nodes - nodes.mean(0)
        u, _, vt = np.linalg.svd(b.T @ a)  # Kabsch: best rotation rest -> current
        d = np.sign(np.linalg.det(u @ vt))
        rot = u @ np.diag([1, 1, d]) @ vt
        return matrix_to_quat(rot)

    def soft_nodes(self) -> np.ndarray | None:
        """(N, 3) FEM node positions (m, world frame) in the order of ``ObjectSpec.render_faces()``; None if rigid."""
        if self.object is None or not self.object.is_soft:
            return None
        _, verts = p.getMeshData(self.object.body_id, -1, flags=p.MESH_DATA_SIMULATION_MESH,
                                 physicsClientId=self.client_id)
        return np.asarray(verts, dtype=np.float64)

    def soft_volume_ratio(self) -> float | None:
        """Current tet volume / rest volume of the soft object (None for rigid)."""
        nodes = self.soft_nodes()
        if nodes is None:
            return None
        return tet_volume(nodes, self.object.spec.tet_mesh().tets) / self._rest_volume

    def _link_name(self, idx: int) -> str:
        for n, i in self.link_index.items():
            if i == idx:
                return n
        return str(idx)

    def contacts(self) -> tuple[Contact, ...]:
        """Hand-object contacts. Rigid: engine contact points (normal from object onto hand, force N).
        Soft: FEM nodes within the collision margin of a hand link (the engine reports no usable
        rigid-soft force, so ``normal_force_N`` is NaN)."""
        if self.object is None:
            return ()
        cid = self.client_id
        out = []
        if not self.object.is_soft:
            for c in p.getContactPoints(self.hand_id, self.object.body_id, physicsClientId=cid):
                out.append(Contact(self._link_name(c[3]), np.asarray(c[5]), np.asarray(c[7]), float(c[9])))
            return tuple(out)
        margin = self.object.spec.soft_params.collision_margin_m
        for node, (d, link, pos, normal) in zip(self.soft_nodes(), self._node_distances(margin * 2)):
            if d <= margin:
                out.append(Contact(self._link_name(link), np.asarray(pos), np.asarray(normal), float("nan")))
        return tuple(out)

    def _node_distances(self, max_dist: float) -> list[tuple[float, int, np.ndarray, np.ndarray]]:
        """Per soft node: (signed distance m to the nearest hand link, link, point on hand, normal)."""
        cid = self.client_id
        if not hasattr(self, "_probe") or self._probe_client_epoch != id(self.object):
            self._probe = p.createCollisionShape(p.GEOM_SPHERE, radius=1e-4, physicsClientId=cid)
            self._probe_client_epoch = id(self.object)
        res = []
        for node in self.soft_nodes():
            pts = p.getClosestPoints(self.hand_id, -1, max_dist, collisionShapeB=self._probe,
                                     collisionShapePositionB=node.tolist(), physicsClientId=cid)
            if pts:
                best = min(pts, key=lambda c: c[8])
                res.append((best[8] + 1e-4, best[3], np.asarray(best[5]), -np.asarray(best[7])))
            else:
                res.append((math.inf, -2, node, np.zeros(3)))
        return res

    def penetration_m(self) -> float:
        """Deepest hand-object penetration (m, >= 0) from engine contact distances (rigid) or the
        node-to-hand signed distances (soft)."""
        if self.object is None:
            return 0.0
        if self.object.is_soft:
            d = [r[0] for r in self._node_distances(0.01)]
            return float(max(0.0, -min(d))) if d else 0.0
        pts = p.getClosestPoints(self.hand_id, self.object.body_id, 0.0, physicsClientId=self.client_id)
        return float(max([0.0] + [-c[8] for c in pts]))

    def palm_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """``palm_link`` URDF frame in the world: position (3,) m, quaternion (4,) xyzw."""
        return base_frame_pose(self.client_id, self.hand_id)

    def privileged_state(self) -> PrivilegedState:
        """Ground truth: object pose (7,), table top (3,), soft nodes (N, 3) or None, hand-object
        contacts, the palm pose (7,) and the object's traits (no tactile forces: the sensor adds them)."""
        obj = self.object.spec if self.object else None
        traits = {}
        if obj is not None:
            pos, quat = self.palm_pose()
            traits = dict(palm_pose=np.concatenate([pos, quat]), object_long=bool(obj.long),
                          object_soft=bool(obj.soft), object_size_m=np.asarray(obj.size_m, dtype=np.float64))
        return PrivilegedState(object_name=obj.name if obj else "", object_pose=self.object_pose(),
                               table_pos_m=self.table_position(), object_nodes_m=self.soft_nodes(),
                               contacts=self.contacts(), time_s=self.time_s, table_retracted=self.table_retracted,
                               **traits)

    def scene_params(self) -> dict:
        """The scene as sampled at the last reset (randomised values included), JSON-able."""
        return dict(self._params)

    def state_vector(self) -> np.ndarray:
        """Flat float64 vector of the full dynamic state (joints, object pose/velocity or nodes, table)."""
        q, dq = self._raw_joint_state()
        parts = [q, dq, [self.time_s]]
        if self.object is not None:
            if self.object.is_soft:
                parts.append(self.soft_nodes().ravel())
            else:
                pos, orn = p.getBasePositionAndOrientation(self.object.body_id, physicsClientId=self.client_id)
                lin, ang = p.getBaseVelocity(self.object.body_id, physicsClientId=self.client_id)
                parts += [pos, orn, lin, ang]
        js = p.getJointState(self.table_id, 0, physicsClientId=self.client_id)
        parts.append([js[0], js[1]])
        return np.concatenate([np.asarray(x, dtype=np.float64).ravel() for x in parts])

    # ------------------------------------------------------------------ lifetime
    def close(self) -> None:
        if self.client_id >= 0:
            try:
                p.disconnect(physicsClientId=self.client_id)
            except p.error:
                pass
            self.client_id = -1
        self._tmp.cleanup()

    def __enter__(self) -> "World":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:  # pragma: no cover
        try:
            self.close()
        except Exception:
            pass
