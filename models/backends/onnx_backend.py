"""The onnxruntime backend: one exported denoiser step (models.checkpoints.export_onnx) run by an
``InferenceSession`` with full graph optimisation."""

from __future__ import annotations

import logging
import os
import tempfile
from pathlib import Path

import numpy as np
import torch


log = logging.getLogger(__name__)


class OnnxBackend:
    """``OnnxBackend(onnx_path, threads=None, providers=None)``; ``__call__(x_t, t, x_src, bev, lidar)
    -> logits`` ``[B, K, X, Y, Z]`` float32 torch tensor. The grid is the one the file was exported at."""

    def __init__(self, onnx_path, threads: int | None = None, providers: list[str] | None = None):
        import onnxruntime as ort

        self.onnx_path = Path(onnx_path)
        if not self.onnx_path.is_file():
            raise FileNotFoundError(f"ONNX model {self.onnx_path} does not exist")
        options = ort.SessionOptions()
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        if threads:
            options.intra_op_num_threads = int(threads)
        self.session = ort.InferenceSession(str(self.onnx_path), options,
                                            providers=providers or ["CPUExecutionProvider"])
        self.input_names = [i.name for i in self.session.get_inputs()]
        expected = ["x_t", "t", "x_src", "bev", "lidar"]
        if self.input_names != expected:
            raise ValueError(f"{self.onnx_path}: inputs {self.input_names}, expected {expected}")
        shape = self.session.get_inputs()[0].shape
        self.grid = tuple(shape[2:]) if all(isinstance(s, int) for s in shape[2:]) else None
        self.name = "onnxruntime"

    def __call__(self, x_t, t, x_src, bev, lidar) -> torch.Tensor:
        if self.grid is not None and tuple(x_t.shape[2:]) != self.grid:
            raise ValueError(f"this ONNX model was exported at grid {self.grid}, got {tuple(x_t.shape[2:])}")
        if not bev.is_floating_point():
            bev = torch.nn.functional.one_hot(bev.long(), x_t.shape[1]).permute(0, 3, 1, 2)
        feeds = {
            "x_t": x_t.detach().cpu().float().numpy(), "t": t.detach().cpu().long().numpy(),
            "x_src": x_src.detach().cpu().float().numpy(), "bev": bev.detach().cpu().float().numpy(),
            "lidar": lidar.detach().cpu().float().numpy(),
        }
        logits = self.session.run(None, feeds)[0]
        return torch.from_numpy(np.ascontiguousarray(logits))

    def __repr__(self) -> str:
        return f"OnnxBackend({str(self.onnx_path)!r})"


def _build_onnx(module, device="cpu"):
    """Export ``module`` lazily, once per grid, and run it under onnxruntime (CPU provider)."""
    if str(device) != "cpu":
        raise ValueError("the onnxruntime path runs on the CPU provider; use device='cpu'")
    return LazyOnnxBackend(module)


class LazyOnnxBackend:
    """Exports ``module`` to a temporary ONNX file on the first call at each grid and runs it there."""

    def __init__(self, module, threads: int | None = None, workdir=None):
        self.module = module.eval()
        self.threads = threads or os.cpu_count()
        self.workdir = Path(workdir) if workdir else Path(tempfile.mkdtemp(prefix="gssc-onnx-"))
        self.name = "onnxruntime"
        self.config = getattr(module, "config", None)
        self._backends: dict[tuple, OnnxBackend] = {}

    def __call__(self, x_t, t, x_src, bev, lidar) -> torch.Tensor:
        from models.checkpoints import export_onnx

        grid = tuple(int(s) for s in x_t.shape[2:])
        if grid not in self._backends:
            path = self.workdir / f"refiner_step_{'x'.join(map(str, grid))}.onnx"
            export_onnx(self.module, path, grid)
            self._backends[grid] = OnnxBackend(path, threads=self.threads)
        return self._backends[grid](x_t, t, x_src, bev, lidar)


def _register_path() -> None:
    from models.backends.paths import EXECUTION_PATHS, ExecutionPath
    
    if "onnxruntime" in EXECUTION_PATHS:
        return
    EXECUTION_PATHS.register("onnxruntime", ExecutionPath(
        name="onnxruntime", description="onnxruntime CPU provider, full graph optimisation", device="cpu",
        compute_dtype=torch.float32, exact=True, build=_build_onnx, available=lambda: (True, "")))


_register_path()
