"""Structured tetrahedral meshes for the soft objects (box, ellipsoid, cylinder) and VTK output.

A regular ``nx × ny × nz`` node grid is split into 6 Kuhn tetrahedra per cell and mapped onto the
shape (identity for a box, cube→ball map for an ellipsoid, square→disc map in y/z for a
cylinder whose axis is the object's x axis). Tets are oriented with positive volume (the
orientation PyBullet's FEM expects; inverted tets explode). Node order is the grid order, which
PyBullet keeps: ``getMeshData(..., MESH_DATA_SIMULATION_MESH)`` returns the nodes in this order.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROUNDING = 0.6
_KUHN = ((0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0))


@dataclass(frozen=True)
class TetMesh:
    """nodes (N, 3) m in the object frame (centred), tets (T, 4) int, faces (F, 3) int outward surface."""

    nodes: np.ndarray
    tets: np.ndarray
    faces: np.ndarray

    def volume_m3(self, nodes: np.ndarray | None = None) -> float:
        """Sum of the (signed) tet volumes for ``nodes`` (N, 3) (default: rest nodes)."""
        return tet_volume(self.nodes if nodes is None else nodes, self.tets)


def tet_volume(nodes: np.ndarray, tets: np.ndarray) -> float:
    """Total signed volume (m³) of tets (T, 4) over nodes (N, 3)."""
    a, b, c, d = (nodes[tets[:, i]] for i in range(4))
    return float(np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a).sum() / 6.0)


def _grid(n: tuple[int, int, int]) -> tuple[np.ndarray, np.ndarray]:
    nx, ny, nz = n
    axes = [np.linspace(-1.0, 1.0, k) for k in n]
    gx, gy, gz = np.meshgrid(*axes, indexing="ij")
    pts = np.stack([gx.ravel(), gy.ravel(), gz.ravel()], axis=1)

    def idx(i, j, k):
        return (i * ny + j) * nz + k

    tets = []
    for i in range(nx - 1):
        for j in range(ny - 1):
            for k in range(nz - 1):
                for perm in _KUHN:
                    cur = [0, 0, 0]
                    tet = [idx(i, j, k)]
                    for ax in perm:
                        cur[ax] += 1
                        tet.append(idx(i + cur[0], j + cur[1], k + cur[2]))
                    tets.append(tet)
    return pts, np.array(tets, dtype=np.int64)


def _orient(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    a, b, c, d = (nodes[tets[:, i]] for i in range(4))
    vol = np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a)
    tets = tets.copy()
    neg = vol < 0
    tets[neg, 2], tets[neg, 3] = tets[neg, 3].copy(), tets[neg, 2].copy()
    return tets


def _surface(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    faces: dict[tuple, tuple] = {}
    for t in tets:
        for skip in range(4):
            tri = tuple(int(v) for k, v in enumerate(t) if k != skip)
            key = tuple(sorted(tri))
            if key in faces:
                del faces[key]
            else:
                faces[key] = (tri, int(t[skip]))
    out = []
    for tri, opp in faces.values():
        a, b, c = nodes[list(tri)]
        n = np.cross(b - a, c - a)
        if np.dot(n, nodes[opp] - a) > 0:  # normal must point away from the opposite vertex
            tri = (tri[0], tri[2], tri[1])
        out.append(tri)
    return np.array(sorted(out), dtype=np.int64)


def make_tet_mesh(shape: str, dims_m: tuple[float, float, float], grid: tuple[int, int, int]) -> TetMesh:
    """Tet mesh of a ``box`` (dims = full size x, y, z), ``ellipsoid`` (dims = full diameters) or
    ``cylinder`` (dims = length along x, diameter, diameter); ``grid`` = nodes per axis (>= 2)."""
    pts, tets = _grid(grid)
    x, y, z = pts.T
    if shape == "box":
        m = pts
    elif shape == "ellipsoid":
        # cube->ball map blended with the cube (ROUNDING) so corner tets stay well shaped (slivers explode)
        m = (1 - ROUNDING) * pts + ROUNDING * np.stack([x * np.sqrt(1 - y**2 / 2 - z**2 / 2 + y**2 * z**2 / 3),
                      y * np.sqrt(1 - z**2 / 2 - x**2 / 2 + z**2 * x**2 / 3),
                      z * np.sqrt(1 - x**2 / 2 - y**2 / 2 + x**2 * y**2 / 3)], axis=1)
        m = m * (np.abs(pts).max() / np.abs(m).max(axis=0))  # keep the full diameters
    elif shape == "cylinder":
        m = np.stack([x, y * np.sqrt(1 - z**2 / 2), z * np.sqrt(1 - y**2 / 2)], axis=1)
    else:
        raise ValueError(f"no tet mesh for shape {shape!r}")
    nodes = m * (np.asarray(dims_m, dtype=float) / 2.0)
    tets = _orient(nodes, tets)
    a, b, c, d = (nodes[tets[:, i]] for i in range(4))
    vol = np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a) / 6
    keep = vol > 1e-12  # drop degenerate corner tets of the mapped grids
    tets = tets[keep]
    return TetMesh(nodes=nodes, tets=tets, faces=_surface(nodes, tets))


def write_vtk(path: Path, mesh: TetMesh) -> Path:
    """Write an ASCII legacy VTK unstructured grid (the format ``loadSoftBody`` reads)."""
    lines = ["# vtk DataFile Version 2.0", "twin soft object", "ASCII", "DATASET UNSTRUCTURED_GRID",
             f"POINTS {len(mesh.nodes)} double"]
    lines += [f"{a:.9f} {b:.9f} {c:.9f}" for a, b, c in mesh.nodes]
    lines.append(f"CELLS {len(mesh.tets)} {5 * len(mesh.tets)}")
    lines += [f"4 {a} {b} {c} {d}" for a, b, c, d in mesh.tets]
    lines.append(f"CELL_TYPES {len(mesh.tets)}")
    lines += ["10"] * len(mesh.tets)
    path = Path(path)
    path.write_text("\n".join(lines) + "\n")
    return path
