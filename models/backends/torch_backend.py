"""The torch backend: one denoiser step in eager fp32 (the reference) or a faster torch variant.

Variants: ``eager`` (fp32, the reference), ``channels_last`` (fp32, channels-last 3D), ``bf16_autocast``
(autocast to bfloat16 + channels-last; logits returned as float32), ``bf16`` (weights and activations
bfloat16), ``compile`` (``torch.compile`` of the eager step), ``compile_bf16`` (``torch.compile`` of the
bfloat16 channels-last network through :class:`~models.backends.compiled_dense.DenseCompilePieces`),
``cuda_fp32`` (the GPU reference). Each variant's traits come from its declaration
(:mod:`models.backends.declarations`).
On CPU, bf16 stride-2 Conv3d layers whose output has Z = 1 run in fp32: oneDNN's kernel returns
garbage there (:func:`models.refiner.unet.strided_conv3d`).
"""

from __future__ import annotations

import contextlib
import copy
import logging

import torch
from torch import nn

from models.backends.base import StepBackend
from models.backends.compiled_dense import DenseCompilePieces
from models.backends.declarations import EXECUTION_PATHS, ExecutionPath, paths_of_backend

log = logging.getLogger(__name__)

TORCH_PATHS = paths_of_backend("torch")  # the declared paths this backend runs


class TorchBackend(StepBackend):
    """``TorchBackend(module, device="cpu", path="eager")``: ``prepare`` / ``step`` of
    :mod:`models.backends.base` on the float32 ``module`` (not modified: a path that changes dtype or
    layout works on a copy); logits ``[B, K, X, Y, Z]`` float32 on ``device``. ``path``: a declared
    torch path (:mod:`models.backends.declarations`) or its name; its traits (compute dtype, autocast,
    channels-last, compilation) say how the step runs."""

    def __init__(self, module: nn.Module, device: str | torch.device = "cpu", path: str | ExecutionPath = "eager"):
        if not isinstance(path, ExecutionPath):
            if path not in TORCH_PATHS:
                raise ValueError(f"unknown torch execution path {path!r}; choose one of {', '.join(TORCH_PATHS)}")
            path = EXECUTION_PATHS.get(path)
        if path.backend != "torch":
            raise ValueError(
                f"execution path {path.name!r} is not a torch path; choose one of {', '.join(TORCH_PATHS)}"
            )
        self.device = torch.device(device)
        self.path = path.name
        self.name = f"torch-{path.name}"
        self.module = module.to(self.device).eval()
        self.config = getattr(module, "config", None)
        self._autocast = path.autocast
        # autocast keeps float32 weights and computes in bfloat16; otherwise the weights take the dtype
        self._dtype = torch.float32 if path.autocast else path.compute_dtype
        self._channels_last = path.channels_last
        net = self.module
        if self._dtype != torch.float32 or self._channels_last:
            net = copy.deepcopy(self.module).to(self._dtype)
        if self._channels_last:
            net = net.to(memory_format=torch.channels_last_3d)
            net.activation_memory_format = torch.channels_last_3d  # the denoiser keeps this layout
        pieces = DenseCompilePieces(net, reference=self.module) if path.compile_pieces else net
        self._pieces = pieces
        self._step = pieces.step
        if path.compiles:
            self._step = torch.compile(pieces.step, dynamic=False)

    def _input(self, x: torch.Tensor, floating: bool = True) -> torch.Tensor:
        x = x.to(self.device)
        if floating:
            x = x.to(self._dtype)
            if self._channels_last and x.ndim == 5:
                x = x.contiguous(memory_format=torch.channels_last_3d)
        return x

    def _context(self):
        if self._autocast:
            return torch.autocast(self.device.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def prepare(self, x_src, bev, lidar):
        with torch.inference_mode(), self._context():
            return self._pieces.prepare(
                self._input(x_src), self._input(bev, floating=bev.is_floating_point()), self._input(lidar)
            )

    def step(self, x_t, t, cond, first: bool = False) -> torch.Tensor:
        state = cond.x_src if first else self._input(x_t)  # on the first step x_t is x_src
        with torch.inference_mode(), self._context():
            logits = self._step(state, self._input(t, floating=False), cond, first and self._pieces.uses_first_step)
        return logits.to(torch.float32, memory_format=torch.contiguous_format)  # one copy

    def __repr__(self) -> str:
        return f"TorchBackend(path={self.path!r}, device={str(self.device)!r})"
