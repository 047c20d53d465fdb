"""Runners of one denoiser step behind one protocol: torch (several execution paths) and onnxruntime.

``DenoiserBackend``: ``__call__(x_t, t, x_src, bev, lidar) -> logits`` on torch tensors (shapes as
:class:`models.refiner.S2D2Denoiser`), plus ``.name``. ``TorchBackend(module, device, path)`` and
``OnnxBackend(onnx_path, threads)`` implement it. ``EXECUTION_PATHS`` (:mod:`models.backends.paths`)
maps a path name to how to build a backend; :func:`build_backend` builds one by name.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import torch

from models.backends import paths as _paths
from models.backends.paths import EXECUTION_PATHS
from models.backends.torch_backend import TORCH_PATHS, TorchBackend
from models.backends.onnx_backend import OnnxBackend


@runtime_checkable
class DenoiserBackend(Protocol):
    name: str

    def __call__(self, x_t: torch.Tensor, t: torch.Tensor, x_src: torch.Tensor, bev: torch.Tensor,
                 lidar: torch.Tensor) -> torch.Tensor: ...


def build_backend(path: str, module, device="cpu"):
    """The backend of execution path ``path`` (an ``EXECUTION_PATHS`` name) running ``module``."""
    builder = getattr(_paths, "build_backend", None) or getattr(_paths, "build_runner", None)
    if builder is not None:
        return builder(path, module, device)
    return EXECUTION_PATHS.get(path).build(module, device)


__all__ = ["DenoiserBackend", "EXECUTION_PATHS", "TORCH_PATHS", "TorchBackend", "OnnxBackend", "build_backend"]
