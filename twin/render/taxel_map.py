"""The 2-D taxel map: XELA's display grid of the 368 server indices, coloured by normal force.

Grid: ``urdf/uskin_display_grid.csv`` (a copy of XELA's ``std_xela_taxel_viz_ahv4/scripts/r-ah.csv``):
31 rows x 26 columns, each non-empty cell holds one xela_server index, laid out like the right hand seen
from the palm side (ring finger left, index right, thumb lower right, palm modules bottom left).

Forces: ``Fz_N = (z - z0) * 0.000729`` and ``Fx_N, Fy_N = (x - x0, y - y0) * 0.000628`` (uSkin
sensitivity H, XELA's uSPa46 datasheet), with the per-taxel zero ``z0``/``x0``/``y0`` from the trial's
first tick (``baseline="first"``) or, for z, the trial minimum (``baseline="min"``). This is the
linear datasheet conversion, not a calibration. Cell colour = inferno(clip(Fz / force_max_N, 0, 1));
shear is an arrow from the cell centre (sensor x to the right, sensor y up in the map; not rotated
per module), full cell length at ``shear_max_N``.
"""
from __future__ import annotations

import csv
from dataclasses import dataclass
from functools import cached_property, lru_cache
from pathlib import Path

import numpy as np

from twin.assets import asset_path
from twin.hand.spec import N_TAXELS

GRID_FILE = "uskin_display_grid.csv"
Z_N_PER_LSB = 0.000729
XY_N_PER_LSB = 0.000628


@dataclass(frozen=True)
class DisplayGrid:
    """row (368,) / col (368,) int: grid cell of each server index; n_rows x n_cols cells."""

    source: Path
    row: np.ndarray
    col: np.ndarray
    n_rows: int
    n_cols: int


@lru_cache(maxsize=4)
def load_display_grid(path: str | None = None) -> DisplayGrid:
    """Read the display grid; ValueError names the file and the cell on a bad entry."""
    p = Path(path) if path else asset_path("urdf", GRID_FILE)
    rows = list(csv.reader(p.read_text().splitlines()))
    row = np.full(N_TAXELS, -1, int)
    col = np.full(N_TAXELS, -1, int)
    n_cols = max(len(r) for r in rows)
    for r, cells in enumerate(rows):
        for c, cell in enumerate(cells):
            cell = cell.strip()
            if not cell:
                continue
            try:
                i = int(cell)
            except ValueError:
                raise ValueError(f"{p}: cell (row {r}, col {c}) is {cell!r}, not a server index") from None
            if not 0 <= i < N_TAXELS:
                raise ValueError(f"{p}: cell (row {r}, col {c}): server index {i} outside 0..367")
            if row[i] >= 0:
                raise ValueError(f"{p}: server index {i} appears twice (row {r}, col {c})")
            row[i], col[i] = r, c
    missing = np.flatnonzero(row < 0)
    if len(missing):
        raise ValueError(f"{p}: server indices missing from the grid: {missing[:10].tolist()}...")
    return DisplayGrid(source=p, row=row, col=col, n_rows=len(rows), n_cols=n_cols)


