"""Pictures of a segmentation: frame 0 and a later frame, coloured by part, in three orthogonal views.

Each view looks along one array axis and shows the nearest labelled voxel, shaded by depth, to the world's
proportions (a grid of unequal spacing is not drawn squashed). The later
frame is drawn by moving every labelled frame-0 voxel with its part's pose (nearest voxel), so the picture
shows the recovered motion, not the input.
"""

from __future__ import annotations

import colorsys
import math
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw
from torch import Tensor

from ..checks import check_number
from ..core.warp import move_labels
from ..io.atomic import atomic_write

__all__ = [
    "PALETTE", "part_colours", "projection", "decided_projection", "segmentation_figure", "confidence_figure",
    "joint_plot", "motion_gif", "save_png",
]  # fmt: skip

PALETTE = np.array(
    [
        (0, 0, 0), (230, 80, 60), (60, 140, 230), (90, 190, 90), (240, 190, 50), (170, 90, 200),
        (60, 200, 200), (240, 120, 180), (140, 110, 70), (150, 150, 150),
        # Kelly's and Trubetskoy's colours of maximum contrast at least 70 apart (RGB distance) from all before them
        (243, 132, 0), (161, 202, 241), (190, 0, 50), (0, 136, 86), (0, 103, 165), (96, 78, 151), (136, 45, 23),
        (141, 182, 0), (43, 61, 38), (0, 0, 128), (240, 50, 230),
    ],
    dtype=np.float64,
)  # fmt: skip


def part_colours(parts: int) -> np.ndarray:
    """``(parts + 1, 3)`` float RGB colours in 0..255 by label: 0 black, parts 1..20 :data:`PALETTE`'s (at least 60
    apart in RGB), and past them hues a golden-ratio turn apart (these may resemble earlier ones); none is black or
    white."""
    out = np.zeros((parts + 1, 3), dtype=np.float64)
    out[: min(parts + 1, len(PALETTE))] = PALETTE[: parts + 1]
    for k in range(len(PALETTE), parts + 1):
        hue = (0.11 + 0.618034 * k) % 1.0
        value = 0.85 if k % 2 else 0.65
        out[k] = 255 * np.array(colorsys.hsv_to_rgb(hue, 0.75, value))
    return out


_SHADE = 0.3  # the farthest voxel of a view is drawn this much darker: more makes shaded colours pass for others


def projection(labels: np.ndarray, axis: int) -> np.ndarray:
    """RGB ``(h, w, 3)`` uint8 view along ``axis``: the nearest labelled voxel, darker with depth (at most by
    30 %). Rows and columns are the other two array axes, in order."""
    lab = np.moveaxis(labels, axis, 0)
    filled = lab > 0
    depth = np.where(filled.any(0), filled.argmax(0), 0)
    front = np.take_along_axis(lab, depth[None], 0)[0]
    shade = 1.0 - _SHADE * depth / max(lab.shape[0] - 1, 1)
    rgb = part_colours(int(front.max(initial=0)))[front] * shade[..., None]
    rgb[front == 0] = 255
    return rgb.astype(np.uint8)


def decided_projection(margin: np.ndarray, decided_margin: float, axis: int) -> np.ndarray:
    """RGB ``(h, w, 3)`` uint8 view along ``axis`` of a margin grid ``(D, H, W)`` (NaN off the object): the fraction
    of the object's voxels on each line of sight whose margin is decided, red (none) through yellow to green
    (all); white off the object."""
    m = np.moveaxis(margin, axis, 0)
    inside = ~np.isnan(m)
    n = inside.sum(0)
    frac = np.where(n > 0, (np.nan_to_num(m, nan=-np.inf) >= decided_margin).sum(0) / np.maximum(n, 1), 0.0)
    red = np.array([215, 48, 39], float)
    yellow = np.array([254, 224, 100], float)
    green = np.array([26, 152, 80], float)
    low = frac[..., None] < 0.5
    t = np.where(low, frac[..., None] * 2, frac[..., None] * 2 - 1)
    rgb = np.where(low, red + t * (yellow - red), yellow + t * (green - yellow))
    rgb[n == 0] = 255
    return rgb.astype(np.uint8)


