"""Compiled hot paths of the tactile emulation (numba), one call per sensor sample.

The kernels replace the per-sample array work of the NumPy reference code, which stays in
:mod:`twin.tactile.field` and :mod:`twin.tactile.transducer` as the reference the tests compare
against:

* :func:`rigid_field` - every loaded (rigid body, sensored link) segment of one sample, from the
  engine's summed contacts and the raw link and body poses: the field frames (poses composed and
  converted as PyBullet does), taxel poses in the body's field frame, the facing test and the
  signed distance to the body's analytic shape, the Winkler solve and the skin spread, the
  stick-slip update of the springs (state arrays updated in place) and the ``(368, 3)`` field.
* :func:`transduce_sample` - the per-module linear maps (spread, Poisson shear, coupling,
  sensitivity) on the modules that carry load, the hysteresis play operator, the rest reading,
  rounding and the reading in newtons, written over the unloaded reading that the transducer
  computes ahead for a block of samples (an unloaded module costs nothing per sample: the memory a
  sample touches, not its arithmetic, is what costs right after the physics step).
* :func:`rigid_sample` - both in one call (a compiled call costs microseconds right after a physics
  step, mostly in passing its arguments).
* :func:`soft_field` - one soft (FEM) body's field: the elastic node forces of its deformed mesh, their
  share per contact point, the Hertz patches on the contacted links, the skin spread and the friction cap.

The kernels are plain loops in IEEE double precision (no ``fastmath``): they reproduce the
reference to rounding (sums are taken in another order than NumPy's BLAS and pairwise
reductions, ~1e-15 relative), so a count that lies within ~1e-12 LSB of a rounding boundary may
differ by one LSB between the two paths; runs of either path are bit-identical for the same seed.

Compilation is cached on disk (numba ``cache=True``) and done by :func:`warm_up`, which the sensor
calls when it is built, never inside the control loop. ``TWIN_TACTILE_KERNEL=numpy`` selects the
reference path; without numba the reference path is used.
"""
from __future__ import annotations

import os
import sys
import time

import numpy as np

try:  # optional at run time: the NumPy reference path needs nothing beyond numpy
    import numba
except ImportError:  # pragma: no cover - numba is a declared dependency
    numba = None

GEOM_SPHERE, GEOM_BOX, GEOM_CYLINDER, GEOM_PLANE, GEOM_CAPSULE = 2, 3, 4, 6, 7
FACING_COS = 0.2  # a taxel faces the object if n_contact . n_taxel > this (as in the reference)


_WARM = False  # warm_up ran in this process
_ENABLED = numba is not None and os.environ.get("TWIN_TACTILE_KERNEL", "numba").strip().lower() != "numpy"


def enabled() -> bool:
    """True if the compiled kernels are available and not switched off (read once, at import)."""
    return _ENABLED


def _jit(fn):
    if numba is None:  # pragma: no cover
        return fn
    return numba.njit(cache=True, nogil=True, error_model="numpy")(fn)


@_jit
def _sdf(geom: int, d0: float, d1: float, d2: float, x: float, y: float, z: float) -> float:
    """Signed distance (m, < 0 inside) of a point in the shape frame to one analytic primitive
    (``d0..d2``: PyBullet's collision dimensions, see :func:`twin.tactile.field.sdf_geom`)."""
    if geom == GEOM_BOX:
        qx = abs(x) - 0.5 * d0
        qy = abs(y) - 0.5 * d1
        qz = abs(z) - 0.5 * d2
        inside = min(max(max(qx, qy), qz), 0.0)
        qx = max(qx, 0.0)
        qy = max(qy, 0.0)
        qz = max(qz, 0.0)
        return np.sqrt(qx * qx + qy * qy + qz * qz) + inside
    if geom == GEOM_SPHERE:
        return np.sqrt(x * x + y * y + z * z) - d0
    if geom == GEOM_CYLINDER:
        rad = np.sqrt(x * x + y * y) - d1
        h = abs(z) - 0.5 * d0
        a = max(rad, 0.0)
        b = max(h, 0.0)
        return np.sqrt(a * a + b * b) + min(max(rad, h), 0.0)
    if geom == GEOM_CAPSULE:
        half = 0.5 * d0
        dz = z - min(max(z, -half), half)
        return np.sqrt(x * x + y * y + dz * dz) - d1
    # plane: dims[0:3] is its normal
    nn = max(np.sqrt(d0 * d0 + d1 * d1 + d2 * d2), 1e-12)
    return (x * d0 + y * d1 + z * d2) / nn


@_jit
def _rot9(x: float, y: float, z: float, w: float) -> tuple:
    """Row-major 3x3 rotation (9,) of the quaternion (x, y, z, w), as PyBullet's
    ``getMatrixFromQuaternion`` computes it (Bullet's ``setRotation``: the same operations, so the
    same doubles)."""
    s = 2.0 / (x * x + y * y + z * z + w * w)
    xs, ys, zs = x * s, y * s, z * s
    wx, wy, wz = w * xs, w * ys, w * zs
    xx, xy, xz = x * xs, x * ys, x * zs
    yy, yz, zz = y * ys, y * zs, z * zs
    return (1.0 - (yy + zz), xy - wz, xz + wy, xy + wz, 1.0 - (xx + zz), yz - wx, xz - wy, yz + wx, 1.0 - (xx + yy))