@dataclass(frozen=True)
class TaxelMapGeometry:
    """Pixel placement of the map inside a frame: cell (368, 4) = x0, y0, x1, y1 (inclusive-exclusive)."""

    origin_xy: tuple[int, int]
    cell_px: int
    cells: np.ndarray  # (368, 4) int

    def centre(self, i: int) -> tuple[int, int]:
        x0, y0, x1, y1 = self.cells[i]
        return (int(x0 + x1) // 2, int(y0 + y1) // 2)

    @cached_property
    def pixels(self) -> tuple[tuple[np.ndarray, np.ndarray], np.ndarray]:
        """Every cell pixel at once: ((ys, xs) frame coordinates, (P,) taxel index), a later cell
        drawn over an earlier one where they meet."""
        x0, y0 = self.cells[:, :2].min(axis=0)
        x1, y1 = self.cells[:, 2:].max(axis=0)
        index = np.full((max(0, y1 - y0), max(0, x1 - x0)), -1, np.int32)
        for i, (a, b, c, d) in enumerate(self.cells):
            index[b - y0:d - y0, a - x0:c - x0] = i
        ys, xs = np.nonzero(index >= 0)
        return (ys + y0, xs + x0), index[ys, xs]


def map_geometry(rect: tuple[int, int, int, int], grid: DisplayGrid | None = None) -> TaxelMapGeometry:
    """Fit the grid into ``rect`` = (x, y, w, h) pixels, centred; integer square cells (1 px gap)."""
    grid = grid or load_display_grid()
    x, y, w, h = rect
    cell = max(2, min(w // grid.n_cols, h // grid.n_rows))
    ox = x + (w - cell * grid.n_cols) // 2
    oy = y + (h - cell * grid.n_rows) // 2
    x0 = ox + grid.col * cell
    y0 = oy + grid.row * cell
    gap = 1 if cell >= 4 else 0
    cells = np.stack([x0, y0, x0 + cell - gap, y0 + cell - gap], axis=1).astype(int)
    return TaxelMapGeometry(origin_xy=(ox, oy), cell_px=cell, cells=cells)


def taxel_baseline(counts: np.ndarray, mode: str = "first") -> np.ndarray:
    """Per-taxel zero ``(368, 3)`` float from ``(T, 368, 3)`` counts (see module docstring)."""
    counts = np.asarray(counts)
    base = counts[0].astype(np.float64)
    if mode == "min":
        base[:, 2] = counts[:, :, 2].min(axis=0)
    elif mode != "first":
        raise ValueError(f"unknown baseline {mode!r}")
    return base


def taxel_forces_N(counts: np.ndarray, baseline: np.ndarray) -> np.ndarray:
    """Approximate forces ``(..., 368, 3)`` N (x, y shear; z normal) from counts and a baseline."""
    d = np.asarray(counts, np.float64) - baseline
    scale = np.array([XY_N_PER_LSB, XY_N_PER_LSB, Z_N_PER_LSB])
    return d * scale


def _inferno_lut() -> np.ndarray:
    import cv2  # imported on use: OpenCV is heavy to load

    ramp = np.arange(256, dtype=np.uint8).reshape(256, 1)
    return cv2.applyColorMap(ramp, cv2.COLORMAP_INFERNO)[:, 0, ::-1].copy()  # (256, 3) RGB


@lru_cache(maxsize=1)
def colormap_rgb() -> np.ndarray:
    """(256, 3) uint8 RGB inferno lookup table."""
    return _inferno_lut()


def force_colours(fz_N: np.ndarray, force_max_N: float) -> np.ndarray:
    """``(368,)`` normal forces -> ``(368, 3)`` uint8 RGB."""
    level = np.clip(np.asarray(fz_N) / force_max_N, 0.0, 1.0)
    return colormap_rgb()[np.round(level * 255).astype(int)]


def draw_taxel_map(img: np.ndarray, geom: TaxelMapGeometry, forces_N: np.ndarray, force_max_N: float,
                   shear_max_N: float) -> None:
    """Draw cells and shear arrows into ``img`` (H, W, 3) uint8 RGB in place."""
    import cv2  # imported on use: OpenCV is heavy to load

    cols = force_colours(forces_N[:, 2], force_max_N)
    where, index = geom.pixels
    img[where] = cols[index]
    shear = forces_N[:, :2]
    mag = np.hypot(shear[:, 0], shear[:, 1])
    L = 1.5 * geom.cell_px
    for i in np.flatnonzero(mag > 0.08 * shear_max_N):
        cx, cy = geom.centre(int(i))
        s = min(1.0, mag[i] / shear_max_N) * L / mag[i]
        tip = (int(round(cx + shear[i, 0] * s)), int(round(cy - shear[i, 1] * s)))
        cv2.arrowedLine(img, (cx, cy), tip, (80, 220, 255), 1, cv2.LINE_AA, tipLength=0.35)


def draw_colour_bar(img: np.ndarray, rect: tuple[int, int, int, int], force_max_N: float) -> None:
    """Horizontal colour bar 0..force_max_N with end labels."""
    import cv2  # imported on use: OpenCV is heavy to load

    x, y, w, h = rect
    lut = colormap_rgb()
    idx = np.linspace(0, 255, max(w, 1)).round().astype(int)
    img[y:y + h, x:x + w] = lut[idx][None, :, :]
    fs = 0.33
    cv2.putText(img, "0", (x, y + h + 11), cv2.FONT_HERSHEY_SIMPLEX, fs, (220, 220, 220), 1, cv2.LINE_AA)
    lab = f"{force_max_N:g} N"
    (tw, _), _ = cv2.getTextSize(lab, cv2.FONT_HERSHEY_SIMPLEX, fs, 1)
    cv2.putText(img, lab, (x + w - tw, y + h + 11), cv2.FONT_HERSHEY_SIMPLEX, fs, (220, 220, 220), 1, cv2.LINE_AA)
