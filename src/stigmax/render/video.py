"""Writes frames to ``.mp4`` (H.264 through imageio-ffmpeg) or ``.gif`` (Pillow), atomically.

Videos are written to a temporary file next to the target and moved into place with ``os.replace`` only
once the encoder has closed cleanly, so an interrupted run (crash, Ctrl-C, full disk) never leaves a
truncated video under the final name, and an existing video is replaced in one step.
"""

from __future__ import annotations

import contextlib
import os
import uuid
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np

VIDEO_SUFFIXES = (".mp4", ".gif")


def _as_rgb(frame: np.ndarray, index: int) -> np.ndarray:
    """Checks one frame and returns it as a contiguous ``(H, W, 3)`` uint8 array."""
    a = np.asarray(frame)
    if a.dtype != np.uint8:
        raise ValueError(f"frame {index}: expected dtype uint8, got {a.dtype}")
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=2)
    elif a.ndim == 3 and a.shape[2] == 4:
        a = a[..., :3]
    elif a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"frame {index}: expected shape (H, W, 3), got {a.shape}")
    if a.shape[0] == 0 or a.shape[1] == 0:
        raise ValueError(f"frame {index}: empty frame of shape {a.shape}")
    return np.ascontiguousarray(a)


def _checked(frames: Iterable[np.ndarray]) -> Iterator[np.ndarray]:
    """Yields validated frames, all of the first frame's size; raises on an empty sequence."""
    shape = None
    for i, frame in enumerate(frames):
        a = _as_rgb(frame, i)
        if shape is None:
            shape = a.shape
        elif a.shape != shape:
            raise ValueError(f"frame {i}: shape {a.shape} differs from the first frame's {shape}")
        yield a
    if shape is None:
        raise ValueError("no frames to write")


def _pad_even(frame: np.ndarray) -> np.ndarray:
    """Pads the bottom and right edges to even sizes, which yuv420p chroma subsampling requires."""
    h, w = frame.shape[:2]
    if h % 2 == 0 and w % 2 == 0:
        return frame
    return np.pad(frame, ((0, h % 2), (0, w % 2), (0, 0)), mode="edge")


def _write_mp4(frames: Iterator[np.ndarray], path: Path, fps: int, quality: float) -> int:
    import imageio.v2 as imageio

    count = 0
    # macro_block_size=1: frames are padded to even sizes here, instead of imageio resizing them to
    # multiples of 16 (which blurs every frame and warns).
    writer = imageio.get_writer(
        path,
        format="FFMPEG",
        mode="I",
        fps=fps,
        codec="libx264",
        pixelformat="yuv420p",
        quality=quality,
        macro_block_size=1,
        ffmpeg_log_level="error",
    )
    try:
        for frame in frames:
            writer.append_data(_pad_even(frame))
            count += 1
    finally:
        writer.close()
    return count


def _write_gif(frames: Iterator[np.ndarray], path: Path, fps: int) -> int:
    from PIL import Image

    # Quantise as frames arrive: a palette image is a third of the RGB size, which matters for a few
    # hundred frames held until Pillow writes the file.
    images = [Image.fromarray(f).quantize(colors=256, dither=Image.Dither.NONE) for f in frames]
    duration = max(20, round(1000 / fps))  # GIF delays are in 1/100 s; browsers clamp below 20 ms
    images[0].save(
        path,
        format="GIF",
        save_all=True,
        append_images=images[1:],
        duration=duration,
        loop=0,
        disposal=1,
    )
    return len(images)


def write_video(
    frames: Iterable[np.ndarray],
    path: str | Path,
    fps: int = 20,
    *,
    quality: float = 7.0,
) -> Path:
    """Encodes RGB frames into a video file.

    ``.mp4`` streams frames to ffmpeg (libx264, yuv420p, odd sizes padded by one pixel), so memory stays
    flat for long videos; ``.gif`` keeps the (palettised) frames in memory until the end. Pillow merges
    identical consecutive GIF frames into one longer frame, so a GIF may hold fewer frames than given
    while playing for the same time.

    Args:
        frames: ``(H, W, 3)`` uint8 arrays (``(H, W)`` grey or ``(H, W, 4)`` RGBA are accepted), all of
            one size; any iterable, consumed once.
        path: the output file; its suffix picks the format. Parent folders are created.
        fps: frames per second.
        quality: H.264 quality from 1 to 10 (10 is best; 7 maps to CRF 15); ignored for GIF.

    Returns:
        The path written, as a :class:`~pathlib.Path`.

    Raises:
        ValueError: for an unsupported suffix, a bad ``fps``, no frames, or frames of the wrong dtype,
            shape or size. Nothing is left at ``path`` or in its folder when any error occurs.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in VIDEO_SUFFIXES:
        raise ValueError(
            f"unsupported video suffix {path.suffix!r} in {str(path)!r}; "
            f"allowed: {', '.join(VIDEO_SUFFIXES)}"
        )
    if not isinstance(fps, (int, np.integer)) or isinstance(fps, bool) or fps <= 0:
        raise ValueError(f"fps must be a positive integer, got {fps!r}")
    path.parent.mkdir(parents=True, exist_ok=True)
    # A hidden sibling (same filesystem, so os.replace is atomic) that keeps the real suffix, from which
    # ffmpeg picks the container. Not tempfile.mkstemp: its 0600 mode would stick to the final video.
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:12]}.tmp{suffix}")
    try:
        if suffix == ".mp4":
            _write_mp4(_checked(frames), tmp, int(fps), quality)
        else:
            _write_gif(_checked(frames), tmp, int(fps))
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    return path