@_jit
def _frames(poses: np.ndarray, frames: np.ndarray, K: int) -> tuple[np.ndarray, np.ndarray]:
    """Positions (R, 3) m and row-major rotations (R, 9) of the pose rows ``K..R-1`` of ``poses`` (R, 7)
    (position m, quaternion xyzw), each composed with its static frame where ``frames`` (R, 8) has a
    1 in column 0 (columns 1-7: position, quaternion): the operations of
    :func:`twin.tactile.field._compose` in the same order (rows below K are left unset)."""
    R = poses.shape[0]
    pos = np.empty((R, 3))
    rot = np.empty((R, 9))
    for r in range(K, R):
        px, py, pz = poses[r, 0], poses[r, 1], poses[r, 2]
        qx, qy, qz, qw = poses[r, 3], poses[r, 4], poses[r, 5], poses[r, 6]
        if frames[r, 0] != 0.0:
            m = _rot9(qx, qy, qz, qw)
            x, y, z = frames[r, 1], frames[r, 2], frames[r, 3]
            px, py, pz = (px + m[0] * x + m[1] * y + m[2] * z, py + m[3] * x + m[4] * y + m[5] * z,
                          pz + m[6] * x + m[7] * y + m[8] * z)
            bx, by, bz, bw = frames[r, 4], frames[r, 5], frames[r, 6], frames[r, 7]
            qx, qy, qz, qw = (qw * bx + bw * qx + qy * bz - qz * by, qw * by + bw * qy + qz * bx - qx * bz,
                              qw * bz + bw * qz + qx * by - qy * bx, qw * bw - qx * bx - qy * by - qz * bz)
        pos[r, 0], pos[r, 1], pos[r, 2] = px, py, pz
        m = _rot9(qx, qy, qz, qw)
        for i in range(9):
            rot[r, i] = m[i]
    return pos, rot


