"""One video frame per trial tick: 3-D view(s) + taxel map + joint strip + text.

Frame layout (W x H = ``config.width`` x ``config.height``; :func:`frame_layout` gives the pixel rects)::

    +-------------------------------+-------------+
    |                               |  taxel map  |
    |   3-D view (cameras tiled,    |  (display   |
    |   row-major)                  |   grid)     |
    |                               | colour bar  |
    +-------------------------------+-------------+
    | joint bars: 16 joints, grouped | text: time, |
    | by finger; bar = follower,     | object,     |
    | tick = leader                  | success     |
    +-------------------------------+-------------+

The side panel is 35 % of W, the strip 25 % of H (at 640 x 480: view 416 x 360, panel 224 x 360,
strip 640 x 120). With ``overlays=False`` the 3-D view fills the frame.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from twin.render.config import RenderConfig
from twin.render.scene import Scene, project_points
from twin.render.taxel_map import (TaxelMapGeometry, draw_colour_bar, draw_taxel_map, force_colours,
                                   map_geometry, taxel_baseline, taxel_forces_N)

Rect = tuple[int, int, int, int]  # x, y, w, h
PANEL_RGB = (28, 28, 32)
TEXT_RGB = (235, 235, 235)
FOLLOWER_RGB = (90, 200, 120)
LEADER_RGB = (255, 120, 60)
FINGER_LABELS = ("index", "middle", "ring", "thumb")


@dataclass(frozen=True)
class FrameLayout:
    """Pixel rectangles (x, y, w, h) of the frame's parts; ``tiles`` = one rect per camera."""

    width: int
    height: int
    view: Rect
    tiles: tuple[Rect, ...]
    taxels: Rect | None
    taxel_map: TaxelMapGeometry | None
    colour_bar: Rect | None
    joints: Rect | None
    text: Rect | None


