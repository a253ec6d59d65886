"""Contact forces of a soft (FEM) body, from its deformed mesh, and their pressure patch on the skin.

PyBullet reports no usable force for a contact between a rigid link and a deformable body (the
normal force is 0 or 1). The force is recovered from the body itself: at (quasi-)equilibrium each
mesh node's external force balances its elastic force and its weight,

    u_i = -f_i(x) - m_i g,

where ``f_i`` is the engine's own stable Neo-Hookean force (Bullet's ``btDeformableNeoHookeanForce``:
first Piola stress ``P = mu (1 - 1 / (tr(F^T F) + 1)) F + (lambda (J - 1) - 3/4 mu) cof F``, node
forces ``-V0 P Dm^-T`` per tetrahedron) on the deformed nodes ``x`` and the body's mass is spread
evenly over its nodes (as ``loadSoftBody`` does). The nodes are then shared among the body's
contact points (``getContactPoints``: the engine gives the places and normals, not the forces): each
node goes to its nearest contact point, if one lies within ``reach`` (about one mesh edge), split
evenly among equally near ones. The force on a contact is the sum of its nodes' ``u``; a node that
touches two bodies (the table and a finger) is split by geometry, not by force, which is the
model's main approximation. The sum over all of a body's contacts is exact (the elastic forces sum
to zero), and it does not depend on the mesh resolution, since the engine's contact forces do not.
Inertia and damping are left out (quasi-static).

The patch a contact presses into the skin follows Hertz: radius ``a = (3 N R / (4 E*))^(1/3)`` with
``R`` the link's surface radius, ``E* = E / (1 - nu^2)`` of the object's material and ``N`` the
normal load of the whole link, and pressure ``sqrt(1 - r^2 / a^2)`` at distance ``r`` from the
contact point (averaged over each taxel's cell), so a soft object lights a wider patch with a lower
peak than a rigid one of the same shape, and the patch grows with the load.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass(frozen=True, eq=False)
class SoftBodyModel:
    """A soft body's rest tet mesh and material, as the engine simulates it.

    ``tets`` (T, 4) int node indices (positive rest volume), ``dm_inv`` (T, 3, 3) inverse rest edge
    matrices (columns x1-x0, x2-x0, x3-x0; m^-1), ``rest_volume_m3`` (T,), Neo-Hookean ``mu_Pa`` and
    ``lambda_Pa``, ``node_mass_kg`` (the body's mass over its nodes), ``edge_m`` (mean rest edge length).
    """

    tets: np.ndarray
    dm_inv: np.ndarray
    rest_volume_m3: np.ndarray
    mu_Pa: float
    lambda_Pa: float
    node_mass_kg: float
    edge_m: float
    n_nodes: int

    @classmethod
    def from_mesh(cls, nodes_m: np.ndarray, tets: np.ndarray, mu_Pa: float, lambda_Pa: float,
                  mass_kg: float) -> "SoftBodyModel":
        """From rest nodes (M, 3) m (any rigid placement) and tets (T, 4)."""
        X = np.asarray(nodes_m, float)
        tets = np.asarray(tets, np.int64)
        if X.ndim != 2 or X.shape[1] != 3 or tets.ndim != 2 or tets.shape[1] != 4 or len(tets) == 0:
            raise ValueError(f"soft body mesh: nodes must be (M, 3) and tets (T, 4), got {X.shape} and {tets.shape}")
        if tets.min() < 0 or tets.max() >= len(X):
            raise ValueError("soft body mesh: tet node index out of range")
        if not (mu_Pa > 0 and lambda_Pa > 0 and mass_kg > 0):
            raise ValueError(f"soft body material: mu_Pa, lambda_Pa and mass_kg must be > 0, got "
                             f"{mu_Pa}, {lambda_Pa}, {mass_kg}")
        Dm = np.stack([X[tets[:, k]] - X[tets[:, 0]] for k in (1, 2, 3)], axis=2)
        det = np.linalg.det(Dm)
        if (np.abs(det) < 1e-18).any():
            raise ValueError("soft body mesh: degenerate tetrahedron")
        pairs = ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))
        edge = float(np.mean([np.linalg.norm(X[tets[:, a]] - X[tets[:, b]], axis=1).mean() for a, b in pairs]))
        return cls(tets, np.linalg.inv(Dm), np.abs(det) / 6.0, float(mu_Pa), float(lambda_Pa),
                   float(mass_kg) / len(X), edge, len(X))

    @classmethod
    def from_vtk(cls, path: str | Path, mu_Pa: float, lambda_Pa: float, mass_kg: float,
                 scale: float = 1.0) -> "SoftBodyModel":
        """From a legacy ASCII VTK tet mesh (the file given to ``loadSoftBody``, with its ``scale``)."""
        nodes, tets = read_vtk_tets(path)
        return cls.from_mesh(nodes * scale, tets, mu_Pa, lambda_Pa, mass_kg)

    @property
    def young_Pa(self) -> float:
        mu, lam = self.mu_Pa, self.lambda_Pa
        return mu * (3 * lam + 2 * mu) / (lam + mu)

    @property
    def poisson(self) -> float:
        return self.lambda_Pa / (2 * (self.lambda_Pa + self.mu_Pa))

    def node_forces(self, x: np.ndarray) -> np.ndarray:
        """Elastic forces (M, 3) N on the nodes at positions ``x`` (M, 3) m (they sum to zero)."""
        t = self.tets
        x0 = x[t[:, 0]]
        Ds = np.stack([x[t[:, 1]] - x0, x[t[:, 2]] - x0, x[t[:, 3]] - x0], axis=2)
        F = Ds @ self.dm_inv
        ic = np.einsum("tij,tij->t", F, F)
        f_ = F.reshape(-1, 9).T  # rows: F[0,0], F[0,1], F[0,2], F[1,0], ...
        a, b_, c, d, e, g, h, i, k = f_
        cof = np.stack([e * k - g * i, g * h - d * k, d * i - e * h,
                        c * i - b_ * k, a * k - c * h, b_ * h - a * i,
                        b_ * g - c * e, c * d - a * g, a * e - b_ * d], axis=1).reshape(-1, 3, 3)  # cof F
        J = a * cof[:, 0, 0] + b_ * cof[:, 0, 1] + c * cof[:, 0, 2]
        mu, lam = self.mu_Pa, self.lambda_Pa
        P = F * (mu * (1.0 - 1.0 / (ic + 1.0)))[:, None, None] + cof * (lam * (J - 1.0) - 0.75 * mu)[:, None, None]
        H = (-self.rest_volume_m3)[:, None, None] * (P @ np.transpose(self.dm_inv, (0, 2, 1)))  # nodes 1..3
        per = np.concatenate([-H.sum(axis=2, keepdims=True), H], axis=2).transpose(0, 2, 1)  # (T, 4, 3)
        flat = per.reshape(-1, 3)
        node = t.reshape(-1)
        return np.stack([np.bincount(node, flat[:, k], self.n_nodes) for k in range(3)], axis=1)

    def energy_J(self, x: np.ndarray) -> float:
        """Elastic energy (J) of the nodes ``x`` (M, 3) m (``node_forces`` is minus its gradient)."""
        t = self.tets
        x0 = x[t[:, 0]]
        F = np.stack([x[t[:, 1]] - x0, x[t[:, 2]] - x0, x[t[:, 3]] - x0], axis=2) @ self.dm_inv
        ic = np.einsum("tij,tij->t", F, F)
        J = np.linalg.det(F)
        mu, lam = self.mu_Pa, self.lambda_Pa
        psi = 0.5 * mu * (ic - 3) - 0.5 * mu * np.log(ic + 1) + 0.5 * lam * (J - 1) ** 2 - 0.75 * mu * (J - 1)
        return float((psi * self.rest_volume_m3).sum())

    def external_forces(self, x: np.ndarray, gravity_m_s2: np.ndarray) -> np.ndarray:
        """(M, 3) N: the force each node receives from outside the body (contacts, anchors) at equilibrium."""
        return -self.node_forces(x) - self.node_mass_kg * np.asarray(gravity_m_s2, float)


def read_vtk_tets(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Nodes (M, 3) and tets (T, 4) of a legacy ASCII VTK unstructured grid of tetrahedra."""
    path = Path(path)
    words = path.read_text().split()
    try:
        i = words.index("POINTS")
        m = int(words[i + 1])
        nodes = np.array(words[i + 3:i + 3 + 3 * m], float).reshape(m, 3)
        j = words.index("CELLS", i)
        t = int(words[j + 1])
        cells = np.array(words[j + 3:j + 3 + 5 * t], np.int64).reshape(t, 5)
    except (ValueError, IndexError) as e:
        raise ValueError(f"{path}: not a legacy VTK tet mesh ({e})") from None
    if (cells[:, 0] != 4).any():
        raise ValueError(f"{path}: CELLS: only tetrahedra (4 nodes) are supported")
    return nodes, cells[:, 1:]


_MODELS: dict[tuple, SoftBodyModel] = {}


def object_model(spec) -> SoftBodyModel:
    """The :class:`SoftBodyModel` of a soft ``twin.sim.objects.ObjectSpec`` (the mesh the world loads; cached)."""
    sp = spec.soft_params
    key = (spec.shape, tuple(spec.size_m), tuple(sp.grid), spec.axis, float(sp.mu_Pa), float(sp.lambda_Pa),
           float(spec.mass_kg))
    model = _MODELS.get(key)
    if model is None:
        if len(_MODELS) > 64:
            _MODELS.clear()
        mesh = spec.tet_mesh()
        model = _MODELS[key] = SoftBodyModel.from_mesh(mesh.nodes, mesh.tets, *key[4:])
    return model


def share_nodes(x: np.ndarray, contact_pos: np.ndarray, reach_m: float) -> np.ndarray:
    """(C, M) share of each node ``x`` (M, 3) m in each contact at ``contact_pos`` (C, 3) m: 1 for the
    nearest contact (split evenly among contacts within 1e-4 m of the nearest), 0 beyond ``reach_m``."""
    d = np.sqrt(((x[None, :, :] - contact_pos[:, None, :]) ** 2).sum(-1))
    dmin = d.min(axis=0)
    w = ((d <= dmin + 1e-4) & (dmin < reach_m)).astype(float)
    return w / np.maximum(w.sum(axis=0), 1.0)


def hertz_radius_m(load_N, radius_m: float, young_Pa: float, poisson: float):
    """Hertz contact radius (m) of a sphere of ``radius_m`` pressed with ``load_N`` (a number or an array)
    into a half-space of modulus ``young_Pa`` and Poisson ratio ``poisson`` (the rigid side's compliance
    left out)."""
    e_star = young_Pa / (1.0 - poisson ** 2)
    return np.cbrt(3.0 * np.maximum(load_N, 0.0) * radius_m / (4.0 * e_star))


def hertz_weights(taxel_pos: np.ndarray, taxel_frames: np.ndarray, cell_m: np.ndarray, cell_off: np.ndarray,
                  centres: np.ndarray, normals: np.ndarray, a_m, min_facing: float) -> np.ndarray:
    """(C, n) Hertz pressure ``sqrt(1 - r^2/a^2)`` of each contact, averaged over each taxel's cell (points
    ``cell_off`` (Q, 2) in cell widths ``cell_m`` (n,) along the taxel's shear axes), for taxels at
    ``taxel_pos`` (n, 3) m with frames (n, 3, 3) (columns sx, sy, n); ``r`` is the distance to the contact
    point ``centres`` (C, 3) m, ``a_m`` the radius (m; one, or (C,) per contact), and a taxel that faces
    the contact normal ``normals`` (C, 3) by less than ``min_facing`` (cosine) gets 0."""
    off = cell_off[None, :, :] * cell_m[:, None, None]  # (n, Q, 2) m
    pts = taxel_pos[:, None, :] + off[..., :1] * taxel_frames[:, None, :, 0] + off[..., 1:] * taxel_frames[:, None, :, 1]
    d = pts[None] - centres[:, None, None, :]  # (C, n, Q, 3)
    r2 = np.einsum("cnqk,cnqk->cnq", d, d)
    a2 = np.broadcast_to(np.asarray(a_m, float) ** 2, (len(centres),))[:, None, None]
    w = np.sqrt(np.maximum(1.0 - r2 / a2, 0.0)).mean(axis=2)
    facing = normals @ taxel_frames[:, :, 2].T  # (C, n)
    return np.where(facing >= min_facing, w, 0.0)


__all__ = ["SoftBodyModel", "object_model", "read_vtk_tets", "share_nodes", "hertz_radius_m", "hertz_weights"]
