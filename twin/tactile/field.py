"""Per-taxel 3-axis contact field: normal and shear forces (N) at the 368 uSkin taxels.

Output ``(368, 3) float64`` N in each taxel's frame: x = ``shear_x``, y = ``shear_y``,
z = outward normal, with z = compressive normal load (>= 0) and (x, y) = the tangential force
the object exerts on the skin (an object dragged along +shear_x gives +x).

Models (all vectorised over taxels; the only Python loops run over contact points and contacted
links/bodies). :class:`FieldParams` are read when the field is built:

* **Rigid objects** - the engine's contact forces (``getContactPoints``: normal force and both
  lateral friction forces with their directions) are summed per hand link and distributed over
  that link's taxels by a Winkler (elastic-foundation) skin model: each taxel is a spring of
  ``skin_stiffness_N_per_m``; the object surface (exact signed distance for sphere / box /
  cylinder / capsule / plane collision shapes, a paraboloid around the contact points
  otherwise) sinks into the skin by the depth at which the springs carry the engine's normal
  force; each taxel's spring is its cell (one pitch wide) sampled at ``cell_samples`` x
  ``cell_samples`` points, so a contact patch that grows with the load loads the taxels at its edge
  partly (a flat press is unchanged). The shapes are those of the link that carries them: the base, or for a body whose base
  has none the one link that has (the table's lawn box is link 0, whose pose follows the
  retracting joint). Then a Gaussian skin-spread kernel (``spread_sigma_m``, column-normalised) smooths
  the load over neighbouring taxels. Both steps conserve the force: the taxel normal loads of a
  link sum to the engine's normal force. A flat plate loads all taxels under it evenly; a
  sphere peaks under its pole and decays with distance.
* **Soft objects** (PyBullet reports no usable rigid-soft force) - the force from the body's own
  mesh (:mod:`twin.tactile.soft`): each node's external force is minus its Neo-Hookean elastic
  force (the engine's) minus its weight; the nodes are shared among the body's contact points
  (nearest within ``soft_reach_edges`` mesh edges), and each hand contact's force, split into its
  normal and tangential parts, is pressed into the skin as a Hertz patch (radius from the link's
  normal load, ``fallback_radius_m`` and the object's modulus) over the taxels facing it; the
  tangential part is shared in proportion to the normal load, within the friction cone. Needs the
  body's :class:`~twin.tactile.soft.SoftBodyModel` (``BodyRef.model``).
* **Shear** (rigid) - stick-slip per taxel: a tangential spring (``shear_stiffness_N_per_m``) anchored
  at first contact to the object's material point (in the body's field frame, i.e. the
  frame of its collision shape), plus the distributed
  engine friction; the sum is limited to the friction cone ``mu * normal`` and slipping re-anchors
  the spring. ``mu`` = object friction x the skin link's lateral friction (Bullet's combination
  rule).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
import pybullet as p

from twin.hand import HandSpec
from twin.sim.world import base_frame_pose, base_inertial_inverse
from twin.tactile import kernels
from twin.tactile.soft import SoftBodyModel, hertz_radius_m, hertz_weights, share_nodes

if TYPE_CHECKING:  # annotations only
    from twin.tactile.transducer import Transducer

GEOM_SPHERE, GEOM_BOX, GEOM_CYLINDER, GEOM_MESH, GEOM_PLANE, GEOM_CAPSULE = 2, 3, 4, 5, 6, 7


@dataclass
class FieldParams:
    """Skin mechanics of the contact field (see the module docstring)."""

    skin_stiffness_N_per_m: float = 2000.0  # normal spring of one taxel cell: E A / h of the silicone skin
    #                                         (E ~0.3 MPa, a 4.7 mm cell, h ~3.5 mm: ~1900 N/m)
    shear_stiffness_N_per_m: float = 2000.0  # tangential spring of one taxel cell
    spread_sigma_m: float = 1.5e-3  # Gaussian spread of load over neighbouring taxels (same link); with the
    #                                 transducer's rim, a partial press lights the patch as on real modules
    contact_range_m: float = 4.0e-3  # taxels farther than this from the object surface carry no load
    # rigid: each taxel's Winkler load is averaged over an n x n grid of points across its cell (one
    # pitch wide), so a contact patch that grows with the load loads the taxels at its edge partly;
    # 1: the load at the taxel centre only
    cell_samples: int = 3
    fallback_radius_m: float = 0.01  # surface curvature radius assumed for mesh shapes
    # soft: a mesh node's force goes to its nearest contact point within this many mean mesh edges
    soft_reach_edges: float = 1.0
    soft_min_facing: float = 0.3  # soft: taxels whose normal is within ~73 deg of the contact normal carry its patch
    # soft: the patch radius is the Hertz radius widened by this many mean mesh edges (added in quadrature):
    # a contact point of a coarse mesh stands for the pressure over the faces around it
    soft_patch_edges: float = 0.4
    engine_shear: bool = True  # add the engine's lateral friction (rigid) to the stick-slip spring
    # rigid, with engine_shear: the springs only redistribute the engine's tangential force over a link's
    # taxels (the reading's excess over it is taken off in proportion to the load; the stick-slip state is
    # unchanged), so a press without tangential load reads no net shear, however the object creeps;
    # False: the springs add to the engine's force
    springs_redistribute: bool = True
    min_normal_N: float = 1e-4  # a taxel below this load is out of contact (spring released)

    def validate(self) -> None:
        for name in ("skin_stiffness_N_per_m", "shear_stiffness_N_per_m", "spread_sigma_m", "contact_range_m",
                     "fallback_radius_m", "soft_reach_edges", "soft_patch_edges"):
            if getattr(self, name) <= 0:
                raise ValueError(f"field '{name}' must be > 0")
        if not 1 <= int(self.cell_samples) <= 7 or int(self.cell_samples) != self.cell_samples:
            raise ValueError("field 'cell_samples' must be an integer in 1..7")
        if self.min_normal_N < 0:
            raise ValueError("field 'min_normal_N' must be >= 0")
        if not -1.0 <= self.soft_min_facing <= 1.0:
            raise ValueError("field 'soft_min_facing' must be a cosine in [-1, 1]")


class BodyRef(NamedTuple):
    """An object the skin can touch: its engine id, whether it is a soft (FEM) body, its friction and,
    for a soft body, its :class:`~twin.tactile.soft.SoftBodyModel` (rest mesh and material)."""

    body_id: int
    is_soft: bool = False
    friction: float = 0.5
    model: SoftBodyModel | None = None


class _Shape(NamedTuple):
    geom: int
    dims: np.ndarray
    pos: np.ndarray  # shape frame in the body (COM) frame
    rot: np.ndarray
    at_com: bool = False  # the shape frame is the body frame (pos 0, rot I)


class _RigidStick:
    """A rigid body's row of the field's stacked stick-slip state: ``active`` (368,) bool,
    ``anchor`` (368, 3) m in the body's field frame (views)."""

    def __init__(self, field: "ContactField", row: int):
        self._field, self.row = field, row

    @property
    def active(self) -> np.ndarray:
        return self._field._r_act[self.row, :self._field.n]

    @property
    def anchor(self) -> np.ndarray:
        return self._field._r_anc[self.row, :, :self._field.n].T


def _quat_rot(q) -> np.ndarray:
    """(3, 3) rotation of one quaternion (x, y, z, w)."""
    return np.array(_rot_tuple(q)).reshape(3, 3)


def quat_to_rot(q: np.ndarray) -> np.ndarray:
    """(L, 4) quaternions (x, y, z, w) -> (L, 3, 3) rotation matrices."""
    x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], axis=-1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], axis=-1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=-1)], axis=1)


def _rot_tuple(q) -> tuple[float, ...]:
    """Row-major 3x3 rotation (9,) of one quaternion (x, y, z, w) in plain floats (PyBullet's
    ``getMatrixFromQuaternion``: double precision, three times cheaper than the Python formula of
    :func:`quat_to_rot`; the hot path converts a few poses per sample)."""
    return p.getMatrixFromQuaternion(q)


def _qmul(a, b) -> tuple[float, float, float, float]:
    """Quaternion product ``a b`` (x, y, z, w) in plain floats."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (aw * bx + bw * ax + ay * bz - az * by, aw * by + bw * ay + az * bx - ax * bz,
            aw * bz + bw * az + ax * by - ay * bx, aw * bw - ax * bx - ay * by - az * bz)


def _compose(p1, q1, p2, q2) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Pose product (position (3,), quaternion xyzw) in double precision (PyBullet's
    ``multiplyTransforms`` rounds to float32)."""
    r = _rot_tuple(q1)
    x, y, z = p2
    return ((p1[0] + r[0] * x + r[1] * y + r[2] * z, p1[1] + r[3] * x + r[4] * y + r[5] * z,
             p1[2] + r[6] * x + r[7] * y + r[8] * z), _qmul(q1, q2))


def _norm(v: np.ndarray, axis: int = -1) -> np.ndarray:
    """Euclidean norm over ``axis`` (the coordinate axis, size 3 or 2)."""
    if axis == -1:
        return np.sqrt(np.einsum("...i,...i->...", v, v))
    return np.sqrt(np.square(v).sum(axis=axis))


