"""Writing rollout videos: animated GIF (always available) or MP4 (needs imageio-ffmpeg).

Videos are for looking at what a policy did; they are written atomically
(temp file + rename) so an interrupted evaluation never leaves a truncated
file that looks finished.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import numpy as np

from patchalign.errors import MissingExtraError


def mp4_available() -> bool:
    """Whether MP4 can be written (imageio with its ffmpeg plugin)."""
    try:
        import imageio  # noqa: F401
        import imageio_ffmpeg  # noqa: F401
    except ImportError:
        return False
    return True


def save_video(frames: Sequence[np.ndarray] | np.ndarray, path: str | os.PathLike, *, fps: float = 20.0) -> Path:
    """Write frames as a video; the format follows the suffix (``.gif`` or ``.mp4``).

    Args:
        frames: ``(T, H, W, 3)`` uint8 RGB frames (a list or an array).
        path: output file.
        fps: frames per second.

    Returns:
        The path written.

    Raises:
        ValueError: for no frames, a bad frame shape or dtype, or an unknown suffix.
        ImportError: for ``.mp4`` without imageio-ffmpeg.
    """
    video = np.asarray(frames)
    if video.ndim != 4 or video.shape[-1] != 3 or video.shape[0] == 0:
        raise ValueError(f"frames must be (T, H, W, 3) with T >= 1, got shape {video.shape}")
    if video.dtype != np.uint8:
        raise ValueError(f"frames must be uint8 RGB, got dtype {video.dtype}")
    if not (np.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be positive, got {fps}")
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".gif", ".mp4"):
        raise ValueError(f"video path must end in .gif or .mp4, got {path.name!r}")
    if suffix == ".mp4" and not mp4_available():
        raise MissingExtraError("writing .mp4 needs imageio and imageio-ffmpeg (pip install imageio-ffmpeg); "
                                "use .gif instead")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}{suffix}")
    try:
        if suffix == ".gif":
            _write_gif(video, tmp, fps)
        else:
            _write_mp4(video, tmp, fps)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def _write_gif(video: np.ndarray, path: Path, fps: float) -> None:
    from PIL import Image

    images = [Image.fromarray(frame) for frame in video]
    # GIF stores frame durations in whole centiseconds.
    duration_ms = max(20, int(round(1000.0 / fps / 10.0)) * 10)
    images[0].save(path, format="GIF", save_all=True, append_images=images[1:], duration=duration_ms, loop=0)


def _write_mp4(video: np.ndarray, path: Path, fps: float) -> None:
    import imageio

    # Most H.264 players need even sizes; pad by repeating the last row/column.
    pad_h, pad_w = video.shape[1] % 2, video.shape[2] % 2
    if pad_h or pad_w:
        video = np.pad(video, ((0, 0), (0, pad_h), (0, pad_w), (0, 0)), mode="edge")
    with imageio.get_writer(path, format="FFMPEG", mode="I", fps=fps, codec="libx264", macro_block_size=1) as writer:
        for frame in video:
            writer.append_data(frame)
