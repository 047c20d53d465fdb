"""The backend of the exact reformulation (:class:`models.backends.fast_denoiser.FastS2D2Denoiser`): the
paths ``fast``, ``fast_compile``, ``fast_bf16``, ``fast_bf16_compile`` and ``cuda_fast_bf16``, each
taking its compute dtype, device and compiled tails from its declaration
(:mod:`models.backends.declarations`)."""

from __future__ import annotations

import torch
from torch import nn

from models.backends.base import StepBackend
from models.backends.copies import eval_copy
from models.backends.declarations import ExecutionPath
from models.backends.fast_denoiser import FastS2D2Denoiser


class FastBackend(StepBackend):
    """Runs a :class:`FastS2D2Denoiser`: ``prepare`` / ``step`` of :mod:`models.backends.base`, logits
    ``[B, K, X, Y, Z]`` float32 on ``device``."""

    def __init__(self, path: ExecutionPath, module: nn.Module, device: str = "cpu"):
        self.name, self.device = path.name, torch.device(device)
        self.fast = FastS2D2Denoiser(
            eval_copy(module, str(self.device)), path.compute_dtype, compile_tails=path.compile_tails
        )
        self.config = getattr(module, "config", None)

    def prepare(self, x_src, bev, lidar):
        d = self.device
        with torch.inference_mode():
            return self.fast.prepare(x_src.to(d), bev.to(d), lidar.to(d))

    def step(self, x_t, t, cond, first: bool = False) -> torch.Tensor:
        with torch.inference_mode():
            return self.fast.step(x_t.to(self.device), t.to(self.device), cond, first)

    def final_labels(self, x_t, t, cond, first: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """The last step to ``(labels, confidence)`` in one pass (:meth:`FastS2D2Denoiser.final_labels`),
        on the CPU; the pipeline calls it for a one-view request at temperature 1 that wants no
        probabilities (see ``models.backends.base``)."""
        with torch.inference_mode():
            labels, confidence = self.fast.final_labels(x_t.to(self.device), t.to(self.device), cond, first)
        return labels.cpu(), confidence.cpu()

    def __repr__(self) -> str:
        return f"FastBackend(name={self.name!r}, dtype={self.fast.compute_dtype}, device={str(self.device)!r})"
