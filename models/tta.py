"""D4 test-time augmentation (docs/method.md, "D4 test-time augmentation"): the 8 views {identity, flip
x, flip y, flip both} x {no rotation, rot90 in the x-y plane}, z never flipped. Each view transforms the
base labels and the LiDAR grid, re-derives the BEV from the transformed base, runs the sampler, and maps
the probabilities back (rotate back first, then un-flip y, then un-flip x). The fused result is the
average of the views' probability grids."""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable, Sequence

import torch

from models.geometry import bev_topmost, d4_apply, d4_elements, d4_invert

TTA_MODES = ("none", "d4")


@dataclass
class View:
    """One D4 view of a batch: ``base_labels`` ``[B, X', Y', Z]`` int64, ``lidar`` ``[B, 1, X', Y', Z]``
    float32, ``bev`` ``[B, X', Y']`` int64 (re-derived from the transformed base)."""

    element: int
    base_labels: torch.Tensor
    lidar: torch.Tensor
    bev: torch.Tensor


def tta_elements(mode: str | Sequence[int], grid: Sequence[int]) -> tuple[int, ...]:
    """The D4 elements of ``mode`` ("none" or "d4", or explicit elements); rotations need X == Y."""
    elements = d4_elements(mode)
    if any(e & 4 for e in elements) and int(grid[0]) != int(grid[1]):
        raise ValueError(f"D4 rotations need a square x-y grid, got {tuple(grid)}; use tta='none'")
    return elements


def make_view(element: int, base_labels: torch.Tensor, lidar: torch.Tensor, timings: dict | None = None) -> View:
    """Transform base labels ``[B, X, Y, Z]`` and lidar ``[B, 1, X, Y, Z]`` by ``element`` and derive the
    view's BEV. ``timings`` (optional) accumulates ``"tta"`` (transforms) and ``"bev"`` seconds."""
    start = time.perf_counter()
    labels_v = d4_apply(base_labels, element, "3d").contiguous()
    lidar_v = d4_apply(lidar, element, "3d").contiguous()
    middle = time.perf_counter()
    bev = torch.from_numpy(bev_topmost(labels_v.cpu().numpy())).to(labels_v.device)  # numpy: ~10x faster on CPU
    if timings is not None:
        timings["tta"] = timings.get("tta", 0.0) + (middle - start)
        timings["bev"] = timings.get("bev", 0.0) + (time.perf_counter() - middle)
    return View(element, labels_v, lidar_v, bev)


def invert_probs(probs: torch.Tensor, element: int) -> torch.Tensor:
    """Map a view's ``[B, K, X', Y', Z]`` probabilities back to the original frame."""
    return d4_invert(probs, element, "3d")


def fuse_views(
    run_view: Callable[[View], torch.Tensor],
    base_labels: torch.Tensor,
    lidar: torch.Tensor,
    mode: str | Sequence[int] = "none",
    timings: dict | None = None,
) -> torch.Tensor:
    """Average over the views of ``mode`` of ``invert(run_view(view))``.

    ``run_view(view) -> [B, K, X', Y', Z]`` float32 probabilities in the view's frame. Returns the fused
    ``[B, K, X, Y, Z]`` float32 (with one view, the inverted ``run_view`` result itself, not a copy). ``timings`` (optional) accumulates ``"tta"`` (transforming, inverting,
    averaging) and ``"bev"`` (deriving each view's BEV); time inside ``run_view`` is not counted."""
    elements = tta_elements(mode, base_labels.shape[1:3])
    timings = {} if timings is None else timings
    fused = None
    for element in elements:
        view = make_view(element, base_labels, lidar, timings)
        probs = run_view(view)
        start = time.perf_counter()
        back = invert_probs(probs, element)
        if fused is None:  # one view: its probabilities are the result; several: sum into a copy
            fused = back if len(elements) == 1 else back.clone()
        else:
            fused = fused.add_(back)
        timings["tta"] = timings.get("tta", 0.0) + (time.perf_counter() - start)
    start = time.perf_counter()
    if len(elements) > 1:
        fused = fused.div_(len(elements))
    fused = fused.contiguous()
    timings["tta"] = timings.get("tta", 0.0) + (time.perf_counter() - start)
    return fused
