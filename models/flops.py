"""Counting the arithmetic of a network: multiply-accumulates of its dense layers, by forward hooks.

One counter for ``gssc describe`` (per top-level module, per architecture) and ``gssc profile`` /
``deploy/gpu_bench.py`` (the refiner's nominal dense GFLOP per forward). FLOPs are 2 x MACs.
"""

from __future__ import annotations

from typing import Callable

import numpy as np
import torch
from torch import nn

CONV_TYPES = (nn.Conv1d, nn.Conv2d, nn.Conv3d, nn.ConvTranspose1d, nn.ConvTranspose2d, nn.ConvTranspose3d)


def count_macs(
    module: nn.Module,
    run: Callable[[], object],
    layer_types: tuple = CONV_TYPES + (nn.Linear,),
    include: Callable[[str], bool] | None = None,
) -> dict[str, int]:
    """Multiply-accumulates per top-level module of every layer of ``layer_types`` (Conv / ConvTranspose
    / Linear) during ``run()``; ``include(qualified name)`` selects layers (default: all). A conv counts
    ``output voxels x C_in/groups x kernel``, a transposed conv ``input voxels x C_out/groups x kernel``
    (the same products, counted from the side where each is one term), a linear ``outputs x in_features``."""
    macs: dict[str, int] = {}
    handles = []

    def hook_for(top: str):
        def hook(layer, inputs, output):
            x = inputs[0]
            if isinstance(layer, nn.Linear):
                n = output.numel() * layer.in_features
            elif isinstance(layer, (nn.ConvTranspose1d, nn.ConvTranspose2d, nn.ConvTranspose3d)):
                n = x.numel() * (layer.out_channels // layer.groups) * int(np.prod(layer.kernel_size))
            else:
                n = output.numel() * (layer.in_channels // layer.groups) * int(np.prod(layer.kernel_size))
            macs[top] = macs.get(top, 0) + int(n)

        return hook

    for name, layer in module.named_modules():
        if isinstance(layer, layer_types) and (include is None or include(name)):
            handles.append(layer.register_forward_hook(hook_for(name.split(".", 1)[0] or name)))
    try:
        with torch.no_grad():
            run()
    finally:
        for h in handles:
            h.remove()
    return macs


def nominal_refiner_gflop(model: nn.Module, grid: tuple[int, int, int]) -> float:
    """GFLOP of one dense forward of the S2D2 ``model`` at ``grid``: 2 x the MACs of every Conv3d,
    ConvTranspose3d and Linear outside the sparse LiDAR encoder, plus the encoder's dense 1x1x1
    projections (as the official network evaluates them). Counted on one forward at the smallest valid
    grid; the convolutions scale by the voxel ratio (every level scales by the same factor), the time
    MLP's linears do not."""
    from models.fidelity import denoiser_inputs

    divisor = model.config.grid_divisor
    small = (divisor, divisor, divisor)
    base = np.zeros(small, dtype=np.uint8)
    occupancy = np.zeros(small, dtype=bool)
    occupancy[0, 0, 0] = True
    inputs = denoiser_inputs(base, occupancy, model.config.num_classes)

    def dense(name: str) -> bool:
        return not name.startswith("lidar_encoder.") or name.split(".")[-1].startswith("proj")

    def run():
        with torch.inference_mode():
            model(*inputs)

    convs = sum(count_macs(model, run, (nn.Conv3d, nn.ConvTranspose3d), dense).values())
    linears = sum(count_macs(model, run, (nn.Linear,), dense).values())
    ratio = (grid[0] * grid[1] * grid[2]) / float(np.prod(small))
    return 2.0 * (convs * ratio + linears) / 1e9
