"""Pictures of a segmentation: frame 0 and a later frame, coloured by part, in three orthogonal views.

Each view looks along one array axis and shows the nearest labelled voxel, shaded by depth. The later
frame is drawn by moving every labelled frame-0 voxel with its part's pose (nearest voxel), so the picture
shows the recovered motion, not the input.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from PIL import Image, ImageDraw
from torch import Tensor

from .io import atomic_write
from .warp import warp_volume

__all__ = ["PALETTE", "move_labels", "projection", "segmentation_figure", "save_png"]

PALETTE = np.array(
    [
        (0, 0, 0), (230, 80, 60), (60, 140, 230), (90, 190, 90), (240, 190, 50), (170, 90, 200),
        (60, 200, 200), (240, 120, 180), (140, 110, 70), (150, 150, 150),
    ],
    dtype=np.float64,
)  # fmt: skip


def move_labels(labels: Tensor, poses: Tensor, spacing: Tensor, origin: Tensor) -> Tensor:
    """Labels ``(D, H, W)`` of frame 0 moved by ``poses`` ``(R, 4, 4)`` (``frame_from_ref``) onto the same grid.

    Backward warping (every output voxel looks up its frame-0 point under each part's inverse motion) leaves no
    holes; where two parts land on one voxel the higher label wins.
    """
    out = torch.zeros_like(labels)
    inv = torch.linalg.inv(poses.double())
    for i in range(poses.shape[0]):
        mask = (labels == i + 1).double()[None]
        moved = warp_volume(mask, inv[i : i + 1, :3, :3], inv[i : i + 1, :3, 3], spacing.double(), origin.double())
        out[moved[0] > 0.5] = i + 1
    return out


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
            draw.text((x, y + 2), f"{name}, view along axis {c}", fill=(0, 0, 0))
    return image


def save_png(image: Image.Image, path: str | Path) -> Path:
    """Write a PNG atomically."""
    with atomic_write(path) as fh:
        image.save(fh, format="PNG")
    return Path(path)
