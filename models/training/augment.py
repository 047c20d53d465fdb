"""Random x/y flips and rot90, applied consistently to every grid of one sample.

The transforms are the D4 group elements of :mod:`models.geometry` (flip x, flip y, rot90 in the
x-y plane; z is never flipped), drawn from a seeded generator so a sample's augmentation is a pure
function of (seed, sample position) and a resumed run sees the same transforms.
"""

from __future__ import annotations

import numpy as np

from models.geometry import d4_apply


def random_d4_element(rng: np.random.Generator, *, flips: bool = True, rot90: bool = True) -> int:
    """Draw a D4 element (bit 0 flip x, bit 1 flip y, bit 2 rot90) with the allowed parts."""
    element = 0
    if flips:
        element |= int(rng.integers(0, 4))
    if rot90 and rng.integers(0, 2):
        element |= 4
    return element


def apply_to_sample(sample: dict[str, np.ndarray], element: int) -> dict[str, np.ndarray]:
    """Apply one D4 element to every grid of ``sample``.

    Keys ending in ``_bev`` (or named ``bev``) are ``[X, Y]`` maps; every other array is a
    ``[..., X, Y, Z]`` grid. Non-array values pass through unchanged. Arrays are made contiguous.
    """
    out: dict[str, np.ndarray] = {}
    for key, value in sample.items():
        if not isinstance(value, np.ndarray):
            out[key] = value
            continue
        spatial = "bev" if key == "bev" or key.endswith("_bev") else "3d"
        out[key] = np.ascontiguousarray(d4_apply(value, element, spatial))
    return out


def random_crop_xy(
    sample: dict[str, np.ndarray],
    crop_xy: tuple[int, int],
    rng: np.random.Generator,
    *,
    around_occupied: bool = False,
) -> dict[str, np.ndarray]:
    """Crop every grid to the same random ``crop_xy`` window in x and y (z is kept whole).

    ``around_occupied``: centre the window on a random occupied voxel of ``sample["occupancy"]`` (the
    sweep), clamped to the grid, instead of a uniformly random window: most of a 256x256 scene is far
    from the sensor and holds no observation, so uniform crops waste most steps on empty space."""
    shapes = {
        v.shape[-3:-1] if not (k == "bev" or k.endswith("_bev")) else v.shape[-2:]
        for k, v in sample.items()
        if isinstance(v, np.ndarray)
    }
    if len(shapes) != 1:
        raise ValueError(f"grids of one sample disagree in x/y size: {sorted(shapes)}")
    ((size_x, size_y),) = shapes
    cx, cy = crop_xy
    if cx > size_x or cy > size_y:
        raise ValueError(f"crop {crop_xy} is larger than the grid's x/y size {(size_x, size_y)}")
    occupied = np.argwhere(sample["occupancy"].any(axis=-1)) if around_occupied else np.empty((0, 2))
    if len(occupied):
        px, py = occupied[int(rng.integers(0, len(occupied)))]
        x0 = int(np.clip(px - cx // 2, 0, size_x - cx))
        y0 = int(np.clip(py - cy // 2, 0, size_y - cy))
    else:
        x0 = int(rng.integers(0, size_x - cx + 1))
        y0 = int(rng.integers(0, size_y - cy + 1))
    out: dict[str, np.ndarray] = {}
    for key, value in sample.items():
        if not isinstance(value, np.ndarray):
            out[key] = value
        elif key == "bev" or key.endswith("_bev"):
            out[key] = np.ascontiguousarray(value[..., x0 : x0 + cx, y0 : y0 + cy])
        else:
            out[key] = np.ascontiguousarray(value[..., x0 : x0 + cx, y0 : y0 + cy, :])
    return out
