"""twin.render: offline rendering of trial files to browser-playable H.264 MP4 with taxel overlays.

    from twin.render import RenderConfig, render_trial
    report = render_trial("trial.h5", "trial.mp4", RenderConfig(workers=2))
"""
from twin.render.config import CameraConfig, RenderConfig
from twin.render.core import RenderReport, iter_frames, render_trial
from twin.render.frames import FrameLayout, frame_layout
from twin.render.taxel_map import DisplayGrid, load_display_grid, map_geometry, taxel_baseline, taxel_forces_N
from twin.render.video import VideoInfo, probe_video, read_video

__all__ = ["CameraConfig", "RenderConfig", "RenderReport", "render_trial", "iter_frames", "FrameLayout",
           "frame_layout", "DisplayGrid", "load_display_grid", "map_geometry", "taxel_baseline", "taxel_forces_N",
           "VideoInfo", "probe_video", "read_video"]
