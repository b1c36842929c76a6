"""Rasterises a :class:`~stigmax.core.scene.Scene` into an RGB frame, headless.

Everything here is numpy plus Pillow's ``ImageDraw``: no display, no GPU, no scenario code. The field is
composited at its own resolution and resized once, and shapes are drawn with Pillow's C rasteriser, so a
512-pixel frame costs a few milliseconds and a 500-frame video renders in seconds.

Layer order, bottom to top: background, field heat map, obstacles, nest ring, items, dead agents, live
agents, text overlay.
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import lru_cache
from typing import TYPE_CHECKING

import numpy as np
from PIL import Image, ImageDraw, ImageFont

if TYPE_CHECKING:  # read by attribute only, so frames never depend on how scenes are built
    from stigmax.core.scene import Scene

# Colours (RGB). The field is blended additively over a dark background, so channel colours should be
# bright and far apart in hue; agent colours are chosen to stay readable on top of either channel.
BACKGROUND = (14, 16, 24)
FIELD_COLOURS = ((40, 210, 120), (220, 70, 200))  # channel 0 green, channel 1 magenta
OBSTACLE_FILL = (96, 98, 104)
OBSTACLE_EDGE = (150, 152, 158)
NEST_COLOUR = (120, 190, 255)
ITEM_COLOUR = (255, 220, 60)
AGENT_IDLE = (80, 150, 255)
AGENT_LOADED = (255, 140, 30)
AGENT_EDGE = (10, 10, 14)
HEADING_COLOUR = (245, 245, 245)
DEAD_COLOUR = (120, 120, 120)
TEXT_COLOUR = (235, 235, 235)
LINK_COLOUR = (170, 230, 255)

# Robust field scaling: values are divided by a high percentile of the positive cells, then passed
# through log1p so that trails at a few percent of the peak remain visible instead of vanishing.
_FIELD_PERCENTILE = 99.0
_FIELD_GAIN = 100.0


def frame_size(width: float, height: float, size: int) -> tuple[int, int]:
    """The ``(size_x, size_y)`` in pixels of a ``width × height`` arena whose long side is ``size``."""
    if not (width > 0 and height > 0):
        raise ValueError(f"arena must have a positive extent, got {width} x {height}")
    if size < 8:
        raise ValueError(f"size must be at least 8 pixels, got {size}")
    scale = size / max(width, height)
    return max(1, round(width * scale)), max(1, round(height * scale))


def field_intensity(values: np.ndarray, scale: float | None = None) -> np.ndarray:
    """Maps one field channel to ``[0, 1]`` so that faint and strong values both stay legible.

    Args:
        values: the channel, any shape; negative values are treated as zero.
        scale: the value drawn at full intensity. ``None`` uses the 99th percentile of the positive cells
            of *this* frame, which adapts to any scenario's units but makes brightness drift over a video;
            pass a fixed scale to keep frames of one video comparable.

    Returns:
        float32 array of ``values``' shape.
    """
    v = np.maximum(np.nan_to_num(np.asarray(values, np.float32), nan=0.0, posinf=0.0), 0.0)
    if scale is None:
        positive = v[v > 0]
        if positive.size == 0:
            return np.zeros_like(v)
        scale = float(np.percentile(positive, _FIELD_PERCENTILE))
    if not scale > 0:
        return np.zeros_like(v)
    u = np.minimum(v * np.float32(1.0 / scale), 1.0)
    return np.log1p(np.float32(_FIELD_GAIN) * u) / np.float32(np.log1p(_FIELD_GAIN))


@lru_cache(maxsize=8)
def _font(px: int) -> ImageFont.ImageFont | ImageFont.FreeTypeFont:
    """Pillow's bundled font at ``px`` pixels (bitmap fallback when Pillow lacks FreeType)."""
    try:
        return ImageFont.load_default(size=px)
    except (TypeError, ValueError, OSError):  # pragma: no cover - Pillow without FreeType
        return ImageFont.load_default()


def _field_layer(
    scene: Scene,
    size_x: int,
    size_y: int,
    scale: float | Sequence[float | None] | None,
    smooth: bool,
) -> np.ndarray:
    """Background plus the additive heat map of field channels 0 and 1: ``(size_y, size_x, 3)`` uint8."""
    base = np.asarray(BACKGROUND, np.float32)
    field = scene.field
    if field is None or np.size(field) == 0:
        return np.broadcast_to(base.astype(np.uint8), (size_y, size_x, 3)).copy()
    field = np.asarray(field)
    if field.ndim == 2:
        field = field[None]
    if field.ndim != 3:
        raise ValueError(f"scene.field must be (C, H, W), got shape {field.shape}")
    scales = scale if isinstance(scale, Sequence) else (scale, scale)
    # Compose at field resolution (cheap) and resize once; rows are flipped because field row 0 lies at
    # y = 0, the bottom of the image.
    rgb = np.broadcast_to(base, (*field.shape[1:], 3)).copy()
    for channel, colour in enumerate(FIELD_COLOURS[: field.shape[0]]):
        intensity = field_intensity(
            field[channel], scales[channel] if channel < len(scales) else None
        )
        rgb += intensity[..., None] * np.asarray(colour, np.float32)
    small = np.clip(rgb[::-1], 0, 255).astype(np.uint8)
    if small.shape[:2] == (size_y, size_x):
        return np.ascontiguousarray(small)
    resample = Image.Resampling.BILINEAR if smooth else Image.Resampling.NEAREST
    image = Image.fromarray(small).resize((size_x, size_y), resample)
    return np.asarray(image).copy()