def _tile(
    labels: np.ndarray, axis: int, spacing: np.ndarray, scale: int, tile: np.ndarray | None = None
) -> Image.Image:
    """The view along ``axis`` (:func:`projection`, or the RGB ``tile`` given) drawn to the world's proportions: a
    voxel is ``scale`` pixels along the grid's finest spacing and proportionally more along coarser ones."""
    tile = projection(labels, axis) if tile is None else tile
    down, across = (a for a in range(3) if a != axis)
    fine = float(spacing.min())
    size = (max(1, round(tile.shape[1] * scale * spacing[across] / fine)),
            max(1, round(tile.shape[0] * scale * spacing[down] / fine)))  # fmt: skip
    return Image.fromarray(tile).resize(size, Image.NEAREST)


def _key_lines(parts: int, width: int) -> tuple[int, int]:
    """Entries per line and lines of a colour key of ``parts`` entries in ``width`` pixels."""
    per_line = max(1, width // _KEY_WIDTH)
    return per_line, -(-parts // per_line)


def _draw_key(draw: ImageDraw.ImageDraw, x0: int, y0: int, parts: int, width: int) -> None:
    """The colour key, which colour is which part, from ``(x0, y0)`` (14 pixels a line)."""
    colours = part_colours(parts)
    per_line, _ = _key_lines(parts, width)
    for k in range(1, parts + 1):
        x = x0 + ((k - 1) % per_line) * _KEY_WIDTH
        y = y0 + 14 * ((k - 1) // per_line)
        draw.rectangle([x, y + 1, x + 9, y + 10], fill=tuple(int(v) for v in colours[k]))
        draw.text((x + 13, y), f"part {k}", fill=(0, 0, 0))


def segmentation_figure(
    labels: Tensor, poses: Tensor, spacing: Tensor, origin: Tensor, *, frame: int = -1, scale: int = 4
) -> Image.Image:
    """A figure of two rows (frame 0 and ``frame``) and three columns (views along axes 0, 1, 2, drawn to the
    world's proportions on a grid of unequal spacing), with a colour key."""
    frames = poses.shape[0]
    frame = frame % frames
    rows = [
        ("frame 0", labels.cpu()),
        (f"frame {frame}", move_labels(labels.cpu(), poses[frame].cpu(), spacing, origin)),
    ]
    sp = spacing.detach().cpu().double().numpy()
    tiles = [[_tile(lab.numpy(), a, sp, scale) for a in range(3)] for _, lab in rows]
    th = max(t.height for row in tiles for t in row)
    tw = max(t.width for row in tiles for t in row)
    title = "{}, view along axis {}"
    longest = title.format(f"frame {frames - 1}", 2)
    tw = max(tw, int(ImageDraw.Draw(Image.new("RGB", (1, 1))).textlength(longest)) + 4)  # titles never overlap
    pad, top = 8, 30
    parts = int(poses.shape[1])
    _, key_lines = _key_lines(parts, 3 * tw + 2 * pad)
    height = 2 * (th + top) + 3 * pad + 14 * key_lines
    image = Image.new("RGB", (3 * tw + 4 * pad, height), "white")
    draw = ImageDraw.Draw(image)
    for r, ((name, _), row) in enumerate(zip(rows, tiles, strict=True)):
        y = pad + r * (th + top + pad)
        for c, img in enumerate(row):
            x = pad + c * (tw + pad)
            image.paste(img, (x, y + top))
            draw.rectangle([x, y + top, x + img.width - 1, y + top + img.height - 1], outline=(200, 200, 200))
            draw.text((x, y + 2), title.format(name, c), fill=(0, 0, 0))
            down, across = (a for a in range(3) if a != c)
            draw.text((x, y + 14), f"down: axis {down}, across: axis {across}", fill=(90, 90, 90))
    _draw_key(draw, pad, 2 * (th + top) + 2 * pad + 2, parts, 3 * tw + 2 * pad)
    return image


_KEY_WIDTH = 64  # pixels per entry of a figure's colour key


def confidence_figure(
    labels: Tensor,
    margin: Tensor,
    decided_margin: float,
    spacing: Tensor,
    *,
    identified: Tensor | None = None,
    scale: int = 4,
) -> Image.Image:
    """Which labels the data decide, without ground truth: frame 0's labels (top row) and, below, the fraction of
    decided voxels along each line of sight (:func:`decided_projection`), in the three axis views; a key of the
    colours and of the parts that cannot be told apart.

    Args:
        labels: ``(D, H, W)``; margin: ``(D, H, W)`` voxel^2, NaN off the object (``FitResult.confidence.margin``).
        decided_margin: the threshold of a decided voxel; spacing: ``(3,)``.
        identified: ``(R,)`` bool, which parts are told apart (named in the key when some are not).
    """
    lab = labels.cpu().numpy()
    marg = margin.detach().cpu().double().numpy()
    sp = spacing.detach().cpu().double().numpy()
    rows = [
        ("labels, frame 0", [_tile(lab, a, sp, scale) for a in range(3)]),
        ("decided along the view", [_tile(lab, a, sp, scale, decided_projection(marg, decided_margin, a))
                                    for a in range(3)]),
    ]  # fmt: skip
    th = max(t.height for _, row in rows for t in row)
    tw = max(max(t.width for _, row in rows for t in row), 190)
    pad, top = 8, 16
    parts = int(lab.max(initial=0)) if identified is None else len(identified)
    _, key_lines = _key_lines(parts, 3 * tw + 2 * pad)
    obj = ~np.isnan(marg)
    share = float((marg[obj] >= decided_margin).mean()) if obj.any() else 0.0
    lost = [] if identified is None else [i + 1 for i, ok in enumerate(identified.tolist()) if not ok]
    notes = [f"{share:.0%} of the object's voxels decided (margin >= {decided_margin:g} voxel^2); red: none on the "
             "line of sight, green: all",
             "not told apart: part " + ", ".join(map(str, lost)) if lost else "every part told apart"]  # fmt: skip
    height = 2 * (th + top) + 4 * pad + 14 * key_lines + 14 * len(notes)
    image = Image.new("RGB", (3 * tw + 4 * pad, height), "white")
    draw = ImageDraw.Draw(image)
    for r, (name, row) in enumerate(rows):
        y = pad + r * (th + top + pad)
        for c, img in enumerate(row):
            x = pad + c * (tw + pad)
            image.paste(img, (x, y + top))
            draw.rectangle([x, y + top, x + img.width - 1, y + top + img.height - 1], outline=(200, 200, 200))
            draw.text((x, y + 2), f"{name}, axis {c}", fill=(0, 0, 0))
    y = 2 * (th + top) + 3 * pad
    _draw_key(draw, pad, y, parts, 3 * tw + 2 * pad)
    for k, line in enumerate(notes):
        draw.text((pad, y + 14 * key_lines + 14 * k + 2), line, fill=(0, 0, 0))
    return image


def save_png(image: Image.Image, path: str | Path) -> Path:
    """Write a PNG atomically."""
    with atomic_write(path) as fh:
        image.save(fh, format="PNG")
    return Path(path)


def nice_ticks(lo: float, hi: float, count: int = 5) -> list[float]:
    """About ``count`` round tick values (steps of 1, 2 or 5 times a power of ten) covering ``[lo, hi]``."""
    span = max(hi - lo, 1e-12)
    raw = span / max(count - 1, 1)
    power = 10.0 ** math.floor(math.log10(raw))
    step = next(m * power for m in (1, 2, 5, 10) if m * power >= raw)
    first, last = math.floor(lo / step + 1e-9), math.ceil(hi / step - 1e-9)
    return [round(k * step, 12) for k in range(first, max(last, first + 1) + 1)]


def joint_plot(
    values: dict[str, Tensor], *, units: dict[str, str] | None = None, size: tuple[int, int] = (720, 300),
    title: str = "joint values over the frames",
) -> Image.Image:  # fmt: skip
    """Line plots of each joint's value over the frames: one panel per unit (``units[name]``, default ``"rad"``:
    angles and displacements get their own axes), one colour per joint, with a legend. ``size`` is the width and
    the height of one panel, in pixels."""
    units = dict(units or {})
    w, panel_h = size
    left, right, top, gap = 64, 170, 26, 30
    series = {k: v.detach().cpu().double().numpy() for k, v in values.items()}
    groups: dict[str, list[str]] = {}
    for name in series:
        groups.setdefault(units.get(name, "rad"), []).append(name)
    # A panel: the plot, tall enough for its legend (14 pixels a name), and 40 pixels of frame axis below.
    heights = [max(panel_h - 40, 14 * len(names) + 4) for names in groups.values()] or [panel_h - 40]
    h = top + sum(heights) + 40 * len(heights) + (len(heights) - 1) * gap + 10
    image = Image.new("RGB", (w, h), "white")
    draw = ImageDraw.Draw(image)
    draw.text((left, 6), title, fill=(0, 0, 0))
    if not series:
        draw.text((left, h // 2), "no movable joint", fill=(0, 0, 0))
        return image
    frames = max(len(v) for v in series.values())
    colours = part_colours(len(series))
    order = list(series)
    pw = w - left - right
    y_top = top
    for (unit, names), ph in zip(groups.items(), heights, strict=True):
        lo = min(float(series[n].min()) for n in names)
        hi = max(float(series[n].max()) for n in names)
        if hi - lo < 1e-9:
            lo, hi = lo - 1, hi + 1
        ticks = nice_ticks(lo, hi)
        lo, hi = min(lo, ticks[0]), max(hi, ticks[-1])

        def xy(
            t: float, v: float, lo: float = lo, hi: float = hi, y_top: int = y_top, ph: int = ph
        ) -> tuple[float, float]:
            return left + pw * t / max(frames - 1, 1), y_top + ph * (1 - (v - lo) / (hi - lo))

        for v in ticks:
            y = xy(0, v)[1]
            draw.line([left - 4, y, left, y], fill=(0, 0, 0))
            draw.line([left + 1, y, left + pw - 1, y], fill=(235, 235, 235))
            draw.text((4, y - 6), f"{v:g}", fill=(0, 0, 0))
        draw.rectangle([left, y_top, left + pw, y_top + ph], outline=(120, 120, 120))
        for f in sorted({round(k * (frames - 1) / 4) for k in range(5)}):
            x = xy(f, lo)[0]
            draw.line([x, y_top + ph, x, y_top + ph + 4], fill=(0, 0, 0))
            draw.text((x - 3 * len(str(f)), y_top + ph + 6), str(f), fill=(0, 0, 0))
        draw.text((left + pw // 2 - 14, y_top + ph + 20), "frame", fill=(0, 0, 0))
        label = {"rad": "angle (rad)"}.get(unit, f"displacement ({unit})")
        draw.text((left + pw + 10, y_top - 14), label, fill=(0, 0, 0))
        for row, name in enumerate(names):
            n = order.index(name) + 1
            colour = tuple(int(0.8 * c) for c in colours[n])  # a shade darker: light hues stay visible on white
            draw.line([xy(t, float(x)) for t, x in enumerate(series[name])], fill=colour, width=2)
            draw.text((left + pw + 10, y_top + 14 * row), name, fill=colour)
        y_top += ph + 40 + gap
    return image


def motion_gif(
    labels: Tensor, poses: Tensor, spacing: Tensor, origin: Tensor, path: str | Path, *, axis: int = 0,
    frames: int = 50, scale: int = 4, fps: float = 25.0,
) -> Path:  # fmt: skip
    """An animated GIF of the coloured parts moving (view along ``axis``, to the world's proportions, with the
    view's axes and a colour key under it): at most ``frames`` frames evenly spread over the whole sequence (the
    first and the last always), each shown until the next one's time, so that the sequence plays at ``fps`` of
    its frames per second (GIF delays are whole centiseconds, at least 2: above 50 fps it plays slower)."""
    check_number(fps, "fps", low=0.0, strict=True, unit="frames per second")
    t = poses.shape[0]
    n = max(1, min(frames, t))
    picks = sorted({round(i * (t - 1) / max(n - 1, 1)) for i in range(n)})
    # each frame shows until the next one's time (the last for one frame time); rounding the cumulative times to
    # centiseconds, not each delay, keeps the whole at the sequence's length
    ticks = [round(100 * f / fps) for f in [*picks, picks[-1] + 1]]
    durations = [max(20, 10 * (b - a)) for a, b in zip(ticks[:-1], ticks[1:], strict=True)]
    sp = spacing.detach().cpu().double().numpy()
    parts = int(poses.shape[1])
    down, across = (a for a in range(3) if a != axis)
    caption = f"view along axis {axis}; down: axis {down}, across: axis {across}"
    images = []
    for f in picks:
        tile = _tile(move_labels(labels.cpu(), poses[f].cpu(), spacing, origin).numpy(), axis, sp, scale)
        width = max(tile.width, int(ImageDraw.Draw(tile).textlength(caption)) + 8, _KEY_WIDTH + 8)
        _, lines = _key_lines(parts, width - 8)
        img = Image.new("RGB", (width, tile.height + 20 + 14 * lines + 4), "white")
        img.paste(tile, (0, 0))
        draw = ImageDraw.Draw(img)
        draw.text((4, 4), f"frame {f}", fill=(0, 0, 0))
        draw.text((4, tile.height + 4), caption, fill=(90, 90, 90))
        _draw_key(draw, 4, tile.height + 20, parts, width - 8)
        images.append(img.convert("P", palette=Image.ADAPTIVE))
    with atomic_write(path) as fh:
        images[0].save(fh, format="GIF", save_all=True, append_images=images[1:], duration=durations, loop=0)
    return Path(path)