def frame_layout(config: RenderConfig) -> FrameLayout:
    """Where each part goes for ``config`` (pure function of width, height, cameras, overlays)."""
    W, H = config.width, config.height
    if config.overlays:
        panel_w = int(round(W * 0.35))
        strip_h = int(round(H * 0.25))
        view = (0, 0, W - panel_w, H - strip_h)
        taxels = (W - panel_w, 0, panel_w, H - strip_h)
        title_h, bar_h = 16, 24
        grid_rect = (taxels[0] + 4, title_h, panel_w - 8, taxels[3] - title_h - bar_h - 4)
        geom = map_geometry(grid_rect)
        bar = (taxels[0] + 12, taxels[3] - bar_h, panel_w - 24, 8)
        split = int(round(W * 0.6))
        joints = (0, H - strip_h, split, strip_h)
        text = (split, H - strip_h, W - split, strip_h)
    else:
        view, taxels, geom, bar, joints, text = (0, 0, W, H), None, None, None, None, None
    n = len(config.cameras)
    ncols = int(math.ceil(math.sqrt(n)))
    nrows = int(math.ceil(n / ncols))
    tw, th = view[2] // ncols, view[3] // nrows
    tiles = tuple((view[0] + (k % ncols) * tw, view[1] + (k // ncols) * th, tw, th) for k in range(n))
    return FrameLayout(W, H, view, tiles, taxels, geom, bar, joints, text)


def _put(img, text, org, scale=0.38, colour=TEXT_RGB):
    import cv2  # imported on use: OpenCV is heavy to load

    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, colour, 1, cv2.LINE_AA)


def text_width_px(text: str, scale: float) -> int:
    """Width in pixels of ``text`` drawn by :func:`_put` at ``scale``."""
    import cv2  # imported on use: OpenCV is heavy to load

    return int(cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)[0][0])


def _fit(text: str, width_px: int, scale: float) -> str:
    while text and text_width_px(text, scale) > width_px:
        text = text[:-2] + "~" if len(text) > 2 else ""
    return text


def wrap_text(text: str, width_px: int, scale: float, indent: str = "  ") -> list[str]:
    """``text`` broken at spaces into lines no wider than ``width_px`` (continuation lines indented);
    a single word too wide for a line is shortened with ``~``."""
    lines: list[str] = []
    cur = ""
    for word in text.split():
        trial = f"{cur} {word}" if cur else (indent + word if lines else word)
        if cur and text_width_px(trial, scale) > width_px:
            lines.append(_fit(cur, width_px, scale))
            cur = indent + word
        else:
            cur = trial
    if cur or not lines:
        lines.append(_fit(cur, width_px, scale))
    return lines


_SHOWN_OR_DETAIL = ("success", "aligned", "held", "axis_error_deg", "long_object", "object_shift_m",
                    "object_palm_distance_m", "table_moved_m")


def status_lines(trial, t: int) -> list[str]:
    """The text panel of tick ``t``: time, tick, object, orientation and the success verdict with the
    criteria's results (aligned, held, axis error); nested details (the criteria themselves) are left
    to the trial file."""
    meta = trial.meta
    ori = "-" if not np.isfinite(meta.orientation_deg) else f"{meta.orientation_deg:g} deg"
    lines = [f"t = {float(trial.time_s[t]):7.3f} s", f"tick {t + 1}/{trial.n_ticks}  ({meta.domain})",
             f"object: {meta.object or '-'}", f"orientation: {ori}"]
    succ = meta.success or {}
    if "success" in succ:
        lines.append(f"success: {_flag(succ['success'])}")
    details = [f"{k} {_flag(succ[k])}" for k in ("aligned", "held") if k in succ]
    if "axis_error_deg" in succ:
        details.append(f"axis error {_flag(succ['axis_error_deg'])} deg")
    details += [f"{k}={_flag(v)}" for k, v in sorted(succ.items())  # flags of other evaluators
                if k not in _SHOWN_OR_DETAIL and not isinstance(v, dict)]
    if details:
        lines.append(", ".join(details))
    if not succ:
        lines.append("success: -")
    return lines


class FrameRenderer:
    """Renders full frames of one trial (owns a :class:`Scene`, i.e. one PyBullet client)."""

    def __init__(self, trial, hand, config: RenderConfig) -> None:
        self.trial = trial
        self.hand = hand
        self.config = config
        self.layout = frame_layout(config)
        self.scene = Scene(trial, hand, egl=config.egl, shadows=config.shadows)
        self.baseline = taxel_baseline(trial.tactile_counts, config.baseline)
        lo, hi = np.asarray(hand.lower_rad, float), np.asarray(hand.upper_rad, float)
        self._lo, self._span = lo, np.maximum(hi - lo, 1e-6)
        self.stage_s = {"view": 0.0, "glyphs": 0.0, "overlays": 0.0}  # seconds spent in render(), summed

    @property
    def warnings(self) -> list[str]:
        return self.scene.warnings

    def close(self) -> None:
        self.scene.close()

    # ------------------------------------------------------------------ frame
    def render(self, t: int) -> np.ndarray:
        """Frame of tick ``t``: (H, W, 3) uint8 RGB. Adds the seconds its stages took to ``stage_s``:
        ``view`` (scene update and cameras), ``glyphs`` (taxels drawn on the hand), ``overlays``."""
        cfg, lay = self.config, self.layout
        t0 = time.perf_counter()
        img = np.empty((lay.height, lay.width, 3), np.uint8)
        img[:] = PANEL_RGB
        forces = taxel_forces_N(self.trial.tactile_counts[t], self.baseline)
        self.scene.set_tick(t)
        taxels_w = self.scene.taxel_world_m() if cfg.hand_glyphs else None
        glyphs_s = 0.0
        for cam, (x, y, w, h) in zip(cfg.cameras, lay.tiles):
            ci = self._camera(cam, w, h)
            tile = ci.rgb
            if taxels_w is not None:
                t1 = time.perf_counter()
                tile = np.ascontiguousarray(tile)
                self._draw_glyphs(tile, ci, cam, taxels_w, forces)
                glyphs_s += time.perf_counter() - t1
            img[y:y + h, x:x + w] = tile
        t2 = time.perf_counter()
        if cfg.overlays:
            self._draw_taxel_panel(img, forces)
            self._draw_joints(img, t)
            self._draw_text(img, t)
        st = self.stage_s
        st["view"] += t2 - t0 - glyphs_s
        st["glyphs"] += glyphs_s
        st["overlays"] += time.perf_counter() - t2
        return img

    def _camera(self, cam, w: int, h: int):
        """The camera image at the tile's size (w, h), drawn at ``view_scale`` of it and scaled up
        (colour bilinear, depth nearest, so occlusion tests stay exact at drawn pixels)."""
        s = self.config.view_scale
        rw, rh = max(16, int(round(w * s))), max(16, int(round(h * s)))
        ci = self.scene.render(cam, rw, rh)
        if (rw, rh) == (w, h):
            return ci
        import cv2  # imported on use: OpenCV is heavy to load

        return ci._replace(rgb=cv2.resize(ci.rgb, (w, h), interpolation=cv2.INTER_LINEAR),
                           depth_m=cv2.resize(ci.depth_m, (w, h), interpolation=cv2.INTER_NEAREST))

    def _draw_glyphs(self, tile: np.ndarray, ci, cam, taxels_w: np.ndarray, forces: np.ndarray) -> None:
        import cv2  # imported on use: OpenCV is heavy to load

        h, w = tile.shape[:2]
        fz = forces[:, 2]
        on = np.flatnonzero(fz > 0.05 * self.config.force_max_N)
        if len(on) == 0:
            return
        px, depth = project_points(taxels_w[on], ci.view, ci.proj, w, h, cam.near_m, cam.far_m)
        cols = force_colours(fz[on], self.config.force_max_N)
        r = max(2, int(round(min(w, h) / 120)))
        for k in np.argsort(-depth, kind="stable"):
            x, y = int(round(px[k, 0])), int(round(px[k, 1]))
            if not (0 <= x < w and 0 <= y < h) or depth[k] <= 0:
                continue
            if depth[k] > ci.depth_m[y, x] + 0.006:  # hidden behind something
                continue
            cv2.circle(tile, (x, y), r, tuple(int(c) for c in cols[k]), -1, cv2.LINE_AA)

    def _draw_taxel_panel(self, img: np.ndarray, forces: np.ndarray) -> None:
        lay = self.layout
        _put(img, "taxels: normal force, shear", (lay.taxels[0] + 6, 12), 0.36)
        draw_taxel_map(img, lay.taxel_map, forces, self.config.force_max_N, self.config.shear_max_N)
        draw_colour_bar(img, lay.colour_bar, self.config.force_max_N)

    def _draw_joints(self, img: np.ndarray, t: int) -> None:
        import cv2  # imported on use: OpenCV is heavy to load

        x, y, w, h = self.layout.joints
        top, bottom = y + 16, y + h - 16
        _put(img, "joints (bar follower, line leader)", (x + 6, y + 12), 0.36)
        q = (np.asarray(self.trial.joint_pos_rad[t], float) - self._lo) / self._span
        ql = (np.asarray(self.trial.leader_rad[t], float) - self._lo) / self._span
        q, ql = np.clip(q, 0, 1), np.clip(ql, 0, 1)
        group_w = (w - 12) // 4
        bar_w = max(3, (group_w - 8) // 4 - 2)
        for g, name in enumerate(FINGER_LABELS):
            gx = x + 6 + g * group_w
            for k in range(4):
                j = g * 4 + k
                bx = gx + k * (bar_w + 2)
                cv2.rectangle(img, (bx, top), (bx + bar_w - 1, bottom), (60, 60, 66), -1)
                fy = int(round(bottom - q[j] * (bottom - top)))
                cv2.rectangle(img, (bx, fy), (bx + bar_w - 1, bottom), FOLLOWER_RGB, -1)
                ly = int(round(bottom - ql[j] * (bottom - top)))
                cv2.line(img, (bx - 1, ly), (bx + bar_w, ly), LEADER_RGB, 2)
            _put(img, name, (gx, y + h - 4), 0.33)

    def _draw_text(self, img: np.ndarray, t: int) -> None:
        x, y, w, h = self.layout.text
        scale = 0.38
        wrapped = [wrap_text(line, w - 12, scale) for line in status_lines(self.trial, t)]
        room = max(1, (h - 8) // 10)
        for drop in (1, 3, 2, 0):  # a small panel drops tick, orientation, object, time; the verdict stays
            if sum(map(len, wrapped)) <= room:
                break
            wrapped[drop] = []
        lines = [part for parts in wrapped for part in parts][:room]
        step = max(10, min(22, (h - 8) // len(lines)))
        for i, line in enumerate(lines):
            _put(img, line, (x + 6, y + 14 + i * step), scale)


def _flag(v) -> str:
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.3g}"
    return str(v)