def _orthonormal(frames: np.ndarray) -> np.ndarray:
    """Taxel frames (n, 3, 3) (columns sx, sy, normal) made exactly orthonormal (the layout's are to
    ~1e-6): the normal normalised, then sx and sy by Gram-Schmidt (directions kept)."""
    nrm = frames[:, :, 2] / np.linalg.norm(frames[:, :, 2], axis=1, keepdims=True)
    sx = frames[:, :, 0] - (frames[:, :, 0] * nrm).sum(1, keepdims=True) * nrm
    sx /= np.linalg.norm(sx, axis=1, keepdims=True)
    sy = frames[:, :, 1] - (frames[:, :, 1] * nrm).sum(1, keepdims=True) * nrm
    sy -= (sy * sx).sum(1, keepdims=True) * sx
    sy /= np.linalg.norm(sy, axis=1, keepdims=True)
    return np.stack([sx, sy, nrm], axis=-1)


def comp_of(v: np.ndarray, j: int, axis: int) -> np.ndarray:
    """Coordinate ``j`` of points with their coordinates along ``axis`` (-1 or -2)."""
    return v[..., j] if axis == -1 else v[..., j, :]


ANALYTIC_GEOMS = frozenset((GEOM_SPHERE, GEOM_BOX, GEOM_CYLINDER, GEOM_CAPSULE, GEOM_PLANE))


def sdf_geom(geom: int, dims: np.ndarray, pts: np.ndarray, axis: int = -1) -> np.ndarray | None:
    """Signed distance (m, < 0 inside) of points given in the shape frame to a PyBullet collision
    primitive; None if it has no exact distance (meshes).

    ``pts``: points with their coordinates along ``axis``: (..., 3) with ``axis=-1``, or (K, 3, W) with
    ``axis=-2`` (K shapes of one kind, W points each). ``dims``: PyBullet's collision dimensions (box:
    full extents m; sphere: radius m; cylinder / capsule: height m, radius m; plane: normal), (D,) for
    one shape or (K, D), one row per shape (``axis=-2`` only). Returns (...,) resp. (K, W) m.
    """
    d = np.asarray(dims, float)
    per = d.ndim == 2  # one row of dims per shape (K, D)

    def comp(j):  # coordinate j of every point: (...,) resp. (K, W)
        return pts[..., j] if axis == -1 else pts[:, j, :]

    def scal(j):  # dimension j, broadcastable against comp()
        return d[:, j, None] if per else d[j]

    def vec(a, b):  # dimensions a..b, broadcastable against pts along the coordinate axis
        if axis == -1:
            return d[a:b]
        return d[:, a:b, None] if per else d[a:b, None]

    if geom == GEOM_SPHERE:
        return _norm(pts, axis) - scal(0)
    if geom == GEOM_BOX:  # (plain ufuncs and one sum: the hot path right after a physics step)
        q = np.abs(pts)
        q -= 0.5 * vec(0, 3)
        inside = np.maximum(np.maximum(comp_of(q, 0, axis), comp_of(q, 1, axis)), comp_of(q, 2, axis))
        np.minimum(inside, 0.0, out=inside)
        np.maximum(q, 0.0, out=q)
        q *= q
        out = q.sum(axis=axis)
        np.sqrt(out, out=out)
        out += inside
        return out
    if geom == GEOM_CYLINDER:
        rad = np.sqrt(np.square(comp(0)) + np.square(comp(1))) - scal(1)
        h = np.abs(comp(2)) - 0.5 * scal(0)
        out = np.sqrt(np.square(np.maximum(rad, 0.0)) + np.square(np.maximum(h, 0.0)))
        return out + np.minimum(np.maximum(rad, h), 0.0)
    if geom == GEOM_CAPSULE:
        z = comp(2)
        dz = z - np.clip(z, -0.5 * scal(0), 0.5 * scal(0))
        return np.sqrt(np.square(comp(0)) + np.square(comp(1)) + np.square(dz)) - scal(1)
    if geom == GEOM_PLANE:
        nrm = vec(0, 3)
        nrm = nrm / np.maximum(_norm(nrm, axis)[..., None] if axis == -1 else _norm(nrm, -2)[:, None], 1e-12)
        return pts @ nrm if axis == -1 else (pts * nrm).sum(axis=-2)
    return None


def _box_sdf(half: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Signed distance (K, W) m of points (K, 3, W) (box frames, coordinate-major) to K boxes of half
    extents ``half`` (K, 3, 1) m: :func:`sdf_geom` for boxes, in the fewest plain array calls."""
    q = np.abs(pts)
    q -= half
    inside = q.max(axis=1)
    np.minimum(inside, 0.0, out=inside)
    np.maximum(q, 0.0, out=q)
    q *= q
    out = q.sum(axis=1)
    np.sqrt(out, out=out)
    out += inside
    return out


def sdf_shape(shape: _Shape, pts: np.ndarray) -> np.ndarray | None:
    """Signed distance (...,) m (< 0 inside) of (..., 3) points in the shape frame; None if not analytic."""
    return sdf_geom(shape.geom, shape.dims, pts)


def shape_link(client_id: int, body_id: int) -> int:
    """The link whose collision shapes are a rigid body's surface: the base (-1) if it has any, else the
    one link that has (the table: a fixed invisible base and its lawn, link 0, on a prismatic joint);
    -1 if none or several links carry shapes."""
    if p.getCollisionShapeData(body_id, -1, physicsClientId=client_id):
        return -1
    carriers = [l for l in range(p.getNumJoints(body_id, physicsClientId=client_id))
                if p.getCollisionShapeData(body_id, l, physicsClientId=client_id)]
    return carriers[0] if len(carriers) == 1 else -1


class _BodyGeom(NamedTuple):
    """A rigid body's collision geometry as the field uses it.

    ``link``: the link whose collision shapes are the body's surface (-1: the base; a body whose base
    has no shape uses the one link that has, e.g. the table's lawn, link 0 on a fixed base). The
    body's *field frame* (SDF, stick-slip anchors) is that link's inertial frame moved by ``frame``
    (position (3,) m, quaternion xyzw (4,)): the shape's own frame when the link carries exactly one
    analytic shape, else None (identity). ``shapes``: the shapes in the field frame; ``analytic``:
    every shape has an exact signed distance (else the paraboloid fallback is used).
    """

    link: int
    frame: tuple | None
    shapes: tuple[_Shape, ...]
    analytic: bool


class _Plan(NamedTuple):
    """Static index data of one set of loaded (body, sensored link) segments (cached per set of
    segment keys and rigid bodies; independent of the state).

    ``key = body * L + slot`` (body: position in the rigid-body list, L sensored links); K segments,
    ascending by key (body-major), laid out padded to the widest one (W taxels): row k, column w.
    The fields from ``W`` to ``fidx3`` are the NumPy reference's (None in a plan built for the compiled
    kernel only, see :meth:`ContactField._plan`).
    """

    keys: tuple[int, ...]  # (K,) segment keys
    seg_links: tuple[int, ...]  # (K,) pybullet link index of each segment (-1: palm)
    seg_body: tuple[int, ...]  # (K,) body position of each segment
    child_links: list[int]  # distinct non-palm links of the segments, ascending (one getLinkStates)
    has_palm: bool
    bodies: tuple[int, ...]  # loaded body positions, ascending
    geoms: dict[int, _BodyGeom]  # body position -> geometry
    W: int
    local4: np.ndarray  # (K, 4, 4 W) homogeneous taxel data in its link frame, column c W + w for column
    #                     c = position (m), ks sx, ks sy (N/m: shear stiffness x shear axes), n of taxel w
    #                     (row 3: 1 on positions, 0 on directions); padding: the link origin with zero
    #                     directions (never faces an object, never sheared)
    valid: np.ndarray  # (K, W) bool, False on padding
    gidx: np.ndarray  # (K, W) server taxel index (368 = a scratch slot on padding)
    distinct: bool  # no two segments share a link (every taxel appears at most once)
    gz: np.ndarray  # (K, W) flat index 3 gidx + 2 (the normal) into a (369, 3) output
    gxy: np.ndarray  # (K, 2, W) flat index 3 gidx + axis (shear x, y) into a (369, 3) output
    kern: np.ndarray  # (K, W, W) N/m per-segment skin-spread kernel x skin stiffness (0 on padding)
    mu: np.ndarray  # (K, W) friction coefficient object x skin link (0 on padding)
    inv_m: np.ndarray  # (W Q,) 1 / (1..W Q) (Winkler: one over the number of loaded cell points, Q per taxel)
    cell: np.ndarray  # (K, W) m cell width of each taxel (0 on padding)
    sdf: tuple  # (k0, k1, geom, dims (k1 - k0, D), box half extents (k1 - k0, 3, 1) m or None) runs of
    #             segments with one analytic shape of one kind (dims per segment), or (k0, k1, -1, body
    #             position, None) for a general body
    fidx: np.ndarray  # (K, W) flat index into the active state (B, 369)
    fidx3: np.ndarray  # (K, 3, W) flat index into the anchor state (B, 3, 369)
    rows: tuple[int, ...]  # stick-state rows of the loaded bodies
    compiled: bool  # every loaded body is one analytic shape: the compiled kernel handles the sample
    # the compiled kernel's arguments (kernels.rigid_field): per segment (K, 7) int64 its body's shape
    # kind, its stick-state row, the pose rows (see _gather) of its body and of its link, its taxel
    # count, its link's column in the field's per-link arrays and its kernel's offset there
    seg: np.ndarray
    frames: np.ndarray  # (R, 8) the static frame each pose row is composed with (column 0: 1 if any)
    kdims: np.ndarray  # (K, 4) the collision dimensions of each segment's body, and its friction
    row_arr: np.ndarray  # (B',) int64 the rows of the loaded bodies


_REFERENCE_FIELDS = ("W", "local4", "valid", "gidx", "distinct", "gz", "gxy", "kern", "mu", "inv_m", "cell", "sdf",
                     "fidx", "fidx3")


class _RigidSample(NamedTuple):
    """One sample's rigid geometry and normal loads (see :meth:`ContactField._rigid_sample`)."""

    plan: _Plan
    a: np.ndarray  # (K, 35) per segment: world B (3, 6) row-major [link rotation | link origin - field
    #                origin (m) | unit contact normal n_c into the object | total engine force F /
    #                (Fn ks) (1/(N/m))], then (5, 3) row-major [field <- world rotation; n_c; F / (Fn ks)],
    #                Fn N, Fn / skin stiffness m
    vb: np.ndarray  # (K, 2, 3) n_c and F / (Fn ks) in each segment's field frame
    X: np.ndarray  # (K, 5, 4 W) laid out as local4: rows 0-2 taxel positions (m) and (scaled) frames in
    #                the field frame; row 3: n_c . column and row 4: F / (Fn ks) . column in the link
    #                frame (the facing cosine on the normals, the engine friction / Fn along ks sx, ks sy)
    fnk: np.ndarray  # (K, W) N normal loads after the skin spread (0 on padding)