@_jit
def _winkler_depth(buf: np.ndarray, nf: int, fq: float) -> float:
    """The Winkler depth d0 = min over m of (fq + the sum of the m smallest of ``buf[:nf]``) / m, the
    sums taken in ascending order (NumPy's ``cumsum`` of the sorted gaps); 1e300 if ``nf`` is 0.

    The m smallest are popped from a binary heap (``buf`` is reordered) until the next gap exceeds
    the best depth: from there on every candidate only grows (by far more than its rounding), so
    the minimum is the one over all m without sorting all gaps."""
    for root in range(nf // 2 - 1, -1, -1):  # heapify
        _sift(buf, root, nf)
    csum = 0.0
    d0 = 1e300
    n = nf
    m = 0
    while n > 0:
        g = buf[0]
        if m > 0 and g > d0 + 1e-9 * (1.0 + abs(d0)):
            break
        n -= 1
        buf[0] = buf[n]
        _sift(buf, 0, n)
        csum += g
        v = (csum + fq) * (1.0 / (m + 1))
        if v < d0:
            d0 = v
        m += 1
    return d0


@_jit
def _sift(h: np.ndarray, i: int, n: int) -> None:
    """Sift ``h[i]`` down the binary min-heap ``h[:n]``."""
    v = h[i]
    while True:
        c = 2 * i + 1
        if c >= n:
            break
        if c + 1 < n and h[c + 1] < h[c]:
            c += 1
        if h[c] >= v:
            break
        h[i] = h[c]
        i = c
    h[i] = v


@_jit
def _rigid(poses: np.ndarray, frames: np.ndarray, seg: np.ndarray, dims: np.ndarray, loc: np.ndarray,
           kern_t: np.ndarray, fr: np.ndarray, cell: np.ndarray, gidx: np.ndarray, cell_off: np.ndarray,
           body_rows: np.ndarray, prm: np.ndarray, act: np.ndarray, anc: np.ndarray) -> np.ndarray:
    """The rigid contact field of one sample, (368, 3) N (see :func:`rigid_field`)."""
    K = seg.shape[0]
    W = 1
    for k in range(K):
        W = max(W, seg[k, 4])
    Q = cell_off.shape[0]
    n_taxels = act.shape[1] - 1
    contact_range_m, min_normal_N, ks = prm[0], prm[1], prm[2]
    kt, skin_k = prm[2], prm[3]
    engine_shear, redistribute = prm[4] != 0.0, prm[5] != 0.0
    out = np.zeros((n_taxels, 3))
    inf = np.inf
    fpos, frot = _frames(poses, frames, K)
    M = np.empty((5, 4))
    B = np.empty((3, 4))
    C = np.empty((5, 3))
    X = np.empty((10, W))  # per taxel: position (3), ks sx (3), ks sy (3) in the field frame; facing cosine
    E = np.empty((2, W))  # F / (Fn ks) . (ks sx, ks sy) in the link frame
    gs = np.empty(W * Q)
    buf = np.empty(W * Q)
    depth = np.empty(W)
    loaded = np.empty(W, np.int64)
    fnk = np.empty(W)
    U = np.empty((3, W))
    inv_ks = 1.0 / ks
    inv_k2 = 1.0 / (ks * ks)
    r_off = 0.0  # the farthest cell point from the centre, in cell widths
    for q in range(Q):
        r_off = max(r_off, np.sqrt(cell_off[q, 0] * cell_off[q, 0] + cell_off[q, 1] * cell_off[q, 1]))
    prev = np.empty((K, W), np.bool_)  # spring engaged before this sample
    for k in range(K):
        for w in range(seg[k, 4]):
            prev[k, w] = act[seg[k, 1], gidx[seg[k, 5] + w]]
    for r in body_rows:  # engaged exactly where in contact now
        act[r, :] = False
    for k in range(K):
        nw, row, geom = seg[k, 4], seg[k, 1], seg[k, 0]
        jb, jl = seg[k, 2], seg[k, 3]
        off, koff, fric = seg[k, 5], seg[k, 6], dims[k, 3]
        # the segment's summed contact: total force F, normal force Fn, contact normal n_c (hand -> object)
        fx, fy, fz, fn = poses[k, 0], poses[k, 1], poses[k, 2], poses[k, 3]
        nx, ny, nz = poses[k, 4], poses[k, 5], poses[k, 6]
        c = -1.0 / max(np.sqrt(nx * nx + ny * ny + nz * nz), 1e-12)
        c2 = 1.0 / (fn * kt)
        fx, fy, fz = fx * c2, fy * c2, fz * c2
        nx, ny, nz = nx * c, ny * c, nz * c
        # M (5, 4) = C [field <- world rotation; n_c; F / (Fn ks)] (5, 3) @ B [link rotation | link origin -
        # field origin] (3, 4)
        for m in range(3):
            B[m, 0], B[m, 1], B[m, 2] = frot[jl, 3 * m], frot[jl, 3 * m + 1], frot[jl, 3 * m + 2]
            B[m, 3] = fpos[jl, m] - fpos[jb, m]
            C[0, m], C[1, m], C[2, m] = frot[jb, 3 * m], frot[jb, 3 * m + 1], frot[jb, 3 * m + 2]
        C[3, 0], C[3, 1], C[3, 2] = nx, ny, nz
        C[4, 0], C[4, 1], C[4, 2] = fx, fy, fz
        for i in range(5):
            for j in range(4):
                s = 0.0
                for m in range(3):
                    s += C[i, m] * B[m, j]
                M[i, j] = s
        # the taxels in the field frame: positions, shear axes (rows 0-2 of M on the local columns), the
        # facing cosine (row 3 on the normals), the engine friction along the shear axes (row 4)
        for w in range(nw):
            col = off + w
            for h in range(3):
                for i in range(3):
                    X[3 * h + i, w] = M[i, 0] * loc[0, h, col] + M[i, 1] * loc[1, h, col] \
                        + M[i, 2] * loc[2, h, col] + M[i, 3] * loc[3, h, col]
                if h > 0:
                    E[h - 1, w] = M[4, 0] * loc[0, h, col] + M[4, 1] * loc[1, h, col] \
                        + M[4, 2] * loc[2, h, col] + M[4, 3] * loc[3, h, col]
            X[9, w] = M[3, 0] * loc[0, 3, col] + M[3, 1] * loc[1, 3, col] + M[3, 2] * loc[2, 3, col] \
                + M[3, 3] * loc[3, 3, col]
        # gaps of the facing taxels' cell points, limited to contact_range_m beyond the closest one
        dk0, dk1, dk2 = dims[k, 0], dims[k, 1], dims[k, 2]
        if Q > 1:  # skip the taxels none of whose cell points can come within that limit: a cell point
            # lies within cell x r_off of the centre, and the distance is 1-Lipschitz (1 nm for rounding)
            cut = inf
            for w in range(nw):
                gc = inf
                if X[9, w] > FACING_COS:
                    gc = _sdf(geom, dk0, dk1, dk2, X[0, w], X[1, w], X[2, w])
                    cut = min(cut, gc + cell[off + w] * r_off)
                depth[w] = gc  # (scratch: the centre's gap)
            cut += contact_range_m + 1e-9 * (1.0 + abs(cut))
        gmin = inf
        for w in range(nw):
            cw = cell[off + w]
            facing = X[9, w] > FACING_COS and (Q == 1 or depth[w] - cw * r_off <= cut)
            for q in range(Q):
                if not facing:
                    g = inf
                elif Q == 1:
                    g = _sdf(geom, dk0, dk1, dk2, X[0, w], X[1, w], X[2, w])
                else:  # the cell point P + c (ox sx + oy sy)
                    cx, cy = cw * cell_off[q, 0], cw * cell_off[q, 1]
                    g = _sdf(geom, dk0, dk1, dk2, X[0, w] + X[3, w] * inv_ks * cx + X[6, w] * inv_ks * cy,
                             X[1, w] + X[4, w] * inv_ks * cx + X[7, w] * inv_ks * cy,
                             X[2, w] + X[5, w] * inv_ks * cx + X[8, w] * inv_ks * cy)
                gs[w * Q + q] = g
                if g < gmin:
                    gmin = g
        lim = gmin + contact_range_m
        nf = 0  # the finite gaps (the others never bound d0)
        for i in range(nw * Q):
            if gs[i] > lim:
                gs[i] = inf
            else:
                buf[nf] = gs[i]
                nf += 1
        # Winkler: d0 = min over m of (Fn / k + sum of the m smallest gaps) / m (k / Q per cell point)
        d0 = _winkler_depth(buf, nf, fn / skin_k * Q)
        nl = 0
        for w in range(nw):
            if Q == 1:
                dp = max(d0 - gs[w], 0.0)
            else:
                dp = 0.0
                for q in range(Q):
                    dp += max(d0 - gs[w * Q + q], 0.0)
                dp = dp / Q
            depth[w] = dp
            fnk[w] = 0.0
            if dp != 0.0:
                loaded[nl] = w
                nl += 1
        # the skin spread (kernel x stiffness) of the loaded taxels' depths, summed in ascending order
        for t in range(nl):
            v = loaded[t]
            dv = depth[v]
            base = koff + v * nw
            for w in range(nw):
                fnk[w] += kern_t[base + w] * dv
        # stick-slip shear along (sx, sy)
        sx = sy = sz = 0.0  # (redistribute) the segment's shear minus the engine's force, field frame x ks
        tot = 0.0
        for w in range(nw):
            t = gidx[off + w]
            f = fnk[w]
            touch = f > min_normal_N
            fn_t = f if touch else 0.0
            px, py, pz = X[0, w], X[1, w], X[2, w]
            if prev[k, w]:
                ax, ay, az = anc[row, 0, t], anc[row, 1, t], anc[row, 2, t]
            else:
                ax, ay, az = px, py, pz
            dx, dy, dz = ax - px, ay - py, az - pz
            u0 = dx * X[3, w] + dy * X[4, w] + dz * X[5, w]
            u1 = dx * X[6, w] + dy * X[7, w] + dz * X[8, w]
            e0 = e1 = 0.0
            if engine_shear:
                e0 = E[0, w] * fn_t
                e1 = E[1, w] * fn_t
                u0 += e0
                u1 += e1
            mag = np.sqrt(u0 * u0 + u1 * u1)
            cone = fr[off + w] * fric * fn_t
            if mag > cone:  # slip: limit to the cone, re-anchor so the spring carries the rest
                sc = cone / max(mag, cone + 1e-300)
                u0 *= sc
                u1 *= sc
                s0, s1 = u0 - e0, u1 - e1
                ax = (X[3, w] * s0 + X[6, w] * s1) * inv_k2 + px
                ay = (X[4, w] * s0 + X[7, w] * s1) * inv_k2 + py
                az = (X[5, w] * s0 + X[8, w] * s1) * inv_k2 + pz
            act[row, t] = touch
            anc[row, 0, t] = ax
            anc[row, 1, t] = ay
            anc[row, 2, t] = az
            U[0, w], U[1, w], U[2, w] = u0, u1, cone
            if redistribute:
                v0, v1 = u0 - e0, u1 - e1
                sx += X[3, w] * v0 + X[6, w] * v1
                sy += X[4, w] * v0 + X[7, w] * v1
                sz += X[5, w] * v0 + X[8, w] * v1
                tot += fn_t
        for w in range(nw):
            t = gidx[off + w]
            u0, u1 = U[0, w], U[1, w]
            if redistribute:  # net = the engine's force; each taxel held in its cone
                f = fnk[w]
                fn_t = f if f > min_normal_N else 0.0
                wgt = (fn_t / tot if tot > 0 else 0.0) * inv_k2
                u0 = u0 - (sx * X[3, w] + sy * X[4, w] + sz * X[5, w]) * wgt
                u1 = u1 - (sx * X[6, w] + sy * X[7, w] + sz * X[8, w]) * wgt
                mag = np.sqrt(u0 * u0 + u1 * u1)
                if mag > U[2, w]:
                    sc = U[2, w] / max(mag, 1e-300)
                    u0 *= sc
                    u1 *= sc
            out[t, 0] += u0
            out[t, 1] += u1
            out[t, 2] += fnk[w]
    return out


@_jit
def rigid_field(poses: np.ndarray, frames: np.ndarray, seg: np.ndarray, dims: np.ndarray, loc: np.ndarray,
                kern_t: np.ndarray, fr: np.ndarray, cell: np.ndarray, gidx: np.ndarray, cell_off: np.ndarray,
                body_rows: np.ndarray, prm: np.ndarray, act: np.ndarray, anc: np.ndarray) -> np.ndarray:
    """One sample of the rigid contact field, (368, 3) N (x, y shear, z normal), from the engine's
    summed contacts and the raw link and body poses (see :meth:`twin.tactile.field.ContactField._loads`
    and ``_rigid_pack`` for the model; this is the same computation, segment by segment).

    ``poses`` (R, 7): rows 0..K-1 the K segments' summed contact (total force on the hand F (3) N,
    normal force Fn N, summed contact normal on the object (3)), then pose rows (position m,
    quaternion xyzw) composed with the static ``frames`` (R, 8) (see :func:`_frames`): the loaded
    bodies' field frames and the loaded links' frames. ``seg`` (K, 7) int per segment: shape kind,
    stick-state row, pose row of its body, pose row of its link, taxel count n_k, its link's first
    column in the per-taxel arrays, its link's offset in ``kern_t``; ``dims`` (K, 4) the body's
    analytic shape in its field frame and its friction coefficient. The sensored links' static data,
    link after link (the field's slot order; n_k columns each): ``loc`` (4, 4, 368) the homogeneous
    taxel data in the link frame ([coordinate, column: position, ks sx, ks sy, normal, taxel]),
    ``kern_t`` the transposed skin-spread kernels x skin stiffness (n_k x n_k per link, [from, to]
    row-major) N/m, ``fr`` the skin friction factor, ``cell`` m the cell widths, ``gidx`` the server
    taxel index; ``cell_off`` (Q, 2) the cell points (in cell widths along sx, sy); ``body_rows`` the
    stick-state rows of the loaded bodies; ``prm`` (6,): contact range m, min normal N, shear
    stiffness N/m, skin stiffness N/m, engine shear (0/1), redistribute (0/1)
    (``FieldParams.springs_redistribute``, see ``ContactField._redistribute``); ``act`` (B, 369) bool
    and ``anc`` (B, 3, 369) m the stick-slip state (updated in place).
    """
    return _rigid(poses, frames, seg, dims, loc, kern_t, fr, cell, gidx, cell_off, body_rows, prm, act, anc)


@_jit
def _transduce(f: np.ndarray, perm3: np.ndarray, blocks: np.ndarray, maps_t: np.ndarray, hyst: np.ndarray,
               band_half: float, rest: np.ndarray, baseline: np.ndarray, nominal: np.ndarray, hot: np.ndarray,
               counts: np.ndarray, newtons: np.ndarray, touched: np.ndarray) -> None:
    """One transducer sample on flat (1104,) arrays (see :func:`transduce_sample`): ``counts`` and
    ``newtons`` hold the unloaded reading on entry and the reading on return; only the blocks that
    carry load are computed (``touched`` (nb,) bool: the blocks whose forces may be non-zero; the
    others are all zero). ``hyst`` and ``hot`` (nb,) bool (the block's play-operator state may be
    non-zero) are updated in place: an unloaded block's state is the band [0, 0], i.e. zero."""
    dmax = 0
    for b in range(blocks.shape[0]):
        dmax = max(dmax, blocks[b, 1])
    acc = np.empty(dmax)
    nz_j = np.empty(dmax, np.int64)
    nz_x = np.empty(dmax)
    for b in range(blocks.shape[0]):
        s, d, o = blocks[b, 0], blocks[b, 1], blocks[b, 2]
        nz = 0
        if touched[b]:
            for j in range(d):
                x = f[perm3[s + j]]
                if x != 0.0:
                    nz_j[nz] = j
                    nz_x[nz] = x
                    nz += 1
        if nz == 0:  # reads its rest reading (already in counts / newtons)
            if hot[b]:
                for i in range(d):
                    hyst[perm3[s + i]] = 0.0
                hot[b] = False
            continue
        hot[b] = True
        for i in range(d):
            acc[i] = 0.0
        for q in range(nz):  # the block's map, column by column over the loaded inputs (ascending)
            col = o + nz_j[q] * d
            x = nz_x[q]
            for i in range(d):
                acc[i] += maps_t[col + i] * x
        for i in range(d):
            t = perm3[s + i]
            v = acc[i]
            band = abs(v) * band_half
            h = max(hyst[t], v - band)
            h = min(h, v + band)
            hyst[t] = h
            c = np.rint(h + rest[t])
            c = min(max(c, 0.0), 65535.0)
            counts[t] = np.uint16(c)
            newtons[t] = (c - baseline[t]) / nominal[t]


@_jit
def transduce_sample(f: np.ndarray, perm3: np.ndarray, blocks: np.ndarray, tblock: np.ndarray, maps_t: np.ndarray,
                     hyst: np.ndarray, band_half: float, rest: np.ndarray, i: int, baseline: np.ndarray,
                     nominal: np.ndarray, hot: np.ndarray, counts: np.ndarray, newtons: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
    """One transducer sample (see :meth:`twin.tactile.transducer.Transducer.sample`): counts (368, 3)
    uint16 and newtons (368, 3) N.

    ``f`` (368, 3) N, server order; ``perm3`` (1104,) the flat server index of each grouped component;
    ``blocks`` (nb, 3) int (start in the grouped order, size 3 m, start in the flat ``maps_t``),
    ``tblock`` (368,) int the block of each taxel, ``maps_t`` flat LSB/N (each module block's (3 m, 3 m)
    map column-major); ``hyst`` (368, 3) the play operator's state in counts above rest (updated in place), ``band_half`` = hysteresis_frac / 2;
    ``rest`` (B, 368, 3) counts (noise + baseline + drift) of the samples drawn ahead, ``i`` this
    sample's row; ``baseline``, ``nominal`` (1104,) counts and LSB/N; ``hot`` (nb,) bool per block: its
    play-operator state may be non-zero (updated in place); ``counts`` (368, 3) uint16 and ``newtons``
    (368, 3) N: this sample's unloaded reading, overwritten where a block carries load and returned.
    """
    touched = np.zeros(blocks.shape[0], np.bool_)
    for t in range(f.shape[0]):
        if f[t, 0] != 0.0 or f[t, 1] != 0.0 or f[t, 2] != 0.0:
            touched[tblock[t]] = True
    _transduce(f.reshape(-1), perm3, blocks, maps_t, hyst.reshape(-1), band_half, rest[i].reshape(-1), baseline,
               nominal, hot, counts.reshape(-1), newtons.reshape(-1), touched)
    return counts, newtons


@_jit
def rigid_sample(poses: np.ndarray, frames: np.ndarray, seg: np.ndarray, dims: np.ndarray, loc: np.ndarray,
                 kern_t: np.ndarray, fr: np.ndarray, cell: np.ndarray, gidx: np.ndarray, cell_off: np.ndarray,
                 body_rows: np.ndarray, prm: np.ndarray, act: np.ndarray, anc: np.ndarray, perm3: np.ndarray,
                 blocks: np.ndarray, tblock: np.ndarray, maps_t: np.ndarray, hyst: np.ndarray, band_half: float,
                 rest: np.ndarray, i: int, baseline: np.ndarray, nominal: np.ndarray, hot: np.ndarray,
                 counts: np.ndarray, newtons: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`rigid_field` then :func:`transduce_sample` of its field, in one call (arguments as
    theirs): the field (368, 3) N, counts (368, 3) uint16 and newtons (368, 3) N."""
    out = _rigid(poses, frames, seg, dims, loc, kern_t, fr, cell, gidx, cell_off, body_rows, prm, act, anc)
    touched = np.zeros(blocks.shape[0], np.bool_)  # the modules of the loaded segments' taxels
    for k in range(seg.shape[0]):
        for w in range(seg[k, 4]):
            touched[tblock[gidx[seg[k, 5] + w]]] = True
    _transduce(out.reshape(-1), perm3, blocks, maps_t, hyst.reshape(-1), band_half, rest[i].reshape(-1), baseline,
               nominal, hot, counts.reshape(-1), newtons.reshape(-1), touched)
    return out, counts, newtons


@_jit
def predict_block(bits: np.ndarray, noise: np.ndarray, drift: np.ndarray, rest: np.ndarray, i: int,
                  d0: np.ndarray, a: float, mul3: np.ndarray, off3: np.ndarray, std3: np.ndarray,
                  baseline: np.ndarray, stepping: bool, idle: np.ndarray, idle_N: np.ndarray,
                  nominal: np.ndarray) -> None:
    """Drift walk and rest readings of a noise block's samples ``i..B-1`` (see
    :meth:`twin.tactile.transducer.Transducer._predict`): ``bits`` (B, 1104) uint16 innovations,
    ``noise`` (B, 1104) standard normals, ``d0`` (1104,) LSB the drift before sample ``i``, ``a`` the
    decay per step, innovation = bits x ``mul3`` - ``off3`` per axis (LSB), ``std3`` the noise std per
    axis (LSB), ``baseline`` (1104,) counts; without ``stepping`` the drift stays ``d0``. Writes
    ``drift`` and ``rest`` (B, 1104) (noise + baseline + drift) for those samples, and their unloaded
    readings: ``idle`` (B, 1104) uint16 counts (the rest reading rounded and clamped) and ``idle_N``
    (B, 1104) N (through ``nominal`` (1104,) LSB/N)."""
    B, n = noise.shape
    d = d0.copy()
    for k in range(i, B):  # sample by sample: contiguous rows
        for e in range(n):
            ax = e % 3
            if stepping:
                d[e] = d[e] * a + (bits[k, e] * mul3[ax] - off3[ax])
            drift[k, e] = d[e]
            r = noise[k, e] * std3[ax] + baseline[e] + d[e]
            rest[k, e] = r
            c = min(max(np.rint(r), 0.0), 65535.0)
            idle[k, e] = np.uint16(c)
            idle_N[k, e] = (c - baseline[e]) / nominal[e]


@_jit
def taxel_poses(lp: np.ndarray, slot: np.ndarray, local: np.ndarray, P: np.ndarray, Fr: np.ndarray) -> None:
    """World taxel positions ``P`` (n, 3) m and frames ``Fr`` (n, 3, 3) (columns sx, sy, n) from the link
    poses ``lp`` (L, 7) (position m, quaternion xyzw; rotation as PyBullet's getMatrixFromQuaternion),
    each taxel's link ``slot`` (n,) and its local position and frame ``local`` (n, 3, 4)."""
    L = lp.shape[0]
    R = np.empty((L, 3, 3))
    for l in range(L):
        m = _rot9(lp[l, 3], lp[l, 4], lp[l, 5], lp[l, 6])
        for a in range(3):
            R[l, a, 0], R[l, a, 1], R[l, a, 2] = m[3 * a], m[3 * a + 1], m[3 * a + 2]
    for i in range(P.shape[0]):
        l = slot[i]
        for a in range(3):
            for c in range(4):
                v = R[l, a, 0] * local[i, 0, c] + R[l, a, 1] * local[i, 1, c] + R[l, a, 2] * local[i, 2, c]
                if c == 0:
                    P[i, a] = v + lp[l, a]
                else:
                    Fr[i, a, c - 1] = v


@_jit
def soft_field(x: np.ndarray, tets: np.ndarray, dm_inv: np.ndarray, vol: np.ndarray, mat: np.ndarray,
               cpos: np.ndarray, cnrm: np.ndarray, cslot: np.ndarray, P: np.ndarray, Fr: np.ndarray,
               cell_m: np.ndarray, cell_off: np.ndarray, slot_start: np.ndarray, slot_taxels: np.ndarray,
               spread: np.ndarray, spread_start: np.ndarray, taxel_mu: np.ndarray) -> np.ndarray:
    """One soft body's field (368, 3) N (x, y shear; z normal), as
    :meth:`twin.tactile.field.ContactField._soft_field` computes it (see :mod:`twin.tactile.soft`).

    ``x`` (M, 3) m the deformed nodes; ``tets`` (T, 4), ``dm_inv`` (T, 3, 3), ``vol`` (T,) m^3 the rest
    mesh; ``mat`` (13,): mu Pa, lambda Pa, node mass kg, gravity (3) m/s^2, node reach m, Young's modulus
    Pa, Poisson ratio, link surface radius m, patch floor m, minimum facing cosine, friction of the
    object; ``cpos`` (C, 3) m, ``cnrm`` (C, 3) the engine's contact points and normals (towards the
    body), ``cslot`` (C,) the sensored slot each touches (-1: not the hand's, or not sensored);
    ``P`` (n, 3) m, ``Fr`` (n, 3, 3) the taxels' world poses, ``cell_m`` (n,) m their cell widths,
    ``cell_off`` (Q, 2) the cell points; ``slot_taxels`` the taxels of slot s at
    ``slot_start[s]:slot_start[s + 1]``, ``spread`` the slots' row-major spread matrices from
    ``spread_start[s]``; ``taxel_mu`` (n,) the skin friction.
    """
    n = P.shape[0]
    out = np.zeros((n, 3))
    C = cpos.shape[0]
    M = x.shape[0]
    mu, lam, m_node, reach = mat[0], mat[1], mat[2], mat[6]
    # elastic node forces (Bullet's stable Neo-Hookean), then u = -f_el - m g
    f = np.zeros((M, 3))
    Ds = np.empty((3, 3))
    F = np.empty((3, 3))
    cof = np.empty((3, 3))
    h = np.empty(3)
    for t in range(tets.shape[0]):
        i0 = tets[t, 0]
        for a in range(3):
            for k in range(3):
                Ds[a, k] = x[tets[t, k + 1], a] - x[i0, a]
        for a in range(3):
            for b in range(3):
                F[a, b] = Ds[a, 0] * dm_inv[t, 0, b] + Ds[a, 1] * dm_inv[t, 1, b] + Ds[a, 2] * dm_inv[t, 2, b]
        ic = 0.0
        for a in range(3):
            for b in range(3):
                ic += F[a, b] * F[a, b]
        fa, fb, fc, fd, fe, fg, fh, fi, fk = F[0, 0], F[0, 1], F[0, 2], F[1, 0], F[1, 1], F[1, 2], F[2, 0], F[2, 1], F[2, 2]
        cof[0, 0], cof[0, 1], cof[0, 2] = fe * fk - fg * fi, fg * fh - fd * fk, fd * fi - fe * fh
        cof[1, 0], cof[1, 1], cof[1, 2] = fc * fi - fb * fk, fa * fk - fc * fh, fb * fh - fa * fi
        cof[2, 0], cof[2, 1], cof[2, 2] = fb * fg - fc * fe, fc * fd - fa * fg, fa * fe - fb * fd
        J = fa * cof[0, 0] + fb * cof[0, 1] + fc * cof[0, 2]
        s1 = mu * (1.0 - 1.0 / (ic + 1.0))
        s2 = lam * (J - 1.0) - 0.75 * mu
        for a in range(3):
            for k in range(3):  # H[a, k] = -V0 sum_b P[a, b] dm_inv[k, b]: the force on node k + 1
                acc = 0.0
                for b in range(3):
                    acc += (F[a, b] * s1 + cof[a, b] * s2) * dm_inv[t, k, b]
                h[k] = -vol[t] * acc
                f[tets[t, k + 1], a] += h[k]
            f[i0, a] += -(h[0] + h[1] + h[2])
    # each node's external force goes to its nearest contact point (split among equally near ones)
    force = np.zeros((C, 3))
    d = np.empty(C)
    for m in range(M):
        dmin = np.inf
        for c in range(C):
            dx, dy, dz = x[m, 0] - cpos[c, 0], x[m, 1] - cpos[c, 1], x[m, 2] - cpos[c, 2]
            d[c] = np.sqrt(dx * dx + dy * dy + dz * dz)
            dmin = min(dmin, d[c])
        if not dmin < reach:
            continue
        cnt = 0
        for c in range(C):
            if d[c] <= dmin + 1e-4:
                cnt += 1
        for c in range(C):
            if d[c] <= dmin + 1e-4:
                for a in range(3):
                    force[c, a] += (-f[m, a] - m_node * mat[3 + a]) / cnt
    # the hand's loaded contacts, their links' loads and Hertz radii
    L = slot_start.shape[0] - 1
    fn = np.zeros(C)
    total = np.zeros(L)
    for c in range(C):
        if cslot[c] >= 0:
            fn[c] = force[c, 0] * cnrm[c, 0] + force[c, 1] * cnrm[c, 1] + force[c, 2] * cnrm[c, 2]
            if fn[c] > 0:
                total[cslot[c]] += fn[c]
    e_star = mat[7] / (1.0 - mat[8] * mat[8])
    load = np.zeros(n)
    shear = np.zeros((n, 3))
    Q = cell_off.shape[0]
    w = np.empty(n)
    for c in range(C):
        s = cslot[c]
        if s < 0 or not fn[c] > 0:
            continue
        ah = np.cbrt(3.0 * max(total[s], 0.0) * mat[9] / (4.0 * e_star))
        a2 = ah * ah + mat[10] * mat[10]  # hypot(Hertz radius, patch floor) squared
        wsum = 0.0
        for j in range(slot_start[s], slot_start[s + 1]):
            t = slot_taxels[j]
            facing = cnrm[c, 0] * Fr[t, 0, 2] + cnrm[c, 1] * Fr[t, 1, 2] + cnrm[c, 2] * Fr[t, 2, 2]
            acc = 0.0
            if facing >= mat[11]:
                for q in range(Q):
                    u0, u1 = cell_off[q, 0] * cell_m[t], cell_off[q, 1] * cell_m[t]
                    r2 = 0.0
                    for a in range(3):
                        dd = P[t, a] + u0 * Fr[t, a, 0] + u1 * Fr[t, a, 1] - cpos[c, a]
                        r2 += dd * dd
                    acc += np.sqrt(max(1.0 - r2 / a2, 0.0))
                acc /= Q
            w[t] = acc
            wsum += acc
        if not wsum > 0:
            continue
        ft = np.empty(3)
        for a in range(3):
            ft[a] = force[c, a] - fn[c] * cnrm[c, a]
        for j in range(slot_start[s], slot_start[s + 1]):
            t = slot_taxels[j]
            wt = w[t] / wsum
            load[t] += fn[c] * wt
            for a in range(3):
                shear[t, a] -= wt * ft[a]
    # the skin spread per contacted link, the normal part of the shear removed, the friction cap
    for s in range(L):
        if not total[s] > 0:
            continue
        k0, k1 = slot_start[s], slot_start[s + 1]
        k = k1 - k0
        g0 = spread_start[s]
        sl = np.zeros(k)
        ss = np.zeros((k, 3))
        for i in range(k):
            for j in range(k):
                gij = spread[g0 + i * k + j]
                if gij != 0.0:
                    tj = slot_taxels[k0 + j]
                    sl[i] += gij * load[tj]
                    for a in range(3):
                        ss[i, a] += gij * shear[tj, a]
        for i in range(k):
            t = slot_taxels[k0 + i]
            nz = ss[i, 0] * Fr[t, 0, 2] + ss[i, 1] * Fr[t, 1, 2] + ss[i, 2] * Fr[t, 2, 2]
            for a in range(3):
                ss[i, a] -= nz * Fr[t, a, 2]
            lim = mat[12] * taxel_mu[t] * sl[i]
            mag = np.sqrt(ss[i, 0] ** 2 + ss[i, 1] ** 2 + ss[i, 2] ** 2)
            sc = lim / max(mag, 1e-15) if mag > lim else 1.0
            for b in range(2):
                out[t, b] = sc * (ss[i, 0] * Fr[t, 0, b] + ss[i, 1] * Fr[t, 1, b] + ss[i, 2] * Fr[t, 2, b])
            out[t, 2] = sl[i]
    return out


def warm_up() -> float:
    """Compile (or load from the on-disk cache) the kernels on tiny inputs; returns the seconds it took
    (the first call of a process; later calls return at once). A compilation (no cache yet) says so on
    stderr."""
    global _WARM
    if not enabled() or _WARM:
        return 0.0
    t0 = time.perf_counter()
    W = 2
    poses = np.zeros((3, 7))
    poses[:, 3] = 1.0
    poses[1:, 6] = 1.0
    frames = np.zeros((3, 8))
    frames[1, 0], frames[1, 7] = 1.0, 1.0
    seg = np.array([[GEOM_BOX, 0, 1, 2, W, 0, 0]], np.int64)
    field = (poses, frames, seg, np.ones((1, 4)), np.zeros((4, 4, W)), np.zeros(W * W), np.zeros(W), np.zeros(W),
             np.zeros(W, np.int64), np.zeros((9, 2)), np.zeros(1, np.int64),
             np.array([4e-3, 1e-4, 2000.0, 2000.0, 1.0, 1.0]), np.zeros((1, 369), np.bool_), np.zeros((1, 3, 369)))
    rigid_field(*field)
    maps = (np.arange(3), np.array([[0, 3, 0]], np.int64), np.zeros(368, np.int64), np.zeros(9))
    hot = np.zeros(1, np.bool_)
    rigid_sample(*field, *maps, np.zeros((368, 3)), 0.01, np.zeros((1, 368, 3)), 0, np.zeros(1104), np.ones(1104), hot,
                 np.zeros((368, 3), np.uint16), np.zeros((368, 3)))
    z = np.zeros(3)
    transduce_sample(np.zeros((1, 3)), *maps, np.zeros((1, 3)), 0.01, np.zeros((1, 1, 3)), 0, z, np.ones(3), hot,
                     np.zeros((1, 3), np.uint16), np.zeros((1, 3)))
    q = np.array([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]])
    taxel_poses(q, np.zeros(1, np.int64), np.zeros((1, 3, 4)), np.zeros((1, 3)), np.zeros((1, 3, 3)))
    b2 = np.zeros((1, 3))
    predict_block(np.zeros((1, 3), np.uint16), b2, b2.copy(), b2.copy(), 0, z, 1.0, z, z, z, z, True,
                  np.zeros((1, 3), np.uint16), b2.copy(), np.ones(3))
    tet = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    one = np.array([0, 1], np.int64)
    soft_field(tet, np.array([[0, 1, 2, 3]], np.int64), np.eye(3)[None], np.array([1.0 / 6.0]), np.ones(13),
               np.zeros((1, 3)), np.array([[0.0, 0.0, 1.0]]), np.zeros(1, np.int64), np.zeros((1, 3)),
               np.eye(3)[None], np.ones(1), np.zeros((1, 2)), one, np.zeros(1, np.int64), np.ones(1), one, np.ones(1))
    _WARM = True
    dt = time.perf_counter() - t0
    if dt > 3.0:
        print(f"[twin] compiled the tactile kernels in {dt:.0f} s (cached for later runs)", file=sys.stderr)
    return dt
