"""Compiled hot paths of the tactile emulation (numba), one call per sensor sample.

Two kernels replace the per-sample array work of the NumPy reference code, which stays in
:mod:`twin.tactile.field` and :mod:`twin.tactile.transducer` as the reference the tests compare
against:

* :func:`rigid_field` - every loaded (rigid body, sensored link) segment of one sample: taxel
  poses in the body's field frame, the facing test and the signed distance to the body's
  analytic shape, the Winkler solve and the skin spread, the stick-slip update of the springs
  (state arrays updated in place) and the scatter into the ``(369, 3)`` output.
* :func:`transduce_sample` - the per-module linear maps (spread, Poisson shear, coupling,
  sensitivity) on the modules that carry load, the hysteresis play operator, the rest reading,
  rounding and the reading in newtons.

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
def _sdf(geom: int, d: np.ndarray, x: float, y: float, z: float) -> float:
    """Signed distance (m, < 0 inside) of a point in the shape frame to one analytic primitive
    (``d``: PyBullet's collision dimensions, see :func:`twin.tactile.field.sdf_geom`)."""
    if geom == GEOM_BOX:
        qx = abs(x) - 0.5 * d[0]
        qy = abs(y) - 0.5 * d[1]
        qz = abs(z) - 0.5 * d[2]
        inside = min(max(max(qx, qy), qz), 0.0)
        qx = max(qx, 0.0)
        qy = max(qy, 0.0)
        qz = max(qz, 0.0)
        return np.sqrt(qx * qx + qy * qy + qz * qz) + inside
    if geom == GEOM_SPHERE:
        return np.sqrt(x * x + y * y + z * z) - d[0]
    if geom == GEOM_CYLINDER:
        rad = np.sqrt(x * x + y * y) - d[1]
        h = abs(z) - 0.5 * d[0]
        a = max(rad, 0.0)
        b = max(h, 0.0)
        return np.sqrt(a * a + b * b) + min(max(rad, h), 0.0)
    if geom == GEOM_CAPSULE:
        half = 0.5 * d[0]
        dz = z - min(max(z, -half), half)
        return np.sqrt(x * x + y * y + dz * dz) - d[1]
    # plane: dims[0:3] is its normal
    nn = max(np.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]), 1e-12)
    return (x * d[0] + y * d[1] + z * d[2]) / nn


