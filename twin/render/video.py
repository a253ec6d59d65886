"""H.264 MP4 in and out through imageio-ffmpeg's bundled ffmpeg.

Written files are browser-playable (H.264 High, yuv420p, ``+faststart`` so the index comes first)
and reproducible: one encoder thread, ``-bitexact`` muxer/codec flags and no metadata (no creation
time, no encoder version string), so the same frames give the same bytes with the same ffmpeg build.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Iterator

import numpy as np

DETERMINISM_FLAGS = ["-threads", "1", "-x264-params", "threads=1:sliced-threads=0",
                     "-fflags", "+bitexact", "-flags:v", "+bitexact", "-map_metadata", "-1",
                     "-metadata", "creation_time=", "-movflags", "+faststart"]


@dataclass(frozen=True)
class VideoInfo:
    """What a decoder reports: codec string (e.g. ``h264 (High) ...``), size, fps, decoded frame count."""

    codec: str
    width: int
    height: int
    fps: float
    n_frames: int
    duration_s: float

    @property
    def is_h264(self) -> bool:
        return self.codec.lower().startswith("h264")


class Mp4Writer:
    """Feed (H, W, 3) uint8 RGB frames in order; ``close()`` finishes and renames atomically."""

    def __init__(self, path: str | os.PathLike, width: int, height: int, fps: float, *, crf: int = 20,
                 preset: str = "medium") -> None:
        import imageio_ffmpeg  # imported on use: imageio-ffmpeg is heavy to load

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.tmp = self.path.with_name(f".{self.path.stem}.{os.getpid()}.tmp.mp4")
        self.size = (int(width), int(height))
        self.n_frames = 0
        self._gen = imageio_ffmpeg.write_frames(
            str(self.tmp), self.size, pix_fmt_in="rgb24", pix_fmt_out="yuv420p", fps=Fraction(fps).limit_denominator(1001),
            quality=None, codec="libx264", macro_block_size=2, ffmpeg_log_level="error",
            output_params=["-crf", str(int(crf)), "-preset", preset, "-profile:v", "high", "-f", "mp4",
                           *DETERMINISM_FLAGS])
        self._gen.send(None)

    def write(self, frame: np.ndarray) -> None:
        frame = np.ascontiguousarray(frame, np.uint8)
        if frame.shape != (self.size[1], self.size[0], 3):
            raise ValueError(f"frame {self.n_frames}: expected {(self.size[1], self.size[0], 3)}, got {frame.shape}")
        self._gen.send(frame)
        self.n_frames += 1

    def close(self) -> Path:
        self._gen.close()
        os.replace(self.tmp, self.path)
        return self.path

    def abort(self) -> None:
        try:
            self._gen.close()
        except Exception:  # noqa: BLE001 - ffmpeg may already be dead
            pass
        self.tmp.unlink(missing_ok=True)


def iter_video(path: str | os.PathLike) -> Iterator[np.ndarray]:
    """Decoded frames (H, W, 3) uint8 RGB of a video file."""
    import imageio_ffmpeg  # imported on use: imageio-ffmpeg is heavy to load

    gen = imageio_ffmpeg.read_frames(str(path), pix_fmt="rgb24")
    meta = next(gen)
    w, h = meta["size"]
    for buf in gen:
        yield np.frombuffer(buf, np.uint8).reshape(h, w, 3)


def read_video(path: str | os.PathLike) -> np.ndarray:
    """All decoded frames: (N, H, W, 3) uint8 RGB."""
    frames = list(iter_video(path))
    if not frames:
        raise ValueError(f"{path}: no frames decoded")
    return np.stack(frames)


def probe_video(path: str | os.PathLike) -> VideoInfo:
    """Codec, size, fps (from ffmpeg's stream header) and the number of frames that actually decode."""
    import imageio_ffmpeg  # imported on use: imageio-ffmpeg is heavy to load

    gen = imageio_ffmpeg.read_frames(str(path), pix_fmt="rgb24")
    meta = next(gen)
    n = sum(1 for _ in gen)
    w, h = meta["size"]
    return VideoInfo(codec=str(meta.get("codec", "")), width=int(w), height=int(h), fps=float(meta.get("fps", 0.0)),
                     n_frames=n, duration_s=float(meta.get("duration", 0.0)))
