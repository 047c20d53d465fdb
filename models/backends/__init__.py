"""Runners of one denoiser step behind one protocol: torch (several execution paths) and onnxruntime.

``DenoiserBackend``: ``__call__(x_t, t, x_src, bev, lidar) -> logits`` on torch tensors (shapes as
:class:`models.refiner.S2D2Denoiser`), plus ``.name``. ``TorchBackend(module, device, path)`` and
``OnnxBackend(onnx_path, threads)`` implement it. ``EXECUTION_PATHS`` (:mod:`models.backends.paths`)
maps a path name to how to build a backend; ``build_backend(name, module, device, model=None)``
(also from paths; ``"auto"`` picks the default) builds one by name.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import torch

from models.backends.paths import EXECUTION_PATHS, build_backend
from models.backends.torch_backend import TORCH_PATHS, TorchBackend
from models.backends.onnx_backend import OnnxBackend


@runtime_checkable
class DenoiserBackend(Protocol):
    name: str

    def __call__(self, x_t: torch.Tensor, t: torch.Tensor, x_src: torch.Tensor, bev: torch.Tensor,
                 lidar: torch.Tensor) -> torch.Tensor: ...


__all__ = ["DenoiserBackend", "EXECUTION_PATHS", "TORCH_PATHS", "TorchBackend", "OnnxBackend", "build_backend"]
