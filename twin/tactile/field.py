"""Per-taxel 3-axis contact field: normal and shear forces (N) at the 368 uSkin taxels.

Output ``(368, 3) float64`` N in each taxel's frame: x = ``shear_x``, y = ``shear_y``,
z = outward normal, with z = compressive normal load (>= 0) and (x, y) = the tangential force
the object exerts on the skin (an object dragged along +shear_x gives +x).

Models (all vectorised over taxels; the only Python loops run over contacted links/bodies):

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


class _SoftRest(NamedTuple):
    rest: np.ndarray  # (M, 3) world node positions at capture
    center: np.ndarray


class _Stick:
    """Stick-slip state of one body over all taxels."""

    def __init__(self, n: int):
        self.active = np.zeros(n, bool)
        self.anchor = np.zeros((n, 3))  # rigid: body-frame point; soft: world offset from node
        self.node = np.zeros(n, np.int64)


def _quat_rot(q) -> np.ndarray:
    return np.array(p.getMatrixFromQuaternion(q)).reshape(3, 3)


def quat_to_rot(q: np.ndarray) -> np.ndarray:
    """(L, 4) quaternions (x, y, z, w) -> (L, 3, 3) rotation matrices."""
    x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], axis=-1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], axis=-1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=-1)], axis=1)


def sdf_shape(shape: _Shape, pts: np.ndarray) -> np.ndarray | None:
    """Signed distance (m, <0 inside) of (N, 3) points in the shape frame; None if not analytic."""
    d = shape.dims
    if shape.geom == GEOM_SPHERE:
        return np.linalg.norm(pts, axis=1) - d[0]
    if shape.geom == GEOM_BOX:
        q = np.abs(pts) - d[:3] / 2.0
        return np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(axis=1), 0.0)
    if shape.geom == GEOM_CYLINDER:
        q = np.stack([np.linalg.norm(pts[:, :2], axis=1) - d[1], np.abs(pts[:, 2]) - d[0] / 2.0], axis=1)
        return np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(axis=1), 0.0)
    if shape.geom == GEOM_CAPSULE:
        z = np.clip(pts[:, 2], -d[0] / 2.0, d[0] / 2.0)
        return np.linalg.norm(pts - np.stack([0 * z, 0 * z, z], axis=1), axis=1) - d[1]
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


def _block_diag(blocks: dict[int, np.ndarray], index: dict[int, np.ndarray], n: int):
    """(n, n) sparse matrix with ``blocks[l]`` at rows/cols ``index[l]`` (the per-link skin kernels)."""
    from scipy.sparse import coo_matrix

    rows, cols, vals = [], [], []
    for l, blk in blocks.items():
        idx = index[l]
        r, c = np.nonzero(blk)
        rows.append(idx[r])
        cols.append(idx[c])
        vals.append(blk[r, c])
    return coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)).tocsr()


class ContactField:
    """The 3-axis contact field of the 368 taxels on a hand in a raw PyBullet client.

    ``link_index``: link name -> pybullet link index (palm_link = -1). ``compute(bodies)`` returns
    ``(368, 3) float64`` N per taxel (x, y shear; z normal) in server order.
    """

    def __init__(self, client_id: int, hand_id: int, link_index: dict[str, int], spec: HandSpec,
                 params: FieldParams | None = None):
        self.cid, self.hand, self.spec = client_id, hand_id, spec
        self.params = params or FieldParams()
        lay = spec.layout
        self.n = len(lay.link)
        names = sorted(set(map(str, lay.link)), key=lambda s: link_index[s])
        self.links = np.array([link_index[s] for s in names])  # pybullet indices of sensored links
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
        self._spread_matrix = _block_diag(self.spread, self.link_taxels, self.n)
        self._shapes: dict[int, list[_Shape]] = {}
        self._soft_rest: dict[int, _SoftRest] = {}
        self._stick: dict[int, _Stick] = {}
        self._palm_inertial = p.invertTransform(*p.getDynamicsInfo(hand_id, -1, physicsClientId=client_id)[3:5])
        self.last_world: tuple[np.ndarray, np.ndarray] | None = None
        self._child_slots = [k for k, l in enumerate(self.links) if l >= 0]
        self._child_links = [int(self.links[k]) for k in self._child_slots]
        self._palm_slot = next((k for k, l in enumerate(self.links) if l == -1), None)
        self._local_stack = np.concatenate([self.pos_local[:, :, None], self.frames_local], axis=2)

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Forget stick-slip anchors, cached shapes and soft rest shapes (re-read at the next compute)."""
        self._soft_rest.clear()
        self._stick.clear()
        self._shapes.clear()

    def capture_soft_rest(self, body_id: int) -> None:
        """Take the soft body's current mesh as its undeformed rest shape."""
        nodes = self._nodes(body_id)
        self._soft_rest[body_id] = _SoftRest(nodes.copy(), nodes.mean(axis=0))

    # ------------------------------------------------------------------ geometry
    def taxel_world(self) -> tuple[np.ndarray, np.ndarray]:
        """World taxel positions (368, 3) m and frames (368, 3, 3) (columns sx, sy, n)."""
        states = p.getLinkStates(self.hand, self._child_links, computeForwardKinematics=1,
                                 physicsClientId=self.cid)
        pos = np.empty((len(self.links), 3))
        quat = np.empty((len(self.links), 4))
        for k, st in zip(self._child_slots, states):
            pos[k], quat[k] = st[4], st[5]
        if self._palm_slot is not None:
            bp, bo = p.getBasePositionAndOrientation(self.hand, physicsClientId=self.cid)
            lp, lo = p.multiplyTransforms(bp, bo, *self._palm_inertial)
            pos[self._palm_slot], quat[self._palm_slot] = lp, lo
        rot = quat_to_rot(quat)  # (L, 3, 3)
        M = rot[self.taxel_slot] @ self._local_stack  # (368, 3, 4): position, sx, sy, n
        P = M[:, :, 0] + pos[self.taxel_slot]
        Fr = M[:, :, 1:]
        self.last_world = (P, Fr)
        return P, Fr

    def _shapes_of(self, body_id: int) -> list[_Shape]:
        if body_id not in self._shapes:
            out = []
            for s in p.getCollisionShapeData(body_id, -1, physicsClientId=self.cid):
                out.append(_Shape(int(s[2]), np.array(s[3], float), np.array(s[5], float), _quat_rot(s[6])))
            self._shapes[body_id] = out
        return self._shapes[body_id]

    def _body_pose(self, body_id: int) -> tuple[np.ndarray, np.ndarray]:
        bp, bo = p.getBasePositionAndOrientation(body_id, physicsClientId=self.cid)
        return np.array(bp), _quat_rot(bo)

    def _sdf(self, body_id: int, pts: np.ndarray) -> np.ndarray | None:
        """Signed distance (N,) of world points to a rigid body's surface; None if a shape is not analytic."""
        bp, R = self._body_pose(body_id)
        local = (pts - bp) @ R
        best = None
        for sh in self._shapes_of(body_id):
            d = sdf_shape(sh, (local - sh.pos) @ sh.rot)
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

        Bodies without contact (and without stuck shear anchors) are skipped before any taxel
        geometry is computed, so an idle hand costs one ``getContactPoints`` per rigid body.
        """
        out = np.zeros((self.n, 3))
        work = []
        for b in bodies:
            cps = None if b.is_soft else p.getContactPoints(self.hand, b.body_id, physicsClientId=self.cid)
            st = self._stick.get(b.body_id)
            if b.is_soft or cps or (st is not None and st.active.any()):
                work.append((b, cps))
        if not work:
            return out
        P, Fr = self.taxel_world()
        for b, cps in work:
            if b.is_soft:
                fn, fvec_t, anchor_pts = self._soft_normal(b, P, Fr)
            else:
                fn, fvec_t = self._rigid_normal(b, P, Fr, cps)
                anchor_pts = None
            out += self._shear_and_pack(b, P, Fr, fn, fvec_t, anchor_pts)
        return out

    def _rigid_normal(self, b: BodyRef, P: np.ndarray, Fr: np.ndarray, cps=None) -> tuple[np.ndarray, np.ndarray]:
        """Per-taxel normal load (368,) N and distributed engine tangential force (368, 3) world N.

        Vectorised over all touched links at once: per link, the engine's summed normal force is
        spread over its taxels as on a Winkler bed (depth solved per link segment), then smoothed by
        the block-diagonal skin kernel (force-conserving).
        """
        prm = self.params
        fn = np.zeros(self.n)
        ft = np.zeros((self.n, 3))
        if cps is None:
            cps = p.getContactPoints(self.hand, b.body_id, physicsClientId=self.cid)
        if not cps:
            return fn, ft
        arr = np.array([(cp[3], *cp[5], *cp[7], cp[9], cp[10], *cp[11], cp[12], *cp[13]) for cp in cps])
        slot = self._slot_of_link(arr[:, 0].astype(int))
        keep = slot >= 0
        if not keep.any():
            return fn, ft
        arr, slot = arr[keep], slot[keep]
        pa, nb, fnc = arr[:, 1:4], arr[:, 4:7], arr[:, 7]
        force = fnc[:, None] * nb + arr[:, 8:9] * arr[:, 9:12] + arr[:, 12:13] * arr[:, 13:16]  # on the hand
        uslots, inv = np.unique(slot, return_inverse=True)
        K = len(uslots)
        Fl = np.stack([np.bincount(inv, weights=force[:, a], minlength=K) for a in range(3)], axis=1)
        Fn = np.bincount(inv, weights=fnc, minlength=K)
        n_c = -np.stack([np.bincount(inv, weights=nb[:, a], minlength=K) for a in range(3)], axis=1)  # into object
        n_c /= np.maximum(np.linalg.norm(n_c, axis=1, keepdims=True), 1e-12)
        k_of_slot = np.full(len(self.links), -1)
        k_of_slot[uslots[Fn > 0]] = np.flatnonzero(Fn > 0)
        seg_all = k_of_slot[self.taxel_slot]
        idx = np.flatnonzero(seg_all >= 0)
        if len(idx) == 0:
            return fn, ft
        idx = idx[np.argsort(seg_all[idx], kind="stable")]  # taxels grouped by link segment
        seg = seg_all[idx]
        gaps = self._sdf(b.body_id, P[idx])
        if gaps is None:  # paraboloid around the nearest contact point of the same link
            rel = P[idx, None, :] - pa[None, :, :]
            along = np.einsum("tck,tk->tc", rel, n_c[seg])
            lat2 = (rel ** 2).sum(-1) - along ** 2
            par = -along + lat2 / (2 * prm.fallback_radius_m)
            par[inv[None, :] != seg[:, None]] = np.inf
            gaps = par.min(axis=1)
        facing = np.einsum("tk,tk->t", Fr[idx, :, 2], n_c[seg])
        gaps = np.where(facing > 0.2, gaps, np.inf)
        starts = _seg_starts(seg)
        gmin = np.minimum.reduceat(gaps, starts)
        with np.errstate(invalid="ignore"):
            g = gaps - np.repeat(gmin, np.diff(np.append(starts, len(seg))))
        near = np.isfinite(g) & (g <= prm.contact_range_m)
        if not near.any():
            return fn, ft
        sel, gs, ss = idx[near], g[near], seg[near]
        order = np.lexsort((gs, ss))
        sel, gs, ss = sel[order], gs[order], ss[order]
        st = _seg_starts(ss)
        lens = np.diff(np.append(st, len(ss)))
        seg_start = np.repeat(st, lens)
        csum = np.cumsum(gs)
        csum_seg = csum - np.concatenate(([0.0], csum))[seg_start]
        m = np.arange(len(gs)) - seg_start + 1
        kk = prm.skin_stiffness_N_per_m
        d0 = (Fn[ss] / kk + csum_seg) / m
        last = np.append(ss[1:] != ss[:-1], True)
        nxt = np.where(last, np.inf, np.append(gs[1:], np.inf))
        ok = (d0 > gs) & (d0 <= nxt)
        pos = np.arange(len(gs))
        first_ok = np.minimum.reduceat(np.where(ok, pos, len(gs)), st)
        ends = np.append(st[1:], len(gs)) - 1
        choice = np.where(first_ok < len(gs), first_ok, ends)
        d0_seg = d0[choice]
        load = kk * np.maximum(0.0, d0_seg[np.repeat(np.arange(len(st)), lens)] - gs)
        seg_sum = np.add.reduceat(load, st)
        scale = np.where(seg_sum > 0, Fn[ss[st]] / np.maximum(seg_sum, 1e-300), 0.0)
        load *= np.repeat(scale, lens)
        raw = np.zeros(self.n)
        raw[sel] = load
        fn = self._spread_matrix @ raw
        if prm.engine_shear:
            touched = idx
            w = fn[touched] / np.maximum(Fn[seg], 1e-300)
            ft[touched] = w[:, None] * Fl[seg]
        return fn, ft

    def _slot_of_link(self, links: np.ndarray) -> np.ndarray:
        """Sensored-link slot of each pybullet link index (-1 for links without taxels)."""
        return np.array([self._slot.get(int(l), -1) for l in links], dtype=int)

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

    def _shear_and_pack(self, b: BodyRef, P, Fr, fn, ft, nearest) -> np.ndarray:
        """Stick-slip shear on the taxels that touch (or held an anchor); packs (368, 3) x, y, z."""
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
        if b.is_soft:
            nodes = self._nodes(b.body_id)
            near = nearest[sub]
            ok = new & (near >= 0)
            node[ok] = near[ok]
            anchor[ok] = nodes[node[ok]] - Ps[ok]  # node position at first contact, relative to the taxel
            anchor_w = nodes[node] - anchor  # material point that was under the taxel
        else:
            bp, R = self._body_pose(b.body_id)
            anchor[new] = (Ps[new] - bp) @ R
            anchor_w = anchor @ R.T + bp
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
        if b.is_soft:
            anchor[slip] = nodes[node[slip]] - (Ps[slip] + sp_new)
        else:
            anchor[slip] = (Ps[slip] + sp_new - bp) @ R
        st.node[sub], st.anchor[sub] = node, anchor
        st.active = touch_all
        total[~touch] = 0.0
        out[sub, 0] = (total * Frs[:, :, 0]).sum(1)
        out[sub, 1] = (total * Frs[:, :, 1]).sum(1)
        return out
