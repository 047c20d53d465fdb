"""Exponential moving average of the trainable parameters (decay 0.9999, every step: docs/method.md,
"Training objective")."""

from __future__ import annotations

import torch
from torch import nn


class EMA:
    """``shadow ← decay · shadow + (1 − decay) · param`` for every parameter with ``requires_grad``.

    Buffers (BatchNorm running statistics) are not averaged: :meth:`state_dict_for` copies them from
    the live model, so the exported EMA state dict loads into the same architecture."""

    def __init__(self, model: nn.Module, decay: float = 0.9999):
        if not 0.0 <= decay < 1.0:
            raise ValueError(f"EMA decay must lie in [0, 1), got {decay}")
        self.decay = float(decay)
        self.shadow: dict[str, torch.Tensor] = {
            name: p.detach().clone() for name, p in model.named_parameters() if p.requires_grad
        }

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        for name, p in model.named_parameters():
            if name in self.shadow:
                self.shadow[name].mul_(self.decay).add_(p.detach(), alpha=1.0 - self.decay)

    def state_dict_for(self, model: nn.Module) -> dict[str, torch.Tensor]:
        """The model's full state dict with the averaged parameters in place of the live ones."""
        state = {k: v.detach().clone() for k, v in model.state_dict().items()}
        for name, value in self.shadow.items():
            if name not in state:
                raise KeyError(f"EMA parameter {name!r} is not in the model's state dict")
            state[name] = value.clone()
        return state

    def state_dict(self) -> dict:
        return {"decay": self.decay, "shadow": {k: v.clone() for k, v in self.shadow.items()}}

    def load_state_dict(self, state: dict) -> None:
        missing = set(self.shadow) - set(state["shadow"])
        unexpected = set(state["shadow"]) - set(self.shadow)
        if missing or unexpected:
            raise KeyError(
                f"EMA state does not match the model: missing {sorted(missing)[:5]}, "
                f"unexpected {sorted(unexpected)[:5]}"
            )
        self.decay = float(state["decay"])
        for k, v in state["shadow"].items():
            self.shadow[k].copy_(v)
