"""The torch backend: one denoiser step in eager fp32 (the reference) or a faster path.

Paths: ``eager`` (fp32, the reference), ``channels_last`` (fp32, channels-last 3D), ``bf16_autocast``
(autocast to bfloat16 + channels-last; logits returned as float32), ``bf16`` (weights and activations
bfloat16), ``compile`` (``torch.compile`` of the eager module). On CPU, bf16 stride-2 Conv3d layers
whose output has Z = 1 run in fp32: oneDNN's AMX kernel returns garbage there (SPEC §10).
"""

from __future__ import annotations

import copy
import logging

import torch
from torch import nn


log = logging.getLogger(__name__)

TORCH_PATHS = ("eager", "channels_last", "bf16_autocast", "bf16", "compile")


def _guard_bf16_stride2(module: nn.Module) -> None:
    """Run stride-2 Conv3d in fp32 when its output's last spatial size would be 1 (oneDNN bf16 bug)."""
    for conv in module.modules():
        if isinstance(conv, nn.Conv3d) and conv.stride[-1] == 2:
            original = conv.forward

            def guarded(x, _conv=conv, _original=original):
                z_out = (x.shape[-1] + 2 * _conv.padding[-1] - _conv.kernel_size[-1]) // _conv.stride[-1] + 1
                if z_out == 1 and (x.dtype == torch.bfloat16 or torch.is_autocast_enabled("cpu")):
                    with torch.autocast("cpu", enabled=False):
                        w = _conv.weight.float()
                        b = None if _conv.bias is None else _conv.bias.float()
                        out = nn.functional.conv3d(x.float(), w, b, _conv.stride, _conv.padding, _conv.dilation, _conv.groups)
                    return out.to(x.dtype) if x.dtype == torch.bfloat16 else out
                return _original(x)

            conv.forward = guarded


class TorchBackend:
    """``TorchBackend(module, device="cpu", path="eager")``; ``__call__(x_t, t, x_src, bev, lidar) ->
    logits`` ``[B, K, X, Y, Z]`` float32 on ``device`` (inputs are moved there)."""

    def __init__(self, module: nn.Module, device: str | torch.device = "cpu", path: str = "eager"):
        if path not in TORCH_PATHS:
            raise ValueError(f"unknown torch execution path {path!r}; choose one of {', '.join(TORCH_PATHS)}")
        self.device = torch.device(device)
        self.path = path
        self.name = f"torch-{path}"
        self.module = module.to(self.device).eval()
        self.config = getattr(module, "config", None)
        self._autocast = path == "bf16_autocast"
        self._dtype = torch.bfloat16 if path == "bf16" else torch.float32
        self._channels_last = path in ("channels_last", "bf16_autocast", "bf16")
        runner = self.module
        if path in ("bf16", "bf16_autocast"):
            runner = copy.deepcopy(self.module)
            if path == "bf16":
                runner = runner.to(torch.bfloat16)
            if self.device.type == "cpu":
                _guard_bf16_stride2(runner)
        if self._channels_last:
            if runner is self.module:
                runner = copy.deepcopy(self.module)
            runner = runner.to(memory_format=torch.channels_last_3d)
            runner.activation_memory_format = torch.channels_last_3d  # the denoiser keeps this layout
        if path == "compile":
            runner = torch.compile(runner)
        self._runner = runner

    def _prepare(self, x: torch.Tensor, floating: bool = True) -> torch.Tensor:
        x = x.to(self.device)
        if floating:
            x = x.to(self._dtype)
            if self._channels_last and x.ndim == 5:
                x = x.contiguous(memory_format=torch.channels_last_3d)
        return x

    def __call__(self, x_t, t, x_src, bev, lidar) -> torch.Tensor:
        src = self._prepare(x_src)
        state = src if x_t is x_src else self._prepare(x_t)  # the first step passes one tensor twice
        inputs = (state, self._prepare(t, floating=False), src,
                  self._prepare(bev, floating=bev.is_floating_point()), self._prepare(lidar))
        with torch.inference_mode():
            if self._autocast:
                with torch.autocast(self.device.type, dtype=torch.bfloat16):
                    logits = self._runner(*inputs)
            else:
                logits = self._runner(*inputs)
        return logits.to(torch.float32, memory_format=torch.contiguous_format)  # one copy

    def __repr__(self) -> str:
        return f"TorchBackend(path={self.path!r}, device={str(self.device)!r})"


def _register_paths() -> None:
    """Register the torch paths in EXECUTION_PATHS unless models.backends.paths already did."""
    from models.backends.paths import EXECUTION_PATHS, ExecutionPath
    
    specs = {
        "eager": ("torch eager float32, the reference", torch.float32, True, False),
        "channels_last": ("torch float32, channels-last 3D", torch.float32, True, False),
        "bf16_autocast": ("torch CPU autocast bfloat16 + channels-last 3D", torch.bfloat16, False, False),
        "bf16": ("torch bfloat16 weights and activations + channels-last 3D", torch.bfloat16, False, False),
        "compile": ("torch.compile of the float32 module", torch.float32, True, True),
    }
    for path, (description, dtype, exact, compiles) in specs.items():
        if path in EXECUTION_PATHS:
            continue
        EXECUTION_PATHS.register(path, ExecutionPath(
            name=path, description=description, device="cpu", compute_dtype=dtype, exact=exact,
            build=lambda module, device="cpu", _path=path: TorchBackend(module, device, _path),
            available=lambda: (True, ""), compiles=compiles))


_register_paths()
