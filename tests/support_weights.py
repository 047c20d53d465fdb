"""Random weights with the statistics training leaves behind, for tests that compare an execution path
with the eager reference: default initialisation has unit norm affines, zero biases and zero BatchNorm
means, which would hide mistakes in how a path folds biases and norms."""

from __future__ import annotations

import torch


def perturb_like_trained(model: torch.nn.Module, seed: int = 0) -> torch.nn.Module:
    """In place: every 1-d parameter (norm affines, biases) moved by 0.2 x N(0, 1), BatchNorm running
    means set to 0.1 x N(0, 1) and running variances to U(0.5, 1.5), from generator seed ``seed + 1``."""
    gen = torch.Generator().manual_seed(seed + 1)
    with torch.no_grad():
        for _name, p in model.named_parameters():
            if p.ndim == 1:
                p.add_(0.2 * torch.randn(p.shape, generator=gen))
        for name, b in model.named_buffers():
            if name.endswith("running_mean"):
                b.copy_(0.1 * torch.randn(b.shape, generator=gen))
            elif name.endswith("running_var"):
                b.copy_(0.5 + torch.rand(b.shape, generator=gen))
    return model
