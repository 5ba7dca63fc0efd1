"""Pictures of a segmentation: frame 0 and a later frame, coloured by part, in three orthogonal views.

Each view looks along one array axis and shows the nearest labelled voxel, shaded by depth. The later
frame is drawn by moving every labelled frame-0 voxel with its part's pose (nearest voxel), so the picture
shows the recovered motion, not the input.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw
from torch import Tensor

from .checks import check_number
from .io import atomic_write
from .warp import move_labels

__all__ = ["PALETTE", "projection", "segmentation_figure", "joint_plot", "motion_gif", "save_png"]

PALETTE = np.array(
    [
        (0, 0, 0), (230, 80, 60), (60, 140, 230), (90, 190, 90), (240, 190, 50), (170, 90, 200),
        (60, 200, 200), (240, 120, 180), (140, 110, 70), (150, 150, 150),
    ],
    dtype=np.float64,
)  # fmt: skip


def projection(labels: np.ndarray, axis: int) -> np.ndarray:
    """RGB ``(h, w, 3)`` uint8 view along ``axis``: the nearest labelled voxel, darker with depth."""
    lab = np.moveaxis(labels, axis, 0)
    filled = lab > 0
    depth = np.where(filled.any(0), filled.argmax(0), 0)
    front = np.take_along_axis(lab, depth[None], 0)[0]
    shade = 1.0 - 0.6 * depth / max(lab.shape[0] - 1, 1)
    rgb = PALETTE[front % len(PALETTE)] * shade[..., None]
    rgb[front == 0] = 255
    return rgb.astype(np.uint8)


def segmentation_figure(
    labels: Tensor, poses: Tensor, spacing: Tensor, origin: Tensor, *, frame: int = -1, scale: int = 4
) -> Image.Image:
    """A figure of two rows (frame 0 and ``frame``) and three columns (views along axes 0, 1, 2)."""
    frames = poses.shape[0]
    frame = frame % frames
    rows = [
        ("frame 0", labels.cpu()),
        (f"frame {frame}", move_labels(labels.cpu(), poses[frame].cpu(), spacing, origin)),
    ]
    tiles = [[projection(lab.numpy(), a) for a in range(3)] for _, lab in rows]
    th = max(t.shape[0] for row in tiles for t in row) * scale
    tw = max(t.shape[1] for row in tiles for t in row) * scale
    title = "{}, view along axis {}"
    longest = title.format(f"frame {frames - 1}", 2)
    tw = max(tw, int(ImageDraw.Draw(Image.new("RGB", (1, 1))).textlength(longest)) + 4)  # titles never overlap
    pad, top = 8, 18
    image = Image.new("RGB", (3 * tw + 4 * pad, 2 * (th + top) + 3 * pad), "white")
    draw = ImageDraw.Draw(image)
    for r, ((name, _), row) in enumerate(zip(rows, tiles, strict=True)):
        y = pad + r * (th + top + pad)
        for c, tile in enumerate(row):
            x = pad + c * (tw + pad)
            img = Image.fromarray(tile).resize((tile.shape[1] * scale, tile.shape[0] * scale), Image.NEAREST)
            image.paste(img, (x, y + top))
            draw.rectangle([x, y + top, x + img.width - 1, y + top + img.height - 1], outline=(200, 200, 200))
            draw.text((x, y + 2), title.format(name, c), fill=(0, 0, 0))
    return image


def save_png(image: Image.Image, path: str | Path) -> Path:
    """Write a PNG atomically."""
    with atomic_write(path) as fh:
        image.save(fh, format="PNG")
    return Path(path)


def joint_plot(
    values: dict[str, Tensor], *, size: tuple[int, int] = (720, 360),
    unit: str = "angle (rad) / displacement (world units)",
) -> Image.Image:  # fmt: skip
    """A line plot of each joint's value over the frames (one colour per joint, with a legend; ``unit`` labels the
    value axis)."""
    w, h = size
    left, right, top, bottom = 60, 170, 24, 40
    image = Image.new("RGB", size, "white")
    draw = ImageDraw.Draw(image)
    if not values:
        draw.text((left, h // 2), "no movable joint", fill=(0, 0, 0))
        return image
    series = {k: v.detach().cpu().double().numpy() for k, v in values.items()}
    lo = min(float(v.min()) for v in series.values())
    hi = max(float(v.max()) for v in series.values())
    if hi - lo < 1e-9:
        lo, hi = lo - 1, hi + 1
    frames = max(len(v) for v in series.values())
    pw, ph = w - left - right, h - top - bottom

    def xy(t: float, v: float) -> tuple[float, float]:
        return left + pw * t / max(frames - 1, 1), top + ph * (1 - (v - lo) / (hi - lo))

    draw.rectangle([left, top, left + pw, top + ph], outline=(120, 120, 120))
    for k in range(5):
        v = lo + (hi - lo) * k / 4
        y = xy(0, v)[1]
        draw.line([left - 4, y, left, y], fill=(0, 0, 0))
        draw.text((4, y - 6), f"{v:.3g}", fill=(0, 0, 0))
    ticks = sorted({round(k * (frames - 1) / 4) for k in range(5)})
    for f in ticks:
        x = xy(f, lo)[0]
        draw.line([x, top + ph, x, top + ph + 4], fill=(0, 0, 0))
        draw.text((x - 3 * len(str(f)), top + ph + 6), str(f), fill=(0, 0, 0))
    draw.text((left + pw // 2 - 14, h - bottom + 22), "frame", fill=(0, 0, 0))
    draw.text((left, 6), unit, fill=(0, 0, 0))
    for n, (name, v) in enumerate(series.items()):
        colour = tuple(int(c) for c in PALETTE[(n + 1) % len(PALETTE)])
        draw.line([xy(t, float(x)) for t, x in enumerate(v)], fill=colour, width=2)
        draw.text((left + pw + 10, top + 14 * n), name, fill=colour)
    return image


def motion_gif(
    labels: Tensor, poses: Tensor, spacing: Tensor, origin: Tensor, path: str | Path, *, axis: int = 0,
    frames: int = 50, scale: int = 4, fps: float = 25.0,
) -> Path:  # fmt: skip
    """An animated GIF of the coloured parts moving (view along ``axis``): at most ``frames`` frames evenly spread
    over the whole sequence (the first and the last always), each shown until the next one's time, so that the
    sequence plays at ``fps`` of its frames per second (GIF delays are whole centiseconds, at least 2: above
    50 fps it plays slower)."""
    check_number(fps, "fps", low=0.0, strict=True, unit="frames per second")
    t = poses.shape[0]
    n = max(1, min(frames, t))
    picks = sorted({round(i * (t - 1) / max(n - 1, 1)) for i in range(n)})
    # each frame shows until the next one's time (the last for one frame time); rounding the cumulative times to
    # centiseconds, not each delay, keeps the whole at the sequence's length
    ticks = [round(100 * f / fps) for f in [*picks, picks[-1] + 1]]
    durations = [max(20, 10 * (b - a)) for a, b in zip(ticks[:-1], ticks[1:], strict=True)]
    images = []
    for f in picks:
        tile = projection(move_labels(labels.cpu(), poses[f].cpu(), spacing, origin).numpy(), axis)
        img = Image.fromarray(tile).resize((tile.shape[1] * scale, tile.shape[0] * scale), Image.NEAREST)
        ImageDraw.Draw(img).text((4, 4), f"frame {f}", fill=(0, 0, 0))
        images.append(img.convert("P", palette=Image.ADAPTIVE))
    with atomic_write(path) as fh:
        images[0].save(fh, format="GIF", save_all=True, append_images=images[1:], duration=durations, loop=0)
    return Path(path)