@_jit
def rigid_field(a: np.ndarray, local4: np.ndarray, geom: np.ndarray, dims: np.ndarray, kern: np.ndarray,
                mu: np.ndarray, gidx: np.ndarray, cell: np.ndarray, cell_off: np.ndarray, seg_row: np.ndarray,
                body_rows: np.ndarray,
                act: np.ndarray, anc: np.ndarray, contact_range_m: float, min_normal_N: float,
                shear_k_N_per_m: float, engine_shear: bool, redistribute: bool, out: np.ndarray,
                fnk: np.ndarray) -> None:
    """One sample of the rigid contact field (see :meth:`twin.tactile.field.ContactField._loads` and
    ``_rigid_pack`` for the model; this is the same computation, segment by segment).

    ``a`` (K, 35) the per-segment rows of ``_RigidSample.a``; ``local4`` (K, 4, 4 W), ``kern``
    (K, W, W) N/m, ``mu`` (K, W), ``gidx`` (K, W) (368 on padding), ``cell`` (K, W) m the cell widths
    and ``cell_off`` (Q, 2) the cell points (in cell widths along sx, sy) from the plan; ``geom`` (K,) and
    ``dims`` (K, 3) the analytic shape of each segment's body in its field frame; ``seg_row`` (K,)
    the stick-state row of each segment, ``body_rows`` the rows of the loaded bodies; ``act``
    (B, 369) bool and ``anc`` (B, 3, 369) m the stick-slip state (updated in place); ``redistribute``:
    the reading's net per segment is set to the engine's force (``FieldParams.springs_redistribute``,
    see ``ContactField._redistribute``; the state is not affected). Writes the
    loads into ``out`` (369, 3) N (added: x, y shear, z normal; row 368 is scratch) and the spread
    normal loads into ``fnk`` (K, W) N.
    """
    K = a.shape[0]
    W = kern.shape[1]
    inf = np.inf
    X = np.empty((5, 4 * W))
    M = np.empty((5, 4))
    Q = cell_off.shape[0]
    gs = np.empty(W * Q)
    srt = np.empty(W * Q)
    depth = np.empty(W)
    inv_ks = 1.0 / shear_k_N_per_m
    U = np.empty((3, W))
    prev = np.empty((K, W), np.bool_)  # spring engaged before this sample
    for k in range(K):
        for w in range(W):
            prev[k, w] = act[seg_row[k], gidx[k, w]]
    for r in body_rows:  # engaged exactly where in contact now
        act[r, :] = False
    for k in range(K):
        ak = a[k]
        # M (5, 4) = [field <- world rotation; n_c; F / (Fn ks)] (5, 3) @ [link rotation | offset] (3, 4)
        for i in range(5):
            for j in range(4):
                s = 0.0
                for m in range(3):
                    s += ak[18 + 3 * i + m] * ak[6 * m + j]
                M[i, j] = s
        for i in range(5):
            for c in range(4 * W):
                X[i, c] = M[i, 0] * local4[k, 0, c] + M[i, 1] * local4[k, 1, c] + M[i, 2] * local4[k, 2, c] \
                    + M[i, 3] * local4[k, 3, c]
        # gaps of the facing taxels, limited to contact_range_m beyond the closest one
        gmin = inf
        for w in range(W):
            facing = X[3, 3 * W + w] > FACING_COS
            c0, c1 = W + w, 2 * W + w
            for q in range(Q):
                if not facing:
                    g = inf
                elif Q == 1:
                    g = _sdf(geom[k], dims[k], X[0, w], X[1, w], X[2, w])
                else:  # the cell point P + c (ox sx + oy sy)
                    cx, cy = cell[k, w] * cell_off[q, 0], cell[k, w] * cell_off[q, 1]
                    g = _sdf(geom[k], dims[k], X[0, w] + X[0, c0] * inv_ks * cx + X[0, c1] * inv_ks * cy,
                             X[1, w] + X[1, c0] * inv_ks * cx + X[1, c1] * inv_ks * cy,
                             X[2, w] + X[2, c0] * inv_ks * cx + X[2, c1] * inv_ks * cy)
                gs[w * Q + q] = g
                if g < gmin:
                    gmin = g
        lim = gmin + contact_range_m
        nf = 0  # the finite gaps (the others never bound d0)
        for i in range(W * Q):
            if gs[i] > lim:
                gs[i] = inf
            else:
                srt[nf] = gs[i]
                nf += 1
        srt[:nf].sort()
        # Winkler: d0 = min over m of (Fn / k + sum of the m smallest gaps) / m (k / Q per cell point)
        csum = 0.0
        d0 = 1e300
        fq = ak[34] * Q
        for m in range(nf):
            csum += srt[m]
            v = (csum + fq) * (1.0 / (m + 1))
            if v < d0:
                d0 = v
        for w in range(W):
            if Q == 1:
                depth[w] = max(d0 - gs[w], 0.0)
            else:
                s = 0.0
                for q in range(Q):
                    s += max(d0 - gs[w * Q + q], 0.0)
                depth[w] = s / Q
        for w in range(W):
            s = 0.0
            for v in range(W):
                s += kern[k, w, v] * depth[v]
            fnk[k, w] = s
        # stick-slip shear along (sx, sy)
        row = seg_row[k]
        fx = fy = fz = 0.0  # (redistribute) the segment's shear minus the engine's force, field frame x ks
        tot = 0.0
        for w in range(W):
            t = gidx[k, w]
            f = fnk[k, w]
            touch = f > min_normal_N
            fn_t = f if touch else 0.0
            px, py, pz = X[0, w], X[1, w], X[2, w]
            if prev[k, w]:
                ax, ay, az = anc[row, 0, t], anc[row, 1, t], anc[row, 2, t]
            else:
                ax, ay, az = px, py, pz
            dx, dy, dz = ax - px, ay - py, az - pz
            c0, c1 = W + w, 2 * W + w
            u0 = dx * X[0, c0] + dy * X[1, c0] + dz * X[2, c0]
            u1 = dx * X[0, c1] + dy * X[1, c1] + dz * X[2, c1]
            e0 = e1 = 0.0
            if engine_shear:
                e0 = X[4, c0] * fn_t
                e1 = X[4, c1] * fn_t
                u0 += e0
                u1 += e1
            mag = np.sqrt(u0 * u0 + u1 * u1)
            cone = mu[k, w] * fn_t
            if mag > cone:  # slip: limit to the cone, re-anchor so the spring carries the rest
                sc = cone / max(mag, cone + 1e-300)
                u0 *= sc
                u1 *= sc
                s0, s1 = u0 - e0, u1 - e1
                inv = 1.0 / (shear_k_N_per_m * shear_k_N_per_m)
                ax = (X[0, c0] * s0 + X[0, c1] * s1) * inv + px
                ay = (X[1, c0] * s0 + X[1, c1] * s1) * inv + py
                az = (X[2, c0] * s0 + X[2, c1] * s1) * inv + pz
            act[row, t] = touch
            anc[row, 0, t] = ax
            anc[row, 1, t] = ay
            anc[row, 2, t] = az
            U[0, w], U[1, w], U[2, w] = u0, u1, cone
            if redistribute:
                v0, v1 = u0 - e0, u1 - e1
                fx += X[0, c0] * v0 + X[0, c1] * v1
                fy += X[1, c0] * v0 + X[1, c1] * v1
                fz += X[2, c0] * v0 + X[2, c1] * v1
                tot += fn_t
        inv_k2 = 1.0 / (shear_k_N_per_m * shear_k_N_per_m)
        for w in range(W):
            t = gidx[k, w]
            u0, u1 = U[0, w], U[1, w]
            if redistribute:  # net = the engine's force; each taxel held in its cone
                f = fnk[k, w]
                fn_t = f if f > min_normal_N else 0.0
                wgt = (fn_t / tot if tot > 0 else 0.0) * inv_k2
                c0, c1 = W + w, 2 * W + w
                u0 = u0 - (fx * X[0, c0] + fy * X[1, c0] + fz * X[2, c0]) * wgt
                u1 = u1 - (fx * X[0, c1] + fy * X[1, c1] + fz * X[2, c1]) * wgt
                mag = np.sqrt(u0 * u0 + u1 * u1)
                if mag > U[2, w]:
                    sc = U[2, w] / max(mag, 1e-300)
                    u0 *= sc
                    u1 *= sc
            out[t, 0] += u0
            out[t, 1] += u1
            out[t, 2] += fnk[k, w]


