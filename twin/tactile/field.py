"""Per-taxel 3-axis contact field: normal and shear forces (N) at the 368 uSkin taxels.

Output ``(368, 3) float64`` N in each taxel's frame: x = ``shear_x``, y = ``shear_y``,
z = outward normal, with z = compressive normal load (>= 0) and (x, y) = the tangential force
the object exerts on the skin (an object dragged along +shear_x gives +x).

Models (all vectorised over taxels; the only Python loops run over contact points and contacted
links/bodies):

* **Rigid objects** - the engine's contact forces (``getContactPoints``: normal force and both
  lateral friction forces with their directions) are summed per hand link and distributed over
  that link's taxels by a Winkler (elastic-foundation) skin model: each taxel is a spring of
  ``skin_stiffness_N_per_m``; the object surface (exact signed distance for sphere / box /
  cylinder / capsule / plane collision shapes, a paraboloid around the contact points
  otherwise) sinks into the skin by the depth at which the springs carry the engine's normal
  force. Then a Gaussian skin-spread kernel (``spread_sigma_m``, column-normalised) smooths
  the load over neighbouring taxels. Both steps conserve the force: the taxel normal loads of a
  link sum to the engine's normal force. A flat plate loads all taxels under it evenly; a
  sphere peaks under its pole and decays with distance.
* **Soft objects** (PyBullet reports no usable rigid-soft force) - indentation from geometry:
  the deformed simulation-mesh nodes (``getMeshData``) are compared with their rest
  configuration (captured at the first call, moved by a weighted Kabsch fit of the far nodes,
  i.e. the object's rigid motion); a taxel's indentation is the Gaussian-weighted outward
  (along its normal) displacement of the nodes near it. Force = indentation x series stiffness
  ``k_skin k_obj / (k_skin + k_obj)`` with ``k_obj = BodyRef.stiffness_N_per_m`` (per taxel).
* **Shear** - stick-slip per taxel: a tangential spring (``shear_stiffness_N_per_m``) anchored
  at first contact to the object's material point (rigid: in the body frame; soft: to the
  nearest mesh node), plus (rigid) the distributed engine friction; the sum is limited to the
  friction cone ``mu * normal`` and slipping re-anchors the spring. ``mu`` = object friction x
  the skin link's lateral friction (Bullet's combination rule).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import pybullet as p

from twin.hand import HandSpec

GEOM_SPHERE, GEOM_BOX, GEOM_CYLINDER, GEOM_MESH, GEOM_PLANE, GEOM_CAPSULE = 2, 3, 4, 5, 6, 7


@dataclass
class FieldParams:
    """Skin mechanics of the contact field (see the module docstring)."""

    skin_stiffness_N_per_m: float = 5000.0  # normal spring of one taxel cell (silicone skin)
    shear_stiffness_N_per_m: float = 2000.0  # tangential spring of one taxel cell
    spread_sigma_m: float = 2.5e-3  # Gaussian spread of load over neighbouring taxels (same link)
    contact_range_m: float = 4.0e-3  # taxels farther than this from the object surface carry no load
    fallback_radius_m: float = 0.01  # surface curvature radius assumed for mesh shapes
    soft_node_radius_m: float = 3.0e-3  # nodes within this distance of a taxel inform its indentation
    soft_margin_m: float = 0.5e-3  # contact margin between soft nodes and the skin (no load)
    engine_shear: bool = True  # add the engine's lateral friction (rigid) to the stick-slip spring
    min_normal_N: float = 1e-4  # a taxel below this load is out of contact (spring released)

    def validate(self) -> None:
        for name in ("skin_stiffness_N_per_m", "shear_stiffness_N_per_m", "spread_sigma_m", "contact_range_m",
                     "fallback_radius_m", "soft_node_radius_m"):
            if getattr(self, name) <= 0:
                raise ValueError(f"field '{name}' must be > 0")
        if self.soft_margin_m < 0 or self.min_normal_N < 0:
            raise ValueError("fields 'soft_margin_m' and 'min_normal_N' must be >= 0")


class BodyRef(NamedTuple):
    """An object the skin can touch. ``stiffness_N_per_m``: object stiffness per taxel cell (soft only)."""

    body_id: int
    is_soft: bool = False
    stiffness_N_per_m: float = float("inf")
    friction: float = 0.5


class _Shape(NamedTuple):
    geom: int
    dims: np.ndarray
    pos: np.ndarray  # shape frame in the body (COM) frame
    rot: np.ndarray
    at_com: bool = False  # the shape frame is the body frame (pos 0, rot I)


class _SoftRest(NamedTuple):
    rest: np.ndarray  # (M, 3) world node positions at capture
    center: np.ndarray


class _Stick:
    """Stick-slip state of one soft body over all taxels."""

    def __init__(self, n: int):
        self.active = np.zeros(n, bool)
        self.anchor = np.zeros((n, 3))  # world offset of the anchor from its mesh node, m
        self.node = np.zeros(n, np.int64)


class _RigidStick:
    """A rigid body's row of the field's stacked stick-slip state: ``active`` (368,), ``anchor`` (368, 3) body m."""

    def __init__(self, field: "ContactField", row: int):
        self._field, self.row = field, row

    @property
    def active(self) -> np.ndarray:
        return self._field._r_active[self.row]

    @property
    def anchor(self) -> np.ndarray:
        return self._field._r_anchor[self.row]


def _quat_rot(q) -> np.ndarray:
    return np.array(p.getMatrixFromQuaternion(q)).reshape(3, 3)


def quat_to_rot(q: np.ndarray) -> np.ndarray:
    """(L, 4) quaternions (x, y, z, w) -> (L, 3, 3) rotation matrices."""
    x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], axis=-1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], axis=-1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=-1)], axis=1)


def _rot_tuple(q) -> tuple[float, ...]:
    """Row-major 3x3 rotation (9,) of one quaternion (x, y, z, w): :func:`quat_to_rot` in plain floats
    (the hot path converts a few link poses per sample; same arithmetic, same result)."""
    x, y, z, w = q
    return (1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
            2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
            2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y))


def _norm(v: np.ndarray) -> np.ndarray:
    """Euclidean norm (...,) over the last axis."""
    return np.sqrt(np.einsum("...i,...i->...", v, v))


def sdf_shape(shape: _Shape, pts: np.ndarray) -> np.ndarray | None:
    """Signed distance (..., ) m (<0 inside) of (..., 3) points in the shape frame; None if not analytic."""
    d = shape.dims
    if shape.geom == GEOM_SPHERE:
        return _norm(pts) - d[0]
    if shape.geom == GEOM_BOX:
        q = np.abs(pts) - d[:3] / 2.0
        inside = np.minimum(np.maximum(np.maximum(q[..., 0], q[..., 1]), q[..., 2]), 0.0)
        return _norm(np.maximum(q, 0.0)) + inside
    if shape.geom == GEOM_CYLINDER:
        q = np.stack([_norm(pts[..., :2]) - d[1], np.abs(pts[..., 2]) - d[0] / 2.0], axis=-1)
        return _norm(np.maximum(q, 0.0)) + np.minimum(np.maximum(q[..., 0], q[..., 1]), 0.0)
    if shape.geom == GEOM_CAPSULE:
        z = np.clip(pts[..., 2], -d[0] / 2.0, d[0] / 2.0)
        return _norm(pts - np.stack([0 * z, 0 * z, z], axis=-1)) - d[1]
    if shape.geom == GEOM_PLANE:
        nrm = d[:3] / max(np.linalg.norm(d[:3]), 1e-12)
        return pts @ nrm
    return None


def winkler_depth(gaps: np.ndarray, force: float, k: float) -> float:
    """Depth d0 with sum(k * max(0, d0 - gaps)) = force (gaps (n,) m, shifted so min = 0)."""
    g = np.sort(gaps)
    m = np.arange(1, len(g) + 1)
    d0 = (force / k + np.cumsum(g)) / m  # depth if the m smallest gaps are loaded
    nxt = np.append(g[1:], np.inf)
    ok = (d0 > g) & (d0 <= nxt)
    return float(d0[np.argmax(ok)] if ok.any() else d0[-1])


def winkler_loads(gaps: np.ndarray, force: float, k: float) -> np.ndarray:
    """Per-taxel loads (n,) N of a Winkler skin pressed by ``force`` N with surface gaps (n,) m."""
    if force <= 0 or len(gaps) == 0:
        return np.zeros_like(gaps)
    g = gaps - gaps.min()
    d0 = winkler_depth(g, force, k)
    load = k * np.maximum(0.0, d0 - g)
    s = load.sum()
    return load * (force / s) if s > 0 else load


def _seg_starts(seg: np.ndarray) -> np.ndarray:
    """Start positions of the runs of equal values in a grouped (sorted) array."""
    starts = np.ones(len(seg), bool)
    starts[1:] = seg[1:] != seg[:-1]
    return np.flatnonzero(starts)


class _Segments(NamedTuple):
    """The hand's contacts with the rigid bodies, summed per loaded (body, sensored link) segment.

    ``key = body * L + slot`` (body: position in the rigid-body list, L sensored links); K loaded
    segments (summed engine normal force > 0), ascending by key (body-major).
    """

    keys: tuple[int, ...]  # (K,) segment keys
    Fn: np.ndarray  # (K,) N summed engine normal force
    Fl_per_Fn: np.ndarray  # (K, 3) total engine force on the link (normal + both frictions, world) / Fn
    n_c: np.ndarray  # (K, 3) unit mean contact normal, from the hand into the object
    points: dict[int, list]  # key -> contact points on the hand (world m), for the paraboloid fallback


class _Layout(NamedTuple):
    """Static index data of one set of loaded segments (cached per set; independent of the state).

    The K segments are laid out padded to the widest one (W taxels): row k, column w.
    """

    seg_links: list[int]  # (K,) pybullet link index of each segment (-1: palm)
    seg_body: list[int]  # (K,) body position of each segment
    local: np.ndarray  # (K, 3, 4 W) taxel position and frame (sx, sy, n) in its link frame, coordinate-major:
    #                    local[k, j, 4 w + c] = coordinate j of column c (position, sx, sy, n); 0 on padding,
    #                    so a padded entry has a zero normal and never faces an object
    valid: np.ndarray  # (K, W) bool, False on padding
    gidx: np.ndarray  # (K, W) server taxel index (0 on padding)
    gidx_valid: np.ndarray  # (V,) gidx[valid]
    gidx3: np.ndarray  # (K, W) 3 gidx + 2: flat index of the normal (z) component in a (368, 3) array
    distinct: bool  # no two segments share a link (then gidx_valid has no repeats)
    kern: np.ndarray  # (K, W, W) per-segment skin-spread kernel (0 on padding)
    friction: np.ndarray  # (K, W) lateral friction of the skin link (0 on padding)
    body_ranges: list[tuple[int, int, int]]  # (body position, first segment, end segment)
    bodies: frozenset[int]  # body positions with a loaded segment
    m: np.ndarray  # (W,) 1..W (Winkler: number of loaded taxels)


_LAYOUT_CACHE_MAX = 4096


def _rowdot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Dot products (...,) over the last axis of two (..., 3) arrays."""
    return np.einsum("...i,...i->...", a, b)