_PLAN_CACHE_MAX = 512
_ROW_PAD = 1  # a scratch taxel slot (index 368) behind every state row and output: padding writes land there


class ContactField:
    """The 3-axis contact field of the 368 taxels on a hand in a raw PyBullet client.

    ``link_index``: link name -> pybullet link index (palm_link = -1). ``compute(bodies)`` returns
    ``(368, 3) float64`` N per taxel (x, y shear; z normal) in server order.

    Per sample, all rigid bodies share one pass: one ``getContactPoints`` query summed per (body,
    link) segment (plain Python: a few points); the poses of the links that carry load and of each
    loaded body's field frame gathered in plain floats; two small matmuls put every loaded taxel
    (position and frame) into its body's field frame and give, on the way, each taxel's facing cosine
    and the engine friction along its shear axes; one signed-distance call per run of bodies of one
    shape kind (boxes: the object's and the table's together); one Winkler solve over every loaded
    segment and one stick-slip update over the padded ``(K, W)`` arrays (anchors stay in the field
    frames, the state is gathered and written back by cached flat indices). The static index data is
    cached per set of segments (:class:`_Plan`). Right after a physics step every array call costs a
    few microseconds, so the pass is written as few, plain calls (no per-taxel Python, no einsum on
    the hot path).
    """

    def __init__(self, client_id: int, hand_id: int, link_index: dict[str, int], spec: HandSpec,
                 params: FieldParams | None = None, compiled: bool | None = None):
        self.cid, self.hand, self.spec = client_id, hand_id, spec
        # the compiled kernel for samples whose loaded bodies are analytic shapes (None: where available)
        self.compiled = kernels.enabled() if compiled is None else bool(compiled and kernels.enabled())
        if self.compiled:
            kernels.warm_up()
        self.params = params or FieldParams()
        lay = spec.layout
        self.n = len(lay.link)
        names = sorted(set(map(str, lay.link)), key=lambda s: link_index[s])
        self.links = np.array([link_index[s] for s in names])  # pybullet indices of sensored links (ascending)
        self._slot = {int(l): k for k, l in enumerate(self.links)}
        self.taxel_slot = np.array([self._slot[link_index[str(s)]] for s in lay.link])  # (368,)
        self.link_taxels = {int(l): np.flatnonzero(self.taxel_slot == k) for k, l in enumerate(self.links)}
        self.pos_local = lay.pos_m.copy()
        self.frames_local = _orthonormal(lay.frames)  # (368, 3, 3) columns sx, sy, n
        self.link_friction = {int(l): p.getDynamicsInfo(hand_id, int(l), physicsClientId=client_id)[1]
                              for l in self.links}
        self.taxel_friction = np.array([self.link_friction[int(self.links[s])] for s in self.taxel_slot])
        # skin-spread kernels per link: column-normalised Gaussian over taxel distances (force-conserving)
        self.spread = {}
        for l, idx in self.link_taxels.items():
            d2 = ((self.pos_local[idx, None, :] - self.pos_local[None, idx, :]) ** 2).sum(-1)
            g = np.exp(-d2 / (2 * self.params.spread_sigma_m ** 2))
            g[g < 1e-6] = 0.0
            self.spread[l] = g / g.sum(axis=0, keepdims=True)
        self._shapes: dict[int, _BodyGeom] = {}
        self._stick: dict[int, _RigidStick] = {}  # per rigid body: views of the stacked state
        self._palm_inertial_inverse = base_inertial_inverse(client_id, hand_id)
        self.last_world: tuple[np.ndarray, np.ndarray] | None = None
        self._local_stack = np.ascontiguousarray(
            np.concatenate([self.pos_local[:, :, None], self.frames_local], axis=2))  # (368, 3, 4)
        # link index -> slot (list index = link index + 1, so the palm's -1 maps to entry 0)
        n_lut = max(p.getNumJoints(hand_id, physicsClientId=client_id), int(self.links.max()) + 1) + 1
        lut = np.full(n_lut, -1, dtype=np.int64)
        lut[self.links + 1] = np.arange(len(self.links))
        self._slot_lut = lut.tolist()
        self._slot_lut_arr = lut  # the same, for the soft path's array lookups
        self._slot_idx = [self.link_taxels[int(l)] for l in self.links]  # taxels of each slot
        # the same for the compiled soft path: slot s's taxels at _slot_taxels[_slot_start[s]:_slot_start[s + 1]],
        # its spread matrix (row-major) from _spread_start[s] in _spread_flat
        sizes = np.array([len(i) for i in self._slot_idx], np.int64)
        self._slot_start = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        self._slot_taxels = np.ascontiguousarray(np.concatenate(self._slot_idx), dtype=np.int64)
        self._spread_start = np.concatenate([[0], np.cumsum(sizes ** 2)]).astype(np.int64)
        self._spread_flat = np.ascontiguousarray(np.concatenate(
            [self.spread[int(l)].reshape(-1) for l in self.links]))
        self._slot_arr = np.ascontiguousarray(self.taxel_slot, dtype=np.int64)
        # cell width of each taxel: the distance to its nearest neighbour on the same module
        same = lay.module_id[:, None] == lay.module_id[None, :]
        dist = np.linalg.norm(self.pos_local[:, None] - self.pos_local[None], axis=-1)
        dist = np.where(same & ~np.eye(self.n, dtype=bool), dist, np.inf).min(axis=1)
        self.cell_m = np.where(np.isfinite(dist), dist, np.median(dist[np.isfinite(dist)]))
        q = int(self.params.cell_samples)
        g = (np.arange(q) - (q - 1) / 2) / q  # cell-point offsets, in cell widths
        self._cell_off = np.ascontiguousarray(np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2))
        self._child_links = [int(l) for l in self.links if l >= 0]  # the links are ascending: the palm is slot 0
        # per slot, for the plans: its taxels, its (4, 4, n) homogeneous local block (see _Plan.local4;
        # the shear axes scaled by the shear stiffness), its kernel x skin stiffness, its skin friction
        self._slot_data = []
        for s, idx in enumerate(self._slot_idx):
            blk = np.zeros((4, 4, len(idx)))
            blk[:3] = self._local_stack[idx].transpose(1, 2, 0)
            blk[:3, 1:3] *= self.params.shear_stiffness_N_per_m
            blk[3, 0] = 1.0
            self._slot_data.append((idx, blk, self.spread[int(self.links[s])] * self.params.skin_stiffness_N_per_m,
                                    self.taxel_friction[idx]))
        # the same, link after link, for the compiled kernel (kernels.rigid_field): slot s's columns from
        # _slot_start[s], its transposed kernel from _spread_start[s]
        self._k_slots = (np.ascontiguousarray(np.concatenate([d[1] for d in self._slot_data], axis=2)),
                         np.ascontiguousarray(np.concatenate([d[2].T.reshape(-1) for d in self._slot_data])),
                         np.ascontiguousarray(np.concatenate([d[3] for d in self._slot_data]), dtype=float),
                         np.ascontiguousarray(self.cell_m[self._slot_taxels]), self._slot_taxels)
        self._plans: dict[tuple, dict[tuple[int, ...], _Plan]] = {}  # rigid bodies -> segment keys -> plan
        prm = self.params  # the compiled kernel's parameters (kernels.rigid_field)
        self._kprm = np.array([prm.contact_range_m, prm.min_normal_N, prm.shear_stiffness_N_per_m,
                               prm.skin_stiffness_N_per_m, prm.engine_shear,
                               prm.engine_shear and prm.springs_redistribute], float)
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Forget stick-slip anchors and cached shapes (re-read at the next compute)."""
        self._gravity: np.ndarray | None = None  # read at the first soft sample
        self._stick.clear()
        self._shapes.clear()
        self._plans.clear()  # they hold the stick-state rows
        # the last bodies: (tuple, rigid, soft, their plans, body id -> position in rigid)
        self._split: tuple | None = None
        self._r_rows: dict[int, int] = {}  # rigid body id -> row of the stacked stick-slip state
        self._r_act = np.zeros((4, self.n + _ROW_PAD), bool)  # (B, 369) spring engaged (column 368: scratch)
        self._r_anc = np.zeros((4, 3, self.n + _ROW_PAD))  # (B, 3, 369) anchor, field frame m (coordinate-major)
        self._r_engaged: set[int] = set()  # rows that may have an engaged spring

    # ------------------------------------------------------------------ geometry
    def _link_poses(self, links: list[int]) -> tuple[np.ndarray, np.ndarray]:
        """World link-frame positions (K, 3) m and rotations (K, 3, 3) of the pybullet ``links`` (K,)
        (-1 = palm; repeats allowed), from one ``getLinkStates`` call and one array conversion."""
        pose = {}
        child = sorted({l for l in links if l >= 0})
        if child:
            states = p.getLinkStates(self.hand, child, computeForwardKinematics=1, physicsClientId=self.cid)
            for l, st in zip(child, states):
                pose[l] = st[4] + _rot_tuple(st[5])
        if len(pose) < len(set(links)):  # the palm
            lp, lo = self._palm_pose()
            pose[-1] = tuple(lp) + _rot_tuple(lo)
        a = np.array([pose[l] for l in links])
        return a[:, :3], a[:, 3:].reshape(-1, 3, 3)

    def _palm_pose(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """World pose (position (3,) m, quaternion xyzw (4,)) of the palm's URDF frame: the world's palm pose
        (:func:`twin.sim.world.base_frame_pose`)."""
        pos, orn = base_frame_pose(self.cid, self.hand, self._palm_inertial_inverse)
        return tuple(pos.tolist()), tuple(orn.tolist())

    def taxel_world(self) -> tuple[np.ndarray, np.ndarray]:
        """World taxel positions (368, 3) m and frames (368, 3, 3) (columns sx, sy, n); also in ``last_world``."""
        if self.compiled:  # the link poses as one (L, 7) array, the rest in one compiled call
            child = self._child_links
            rows = [st[4] + st[5] for st in p.getLinkStates(self.hand, child, computeForwardKinematics=1,
                                                             physicsClientId=self.cid)]
            if len(child) < len(self.links):
                lp, lo = self._palm_pose()
                rows.insert(0, tuple(lp) + tuple(lo))
            P, Fr = np.empty((self.n, 3)), np.empty((self.n, 3, 3))
            kernels.taxel_poses(np.array(rows), self._slot_arr, self._local_stack, P, Fr)
            self.last_world = (P, Fr)
            return P, Fr
        pos, rot = self._link_poses(self.links.tolist())
        M = rot[self.taxel_slot] @ self._local_stack  # (368, 3, 4): position, sx, sy, n
        P = M[:, :, 0] + pos[self.taxel_slot]
        Fr = M[:, :, 1:]
        self.last_world = (P, Fr)
        return P, Fr

    def _geom(self, body_id: int) -> _BodyGeom:
        """The body's :class:`_BodyGeom` (cached until :meth:`reset`): its shapes are read from the link
        that carries them (the base, or else the only link with collision shapes)."""
        g = self._shapes.get(body_id)
        if g is not None:
            return g
        link = shape_link(self.cid, body_id)
        data = p.getCollisionShapeData(body_id, link, physicsClientId=self.cid)
        shapes = self._raw_shapes(data)
        analytic = bool(shapes) and all(s.geom in ANALYTIC_GEOMS for s in shapes)
        frame = None
        if analytic and len(shapes) == 1 and not shapes[0].at_com:  # the field frame = the shape frame
            frame = (tuple(map(float, data[0][5])), tuple(map(float, data[0][6])))
            shapes = [_Shape(shapes[0].geom, shapes[0].dims, np.zeros(3), np.eye(3), True)]
        g = self._shapes[body_id] = _BodyGeom(link, frame, tuple(shapes), analytic)
        return g

    @staticmethod
    def _raw_shapes(data) -> list[_Shape]:
        """``getCollisionShapeData`` entries -> shapes in their link's inertial frame."""
        out = []
        for s in data:
            pos, rot = np.array(s[5], float), _quat_rot(s[6])
            out.append(_Shape(int(s[2]), np.array(s[3], float), pos, rot,
                              bool(not pos.any() and np.array_equal(rot, np.eye(3)))))
        return out

    def _shapes_of(self, body_id: int) -> list[_Shape]:
        """The body's collision shapes in the inertial frame of the link that carries them (see
        :meth:`_geom`; the table's box is on its link 0); empty if none is found."""
        g = self._geom(body_id)
        if g.frame is None:
            return list(g.shapes)
        s = g.shapes[0]
        pos, orn = g.frame
        rot = _quat_rot(orn)
        return [_Shape(s.geom, s.dims, np.array(pos), rot, bool(not any(pos) and np.array_equal(rot, np.eye(3))))]

    def _carrier_pose(self, body_id: int) -> tuple[tuple, tuple]:
        """World pose (position (3,) m, quaternion xyzw) of the inertial frame of the body's shape link."""
        link = self._geom(body_id).link
        if link < 0:
            return p.getBasePositionAndOrientation(body_id, physicsClientId=self.cid)
        st = p.getLinkState(body_id, link, computeForwardKinematics=1, physicsClientId=self.cid)
        return st[0], st[1]

    def _body_pose(self, body_id: int) -> tuple[np.ndarray, np.ndarray]:
        """World position (3,) m and rotation (3, 3) of the inertial frame of the link that carries the
        body's collision shapes (the base (COM) frame for an ordinary object; the lawn link of the table)."""
        bp, bo = self._carrier_pose(body_id)
        return np.array(bp), _quat_rot(bo)

    def _sdf(self, body_id: int, pts: np.ndarray, pose: tuple[np.ndarray, np.ndarray] | None = None
             ) -> np.ndarray | None:
        """Signed distance (...,) m of world points (..., 3) to a rigid body's surface (``pose``: the
        body's :meth:`_body_pose`, read if None); None if a shape is not analytic (or none is found)."""
        shapes = self._shapes_of(body_id)
        if not shapes:
            return None
        bp, R = self._body_pose(body_id) if pose is None else pose
        best = None
        for sh in shapes:
            if sh.at_com:
                d = sdf_shape(sh, (pts - bp) @ R)
            else:  # world -> shape frame in one affine map: x_s = (x - bp) R rot - pos rot
                A = R @ sh.rot
                d = sdf_shape(sh, pts @ A - (bp @ A + sh.pos @ sh.rot))
            if d is None:
                return None
            best = d if best is None else np.minimum(best, d)
        return best

    def _nodes(self, body_id: int) -> np.ndarray:
        _, pos = p.getMeshData(body_id, -1, flags=p.MESH_DATA_SIMULATION_MESH, physicsClientId=self.cid)
        return np.asarray(pos, float)

    # ------------------------------------------------------------------ compute
    def compute(self, bodies: list[BodyRef]) -> np.ndarray:
        """(368, 3) float64 N per taxel in its frame (x, y shear; z normal >= 0), all bodies summed.

        Rigid bodies: one contact query for all of them; without load nothing else is computed (an
        idle hand costs one ``getContactPoints``), and taxel poses are computed only for the links
        that carry load. Soft bodies need all 368 taxel poses.
        """
        rigid, soft, got = self._rigid_load(bodies)
        return self._field(rigid, soft, got)

    def sample(self, bodies: list[BodyRef], transducer: Transducer, t_s: float
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One sensor sample at ``t_s`` s: the field of :meth:`compute` (368, 3) N and
        ``transducer.sample(field, t_s)``: counts (368, 3) uint16 and their reading (368, 3) N.

        When the compiled kernels handle both (only analytic rigid bodies carry load and
        ``transducer.kernel_args`` gives the transducer's kernel arguments), the field and the
        transducer run in one compiled call (:func:`kernels.rigid_sample`); the results are the same.
        """
        rigid, soft, got = self._rigid_load(bodies)
        if got is None and not soft:  # nothing touches the skin
            self._release(rigid)
            counts, newtons = transducer.sample_unloaded(t_s)
            return np.zeros((self.n, 3)), counts, newtons
        if got is not None and not soft and self.compiled and got[0].compiled:
            targs = transducer.kernel_args(t_s)
            if targs is not None:
                plan = got[0]
                out, counts, newtons = kernels.rigid_sample(*self._kernel_args(rigid, plan, got[1]), *targs)
                self._r_engaged.update(plan.rows)
                return out, counts, newtons
        out = self._field(rigid, soft, got)
        counts, newtons = transducer.sample(out, t_s)
        return out, counts, newtons

    def _rigid_load(self, bodies: list[BodyRef]) -> tuple[list[BodyRef], list[BodyRef], tuple | None]:
        """The rigid and soft bodies of ``bodies`` and :meth:`_gather` of the rigid ones' contacts (None
        without rigid load)."""
        key = tuple(bodies)
        split = self._split
        if split is None or split[0] != key:  # the bodies changed: split them again
            rigid = [b for b in bodies if not b.is_soft]
            split = self._split = (key, rigid, [b for b in bodies if b.is_soft], self._plans_for(rigid),
                                   {b.body_id: j for j, b in enumerate(rigid)})
        _, rigid, soft, plans, where = split
        return rigid, soft, self._gather(self._query_contacts(rigid), rigid, plans, where) if rigid else None

    def _field(self, rigid: list[BodyRef], soft: list[BodyRef], got: tuple | None) -> np.ndarray:
        """:meth:`compute` from :meth:`_rigid_load`'s results: (368, 3) N."""
        if got is None:
            self._release(rigid)
            out = np.zeros((self.n, 3))
        elif got[0].compiled and self.compiled:
            plan = got[0]
            out = kernels.rigid_field(*self._kernel_args(rigid, plan, got[1]))
            self._r_engaged.update(plan.rows)
        else:
            plan = self._full_plan(got[0], rigid)
            out = self._rigid_pack(rigid, self._rigid_arrays(rigid, plan, *self._segment_rows(plan, got[1]), got[2]))
        if soft:
            P, Fr = self.taxel_world()
            for b in soft:
                out += self._soft_field(b, P, Fr)
        return out

    def _release(self, rigid: list[BodyRef]) -> None:
        """Out of contact: release the stick-slip springs of these rigid bodies."""
        rows = [r for r in (self._r_rows.get(b.body_id) for b in rigid) if r in self._r_engaged]
        if rows:
            self._r_act[rows] = False
            self._r_engaged.difference_update(rows)

    def _query_contacts(self, rigid: list[BodyRef]):
        """The engine's contact points (tuples) of the hand with the ``rigid`` bodies (others may be included)."""
        if len(rigid) == 1:
            return p.getContactPoints(self.hand, rigid[0].body_id, physicsClientId=self.cid)
        return p.getContactPoints(self.hand, physicsClientId=self.cid)  # one query; the hand is body A

    def _rigid_sample(self, cps, rigid: list[BodyRef], plans: dict | None = None,
                      where: dict[int, int] | None = None) -> _RigidSample | None:
        """The loaded segments of this sample and their normal loads (the NumPy reference path); None
        if no sensored link carries load. Arguments as :meth:`_gather`."""
        got = self._gather(cps, rigid, plans, where)
        if got is None:
            return None
        plan = self._full_plan(got[0], rigid)
        return self._rigid_arrays(rigid, plan, *self._segment_rows(plan, got[1]), got[2])

    def _gather(self, cps, rigid: list[BodyRef], plans: dict | None = None, where: dict[int, int] | None = None
                ) -> tuple[_Plan, list, dict[int, list]] | None:
        """The plan of this sample's loaded segments, their pose rows and the contact points per segment
        key; None if no sensored link carries load.

        The pose rows (R lists of 7 floats) are the K segments' summed contacts (total engine force on
        the hand F (3) N, normal force Fn N, summed contact normal on the object (3)), then the raw
        engine poses (position m, quaternion xyzw) of the loaded bodies' shape links (``plan.bodies``
        order), of the loaded hand links (``plan.child_links``) and, if it is loaded, of the palm
        (:meth:`_palm_pose`): one engine query per body and one for the hand links. The contact points (a few per sample)
        are summed per (body, link) segment in plain Python. ``plans``: :meth:`_plans_for` of
        ``rigid``, ``where``: body id -> position in ``rigid`` (both made if None).
        """
        if not cps:
            return None
        if where is None:
            where = {b.body_id: j for j, b in enumerate(rigid)}
        lut, L = self._slot_lut, len(self.links)
        acc: dict[int, list[float]] = {}
        points: dict[int, list] = {}
        for cp in cps:
            j = where.get(cp[2])
            if j is None:
                continue
            s = lut[cp[3] + 1]
            if s < 0:
                continue
            key = j * L + s
            a = acc.get(key)
            if a is None:
                a = acc[key] = [0.0] * 7
                points[key] = []
            fn, nb, f1, d1, f2, d2 = cp[9], cp[7], cp[10], cp[11], cp[12], cp[13]
            # total engine force on the hand (normal + both frictions), normal force, normal on B
            a[0] += fn * nb[0] + f1 * d1[0] + f2 * d2[0]
            a[1] += fn * nb[1] + f1 * d1[1] + f2 * d2[1]
            a[2] += fn * nb[2] + f1 * d1[2] + f2 * d2[2]
            a[3] += fn
            a[4] += nb[0]
            a[5] += nb[1]
            a[6] += nb[2]
            points[key].append(cp[5])
        keys = tuple(sorted(k for k, a in acc.items() if a[3] > 0))
        if not keys:
            return None
        plan = (self._plans_for(rigid) if plans is None else plans).get(keys) or self._plan(keys, rigid)
        cid = self.cid
        rows = [acc[key] for key in keys]
        for j in plan.bodies:
            link = plan.geoms[j].link
            if link < 0:
                pos, orn = p.getBasePositionAndOrientation(rigid[j].body_id, physicsClientId=cid)
            else:
                pos, orn = p.getLinkState(rigid[j].body_id, link, computeForwardKinematics=1, physicsClientId=cid)[:2]
            rows.append(pos + orn)
        if plan.child_links:
            rows += [st[4] + st[5] for st in p.getLinkStates(self.hand, plan.child_links, computeForwardKinematics=1,
                                                             physicsClientId=cid)]
        if plan.has_palm:
            pos, orn = self._palm_pose()
            rows.append(pos + orn)
        return plan, rows, points

    def _segment_rows(self, plan: _Plan, rows: list) -> tuple[np.ndarray, dict]:
        """The NumPy reference's per-segment rows ``a`` (K, 35) (see :class:`_RigidSample`) and the field
        frames per body position (origin (3,) m, field <- world rotation row-major (9,)) from the pose
        rows of :meth:`_gather`, in plain floats (cheaper than array calls at this size)."""
        K, nb = len(plan.keys), len(plan.bodies)
        inv = {}  # body position -> field frame origin (3,) m and field <- world rotation, row-major (9,)
        for r, j in enumerate(plan.bodies):
            pos, orn = rows[K + r][:3], rows[K + r][3:]
            g = plan.geoms[j]
            if g.frame is not None:
                pos, orn = _compose(pos, orn, *g.frame)
            r9 = _rot_tuple(orn)
            inv[j] = (pos, (r9[0], r9[3], r9[6], r9[1], r9[4], r9[7], r9[2], r9[5], r9[8]))
        links = plan.child_links + ([-1] if plan.has_palm else [])  # the palm's pose is its frame's
        lp = {l: (rows[K + nb + r][:3], rows[K + nb + r][3:]) for r, l in enumerate(links)}
        ks, kt = self.params.skin_stiffness_N_per_m, self.params.shear_stiffness_N_per_m
        a = []
        for k, (j, l) in enumerate(zip(plan.seg_body, plan.seg_links)):
            bp, ir = inv[j]
            (px, py, pz), lo = lp[l]
            r = _rot_tuple(lo)
            fx, fy, fz, fn, nx, ny, nz = rows[k]
            c = -1.0 / max(math.sqrt(nx * nx + ny * ny + nz * nz), 1e-12)  # n_c: from the hand into the object
            c2 = 1.0 / (fn * kt)  # F / (Fn ks): times the ks-scaled shear axes gives F . s / Fn
            fx, fy, fz = fx * c2, fy * c2, fz * c2
            nx, ny, nz = nx * c, ny * c, nz * c
            # world B = [link rotation | link origin - field origin | n_c | F / (Fn ks)] (3, 6), then
            # (5, 3) [field <- world rotation; n_c; F / (Fn ks)] (rows 3, 4: B's rotation columns give them
            # in the link frame), Fn, Fn / k
            a.append((r[0], r[1], r[2], px - bp[0], nx, fx, r[3], r[4], r[5], py - bp[1], ny, fy,
                      r[6], r[7], r[8], pz - bp[2], nz, fz, *ir, nx, ny, nz, fx, fy, fz, fn, fn / ks))
        return np.array(a), inv

    def _rigid_arrays(self, rigid: list[BodyRef], plan: _Plan, a: np.ndarray, inv: dict,
                      points: dict[int, list]) -> _RigidSample:
        """NumPy reference: two matmuls give every loaded taxel in its body's field frame, then the loads."""
        K = len(plan.keys)
        M = np.matmul(a[:, 18:33].reshape(K, 5, 3), a[:, :18].reshape(K, 3, 6))  # (K, 5, 6)
        vb = M[:, :3, 4:].transpose(0, 2, 1)  # (K, 2, 3): n_c, F / (Fn ks) in the field frame
        # (K, 5, 4 W): taxel positions and frames in the field frame (rows 0-2); n_c (row 3) and
        # F / (Fn ks) (row 4) dotted with each column in the link frame: the facing cosine on the normal
        # columns, the engine friction along (ks sx, ks sy) on the shear columns
        X = np.matmul(M[:, :, :4], plan.local4)
        return _RigidSample(plan, a, vb, X, self._loads(rigid, plan, a, vb, X, points, inv))

    def _kernel_args(self, rigid: list[BodyRef], plan: _Plan, rows: list) -> tuple:
        """The arguments of :func:`kernels.rigid_field` for the pose rows of :meth:`_gather` (releases the
        springs of the rigid bodies without load)."""
        if len(rigid) > len(plan.bodies):
            self._release([b for j, b in enumerate(rigid) if j not in plan.geoms])
        return (np.array(rows), plan.frames, plan.seg, plan.kdims, *self._k_slots,
                self._cell_off, plan.row_arr, self._kprm, self._r_act, self._r_anc)

    def _plans_for(self, rigid: list[BodyRef]) -> dict[tuple[int, ...], _Plan]:
        """The cache of :class:`_Plan` per segment keys for this list of rigid bodies."""
        plans = self._plans.get(tuple(rigid))
        if plans is None:
            if len(self._plans) >= 64:
                self._plans.clear()
                self._split = None
            plans = self._plans[tuple(rigid)] = {}
        return plans

    def _plan(self, keys: tuple[int, ...], rigid: list[BodyRef], full: bool | None = None) -> _Plan:
        """Build (and cache) the :class:`_Plan` of the loaded segment keys (K,) with these rigid bodies.

        ``full``: also the NumPy reference's arrays (``local4`` ... ``fidx3``); None: where the
        reference path will use them (the compiled kernel reads the field's per-link arrays instead,
        so its plans are a few small arrays)."""
        L = len(self.links)
        seg_slot = [k % L for k in keys]
        seg_body = [k // L for k in keys]
        seg_links = tuple(int(self.links[s]) for s in seg_slot)
        bodies = tuple(sorted(set(seg_body)))
        geoms = {j: self._geom(rigid[j].body_id) for j in bodies}
        compiled = all(geoms[j].analytic and len(geoms[j].shapes) == 1 for j in bodies)
        if full is None:
            full = not (compiled and self.compiled)
        rowmap = {j: self._rigid_row(rigid[j].body_id) for j in bodies}
        # the pose rows of _gather: K contact sums, the bodies, the hand links, the palm
        child_links = sorted({l for l in seg_links if l >= 0})
        has_palm = -1 in seg_links
        K, nb = len(keys), len(bodies)
        kdims = np.zeros((K, 4))
        if compiled:
            for k, j in enumerate(seg_body):
                d = np.asarray(geoms[j].shapes[0].dims, float).ravel()[:3]
                kdims[k, :len(d)] = d
                kdims[k, 3] = rigid[j].friction
        frames = np.zeros((K + nb + len(child_links) + has_palm, 8))
        for r, j in enumerate(bodies):
            if geoms[j].frame is not None:
                frames[K + r] = (1.0, *geoms[j].frame[0], *geoms[j].frame[1])
        link_row = {l: K + nb + r for r, l in enumerate(child_links + [-1])}
        seg = np.array([(geoms[j].shapes[0].geom if compiled else -1, rowmap[j], K + bodies.index(j), link_row[l],
                         len(self._slot_idx[s]), self._slot_start[s], self._spread_start[s])
                        for s, j, l in zip(seg_slot, seg_body, seg_links)], np.int64)
        light = dict(keys=keys, seg_links=seg_links, seg_body=tuple(seg_body), child_links=child_links,
                     has_palm=has_palm, bodies=bodies, geoms=geoms, rows=tuple(rowmap[j] for j in bodies),
                     compiled=compiled, seg=seg, frames=frames, kdims=kdims,
                     row_arr=np.array([rowmap[j] for j in bodies], np.int64))
        plan = _Plan(**light, **(self._plan_arrays(seg_slot, seg_body, bodies, rigid, geoms, rowmap) if full else
                                 dict.fromkeys(_REFERENCE_FIELDS)))
        plans = self._plans_for(rigid)
        if len(plans) >= _PLAN_CACHE_MAX:
            plans.clear()
        plans[keys] = plan
        return plan

    def _full_plan(self, plan: _Plan, rigid: list[BodyRef]) -> _Plan:
        """``plan`` with the NumPy reference's arrays (built and cached in its place if it lacks them)."""
        return plan if plan.local4 is not None else self._plan(plan.keys, rigid, full=True)

    def _plan_arrays(self, seg_slot: list[int], seg_body: list[int], bodies: tuple[int, ...], rigid: list[BodyRef],
                     geoms: dict, rowmap: dict) -> dict:
        """The NumPy reference's fields of :class:`_Plan` (``local4`` ... ``fidx3``)."""
        n1 = self.n + _ROW_PAD
        K, W = len(seg_slot), max(len(self._slot_idx[s]) for s in seg_slot)
        local = np.zeros((K, 4, 4, W))  # [k, coordinate (+ homogeneous), column, taxel]
        local[:, 3, 0, :] = 1.0
        gidx = np.full((K, W), self.n, np.int64)
        kern = np.zeros((K, W, W))
        mu = np.zeros((K, W))
        cell = np.zeros((K, W))
        for k, (s, j) in enumerate(zip(seg_slot, seg_body)):  # once per new set of segments, not per sample
            idx, blk, kr, fr = self._slot_data[s]
            n = len(idx)
            local[k, :, :, :n] = blk
            gidx[k, :n] = idx
            kern[k, :n, :n] = kr
            mu[k, :n] = fr * rigid[j].friction
            cell[k, :n] = self.cell_m[idx]
        valid = gidx < self.n
        seg_row = np.array([rowmap[j] for j in seg_body], np.int64)
        # signed-distance runs: consecutive bodies with one analytic shape of the same kind share a call
        runs: list[list] = []
        bstart = 0
        for j in bodies:
            bend = bstart + seg_body.count(j)
            g = geoms[j]
            if g.analytic and len(g.shapes) == 1:
                gk, dims = g.shapes[0].geom, np.tile(g.shapes[0].dims, (bend - bstart, 1))
                if runs and runs[-1][2] == gk and runs[-1][1] == bstart:
                    runs[-1][1], runs[-1][3] = bend, np.concatenate([runs[-1][3], dims])
                else:
                    runs.append([bstart, bend, gk, dims])
            else:
                runs.append([bstart, bend, -1, j])
            bstart = bend
        return dict(W=W, local4=np.ascontiguousarray(local.reshape(K, 4, 4 * W)), valid=valid, gidx=gidx,
                    distinct=len(set(seg_slot)) == len(seg_slot), gz=3 * gidx + 2,
                    gxy=3 * gidx[:, None, :] + np.arange(2)[None, :, None], kern=kern, mu=mu,
                    inv_m=1.0 / np.arange(1, W * len(self._cell_off) + 1), cell=cell, sdf=tuple(
                        (k0, k1, gk, dims, 0.5 * dims[:, :3, None] if gk == GEOM_BOX else None)
                        for k0, k1, gk, dims in runs),
                    fidx=seg_row[:, None] * n1 + gidx,
                    fidx3=(3 * seg_row[:, None, None] + np.arange(3)[None, :, None]) * n1 + gidx[:, None, :])

    def _loads(self, rigid: list[BodyRef], plan: _Plan, a: np.ndarray, vb: np.ndarray, X: np.ndarray,
               points: dict[int, list], inv: dict) -> np.ndarray:
        """Padded per-segment normal loads (K, W) N after the skin spread (0 on padding).

        ``X`` (K, 3, 4 W): the taxels in their body's field frame (see :class:`_RigidSample`). Per
        segment, the engine's summed normal force is spread over the link's taxels as on a Winkler bed
        (all segments at once), then smoothed by the link's skin kernel (force-conserving).
        """
        prm = self.params
        W, Q = plan.W, len(self._cell_off)
        P = X[:, :3, :W]
        if Q > 1:  # the cell points of every taxel: P + c (ox sx + oy sy), (K, 3, W Q)
            K = len(P)
            S = X[:, :3, W:3 * W] * (1.0 / prm.shear_stiffness_N_per_m)
            cw = plan.cell[:, None, :, None]
            P = (P[..., None] + S[:, :, :W, None] * (cw * self._cell_off[:, 0])
                 + S[:, :, W:, None] * (cw * self._cell_off[:, 1])).reshape(K, 3, W * Q)
        runs = plan.sdf
        if len(runs) == 1 and runs[0][2] == GEOM_BOX:  # boxes only (e.g. a box and the table's box)
            gaps = _box_sdf(runs[0][4], P)
        elif len(runs) == 1 and runs[0][2] >= 0:
            gaps = sdf_geom(runs[0][2], runs[0][3], P, axis=-2)
        else:
            gaps = np.empty((P.shape[0], P.shape[2]))  # (K, W Q)
            for k0, k1, gk, dims, half in runs:
                if gk == GEOM_BOX:
                    gaps[k0:k1] = _box_sdf(half, P[k0:k1])
                elif gk >= 0:
                    gaps[k0:k1] = sdf_geom(gk, dims, P[k0:k1], axis=-2)
                else:
                    gaps[k0:k1] = self._gaps_general(rigid, plan, k0, k1, dims, P[k0:k1], vb, points, inv)
        # only taxels facing the object (padding has a zero normal) within range of the closest one
        facing = X[:, 3, 3 * W:] > 0.2
        gaps = np.where(np.repeat(facing, Q, axis=1) if Q > 1 else facing, gaps, np.inf)
        lim = gaps.min(axis=1, keepdims=True)
        lim += prm.contact_range_m  # a segment facing away: inf, all its gaps stay inf
        gs = np.where(gaps > lim, np.inf, gaps)
        # Winkler: depth d0 with sum k max(0, d0 - g) = Fn (exactly: no rescaling needed). Loading the m
        # smallest gaps needs d0_m = (Fn / k + their sum) / m; every d0_m >= d0 with equality for the
        # true m: d0 = min_m d0_m. The loads k (d0 - g)+ then go through the link's kernel (k folded in).
        d0 = np.cumsum(np.sort(gs, axis=1), axis=1)
        d0 += a[:, 34:35] * Q  # each cell point is a spring of k / Q
        d0 *= plan.inv_m
        depth = d0.min(axis=1, keepdims=True, initial=1e300) - gs  # no facing taxel: 1e300 - inf = -inf
        np.maximum(depth, 0.0, out=depth)
        if Q > 1:  # the taxel's load: k times its cell's mean depth
            depth = depth.reshape(len(depth), W, Q).mean(axis=2)
        return np.matmul(plan.kern, depth[:, :, None])[:, :, 0]

    def _gaps_general(self, rigid: list[BodyRef], plan: _Plan, k0: int, k1: int, j: int, P: np.ndarray,
                      vb: np.ndarray, points: dict[int, list], inv: dict) -> np.ndarray:
        """Gaps (k, W) m of the taxels ``P`` (k, 3, W) (field frame) of segments k0..k1 of body ``j``: the
        minimum over its analytic shapes, or else the paraboloid (radius ``fallback_radius_m``) around
        each contact point of the same segment (the nearest one)."""
        g = plan.geoms[j]
        if g.analytic:
            best = None
            for sh in g.shapes:  # x_s = rot^T (x - pos)
                d = sdf_geom(sh.geom, sh.dims, np.matmul(sh.rot.T, P - sh.pos[:, None]), axis=-2)
                best = d if best is None else np.minimum(best, d)
            return best
        pts = [points[plan.keys[k]] for k in range(k0, k1)]
        bp, ir = inv[j]
        C = (np.array([q for ps in pts for q in ps]) - bp) @ np.array(ir).reshape(3, 3).T  # (C, 3) field frame
        rel = P[:, :, :, None] - C.T[None, :, None, :]  # (k, 3, W, C)
        along = np.einsum("kiwc,ki->kwc", rel, vb[k0:k1, 0])
        par = (np.einsum("kiwc,kiwc->kwc", rel, rel) - along ** 2) / (2 * self.params.fallback_radius_m) - along
        if k1 - k0 > 1:  # only the contact points of the same segment
            seg_of = np.array([k for k, ps in enumerate(pts) for _ in ps])  # (C,) segment of each point
            par = np.where((np.arange(k1 - k0)[:, None] != seg_of)[:, None, :], np.inf, par)
        return par.min(axis=2)

    def _rigid_pack(self, rigid: list[BodyRef], smp: _RigidSample) -> np.ndarray:
        """Normal loads and stick-slip shear of all rigid bodies: (368, 3) N (x, y shear; z normal).

        Vectorised over the padded (K, W) entries in the field frames: the anchors (field frame,
        stacked over bodies, coordinate-major) are gathered by the plan's flat indices; a taxel out of
        contact carries no shear and releases its spring (its anchor is set again at the next first
        contact). The state of every entry is written back (unchanged anchors keep their value).
        """
        prm = self.params
        ks = prm.shear_stiffness_N_per_m
        plan, X, fnk = smp.plan, smp.X, smp.fnk
        K, W = fnk.shape
        if len(rigid) > len(plan.bodies):
            self._release([b for j, b in enumerate(rigid) if j not in plan.geoms])
        rows = list(plan.rows)
        act = self._r_act
        touch = fnk > prm.min_normal_N  # (K, W) in contact
        P, S = X[:, :3, :W], X[:, :3, W:3 * W]  # positions (K, 3, W) m; ks sx then ks sy (K, 3, 2 W) N/m
        S4 = S.reshape(K, 3, 2, W)
        fn_t = np.where(touch, fnk, 0.0)  # no shear outside contact: zero load there makes the cone zero
        prev = act.reshape(-1)[plan.fidx]  # (K, W) spring engaged before this sample
        # (K, 3, W) anchors, field frame; a new contact is anchored at the point under the taxel
        A = np.where(prev[:, None, :], self._r_anc.reshape(-1)[plan.fidx3], P)
        # shear along (sx, sy) (K, 2, W) N: the tangential spring (the frames are orthonormal, so the
        # tangential part of a force has these components; ks is folded into S) plus the engine's
        # friction, distributed like the normal load (plain ufuncs and sums: cheap right after physics)
        u = ((A - P)[:, :, None, :] * S4).sum(axis=1)
        if prm.engine_shear:
            ue = X[:, 4, W:3 * W].reshape(K, 2, W) * fn_t[:, None, :]  # fn F / (Fn ks) . ks s
            u += ue
        mag = u * u
        mag = np.sqrt(mag.sum(axis=1))
        lim = plan.mu * fn_t  # friction cone
        slip = mag > lim
        if slip.any():  # limit to the cone (lim / mag where slipping, else 1); re-anchor so the spring carries the rest
            u *= (lim / np.maximum(mag, lim + 1e-300))[:, None, :]
            spring = (S4 * (u - ue if prm.engine_shear else u)[:, None, :, :]).sum(axis=2)
            spring *= 1.0 / (ks * ks)
            spring += P
            A = np.where(slip[:, None, :], spring, A)
        if prm.engine_shear and prm.springs_redistribute:
            u = self._redistribute(u, ue, S4, fn_t, lim)
        for r in rows:  # engaged exactly where in contact now
            act[r] = False
        act.reshape(-1)[plan.fidx] = touch
        self._r_engaged.update(rows)
        self._r_anc.reshape(-1)[plan.fidx3] = A
        return self._pack(plan, fnk, u)

    def _redistribute(self, u: np.ndarray, ue: np.ndarray, S4: np.ndarray, fn_t: np.ndarray, lim: np.ndarray
                      ) -> np.ndarray:
        """The shear reading (K, 2, W) N of each segment with its net equal to the engine's tangential force:
        the excess of the taxels' summed shear ``u`` over the engine's distributed force ``ue`` (field
        frame vectors; ``S4`` (K, 3, 2, W) the ks-scaled shear axes) is taken off the taxels in proportion
        to their loads ``fn_t`` (K, W) N, then each taxel is held in its friction cone ``lim`` (K, W) N.
        The stick-slip state is not changed."""
        ks = self.params.shear_stiffness_N_per_m
        net = (S4 * (u - ue)[:, None, :, :]).sum(axis=2).sum(axis=2)  # (K, 3) x ks
        tot = fn_t.sum(axis=1, keepdims=True)
        wgt = np.where(tot > 0, fn_t / np.where(tot > 0, tot, 1.0), 0.0) * (1.0 / (ks * ks))  # (K, W)
        u = u - (net[:, :, None, None] * S4).sum(axis=1) * wgt[:, None, :]
        mag = np.sqrt((u * u).sum(axis=1))
        return u * np.where(mag > lim, lim / np.maximum(mag, 1e-300), 1.0)[:, None, :]

    def _rigid_row(self, body_id: int) -> int:
        """Row of a rigid body in the stacked stick-slip state (``_r_act`` (B, 369), ``_r_anc`` (B, 3, 369))."""
        row = self._r_rows.get(body_id)
        if row is None:
            row = self._r_rows[body_id] = len(self._r_rows)
            if row >= len(self._r_act):
                self._r_act = np.concatenate([self._r_act, np.zeros_like(self._r_act)])
                self._r_anc = np.concatenate([self._r_anc, np.zeros_like(self._r_anc)])
            self._stick[body_id] = _RigidStick(self, row)
        return row

    def _pack(self, plan: _Plan, fnk: np.ndarray, shear: np.ndarray | None = None) -> np.ndarray:
        """(368, 3) N from the padded normal loads ``fnk`` (K, W) N and shear ``shear`` (K, 2, W) N (along
        sx, sy), by flat indices; padding lands on a scratch row that is dropped."""
        if plan.distinct:  # no two segments share a link: every taxel appears once
            out = np.zeros(3 * (self.n + _ROW_PAD))
            out[plan.gz] = fnk
            if shear is not None:
                out[plan.gxy] = shear
            return out.reshape(-1, 3)[:self.n]
        # a link touched by several bodies: one accumulating scatter
        idx, w = plan.gz.ravel(), fnk.ravel()
        if shear is not None:
            idx, w = np.concatenate([idx, plan.gxy.ravel()]), np.concatenate([w, shear.ravel()])
        return np.bincount(idx, weights=w, minlength=3 * (self.n + _ROW_PAD)).reshape(-1, 3)[:self.n]

    def _rigid_normal(self, b: BodyRef, cps=None) -> tuple[np.ndarray, np.ndarray]:
        """One rigid body: per-taxel normal load (368,) N and distributed engine force (368, 3) world N,
        by the path of :meth:`compute` (for checks). ``cps``: the body's ``getContactPoints`` (queried if None)."""
        if cps is None:
            cps = p.getContactPoints(self.hand, b.body_id, physicsClientId=self.cid)
        fn, ft = np.zeros(self.n), np.zeros((self.n, 3))
        smp = self._rigid_sample(cps, [b])
        if smp is None:
            return fn, ft
        valid, gv = smp.plan.valid, smp.plan.gidx[smp.plan.valid]
        fn[gv] = smp.fnk[valid]
        if self.params.engine_shear:
            ft[gv] = (smp.fnk[:, :, None] * smp.a[:, None, 30:33])[valid] * self.params.shear_stiffness_N_per_m
        return fn, ft

    def soft_contact_forces(self, b: BodyRef) -> list[tuple[int, int, np.ndarray, np.ndarray, np.ndarray]]:
        """A soft body's contact forces (see :mod:`twin.tactile.soft`): one ``(body, link, position (3,) m,
        normal (3,), force (3,) N)`` per engine contact point of the body; ``position`` on the other body,
        ``normal`` from it towards the soft body, ``force`` the world force on the soft body there."""
        got = self._soft_contacts(b)
        if got is None:
            return []
        body, link, pos, nrm, force = got
        return [(int(body[k]), int(link[k]), pos[k], nrm[k], force[k]) for k in range(len(body))]

    def _soft_contacts(self, b: BodyRef) -> tuple[np.ndarray, ...] | None:
        """:meth:`soft_contact_forces` as arrays: body (C,), link (C,), position (C, 3) m, normal (C, 3),
        force (C, 3) N; None without contacts."""
        got = self._soft_query(b)
        if got is None:
            return None
        body, link, pos, nrm = got
        x = self._soft_nodes(b)
        u = b.model.external_forces(x, self._gravity_m_s2())
        force = share_nodes(x, pos, self.params.soft_reach_edges * b.model.edge_m) @ u  # (C, 3)
        return body, link, pos, nrm, force

    def _soft_query(self, b: BodyRef) -> tuple[np.ndarray, ...] | None:
        """The soft body's engine contact points: body (C,), link (C,) of the other side, position on it
        (C, 3) m, normal towards the soft body (C, 3); None without contacts. A body without a
        :class:`SoftBodyModel` is an error."""
        if b.model is None:
            raise ValueError(f"soft body {b.body_id}: no SoftBodyModel (BodyRef.model) to read its contact forces")
        cps = p.getContactPoints(bodyA=b.body_id, physicsClientId=self.cid)
        if not cps:
            return None
        ids = np.array([(cp[2], cp[4]) for cp in cps], np.int64)
        geo = np.array([cp[6] + cp[7] for cp in cps])  # (C, 6): position on the other body, normal
        return ids[:, 0], ids[:, 1], np.ascontiguousarray(geo[:, :3]), np.ascontiguousarray(geo[:, 3:])

    def _soft_nodes(self, b: BodyRef) -> np.ndarray:
        """The soft body's deformed mesh nodes (M, 3) m, checked against its model's node count."""
        x = self._nodes(b.body_id)
        if len(x) != b.model.n_nodes:
            raise ValueError(f"soft body {b.body_id}: {len(x)} mesh nodes, its SoftBodyModel has {b.model.n_nodes}")
        return x

    def _hand_slots(self, body: np.ndarray, link: np.ndarray) -> np.ndarray:
        """(C,) the sensored slot of each contact's (body, link), -1 where it is not a sensored hand link."""
        lut = self._slot_lut_arr
        slot = np.where(link + 1 < len(lut), lut[np.minimum(link + 1, len(lut) - 1)], -1)
        return np.where(body == self.hand, slot, -1)

    def _gravity_m_s2(self) -> np.ndarray:
        """The world's gravity (3,) m/s^2 (read once, at the first soft sample after :meth:`reset`)."""
        if self._gravity is None:
            prm = p.getPhysicsEngineParameters(physicsClientId=self.cid)
            self._gravity = np.array([prm["gravityAccelerationX"], prm["gravityAccelerationY"],
                                      prm["gravityAccelerationZ"]])
        return self._gravity

    def _soft_field(self, b: BodyRef, P: np.ndarray, Fr: np.ndarray) -> np.ndarray:
        """Soft body: (368, 3) N (x, y shear; z normal) from its contact forces on the hand's sensored links.

        All of the body's hand contacts in one pass: each contact's Hertz weights over the taxels of its
        link (radius from its link's load), normalised per contact; then the skin spread per link. With
        the compiled kernels, one call of :func:`kernels.soft_field` (the same computation), and nothing
        beyond the contact query while the body touches no sensored link."""
        if self.compiled:
            return self._soft_field_compiled(b, P, Fr)
        prm = self.params
        out = np.zeros((self.n, 3))
        got = self._soft_contacts(b)
        if got is None:
            return out
        body, link, pos, nrm, f = got
        fn = (f * nrm).sum(axis=1)
        slot = self._hand_slots(body, link)
        sel = (fn > 0) & (slot >= 0)
        if not sel.any():
            return out
        slot, pos, nrm, fn = slot[sel], pos[sel], nrm[sel], fn[sel]
        ft = f[sel] - fn[:, None] * nrm  # (C, 3) N on the object
        slots, inv = np.unique(slot, return_inverse=True)
        total = np.bincount(inv, fn)  # (L,) N per contacted link
        a = np.hypot(hertz_radius_m(total, prm.fallback_radius_m, b.model.young_Pa, b.model.poisson),
                     prm.soft_patch_edges * b.model.edge_m)[inv]  # (C,) m
        idx = [self._slot_idx[s] for s in slots]
        cat = np.concatenate(idx)
        owner = np.repeat(np.arange(len(slots)), [len(i) for i in idx])  # (n,) link of each taxel
        w = hertz_weights(P[cat], Fr[cat], self.cell_m[cat], self._cell_off, pos, nrm, a, prm.soft_min_facing)
        w *= owner[None, :] == inv[:, None]  # a contact presses only its own link's taxels
        s = w.sum(axis=1, keepdims=True)  # (C, 1); 0: the contact lies where its link has no taxels
        w = np.divide(w, s, out=np.zeros_like(w), where=s > 0)
        load, shear = fn @ w, -(w.T @ ft)  # shear: the force the object exerts on the skin
        k0 = 0
        for s_, i in zip(slots, idx):
            k1 = k0 + len(i)
            g = self.spread[int(self.links[s_])]
            load[k0:k1], shear[k0:k1] = g @ load[k0:k1], g @ shear[k0:k1]
            k0 = k1
        nz = Fr[cat, :, 2]
        shear -= (shear * nz).sum(axis=1, keepdims=True) * nz
        lim = b.friction * self.taxel_friction[cat] * load
        mag = np.linalg.norm(shear, axis=1)
        shear *= np.where(mag > lim, lim / np.maximum(mag, 1e-15), 1.0)[:, None]
        out[cat, 0] = (shear * Fr[cat, :, 0]).sum(axis=1)
        out[cat, 1] = (shear * Fr[cat, :, 1]).sum(axis=1)
        out[cat, 2] = load
        return out

    def _soft_field_compiled(self, b: BodyRef, P: np.ndarray, Fr: np.ndarray) -> np.ndarray:
        """:meth:`_soft_field` through :func:`kernels.soft_field`."""
        got = self._soft_query(b)
        if got is None:
            return np.zeros((self.n, 3))
        body, link, pos, nrm = got
        cslot = self._hand_slots(body, link)
        if not (cslot >= 0).any():
            return np.zeros((self.n, 3))
        x = self._soft_nodes(b)
        model = b.model
        prm = self.params
        mat = np.array([model.mu_Pa, model.lambda_Pa, model.node_mass_kg, *self._gravity_m_s2(),
                        prm.soft_reach_edges * model.edge_m, model.young_Pa, model.poisson, prm.fallback_radius_m,
                        prm.soft_patch_edges * model.edge_m, prm.soft_min_facing, b.friction])
        return kernels.soft_field(x, model.tets, model.dm_inv, model.rest_volume_m3, mat,
                                  pos, nrm, cslot, P, Fr,
                                  self.cell_m, self._cell_off, self._slot_start, self._slot_taxels,
                                  self._spread_flat, self._spread_start, self.taxel_friction)