@_jit
def _transduce(f: np.ndarray, perm3: np.ndarray, blocks: np.ndarray, maps_t: np.ndarray, hyst: np.ndarray,
               band_half: float, rest: np.ndarray, baseline: np.ndarray, nominal: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
    """One loaded transducer sample on flat (1104,) arrays (see :func:`transduce_sample`); returns the
    counts and newtons (1104,); ``hyst`` is updated in place."""
    n = f.shape[0]
    dmax = 0
    for b in range(blocks.shape[0]):
        dmax = max(dmax, blocks[b, 1])
    lin = np.zeros(n)
    acc = np.empty(dmax)
    nz_j = np.empty(dmax, np.int64)
    nz_x = np.empty(dmax)
    for b in range(blocks.shape[0]):
        s, d, o = blocks[b, 0], blocks[b, 1], blocks[b, 2]
        nz = 0
        for j in range(d):
            x = f[perm3[s + j]]
            if x != 0.0:
                nz_j[nz] = j
                nz_x[nz] = x
                nz += 1
        for i in range(d):
            acc[i] = 0.0
        for q in range(nz):  # the block's map, column by column over the loaded inputs (ascending)
            col = o + nz_j[q] * d
            x = nz_x[q]
            for i in range(d):
                acc[i] += maps_t[col + i] * x
        for i in range(d):
            lin[perm3[s + i]] = acc[i]
    counts = np.empty(n, np.uint16)
    newtons = np.empty(n)
    for t in range(n):
        v = lin[t]
        band = abs(v) * band_half
        h = max(hyst[t], v - band)
        h = min(h, v + band)
        hyst[t] = h
        c = np.rint(h + rest[t])
        c = min(max(c, 0.0), 65535.0)
        counts[t] = np.uint16(c)
        newtons[t] = (c - baseline[t]) / nominal[t]
    return counts, newtons


@_jit
def transduce_sample(f: np.ndarray, perm3: np.ndarray, blocks: np.ndarray, maps_t: np.ndarray, hyst: np.ndarray,
                     band_half: float, rest: np.ndarray, i: int, baseline: np.ndarray, nominal: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
    """One transducer sample (see :meth:`twin.tactile.transducer.Transducer.sample`): counts (368, 3)
    uint16 and newtons (368, 3) N.

    ``f`` (368, 3) N, server order; ``perm3`` (1104,) the flat server index of each grouped component;
    ``blocks`` (nb, 3) int (start in the grouped order, size 3 m, start in the flat ``maps_t``),
    ``maps_t`` flat LSB/N (each module block's (3 m, 3 m) map column-major); ``hyst`` (368, 3) the play
    operator's state in counts above rest (updated in place), ``band_half`` = hysteresis_frac / 2;
    ``rest`` (B, 368, 3) counts (noise + baseline + drift) of the samples drawn ahead, ``i`` this
    sample's row; ``baseline``, ``nominal`` (1104,) counts and LSB/N.
    """
    c, nw = _transduce(f.reshape(-1), perm3, blocks, maps_t, hyst.reshape(-1), band_half, rest[i].reshape(-1),
                       baseline, nominal)
    return c.reshape(f.shape), nw.reshape(f.shape)


@_jit
def predict_block(bits: np.ndarray, noise: np.ndarray, drift: np.ndarray, rest: np.ndarray, i: int,
                  d0: np.ndarray, a: float, mul3: np.ndarray, off3: np.ndarray, std3: np.ndarray,
                  baseline: np.ndarray, stepping: bool) -> None:
    """Drift walk and rest readings of a noise block's samples ``i..B-1`` (see
    :meth:`twin.tactile.transducer.Transducer._predict`): ``bits`` (B, 1104) uint16 innovations,
    ``noise`` (B, 1104) standard normals, ``d0`` (1104,) LSB the drift before sample ``i``, ``a`` the
    decay per step, innovation = bits x ``mul3`` - ``off3`` per axis (LSB), ``std3`` the noise std per
    axis (LSB), ``baseline`` (1104,) counts; without ``stepping`` the drift stays ``d0``. Writes
    ``drift`` and ``rest`` (B, 1104) (noise + baseline + drift) for those samples."""
    B, n = noise.shape
    d = d0.copy()
    for k in range(i, B):  # sample by sample: contiguous rows
        for e in range(n):
            ax = e % 3
            if stepping:
                d[e] = d[e] * a + (bits[k, e] * mul3[ax] - off3[ax])
            drift[k, e] = d[e]
            rest[k, e] = noise[k, e] * std3[ax] + baseline[e] + d[e]


@_jit
def taxel_poses(lp: np.ndarray, slot: np.ndarray, local: np.ndarray, P: np.ndarray, Fr: np.ndarray) -> None:
    """World taxel positions ``P`` (n, 3) m and frames ``Fr`` (n, 3, 3) (columns sx, sy, n) from the link
    poses ``lp`` (L, 7) (position m, quaternion xyzw; rotation as PyBullet's getMatrixFromQuaternion),
    each taxel's link ``slot`` (n,) and its local position and frame ``local`` (n, 3, 4)."""
    L = lp.shape[0]
    R = np.empty((L, 3, 3))
    for l in range(L):
        x, y, z, w = lp[l, 3], lp[l, 4], lp[l, 5], lp[l, 6]
        s = 2.0 / (x * x + y * y + z * z + w * w)
        xs, ys, zs = x * s, y * s, z * s
        wx, wy, wz = w * xs, w * ys, w * zs
        xx, xy, xz = x * xs, x * ys, x * zs
        yy, yz, zz = y * ys, y * zs, z * zs
        R[l, 0, 0], R[l, 0, 1], R[l, 0, 2] = 1.0 - (yy + zz), xy - wz, xz + wy
        R[l, 1, 0], R[l, 1, 1], R[l, 1, 2] = xy + wz, 1.0 - (xx + zz), yz - wx
        R[l, 2, 0], R[l, 2, 1], R[l, 2, 2] = xz - wy, yz + wx, 1.0 - (xx + yy)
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
def soft_indent(nodes: np.ndarray, rest: np.ndarray, P: np.ndarray, Fr: np.ndarray, r: float, margin: float,
                keff: float, loads: np.ndarray, nearest: np.ndarray) -> int:
    """Soft body indentation loads (see :meth:`twin.tactile.field.ContactField._soft_normal`): mesh nodes
    ``nodes`` (M, 3) m and their rest shape ``rest`` (M, 3), taxels ``P`` (n, 3) m with frames ``Fr``
    (n, 3, 3); node radius ``r`` m, contact margin m, series stiffness ``keff`` N/m. Writes the loads
    (n,) N before the skin spread and the nearest node (n,) (-1: not a candidate); returns the number of
    candidate taxels (inside the nodes' bounding box grown by ``r``)."""
    M, n = nodes.shape[0], P.shape[0]
    lo = np.empty(3)
    hi = np.empty(3)
    for a in range(3):
        lo[a] = nodes[:, a].min() - r
        hi[a] = nodes[:, a].max() + r
    cand = np.empty(n, np.int64)
    C = 0
    for i in range(n):
        loads[i] = 0.0
        nearest[i] = -1
        if lo[0] <= P[i, 0] <= hi[0] and lo[1] <= P[i, 1] <= hi[1] and lo[2] <= P[i, 2] <= hi[2]:
            cand[C] = i
            C += 1
    if C == 0:
        return 0
    d2 = np.empty((C, M))
    for c in range(C):
        i = cand[c]
        for m in range(M):
            dx, dy, dz = P[i, 0] - nodes[m, 0], P[i, 1] - nodes[m, 1], P[i, 2] - nodes[m, 2]
            d2[c, m] = dx * dx + dy * dy + dz * dz
    # rigid motion of the body from the nodes far from every taxel (weighted Kabsch)
    wfar = np.empty(M)
    for m in range(M):
        wfar[m] = 1.0 - np.exp(-d2[:, m].min() / (2 * (2 * r) ** 2))
    if wfar.sum() < 1e-9:
        wfar[:] = 1.0
    ws = wfar.sum()
    ca = (wfar @ rest) / ws
    cb = (wfar @ nodes) / ws
    H = ((rest - ca) * wfar.reshape(-1, 1)).T @ (nodes - cb)
    U, _, Vt = np.linalg.svd(H)
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(Vt.T @ U.T))
    Rk = Vt.T @ D @ U.T
    u = nodes - ((rest - ca) @ Rk.T + cb)  # (M, 3) deformation displacement
    sig2 = 2 * (r / 2) ** 2
    for c in range(C):
        i = cand[c]
        nx, ny, nz = Fr[i, 0, 2], Fr[i, 1, 2], Fr[i, 2, 2]
        wsum = 0.0
        acc = 0.0
        best = np.inf
        for m in range(M):
            dd = d2[c, m]
            if dd < best:
                best = dd
                nearest[i] = m
            w = np.exp(-dd / sig2) * (1.0 if dd < r * r else 0.0)
            push = u[m, 0] * nx + u[m, 1] * ny + u[m, 2] * nz
            wsum += w
            acc += w * max(push, 0.0)
        ind = acc / max(wsum, 1e-12) if wsum > 1e-12 else 0.0
        loads[i] = keff * max(ind - margin, 0.0)
    return C


def warm_up() -> float:
    """Compile (or load from the on-disk cache) the kernels on tiny inputs; returns the seconds it took
    (the first call of a process; later calls return at once). A compilation (no cache yet) says so on
    stderr."""
    global _WARM
    if not enabled() or _WARM:
        return 0.0
    t0 = time.perf_counter()
    W = 2
    a = np.zeros((1, 35))
    a[0, [0, 4, 8, 18, 22, 26]] = 1.0
    act = np.zeros((1, 369), np.bool_)
    rigid_field(a, np.zeros((1, 4, 4 * W)), np.full(1, GEOM_BOX, np.int64), np.ones((1, 3)), np.zeros((1, W, W)),
                np.zeros((1, W)), np.full((1, W), 368, np.int64), np.zeros((1, W)), np.zeros((9, 2)),
                np.zeros(1, np.int64), np.zeros(1, np.int64),
                act, np.zeros((1, 3, 369)), 4e-3, 1e-4, 2000.0, True, True, np.zeros((369, 3)), np.zeros((1, W)))
    z = np.zeros(3)
    maps = (np.arange(3), np.array([[0, 3, 0]], np.int64), np.zeros(9))
    transduce_sample(np.zeros((1, 3)), *maps, np.zeros((1, 3)), 0.01, np.zeros((1, 1, 3)), 0, z, np.ones(3))
    q = np.array([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]])
    taxel_poses(q, np.zeros(1, np.int64), np.zeros((1, 3, 4)), np.zeros((1, 3)), np.zeros((1, 3, 3)))
    nodes = np.random.default_rng(0).normal(size=(6, 3))
    soft_indent(nodes, nodes.copy(), nodes[:2].copy(), np.tile(np.eye(3), (2, 1, 1)), 0.5, 0.0, 1.0, np.zeros(2),
                np.zeros(2, np.int64))
    b2 = np.zeros((1, 3))
    predict_block(np.zeros((1, 3), np.uint16), b2, b2.copy(), b2.copy(), 0, z, 1.0, z, z, z, z, True)
    _WARM = True
    dt = time.perf_counter() - t0
    if dt > 3.0:
        print(f"[twin] compiled the tactile kernels in {dt:.0f} s (cached for later runs)", file=sys.stderr)
    return dt
