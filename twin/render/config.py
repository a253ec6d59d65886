"""Render settings: :class:`RenderConfig` (TOML-loadable via ``twin.config.load_config``) and cameras.

Example ``render.toml``::

    width = 960
    height = 540
    workers = 2
    [[cameras]]
    distance_m = 0.45
    yaw_deg = 50.0
    pitch_deg = -25.0
    [[cameras]]
    target_m = [0.05, 0.0, 0.05]
    distance_m = 0.35
    yaw_deg = 180.0
    pitch_deg = -10.0
"""
from __future__ import annotations

from dataclasses import dataclass, field

BASELINES = ("first", "min")
RENDERERS = ("tiny", "egl")


@dataclass
class CameraConfig:
    """One PyBullet camera (z up), orbiting ``target_m``.

    target_m: look-at point in world metres; ``None`` = automatic (between the fingers of the hand,
    slightly toward the table). distance_m from the target; yaw_deg about world z, pitch_deg
    (negative looks down), roll_deg; vertical field of view fov_deg; clip planes near_m/far_m.
    """

    target_m: tuple[float, float, float] | None = None
    distance_m: float = 0.42
    yaw_deg: float = 50.0
    pitch_deg: float = -25.0
    roll_deg: float = 0.0
    fov_deg: float = 45.0
    near_m: float = 0.01
    far_m: float = 5.0

    def validate(self) -> None:
        if self.distance_m <= 0:
            raise ValueError(f"distance_m must be > 0, got {self.distance_m}")
        if not 1.0 <= self.fov_deg <= 170.0:
            raise ValueError(f"fov_deg must be in [1, 170], got {self.fov_deg}")
        if not 0 < self.near_m < self.far_m:
            raise ValueError(f"need 0 < near_m < far_m, got {self.near_m}, {self.far_m}")


@dataclass
class RenderConfig:
    """How to turn a trial into an MP4.

    width/height: output frame in pixels (even numbers; H.264 yuv420p). fps: playback rate,
    0 = the trial's control rate (20 Hz); either way there is exactly one frame per trial tick.
    cameras: one or more views, tiled (row-major) inside the 3-D region. workers: processes
    rendering chunks of ``chunk_ticks`` ticks (spawn context, one PyBullet client each).
    egl: try PyBullet's eglRenderer plugin (falls back to the CPU tiny renderer with a warning).
    overlays: draw the taxel map, joint strip and text (False: the 3-D view fills the frame).
    baseline: taxel zero per taxel: "first" = the trial's first tick, "min" = per-axis minimum of
    z over the trial (robust when the first tick is already in contact; x/y then use the first tick).
    force_max_N: normal force at the top of the colour scale; shear_max_N: shear for a full-cell
    arrow. hand_glyphs: also draw pressed taxels as dots on the 3-D hand (depth-tested).
    shadows: tiny-renderer shadows. view_scale: the 3-D view is drawn at this fraction of its tile's
    pixels and scaled up (the CPU renderer's cost grows with the pixel count: 0.75 draws 56 % of them;
    1 = full resolution). crf/preset: libx264 quality (lower crf = better, 0..51) and speed.
    progress: tqdm bar on stderr.
    """

    width: int = 640
    height: int = 480
    fps: float = 0.0
    cameras: list[CameraConfig] = field(default_factory=lambda: [CameraConfig()])
    workers: int = 1
    chunk_ticks: int = 16
    egl: bool = False
    overlays: bool = True
    baseline: str = "first"
    force_max_N: float = 1.5
    shear_max_N: float = 0.4
    hand_glyphs: bool = True
    shadows: bool = True
    view_scale: float = 0.75
    crf: int = 20
    preset: str = "veryfast"
    progress: bool = True

    def validate(self) -> None:
        if self.width < 64 or self.height < 64:
            raise ValueError(f"width/height must be >= 64, got {self.width}x{self.height}")
        if self.width % 2 or self.height % 2:
            raise ValueError(f"width/height must be even for yuv420p H.264, got {self.width}x{self.height}")
        if self.fps < 0:
            raise ValueError(f"fps must be >= 0 (0 = the trial's rate), got {self.fps}")
        if not self.cameras:
            raise ValueError("cameras: need at least one camera")
        for c in self.cameras:
            c.validate()
        if self.workers < 1:
            raise ValueError(f"workers must be >= 1, got {self.workers}")
        if self.chunk_ticks < 1:
            raise ValueError(f"chunk_ticks must be >= 1, got {self.chunk_ticks}")
        if self.baseline not in BASELINES:
            raise ValueError(f"baseline must be one of {BASELINES}, got {self.baseline!r}")
        if self.force_max_N <= 0 or self.shear_max_N <= 0:
            raise ValueError("force_max_N and shear_max_N must be > 0")
        if not 0.25 <= self.view_scale <= 1:
            raise ValueError(f"view_scale must be in 0.25..1, got {self.view_scale}")
        if not 0 <= self.crf <= 51:
            raise ValueError(f"crf must be in 0..51, got {self.crf}")
