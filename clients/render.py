"""Bird's-eye-view (BEV) images of a sweep and of label grids in the SemanticKITTI palette.

Orientation (shared with the viewer page, ``service/static/viewer.html``): the sensor looks up the
image. Image row ``r`` shows grid ``x = X - 1 - r`` (far forward at the top) and column ``c`` shows
``y = Y - 1 - c`` (the car's left, +y, on the left), so at scale ``s`` the pixel ``(r, c)`` shows the
voxel column ``(X - 1 - r // s, Y - 1 - c // s)``.

- label panels (base, refined, ground truth): the topmost-class BEV (:func:`models.geometry.bev_topmost`)
  coloured with ``models.semkitti.COLORS_RGB`` (class 0, empty, is black). Ground-truth voxels the
  evaluator ignores (train id 255) are drawn as empty.
- the sweep panel: occupied columns in grey, brighter the higher the topmost occupied voxel
  (``64 + 191 * z_top / (Z - 1)``), empty columns black.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np

from models.geometry import bev_topmost
from models.semkitti import COLORS_RGB, IGNORE_INDEX, NUM_CLASSES

log = logging.getLogger(__name__)

PANELS = ("sweep", "base", "refined", "ground_truth")


def to_image_orientation(bev: np.ndarray) -> np.ndarray:
    """``[X, Y, ...]`` grid-ordered map -> image order (forward up, left on the left)."""
    return np.ascontiguousarray(bev[::-1, ::-1])


def _upscale(image: np.ndarray, scale: int) -> np.ndarray:
    if scale < 1:
        raise ValueError(f"scale must be >= 1, got {scale}")
    return np.repeat(np.repeat(image, scale, axis=0), scale, axis=1) if scale > 1 else image


def labels_bev_rgb(labels: np.ndarray, scale: int = 1) -> np.ndarray:
    """uint8 train ids ``[X, Y, Z]`` (255 = ignore, drawn empty) -> RGB uint8 ``[X*s, Y*s, 3]``."""
    labels = np.asarray(labels)
    if labels.ndim != 3:
        raise ValueError(f"labels must be a [X, Y, Z] grid, got shape {labels.shape}")
    labels = np.where(labels == IGNORE_INDEX, 0, labels).astype(np.uint8)
    if labels.size and int(labels.max()) >= NUM_CLASSES:
        raise ValueError(f"labels must be train ids 0..{NUM_CLASSES - 1} (or 255), found {int(labels.max())}")
    return _upscale(COLORS_RGB[to_image_orientation(bev_topmost(labels))], scale)


def sweep_bev_rgb(occupancy: np.ndarray, scale: int = 1) -> np.ndarray:
    """bool occupancy ``[X, Y, Z]`` -> RGB uint8 ``[X*s, Y*s, 3]`` (grey by height of the top voxel)."""
    occupancy = np.asarray(occupancy, dtype=bool)
    if occupancy.ndim != 3:
        raise ValueError(f"occupancy must be a [X, Y, Z] grid, got shape {occupancy.shape}")
    z = occupancy.shape[2]
    top = (z - 1) - np.argmax(occupancy[..., ::-1], axis=-1)
    grey = np.where(occupancy.any(axis=-1), 64 + (191 * top) // max(1, z - 1), 0).astype(np.uint8)
    return _upscale(np.repeat(to_image_orientation(grey)[..., None], 3, axis=-1), scale)


def render_panels(sweep=None, base=None, refined=None, ground_truth=None, scale: int = 1) -> dict[str, np.ndarray]:
    """The BEV images of whichever of the four panels are given (see :data:`PANELS`)."""
    images = {}
    if sweep is not None:
        images["sweep"] = sweep_bev_rgb(sweep, scale)
    for name, labels in (("base", base), ("refined", refined), ("ground_truth", ground_truth)):
        if labels is not None:
            images[name] = labels_bev_rgb(labels, scale)
    if not images:
        raise ValueError("nothing to render: give at least one of sweep, base, refined, ground_truth")
    return images


def write_png(path: str | os.PathLike, rgb: np.ndarray) -> Path:
    from PIL import Image

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.ascontiguousarray(rgb, dtype=np.uint8), mode="RGB").save(path, format="PNG")
    return path


def write_panels(images: dict[str, np.ndarray], out_dir: str | os.PathLike, prefix: str = "") -> dict[str, Path]:
    """Write ``<prefix><panel>.png`` per panel and ``<prefix>panels.png`` (side by side, 4 px gaps)."""
    out_dir = Path(out_dir)
    written = {name: write_png(out_dir / f"{prefix}{name}.png", img) for name, img in images.items()}
    ordered = [images[n] for n in PANELS if n in images]
    h = max(i.shape[0] for i in ordered)
    gap = np.full((h, 4, 3), 255, np.uint8)
    strip = [np.pad(i, ((0, h - i.shape[0]), (0, 0), (0, 0))) for i in ordered]
    combined = np.concatenate([x for img in strip for x in (img, gap)][:-1], axis=1)
    written["panels"] = write_png(out_dir / f"{prefix}panels.png", combined)
    return written
