"""Deep copies of a network for a backend: in eval mode on its device, without gradients."""

from __future__ import annotations

import copy

from torch import nn


def eval_copy(model: nn.Module, device: str) -> nn.Module:
    """A copy of ``model`` on ``device`` in eval mode with ``requires_grad`` off (the backend's own)."""
    m = copy.deepcopy(model).eval().to(device)
    for p in m.parameters():
        p.requires_grad_(False)
    return m