class ContactField:
    """The 3-axis contact field of the 368 taxels on a hand in a raw PyBullet client.

    ``link_index``: link name -> pybullet link index (palm_link = -1). ``compute(bodies)`` returns
    ``(368, 3) float64`` N per taxel (x, y shear; z normal) in server order.

    Per sample, all rigid bodies share one pass: one ``getContactPoints`` query summed per (body,
    link) segment, link poses only for the links that carry load, one Winkler solve over every
    loaded segment (padded ``(K, W)`` arrays whose index data is cached per set of segments) and one
    vectorised stick-slip update over every (taxel, body) pair in contact.
    """

    def __init__(self, client_id: int, hand_id: int, link_index: dict[str, int], spec: HandSpec,
                 params: FieldParams | None = None):
        self.cid, self.hand, self.spec = client_id, hand_id, spec
        self.params = params or FieldParams()
        lay = spec.layout
        self.n = len(lay.link)
        names = sorted(set(map(str, lay.link)), key=lambda s: link_index[s])
        self.links = np.array([link_index[s] for s in names])  # pybullet indices of sensored links (ascending)
        self._slot = {int(l): k for k, l in enumerate(self.links)}
        self.taxel_slot = np.array([self._slot[link_index[str(s)]] for s in lay.link])  # (368,)
        self.link_taxels = {int(l): np.flatnonzero(self.taxel_slot == k) for k, l in enumerate(self.links)}
        self.pos_local = lay.pos_m.copy()
        self.frames_local = lay.frames  # (368, 3, 3) columns sx, sy, n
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
        self._shapes: dict[int, list[_Shape]] = {}
        self._soft_rest: dict[int, _SoftRest] = {}
        self._stick: dict[int, _Stick | _RigidStick] = {}  # per body (rigid: views of the stacked state)
        self._palm_inertial = p.invertTransform(*p.getDynamicsInfo(hand_id, -1, physicsClientId=client_id)[3:5])
        self.last_world: tuple[np.ndarray, np.ndarray] | None = None
        self._local_stack = np.ascontiguousarray(
            np.concatenate([self.pos_local[:, :, None], self.frames_local], axis=2))  # (368, 3, 4)
        # link index -> slot (list index = link index + 1, so the palm's -1 maps to entry 0)
        n_lut = max(p.getNumJoints(hand_id, physicsClientId=client_id), int(self.links.max()) + 1) + 1
        lut = np.full(n_lut, -1, dtype=np.int64)
        lut[self.links + 1] = np.arange(len(self.links))
        self._slot_lut = lut.tolist()
        self._slot_idx = [self.link_taxels[int(l)] for l in self.links]  # taxels of each slot
        self._layouts: dict[tuple[int, ...], _Layout] = {}
        self._mu_cache: dict[tuple, np.ndarray] = {}
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Forget stick-slip anchors, cached shapes and soft rest shapes (re-read at the next compute)."""
        self._soft_rest.clear()
        self._stick.clear()
        self._shapes.clear()
        self._mu_cache.clear()
        self._r_rows: dict[int, int] = {}  # rigid body id -> row of the stacked stick-slip state
        self._r_active = np.zeros((4, self.n), bool)  # (B, 368) spring engaged
        self._r_anchor = np.zeros((4, self.n, 3))  # (B, 368, 3) anchor, body frame m
        self._r_engaged: set[int] = set()  # rows that may have an engaged spring

    def capture_soft_rest(self, body_id: int) -> None:
        """Take the soft body's current mesh as its undeformed rest shape."""
        nodes = self._nodes(body_id)
        self._soft_rest[body_id] = _SoftRest(nodes.copy(), nodes.mean(axis=0))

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
        if len(pose) < len(set(links)):  # the palm: its URDF frame from the base (inertial) pose
            bp, bo = p.getBasePositionAndOrientation(self.hand, physicsClientId=self.cid)
            lp, lo = p.multiplyTransforms(bp, bo, *self._palm_inertial)
            pose[-1] = tuple(lp) + _rot_tuple(lo)
        a = np.array([pose[l] for l in links])
        return a[:, :3], a[:, 3:].reshape(-1, 3, 3)

    def taxel_world(self) -> tuple[np.ndarray, np.ndarray]:
        """World taxel positions (368, 3) m and frames (368, 3, 3) (columns sx, sy, n); also in ``last_world``."""
        pos, rot = self._link_poses(self.links.tolist())
        M = rot[self.taxel_slot] @ self._local_stack  # (368, 3, 4): position, sx, sy, n
        P = M[:, :, 0] + pos[self.taxel_slot]
        Fr = M[:, :, 1:]
        self.last_world = (P, Fr)
        return P, Fr

    def _shapes_of(self, body_id: int) -> list[_Shape]:
        if body_id not in self._shapes:
            out = []
            for s in p.getCollisionShapeData(body_id, -1, physicsClientId=self.cid):
                pos, rot = np.array(s[5], float), _quat_rot(s[6])
                out.append(_Shape(int(s[2]), np.array(s[3], float), pos, rot,
                                  bool(not pos.any() and np.array_equal(rot, np.eye(3)))))
            self._shapes[body_id] = out
        return self._shapes[body_id]

    def _body_pose(self, body_id: int) -> tuple[np.ndarray, np.ndarray]:
        """World position (3,) m and rotation (3, 3) of a body's base (COM) frame."""
        bp, bo = p.getBasePositionAndOrientation(body_id, physicsClientId=self.cid)
        return np.array(bp), _quat_rot(bo)

    def _sdf(self, body_id: int, pts: np.ndarray, pose: tuple[np.ndarray, np.ndarray] | None = None
             ) -> np.ndarray | None:
        """Signed distance (...,) m of world points (..., 3) to a rigid body's surface (``pose``: the
        body's :meth:`_body_pose`, read if None); None if a shape is not analytic (or the base has none)."""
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
        rigid = [b for b in bodies if not b.is_soft]
        soft = [b for b in bodies if b.is_soft]
        sg = self._segments(self._query_contacts(rigid), rigid) if rigid else None
        if sg is None:
            self._release(rigid)
            out = np.zeros((self.n, 3))
        else:
            lay = self._layout(sg.keys)
            pos, rot = self._link_poses(lay.seg_links)  # (K, 3), (K, 3, 3)
            K, W = lay.valid.shape
            M = np.matmul(rot, lay.local).reshape(K, 3, W, 4)  # [k, i, w, c]: world coordinate i
            Pk = M[:, :, :, 0].transpose(0, 2, 1) + pos[:, None, :]  # (K, W, 3) m
            out = self._rigid_pack(rigid, sg, lay, Pk, M[:, :, :, 1:].transpose(0, 2, 1, 3))
        if soft:
            P, Fr = self.taxel_world()
            for b in soft:
                fn_s, ft_s, nearest = self._soft_normal(b, P, Fr)
                out += self._soft_shear(b, P, Fr, fn_s, ft_s, nearest)
        return out

    def _release(self, rigid: list[BodyRef]) -> None:
        """Out of contact: release the stick-slip springs of these rigid bodies."""
        rows = [r for r in (self._r_rows.get(b.body_id) for b in rigid) if r in self._r_engaged]
        if rows:
            self._r_active[rows] = False
            self._r_engaged.difference_update(rows)

    def _query_contacts(self, rigid: list[BodyRef]):
        """The engine's contact points (tuples) of the hand with the ``rigid`` bodies (others may be included)."""
        if len(rigid) == 1:
            return p.getContactPoints(self.hand, rigid[0].body_id, physicsClientId=self.cid)
        return p.getContactPoints(self.hand, physicsClientId=self.cid)  # one query; the hand is body A

    def _segments(self, cps, rigid: list[BodyRef]) -> _Segments | None:
        """Sum the contact points per (body, sensored link); None if no sensored link carries load.

        A few contact points per sample: summed in plain Python (cheaper than array calls here).
        """
        if not cps:
            return None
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
        rows = []
        for k in keys:
            fx, fy, fz, fn, nx, ny, nz = acc[k]
            norm = max(math.sqrt(nx * nx + ny * ny + nz * nz), 1e-12)
            rows.append((fn, fx / fn, fy / fn, fz / fn, -nx / norm, -ny / norm, -nz / norm))  # n_c into the object
        arr = np.array(rows)
        return _Segments(keys, arr[:, 0], arr[:, 1:4], arr[:, 4:], points)

    def _layout(self, keys: tuple[int, ...]) -> _Layout:
        """The cached :class:`_Layout` of the loaded segment keys (K,)."""
        lay = self._layouts.get(keys)
        if lay is not None:
            return lay
        L = len(self.links)
        seg_slot = [k % L for k in keys]
        seg_body = [k // L for k in keys]
        K, W = len(keys), max(len(self._slot_idx[s]) for s in seg_slot)
        local = np.zeros((K, W, 3, 4))
        valid = np.zeros((K, W), bool)
        gidx = np.zeros((K, W), np.int64)
        kern = np.zeros((K, W, W))
        for k, s in enumerate(seg_slot):  # once per new set of segments, not per sample
            idx = self._slot_idx[s]
            n = len(idx)
            local[k, :n] = self._local_stack[idx]
            valid[k, :n] = True
            gidx[k, :n] = idx
            kern[k, :n, :n] = self.spread[int(self.links[s])]
        bstart = _seg_starts(np.array(seg_body))
        bend = np.append(bstart[1:], K)
        lay = _Layout(seg_links=[int(self.links[s]) for s in seg_slot], seg_body=seg_body,
                      local=np.ascontiguousarray(local.transpose(0, 2, 1, 3).reshape(K, 3, 4 * W)),
                      valid=valid, gidx=gidx, gidx_valid=gidx[valid], gidx3=3 * gidx + 2,
                      distinct=len(set(seg_slot)) == len(seg_slot), kern=kern,
                      friction=np.where(valid, self.taxel_friction[gidx], 0.0),
                      body_ranges=[(seg_body[a], int(a), int(e)) for a, e in zip(bstart, bend)],
                      bodies=frozenset(seg_body),
                      m=np.arange(1, W + 1, dtype=float))
        if len(self._layouts) >= _LAYOUT_CACHE_MAX:
            self._layouts.clear()
        self._layouts[keys] = lay
        return lay

    def _segment_loads(self, rigid: list[BodyRef], sg: _Segments, lay: _Layout, Pk: np.ndarray, Nk: np.ndarray,
                       poses: dict[int, tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
        """Padded per-segment normal loads (K, W) N after the skin spread (0 on padding).

        ``Pk`` (K, W, 3) m taxel positions and ``Nk`` (K, W, 3) taxel normals (world) of the segments.
        Per segment, the engine's summed normal force is spread over the link's taxels as on a Winkler
        bed (all segments at once), then smoothed by the link's skin kernel (force-conserving).
        ``poses`` caches the body poses of this sample.
        """
        prm = self.params
        K, W = lay.valid.shape
        gaps = np.empty((K, W))
        for j, k0, k1 in lay.body_ranges:  # one signed-distance call per touching body
            bid = rigid[j].body_id
            if bid not in poses:
                poses[bid] = self._body_pose(bid)
            g = self._sdf(bid, Pk[k0:k1], poses[bid])
            gaps[k0:k1] = self._paraboloid(sg, k0, k1, Pk[k0:k1]) if g is None else g
        # only taxels facing the object (padding has a zero normal) within range of the closest one
        gaps = np.where(np.einsum("kwi,ki->kw", Nk, sg.n_c) > 0.2, gaps, np.inf)
        g = gaps - np.minimum(gaps.min(axis=1, keepdims=True), 1e300)  # a segment facing away stays at inf
        gs = np.where(g <= prm.contact_range_m, g, np.inf)
        # Winkler: depth d0 with sum k max(0, d0 - g) = Fn. Loading the m smallest gaps needs
        # d0_m = (Fn / k + their sum) / m; every d0_m >= d0 with equality for the true m: d0 = min_m d0_m.
        d0 = ((sg.Fn / prm.skin_stiffness_N_per_m)[:, None] + np.cumsum(np.sort(gs, axis=1), axis=1)) / lay.m
        depth = np.maximum(0.0, np.minimum(d0.min(axis=1, keepdims=True), 1e300) - gs)  # no facing taxel: 0
        # loads k * depth, scaled to carry exactly Fn (force conservation)
        load = depth * (sg.Fn / np.maximum(depth.sum(axis=1), 1e-300))[:, None]
        return np.matmul(lay.kern, load[:, :, None])[:, :, 0]

    def _paraboloid(self, sg: _Segments, k0: int, k1: int, Pk: np.ndarray) -> np.ndarray:
        """Gaps (k, W) m of the taxels ``Pk`` (k, W, 3) of segments k0..k1 to a paraboloid (radius
        ``fallback_radius_m``) around each contact point of the same segment (the nearest one)."""
        pts = [sg.points[sg.keys[k]] for k in range(k0, k1)]
        rel = Pk[:, :, None, :] - np.array([q for ps in pts for q in ps])  # (k, W, C, 3)
        along = np.einsum("kwci,ki->kwc", rel, sg.n_c[k0:k1])
        par = (_rowdot(rel, rel) - along ** 2) / (2 * self.params.fallback_radius_m) - along
        if k1 - k0 > 1:  # only the contact points of the same segment
            seg_of = np.array([k for k, ps in enumerate(pts) for _ in ps])  # (C,) segment of each point
            par = np.where((np.arange(k1 - k0)[:, None] != seg_of)[:, None, :], np.inf, par)
        return par.min(axis=2)

    def _rigid_pack(self, rigid: list[BodyRef], sg: _Segments, lay: _Layout, Pk: np.ndarray,
                    Frk: np.ndarray) -> np.ndarray:
        """Normal loads and stick-slip shear of all rigid bodies: (368, 3) N (x, y shear; z normal).

        ``Pk`` (K, W, 3) m and ``Frk`` (K, W, 3, 3) world taxel positions and frames of the segments.
        Shear is vectorised over the (taxel, body) pairs in contact, with the anchors (body frame,
        stacked over bodies) taken to world coordinates; a taxel out of contact releases its spring
        (its anchor is set again at the next first contact). Only new or slipping anchors are
        written back.
        """
        prm = self.params
        ks = prm.shear_stiffness_N_per_m
        poses: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        fnk = self._segment_loads(rigid, sg, lay, Pk, Frk[..., 2], poses)
        self._release([b for j, b in enumerate(rigid) if j not in lay.bodies])
        seg_rows = [self._rigid_row(rigid[j].body_id) for j in lay.seg_body]  # stick-state row per segment
        kp, wp = np.nonzero(fnk > prm.min_normal_N)  # (taxel, body) pairs in contact, grouped by segment
        if len(kp) == 0:
            self._r_active[seg_rows] = False
            self._r_engaged.difference_update(seg_rows)
            return self._pack(lay, fnk)
        tt = lay.gidx[kp, wp]
        if len(lay.body_ranges) == 1:  # one loaded body (the usual case): its pose for all pairs
            rows = seg_rows[0]
            bp, R = poses[rigid[lay.seg_body[0]].body_id]
        else:
            rows = np.array(seg_rows)[kp]
            bp = np.array([poses[rigid[j].body_id][0] for j in lay.seg_body])[kp]  # (T, 3)
            R = np.array([poses[rigid[j].body_id][1] for j in lay.seg_body])[kp]  # (T, 3, 3)
        prev = self._r_active[rows, tt]
        anchor = self._r_anchor[rows, tt]  # body frame m
        aw = anchor @ R.T + bp if R.ndim == 2 else np.einsum("tij,tj->ti", R, anchor) + bp  # world m
        Ps, fnp, Frs = Pk[kp, wp], fnk[kp, wp], Frk[kp, wp]
        normals = Frs[:, :, 2]
        aw = np.where(prev[:, None], aw, Ps)  # first contact: anchored at the point under the taxel
        d = aw - Ps
        total = ks * (d - _rowdot(d, normals)[:, None] * normals)  # tangential spring (world)
        et = 0.0
        if prm.engine_shear:  # plus the engine's friction, distributed like the normal load, tangential part
            fts = fnp[:, None] * sg.Fl_per_Fn[kp]
            et = fts - _rowdot(fts, normals)[:, None] * normals
            total += et
        lim = self._mu(rigid, sg.keys, lay)[kp, wp] * fnp  # friction cone
        mag = np.sqrt(_rowdot(total, total))
        slip = mag > lim
        changed = ~prev
        if slip.any():  # limit to the cone; re-anchor so the spring carries what is left
            total *= np.where(slip, lim / np.maximum(mag, 1e-15), 1.0)[:, None]
            aw = np.where(slip[:, None], Ps + (total - et) / ks, aw)
            changed |= slip
        self._r_active[seg_rows] = False  # engaged exactly where in contact now
        self._r_active[rows, tt] = True
        self._r_engaged.update(seg_rows)
        if changed.any():  # back to the body frame: (aw - bp) R
            c = changed
            if R.ndim == 2:
                self._r_anchor[rows, tt[c]] = (aw[c] - bp) @ R
            else:
                self._r_anchor[rows[c], tt[c]] = np.einsum("ti,tij->tj", aw[c] - bp[c], R[c])
        return self._pack(lay, fnk, tt, np.einsum("ti,tia->ta", total, Frs[:, :, :2]))

    def _rigid_row(self, body_id: int) -> int:
        """Row of a rigid body in the stacked stick-slip state (``_r_active`` (B, 368), ``_r_anchor`` (B, 368, 3))."""
        row = self._r_rows.get(body_id)
        if row is None:
            row = self._r_rows[body_id] = len(self._r_rows)
            if row >= len(self._r_active):
                self._r_active = np.concatenate([self._r_active, np.zeros_like(self._r_active)])
                self._r_anchor = np.concatenate([self._r_anchor, np.zeros_like(self._r_anchor)])
            self._stick[body_id] = _RigidStick(self, row)
        return row

    def _mu(self, rigid: list[BodyRef], keys: tuple[int, ...], lay: _Layout) -> np.ndarray:
        """(K, W) friction coefficient object x skin link of each padded entry of the segments ``keys``
        (cached per segments and object frictions)."""
        key = (keys, tuple(rigid[j].friction for j in lay.seg_body))
        mu = self._mu_cache.get(key)
        if mu is None:
            if len(self._mu_cache) >= _LAYOUT_CACHE_MAX:
                self._mu_cache.clear()
            mu = self._mu_cache[key] = np.array(key[1])[:, None] * lay.friction
        return mu

    def _pack(self, lay: _Layout, fnk: np.ndarray, tt: np.ndarray | None = None,
              shear: np.ndarray | None = None) -> np.ndarray:
        """(368, 3) N from the padded normal loads ``fnk`` (K, W) N and the pairs' shear ``shear`` (T, 2) N
        (along sx, sy) at the taxels ``tt`` (T,)."""
        if lay.distinct:  # no two segments share a link: every taxel appears once
            out = np.zeros((self.n, 3))
            out[lay.gidx_valid, 2] = fnk[lay.valid]
            if tt is not None:
                out[tt, :2] = shear
            return out
        # a link touched by several bodies: one accumulating scatter, flat index 3 taxel + axis
        flat, w = [lay.gidx3.ravel()], [fnk.ravel()]
        if tt is not None:
            flat += [3 * tt, 3 * tt + 1]
            w += [shear[:, 0], shear[:, 1]]
        return np.bincount(np.concatenate(flat), weights=np.concatenate(w), minlength=3 * self.n).reshape(self.n, 3)

    def _rigid_normal(self, b: BodyRef, P: np.ndarray, Fr: np.ndarray, cps=None) -> tuple[np.ndarray, np.ndarray]:
        """One rigid body: per-taxel normal load (368,) N and distributed engine tangential force (368, 3)
        world N, from the world taxel poses ``P`` (368, 3), ``Fr`` (368, 3, 3) (the path of
        :meth:`compute`, for checks). ``cps``: the body's ``getContactPoints`` (queried if None)."""
        if cps is None:
            cps = p.getContactPoints(self.hand, b.body_id, physicsClientId=self.cid)
        fn, ft = np.zeros(self.n), np.zeros((self.n, 3))
        sg = self._segments(cps, [b])
        if sg is None:
            return fn, ft
        lay = self._layout(sg.keys)
        Nk = np.where(lay.valid[..., None], Fr[lay.gidx][..., 2], 0.0)  # padding: zero normal, as in compute
        fnk = self._segment_loads([b], sg, lay, P[lay.gidx], Nk, {})
        fn[lay.gidx_valid] = fnk[lay.valid]
        if self.params.engine_shear:
            ft[lay.gidx_valid] = (fnk[:, :, None] * sg.Fl_per_Fn[:, None, :])[lay.valid]
        return fn, ft

    def _soft_normal(self, b: BodyRef, P: np.ndarray, Fr: np.ndarray):
        """Soft body: per-taxel normal load (368,) from node indentation; returns nearest node per taxel."""
        prm = self.params
        fn = np.zeros(self.n)
        ft = np.zeros((self.n, 3))
        nodes = self._nodes(b.body_id)
        if b.body_id not in self._soft_rest or len(self._soft_rest[b.body_id].rest) != len(nodes):
            self.capture_soft_rest(b.body_id)
        rest = self._soft_rest[b.body_id].rest
        r = prm.soft_node_radius_m
        lo, hi = nodes.min(axis=0) - r, nodes.max(axis=0) + r
        cand = np.flatnonzero(((P >= lo) & (P <= hi)).all(axis=1))
        nearest = np.full(self.n, -1)
        if len(cand) == 0:
            return fn, ft, nearest
        d2 = ((P[cand, None, :] - nodes[None, :, :]) ** 2).sum(-1)  # (C, M)
        # rigid motion of the body from the nodes far from every taxel (weighted Kabsch)
        wfar = 1.0 - np.exp(-d2.min(axis=0) / (2 * (2 * r) ** 2))
        if wfar.sum() < 1e-9:
            wfar = np.ones(len(nodes))
        ca, cb = (wfar @ rest) / wfar.sum(), (wfar @ nodes) / wfar.sum()
        H = ((rest - ca) * wfar[:, None]).T @ (nodes - cb)
        U, _, Vt = np.linalg.svd(H)
        D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
        Rk = Vt.T @ D @ U.T
        u = nodes - ((rest - ca) @ Rk.T + cb)  # (M, 3) deformation displacement
        normals = Fr[cand, :, 2]
        w = np.exp(-d2 / (2 * (r / 2) ** 2)) * (d2 < r * r)
        push = np.einsum("mk,ck->cm", u, normals)  # outward push of node m along taxel c's normal
        # only nodes touching the skin (within margin + r of the taxel plane) load it
        wsum = w.sum(axis=1)
        indent = np.where(wsum > 1e-12, (w * np.maximum(push, 0.0)).sum(axis=1) / np.maximum(wsum, 1e-12), 0.0)
        indent = np.maximum(indent - prm.soft_margin_m, 0.0)
        ks, ko = prm.skin_stiffness_N_per_m, b.stiffness_N_per_m
        keff = ks if not np.isfinite(ko) else ks * ko / (ks + ko)
        loads = keff * indent
        fn[cand] = loads
        # spread per link (force-conserving), vectorised per contacted link
        for slot in np.unique(self.taxel_slot[cand[loads > 0]]):
            l = int(self.links[slot])
            idx = self.link_taxels[l]
            fn[idx] = self.spread[l] @ fn[idx]
        nearest[cand] = d2.argmin(axis=1)
        return fn, ft, nearest

    def _soft_shear(self, b: BodyRef, P: np.ndarray, Fr: np.ndarray, fn: np.ndarray, ft: np.ndarray,
                    nearest: np.ndarray) -> np.ndarray:
        """Soft body: stick-slip shear on the taxels that touch (or held an anchor); packs (368, 3) x, y, z N.

        ``fn`` (368,) N, ``ft`` (368, 3) world N, ``nearest`` (368,) nearest mesh node per taxel (-1: none).
        """
        prm = self.params
        st = self._stick.setdefault(b.body_id, _Stick(self.n))
        touch_all = fn > prm.min_normal_N
        sub = np.flatnonzero(touch_all | st.active)
        out = np.zeros((self.n, 3))
        out[:, 2] = fn
        if len(sub) == 0:
            st.active = touch_all
            return out
        touch = touch_all[sub]
        new = touch & ~st.active[sub]
        Ps, Frs, fts = P[sub], Fr[sub], ft[sub]
        node, anchor = st.node[sub], st.anchor[sub]
        nodes = self._nodes(b.body_id)
        near = nearest[sub]
        ok = new & (near >= 0)
        node[ok] = near[ok]
        anchor[ok] = nodes[node[ok]] - Ps[ok]  # node position at first contact, relative to the taxel
        anchor_w = nodes[node] - anchor  # material point that was under the taxel
        normals = Frs[:, :, 2]
        d = anchor_w - Ps
        d -= (d * normals).sum(1, keepdims=True) * normals
        d[~touch] = 0.0
        spring = prm.shear_stiffness_N_per_m * d
        et = fts - (fts * normals).sum(1, keepdims=True) * normals
        total = spring + et
        lim = b.friction * self.taxel_friction[sub] * fn[sub]
        mag = np.linalg.norm(total, axis=1)
        slip = touch & (mag > lim)
        scale = np.where(slip, lim / np.maximum(mag, 1e-15), 1.0)
        total = total * scale[:, None]
        # re-anchor slipping taxels so the spring carries exactly what is left inside the cone
        sp_new = (total - et)[slip] / prm.shear_stiffness_N_per_m
        anchor[slip] = nodes[node[slip]] - (Ps[slip] + sp_new)
        st.node[sub], st.anchor[sub] = node, anchor
        st.active = touch_all
        total[~touch] = 0.0
        out[sub, 0] = (total * Frs[:, :, 0]).sum(1)
        out[sub, 1] = (total * Frs[:, :, 1]).sum(1)
        return out
