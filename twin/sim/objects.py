"""The paper's objects as data: one TOML file per object in ``objects/``, validated on load.

File format (all lengths in m, object frame: x = the long axis, z up, origin = bounding-box centre)::

    name = "corrugated_box"
    category = "trained"            # trained | untrained | irregular
    long = true                     # long object: the ±15° orientation criterion applies
    soft = false                    # true: a PyBullet FEM deformable (needs [soft_params])
    shape = "box"                   # box | cylinder | sphere | ellipsoid | compound
    size_m = [0.20, 0.06, 0.05]     # box: full extents; sphere/ellipsoid: diameters;
                                    # cylinder: extents with the axis along `axis`
    axis = "x"                      # cylinder axis (x or z)
    mass_kg = 0.12
    friction = 0.6                  # lateral friction coefficient against the hand
    notes = "why these numbers"
    [[parts]]                       # compound only: rigid primitives in the object frame
    shape = "sphere"; size_m = [..]; pos_m = [..]
    [soft_params]                   # soft only (Neo-Hookean FEM, see twin.sim.softmesh)
    grid = [5, 4, 3]; mu_Pa = 3000.0; lambda_Pa = 3000.0; damping = 0.01; collision_margin_m = 0.003

``load_object_spec(name_or_path)`` raises :class:`ObjectSpecError` naming the file and the field.
"""
from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

from twin.assets import asset_dir
from twin.config import ConfigError, load_config
from twin.sim.softmesh import make_tet_mesh

SHAPES = ("box", "cylinder", "sphere", "ellipsoid", "compound")
PART_SHAPES = ("box", "cylinder", "sphere", "ellipsoid")
SOFT_SHAPES = ("box", "cylinder", "sphere", "ellipsoid")
CATEGORIES = ("trained", "untrained", "irregular")
# Plausibility bounds for an object the Allegro hand (about 0.2 m long) can hold and drag; values
# outside are typos (mm for m, g for kg) rather than objects.
MAX_SIZE_M = 1.0
MAX_MASS_KG = 20.0
MAX_FRICTION = 10.0  # Coulomb coefficients of real materials stay well below this
MAX_GRID_NODES = 32  # per axis: 32^3 FEM nodes is already far beyond a real-time soft body


class ObjectSpecError(ConfigError):
    """A malformed object file (ConfigError, hence ValueError); the message names the file and field."""


def _check_size(size, where: str) -> None:
    if len(size) != 3:
        raise ValueError(f"{where}: expected 3 values, got {len(size)}")
    if any(not 0 < s <= MAX_SIZE_M for s in size):
        raise ValueError(f"{where}: sizes must be > 0 and <= {MAX_SIZE_M} m, got {list(size)}")


def _check_range(name: str, v: float, lo: float, hi: float, unit: str = "", lo_open: bool = False) -> None:
    """``lo <= v <= hi`` (``lo < v`` with ``lo_open``), else ValueError naming the field."""
    ok = (lo < v if lo_open else lo <= v) and v <= hi
    if not ok:
        raise ValueError(f"{name}: must be {'>' if lo_open else '>='} {lo:g} and <= {hi:g}{unit}, got {v}")


@dataclass(frozen=True)
class PartSpec:
    """One rigid primitive of a compound object; pos_m (3,) in the object frame."""

    shape: str
    size_m: tuple[float, float, float]
    pos_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    axis: str = "x"

    def validate(self) -> None:
        if self.shape not in PART_SHAPES:
            raise ValueError(f"shape: unknown part shape {self.shape!r}; expected one of {PART_SHAPES}")
        _check_size(self.size_m, "size_m")
        if self.axis not in ("x", "z"):
            raise ValueError(f"axis: must be 'x' or 'z', got {self.axis!r}")
        if any(abs(p) > MAX_SIZE_M for p in self.pos_m):
            raise ValueError(f"pos_m: each coordinate must be within +-{MAX_SIZE_M} m, got {list(self.pos_m)}")