def render_frame(
    scene: Scene,
    size: int = 512,
    *,
    show_text: bool = True,
    field_scale: float | Sequence[float | None] | None = None,
    smooth_field: bool = True,
) -> np.ndarray:
    """Draws one scene as an RGB image.

    Args:
        scene: what to draw, in world coordinates (origin bottom-left, y up).
        size: pixels along the arena's long side; the other side keeps the arena's aspect ratio.
        show_text: draw ``scene.title`` and ``scene.lines`` in the top-left corner.
        field_scale: the field value drawn at full intensity, one for both channels or one per channel;
            ``None`` rescales every frame by its own 99th percentile (see :func:`field_intensity`).
        smooth_field: upsample the field bilinearly; ``False`` shows its cells as blocks (nearest
            neighbour), which is about 2 ms faster at 512 pixels and shows the grid exactly.

    Returns:
        ``(size_y, size_x, 3)`` uint8 array, row 0 at the top of the arena.
    """
    size_x, size_y = frame_size(float(scene.width), float(scene.height), int(size))
    s = size_x / float(scene.width)
    top = float(scene.height)

    def px(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return np.asarray(x, np.float64) * s, (top - np.asarray(y, np.float64)) * s

    pixels = _field_layer(scene, size_x, size_y, field_scale, smooth_field)

    # The text box is darkened in numpy before drawing shapes: cheaper than alpha compositing, and the
    # text itself is drawn last so agents never hide it.
    text = [scene.title, *scene.lines] if show_text else []
    text = [t for t in text if t]
    font = _font(max(9, round(max(size_x, size_y) / 42)))
    line_h = 0
    if text:
        line_h = int(font.getbbox("Ag")[3]) + 2
        box_w = int(max(font.getlength(t) for t in text)) + 8
        box_h = line_h * len(text) + 6
        region = pixels[: min(box_h, size_y), : min(box_w, size_x)]
        region[...] = (region.astype(np.uint16) * 2 // 5).astype(np.uint8)

    image = Image.fromarray(pixels)
    draw = ImageDraw.Draw(image)

    for cx, cy, r in np.asarray(scene.circles, np.float64).reshape(-1, 3):
        if r <= 0:
            continue
        (x,), (y,) = px(np.array([cx]), np.array([cy]))
        rp = r * s
        draw.ellipse((x - rp, y - rp, x + rp, y + rp), fill=OBSTACLE_FILL, outline=OBSTACLE_EDGE)
    for x0, y0, x1, y1 in np.asarray(scene.rects, np.float64).reshape(-1, 4):
        if x1 <= x0 or y1 <= y0:
            continue
        draw.rectangle(
            (x0 * s, (top - y1) * s, x1 * s, (top - y0) * s),
            fill=OBSTACLE_FILL,
            outline=OBSTACLE_EDGE,
        )

    # Links (communication edges) under the nest, items and agents, so the nodes stay visible.
    link_w = max(1, round(size / 340))
    for x0, y0, x1, y1 in np.asarray(scene.links, np.float64).reshape(-1, 4):
        draw.line((x0 * s, (top - y0) * s, x1 * s, (top - y1) * s), fill=LINK_COLOUR, width=link_w)

    if scene.nest is not None:
        nx, ny, nr = (float(v) for v in scene.nest)
        x, y = nx * s, (top - ny) * s
        rp = max(nr * s, 3.0)
        ring = max(2, round(size / 200))
        draw.ellipse((x - rp, y - rp, x + rp, y + rp), outline=NEST_COLOUR, width=ring)

    items = np.asarray(scene.items, np.float64).reshape(-1, 2)
    if len(items):
        ix, iy = px(items[:, 0], items[:, 1])
        ir = max(1.5, 0.35 * float(scene.agent_radius) * s)
        for x, y in zip(ix.tolist(), iy.tolist(), strict=True):
            draw.ellipse((x - ir, y - ir, x + ir, y + ir), fill=ITEM_COLOUR)

    pos = np.asarray(scene.agent_pos, np.float64).reshape(-1, 2)
    n = len(pos)
    if n:
        heading = np.asarray(scene.agent_heading, np.float64).reshape(n)
        alive = np.asarray(scene.agent_alive, bool).reshape(n)
        load = np.asarray(scene.agent_load, bool).reshape(n)
        ax, ay = px(pos[:, 0], pos[:, 1])
        ar = max(2.5, float(scene.agent_radius) * s)
        # Image y points down, so the heading's y component flips sign.
        hx = ax + 1.6 * ar * np.cos(heading)
        hy = ay - 1.6 * ar * np.sin(heading)
        hw = max(1, round(ar / 3))
        order = np.argsort(alive, kind="stable")  # dead first, underneath the living
        for i in order.tolist():
            box = (ax[i] - ar, ay[i] - ar, ax[i] + ar, ay[i] + ar)
            if not alive[i]:
                draw.ellipse(box, outline=DEAD_COLOUR, width=max(1, round(ar / 4)))
                continue
            draw.ellipse(box, fill=AGENT_LOADED if load[i] else AGENT_IDLE, outline=AGENT_EDGE)
            draw.line((ax[i], ay[i], hx[i], hy[i]), fill=HEADING_COLOUR, width=hw)

    for row, t in enumerate(text):
        draw.text((4, 3 + row * line_h), t, fill=TEXT_COLOUR, font=font)

    return np.array(image)
