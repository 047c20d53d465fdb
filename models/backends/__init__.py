"""Runners of one denoiser step behind one protocol (:mod:`models.backends.base`): a stateless
``prepare(x_src, bev, lidar) -> cond`` / ``step(x_t, t, cond, first=...) -> logits`` pair plus ``.name``.
``TorchBackend(module, device, path)`` and ``OnnxBackend(onnx_path, threads)`` implement it.
``EXECUTION_PATHS`` (:mod:`models.backends.paths`) declares every path and how to build its backend;
``build_backend(name, module, device, model=None)`` (``"auto"`` picks the default) builds one by name.
"""

from __future__ import annotations

from models.backends.base import DenoiserBackend, StepBackend
from models.backends.onnx_backend import OnnxBackend
from models.backends.paths import EXECUTION_PATHS, build_backend
from models.backends.torch_backend import TORCH_PATHS, TorchBackend

__all__ = [
    "DenoiserBackend",
    "StepBackend",
    "EXECUTION_PATHS",
    "TORCH_PATHS",
    "TorchBackend",
    "OnnxBackend",
    "build_backend",
]