@dataclass(frozen=True)
class SoftParams:
    """Neo-Hookean FEM parameters (PyBullet loadSoftBody); grid = tet-grid nodes per axis."""

    grid: tuple[int, int, int] = (4, 3, 3)
    mu_Pa: float = 3000.0
    lambda_Pa: float = 3000.0
    damping: float = 0.01
    collision_margin_m: float = 0.003
    use_face_contact: bool = True

    def validate(self) -> None:
        if len(self.grid) != 3 or any(not 2 <= g <= MAX_GRID_NODES for g in self.grid):
            raise ValueError(f"grid: need 3 node counts in 2..{MAX_GRID_NODES}, got {list(self.grid)}")
        for name in ("mu_Pa", "lambda_Pa"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: must be > 0, got {getattr(self, name)}")
        if self.damping < 0:
            raise ValueError(f"damping: must be >= 0, got {self.damping}")
        if not 0 < self.collision_margin_m < 0.02:
            raise ValueError(f"collision_margin_m: must be in (0, 0.02), got {self.collision_margin_m}")


@dataclass(frozen=True)
class ObjectSpec:
    """One object (see module doc for the file format)."""

    name: str
    category: str
    long: bool
    soft: bool
    shape: str
    size_m: tuple[float, float, float]
    mass_kg: float
    friction: float
    axis: str = "x"
    spinning_friction: float = 0.001
    rolling_friction: float = 0.0005
    parts: tuple[PartSpec, ...] = ()
    soft_params: SoftParams | None = None
    notes: str = ""
    source: str = ""

    def validate(self) -> None:
        if not self.name:
            raise ValueError("name: must not be empty")
        if self.category not in CATEGORIES:
            raise ValueError(f"category: unknown category {self.category!r}; expected one of {CATEGORIES}")
        if self.shape not in SHAPES:
            raise ValueError(f"shape: unknown shape {self.shape!r}; expected one of {SHAPES}")
        _check_size(self.size_m, "size_m")
        _check_range("mass_kg", self.mass_kg, 0.0, MAX_MASS_KG, " kg", lo_open=True)
        for name in ("friction", "spinning_friction", "rolling_friction"):
            _check_range(name, getattr(self, name), 0.0, MAX_FRICTION)
        if self.axis not in ("x", "z"):
            raise ValueError(f"axis: must be 'x' or 'z', got {self.axis!r}")
        if self.shape == "compound" and not self.parts:
            raise ValueError("parts: a compound object needs at least one [[parts]] entry")
        if self.shape != "compound" and self.parts:
            raise ValueError(f"parts: only a compound object has [[parts]] (shape is {self.shape!r})")
        if self.soft:
            if self.soft_params is None:
                raise ValueError("soft_params: a soft object needs a [soft_params] table")
            if self.shape not in SOFT_SHAPES:
                raise ValueError(f"shape: soft objects must be one of {SOFT_SHAPES}, got {self.shape!r}")
            if self.shape == "cylinder" and self.axis != "x":
                raise ValueError(f"axis: a soft cylinder must have axis = 'x', got {self.axis!r}")
        elif self.soft_params is not None:
            raise ValueError("soft_params: only a soft object (soft = true) takes a [soft_params] table")

    # ------------------------------------------------------------------ geometry
    def _primitive_mesh(self, shape: str, size, pos, axis: str):
        import trimesh  # imported on use: trimesh is heavy to load

        size = np.asarray(size, dtype=float)
        if shape == "box":
            m = trimesh.creation.box(extents=size)
        elif shape in ("sphere", "ellipsoid"):
            m = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
            m.apply_scale(size / 2.0)
        elif shape == "cylinder":
            if axis == "x":
                m = trimesh.creation.cylinder(radius=size[1] / 2, height=size[0], sections=24)
                m.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
            else:
                m = trimesh.creation.cylinder(radius=size[0] / 2, height=size[2], sections=24)
        else:  # pragma: no cover - validated
            raise ValueError(shape)
        m.apply_translation(np.asarray(pos, dtype=float))
        return m

    def tet_mesh(self):
        """The soft object's rest tet mesh (``twin.sim.softmesh.TetMesh``), object frame."""
        if not self.soft or self.soft_params is None:
            raise ValueError(f"{self.name}: not a soft object")
        return _tet_mesh_cached(self.shape, tuple(self.size_m), tuple(self.soft_params.grid), self.axis)

    def visual_mesh(self):
        """Rest geometry as a ``trimesh.Trimesh`` in the object frame (m)."""
        import trimesh  # imported on use: trimesh is heavy to load

        if self.soft:
            tm = self.tet_mesh()
            return trimesh.Trimesh(vertices=tm.nodes.copy(), faces=tm.faces.copy(), process=False)
        if self.shape == "compound":
            return trimesh.util.concatenate([self._primitive_mesh(p.shape, p.size_m, p.pos_m, p.axis)
                                             for p in self.parts])
        return self._primitive_mesh(self.shape, self.size_m, (0, 0, 0), self.axis)

    def render_faces(self) -> np.ndarray:
        """(F, 3) int surface triangles indexing the node array of ``World.soft_nodes()`` (soft only)."""
        return self.tet_mesh().faces.copy()

    def rest_bottom_m(self) -> float:
        """Depth (m, > 0) of the lowest point below the object-frame origin."""
        return float(-self.visual_mesh().bounds[0, 2])


@lru_cache(maxsize=32)
def _tet_mesh_cached(shape: str, size, grid, axis: str):
    kind = "ellipsoid" if shape == "sphere" else shape
    if shape == "cylinder" and axis != "x":
        raise ValueError("soft cylinders must have axis = 'x'")
    return make_tet_mesh(kind, size, grid)


def objects_dir() -> Path:
    return asset_dir("objects")


def list_objects() -> list[str]:
    """Names of the shipped objects (``objects/*.toml``), sorted."""
    return sorted(p.stem for p in objects_dir().glob("*.toml"))


def is_object_path(name_or_path: str | os.PathLike) -> bool:
    """Whether an object argument is a path to an object file (``*.toml`` or with a separator), not a
    shipped name."""
    s = str(name_or_path)
    return s.endswith(".toml") or os.sep in s or "/" in s


@contextlib.contextmanager
def object_file(object_toml: str, name: str = "object") -> Iterator[Path]:
    """A temporary ``NAME.toml`` holding an object file's text (as trials carry it), for
    :func:`load_object_spec` or a scene's ``object``; removed on exit."""
    with tempfile.TemporaryDirectory(prefix="twin_object_") as tmp:
        path = Path(tmp) / f"{name or 'object'}.toml"
        path.write_text(object_toml, encoding="utf-8")
        yield path


@contextlib.contextmanager
def object_source(name: str, object_toml: str = "") -> Iterator[str | Path]:
    """What a scene or :func:`load_object_spec` takes for an object a trial or task names: the shipped
    ``name`` itself, or, when it carries its file's text, that text as a temporary file
    (:func:`object_file`)."""
    if not object_toml:
        yield name
        return
    with object_file(object_toml, name) as path:
        yield path


def load_object_spec(name_or_path: str | os.PathLike) -> ObjectSpec:
    """Load and validate one object (a shipped name such as ``"sponge"`` or a path to a TOML file)."""
    s = str(name_or_path)
    path = Path(s) if is_object_path(s) else objects_dir() / f"{s}.toml"
    if not path.is_file():
        raise ObjectSpecError(f"{path}: object file not found (known: {', '.join(list_objects())})")
    try:
        path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ObjectSpecError(f"{path}: not UTF-8 text (byte {exc.start}: {exc.reason}); TOML files are UTF-8") from None
    except OSError as exc:
        raise ObjectSpecError(f"{path}: cannot read the object file: {exc}") from exc
    try:
        spec = load_config(ObjectSpec, path)
    except ConfigError as exc:
        raise ObjectSpecError(str(exc)) from exc
    if spec.source:
        raise ObjectSpecError(f"{path}: field 'source' is set by the loader (the file's path), not in the file")
    return ObjectSpec(**{**spec.__dict__, "source": str(path)})
