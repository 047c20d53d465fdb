"""Grid geometry: voxelising point clouds, the topmost-class BEV map and the D4 group.

Arrays are indexed ``[..., X, Y, Z]`` (3D grids) or ``[..., X, Y]`` (BEV maps). ``bev_topmost`` and
the D4 functions accept numpy arrays and torch tensors alike and return the same kind they were given
(numpy results of D4 may be views with negative strides: ``np.ascontiguousarray`` them before
``torch.from_numpy``); ``voxelize`` takes and returns numpy arrays.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from models.semkitti import GRID_MIN_M, GRID_SHAPE, VOXEL_SIZE_M

try:  # torch is a hard dependency of the package, but geometry stays importable without it
    import torch
except ImportError:  # pragma: no cover
    torch = None  # type: ignore[assignment]

Z_CONVENTIONS = ("v1.0", "v1.1")


def parse_grid(text: str) -> tuple[int, int, int]:
    """``"256x256x32"`` -> ``(256, 256, 32)``; anything else (not three positive integers joined by
    ``x``) raises ValueError naming the text."""
    parts = str(text).lower().split("x")
    if len(parts) != 3 or not all(p.strip().isdigit() and int(p) > 0 for p in parts):
        raise ValueError(f"grid must look like 256x256x32, got {text!r}")
    return tuple(int(p) for p in parts)  # type: ignore[return-value]


def voxel_indices(
    points: np.ndarray, *, version: str = "v1.1", grid_shape: tuple[int, int, int] = GRID_SHAPE
) -> tuple[np.ndarray, np.ndarray]:
    """-> (voxel index ``[M, 3]`` int64, point index ``[M]`` int64) of the points of ``[N, >=3]`` that fall
    inside the grid: index = floor((xyz - min corner) / 0.2) in float32; ``version="v1.0"`` adds 1 to z
    after the range check and drops z = Z (the SSC v1.0 voxelizer), ``"v1.1"`` does not."""
    if version not in Z_CONVENTIONS:
        raise ValueError(f"unknown z convention {version!r}; choose one of {Z_CONVENTIONS}")
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] < 3:
        raise ValueError(f"points must be [N, >=3], got shape {points.shape}")
    xyz = points[:, :3].astype(np.float32, copy=False)
    origin = np.asarray(GRID_MIN_M, dtype=np.float32)
    idx = np.floor((xyz - origin) / np.float32(VOXEL_SIZE_M)).astype(np.int64)
    shape = np.asarray(grid_shape)
    inside = np.all((idx >= 0) & (idx < shape), axis=1)
    if version == "v1.0":
        # the v1.0 voxelizer shifted everything one voxel up: range check first, then shift, drop the top
        idx[:, 2] += 1
        inside &= idx[:, 2] < grid_shape[2]
    which = np.nonzero(inside)[0]
    return idx[which], which


def voxelize(
    points: np.ndarray,
    labels: np.ndarray | None = None,
    *,
    version: str = "v1.1",
    keep_label: "callable | None" = None,
    grid_shape: tuple[int, int, int] = GRID_SHAPE,
) -> np.ndarray:
    """Voxelise a point cloud ``[N, >=3]`` (float) into a bool occupancy grid ``grid_shape``.

    index = floor((xyz - min corner) / 0.2) in float32; points outside the grid are dropped.
    ``labels`` (semantic ids ``[N]``) filters points: by default only label != 0 (unlabelled) is
    kept, or ``keep_label(labels) -> bool mask`` decides. Without labels (a live sensor) every point
    in range is kept. ``version="v1.0"`` reproduces the SSC v1.0 files, whose grids sit one voxel
    UP in z (add 1 to z, drop z = 32); ``"v1.1"`` is the corrected convention.
    """
    points = np.asarray(points)
    if labels is not None:
        labels = np.asarray(labels)
        if labels.shape[0] != points.shape[0]:
            raise ValueError(f"{labels.shape[0]} labels for {points.shape[0]} points")
        keep = keep_label(labels) if keep_label is not None else labels != 0
        points = points[keep]
    idx, _ = voxel_indices(points, version=version, grid_shape=grid_shape)
    grid = np.zeros(grid_shape, dtype=bool)
    grid[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    return grid


def bev_topmost(labels):
    """Topmost-class BEV: for each (x, y) column the label of the highest z whose label > 0,
    0 where the column is empty. ``[..., X, Y, Z]`` integer -> ``[..., X, Y]`` same dtype.

    Works for numpy arrays and torch tensors with identical results."""
    if torch is not None and isinstance(labels, torch.Tensor):
        z = labels.shape[-1]
        occupied = labels > 0
        heights = torch.arange(1, z + 1, device=labels.device, dtype=torch.int64)
        # highest occupied z per column (0 where none), as a 1-based index
        top = torch.amax(occupied.to(torch.int64) * heights, dim=-1)
        gathered = torch.gather(labels, -1, (top - 1).clamp_min(0).unsqueeze(-1)).squeeze(-1)
        return torch.where(top > 0, gathered, torch.zeros_like(gathered))
    labels = np.asarray(labels)
    z = labels.shape[-1]
    occupied = labels > 0
    # argmax over the reversed z axis finds the first occupied voxel from the top
    top_from_above = np.argmax(occupied[..., ::-1], axis=-1)
    any_occ = occupied.any(axis=-1)
    top = (z - 1) - top_from_above
    out = np.take_along_axis(labels, top[..., None], axis=-1)[..., 0]
    return np.where(any_occ, out, np.zeros((), dtype=labels.dtype)).astype(labels.dtype)


# ---------------------------------------------------------------------------------------------
# The D4 group acting on the x-y plane (docs/method.md, "D4 test-time augmentation"): element e in 0..7 is
# flip x if e & 1, then flip y if e & 2, then rot90 in the x-y plane if e & 4. z never changes.

D4_NAMES: tuple[str, ...] = (
    "identity",
    "flip_x",
    "flip_y",
    "flip_xy",
    "rot90",
    "flip_x_rot90",
    "flip_y_rot90",
    "flip_xy_rot90",
)
D4_SIZE = 8


def _xy_dims(x, spatial: str) -> tuple[int, int]:
    if spatial == "3d":
        if x.ndim < 3:
            raise ValueError(f"a 3D grid needs [..., X, Y, Z]; got {x.ndim} dims")
        return x.ndim - 3, x.ndim - 2
    if spatial == "bev":
        if x.ndim < 2:
            raise ValueError(f"a BEV map needs [..., X, Y]; got {x.ndim} dims")
        return x.ndim - 2, x.ndim - 1
    raise ValueError(f"spatial must be '3d' or 'bev', got {spatial!r}")


def _flip(x, dim: int):
    if torch is not None and isinstance(x, torch.Tensor):
        return torch.flip(x, dims=(dim,))
    return np.flip(x, axis=dim)


def _rot90(x, k: int, dims: tuple[int, int]):
    if torch is not None and isinstance(x, torch.Tensor):
        return torch.rot90(x, k, dims=dims)
    return np.rot90(x, k, axes=dims)


def _check_element(element: int) -> int:
    element = int(element)
    if not 0 <= element < D4_SIZE:
        raise ValueError(f"D4 element must be in 0..7, got {element}")
    return element


def d4_apply(x, element: int, spatial: str = "3d"):
    """Apply D4 ``element`` to ``x`` (``[..., X, Y, Z]`` for ``spatial='3d'``, ``[..., X, Y]`` for
    ``'bev'``). rot90 requires X == Y. Returns a view where numpy allows one."""
    element = _check_element(element)
    dx, dy = _xy_dims(x, spatial)
    if element & 1:
        x = _flip(x, dx)
    if element & 2:
        x = _flip(x, dy)
    if element & 4:
        x = _rot90(x, 1, (dx, dy))
    return x


def d4_invert(x, element: int, spatial: str = "3d"):
    """Exact inverse of :func:`d4_apply`: rotate back first, then un-flip y, then un-flip x."""
    element = _check_element(element)
    dx, dy = _xy_dims(x, spatial)
    if element & 4:
        x = _rot90(x, -1, (dx, dy))
    if element & 2:
        x = _flip(x, dy)
    if element & 1:
        x = _flip(x, dx)
    return x


def d4_elements(mode: str | Sequence[int] = "d4") -> tuple[int, ...]:
    """The view set for a TTA mode: ``'none'`` -> (0,), ``'d4'`` -> all 8, or explicit elements."""
    if isinstance(mode, str):
        if mode == "none":
            return (0,)
        if mode == "d4":
            return tuple(range(D4_SIZE))
        raise ValueError(f"unknown TTA mode {mode!r}; choose 'none' or 'd4'")
    return tuple(_check_element(e) for e in mode)
