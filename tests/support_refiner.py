"""Small helpers shared by the refiner's unit and parity tests (tiny scenes, non-trivial BatchNorm)."""

from __future__ import annotations

import numpy as np
import torch


def randomise_batchnorm(module: torch.nn.Module, seed: int = 0) -> None:
    """Give every BatchNorm1d non-trivial running statistics and affine parameters."""
    g = torch.Generator().manual_seed(seed)
    for m in module.modules():
        if isinstance(m, torch.nn.BatchNorm1d):
            c = m.num_features
            m.running_mean.copy_(torch.rand(c, generator=g) - 0.5)
            m.running_var.copy_(torch.rand(c, generator=g) + 0.5)
            m.weight.data.copy_(torch.rand(c, generator=g) + 0.5)
            m.bias.data.copy_(torch.rand(c, generator=g) - 0.5)


def small_scene(seed: int, grid) -> tuple[np.ndarray, np.ndarray]:
    """(occupancy bool, base labels uint8) of a random scene: 60 % empty labels, 5 % occupied sweep."""
    rng = np.random.default_rng(seed)
    labels = rng.integers(0, 20, grid).astype(np.uint8)
    labels[rng.random(grid) < 0.6] = 0
    occupancy = rng.random(grid) < 0.05
    return occupancy, labels
