"""The onnxruntime backend: one exported denoiser step (models.checkpoints.export_onnx) run by an
``InferenceSession`` with full graph optimisation."""

from __future__ import annotations

import logging
import os
import tempfile
import threading
from pathlib import Path

import numpy as np
import torch

from models.backends.base import StepBackend

log = logging.getLogger(__name__)


class OnnxBackend(StepBackend):
    """``OnnxBackend(onnx_path, threads=None, providers=None)``: ``prepare`` / ``step`` of
    :mod:`models.backends.base`, logits ``[B, K, X, Y, Z]`` float32 torch tensors. The grid is the one
    the file was exported at."""

    def __init__(self, onnx_path, threads: int | None = None, providers: list[str] | None = None):
        import onnxruntime as ort

        self.onnx_path = Path(onnx_path)
        if not self.onnx_path.is_file():
            raise FileNotFoundError(f"ONNX model {self.onnx_path} does not exist")
        options = ort.SessionOptions()
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        if threads:
            options.intra_op_num_threads = int(threads)
        self.session = ort.InferenceSession(
            str(self.onnx_path), options, providers=providers or ["CPUExecutionProvider"]
        )
        self.input_names = [i.name for i in self.session.get_inputs()]
        expected = ["x_t", "t", "x_src", "bev", "lidar"]
        if self.input_names != expected:
            raise ValueError(f"{self.onnx_path}: inputs {self.input_names}, expected {expected}")
        shape = self.session.get_inputs()[0].shape
        self.grid = tuple(shape[2:]) if all(isinstance(s, int) for s in shape[2:]) else None
        self.name = "onnxruntime"

    def prepare(self, x_src, bev, lidar) -> dict[str, np.ndarray]:
        """The request's feeds (``x_src``, ``bev`` one-hot, ``lidar``) as float32 numpy arrays."""
        if self.grid is not None and tuple(x_src.shape[2:]) != self.grid:
            raise ValueError(f"this ONNX model was exported at grid {self.grid}, got {tuple(x_src.shape[2:])}")
        if not bev.is_floating_point():
            bev = torch.nn.functional.one_hot(bev.long(), x_src.shape[1]).permute(0, 3, 1, 2)
        return {
            name: value.detach().cpu().float().numpy()
            for name, value in (("x_src", x_src), ("bev", bev), ("lidar", lidar))
        }

    def step(self, x_t, t, cond: dict[str, np.ndarray], first: bool = False) -> torch.Tensor:
        if tuple(x_t.shape) != cond["x_src"].shape:
            raise ValueError(
                f"x_t shape {tuple(x_t.shape)} differs from the prepared x_src shape {cond['x_src'].shape}"
            )
        feeds = dict(
            cond, x_t=cond["x_src"] if first else x_t.detach().cpu().float().numpy(), t=t.detach().cpu().long().numpy()
        )
        logits = self.session.run(None, feeds)[0]
        return torch.from_numpy(np.ascontiguousarray(logits))

    def __repr__(self) -> str:
        return f"OnnxBackend({str(self.onnx_path)!r})"


def build_onnx(module, device="cpu"):
    """Export ``module`` lazily, once per grid, and run it under onnxruntime (CPU provider)."""
    if str(device) != "cpu":
        raise ValueError("the onnxruntime path runs on the CPU provider; use device='cpu'")
    return LazyOnnxBackend(module)


class LazyOnnxBackend(StepBackend):
    """Exports ``module`` to a temporary ONNX file on the first call at each grid and runs it there."""

    def __init__(self, module, threads: int | None = None, workdir=None):
        self.module = module.eval()
        self.threads = threads or os.cpu_count()
        self.workdir = Path(workdir) if workdir else Path(tempfile.mkdtemp(prefix="gssc-onnx-"))
        self.name = "onnxruntime"
        self.config = getattr(module, "config", None)
        self._backends: dict[tuple, OnnxBackend] = {}
        self._lock = threading.Lock()  # threads sharing this backend export each grid once

    def _backend(self, grid: tuple[int, ...]) -> OnnxBackend:
        from models.checkpoints import export_onnx

        with self._lock:
            if grid in self._backends:
                return self._backends[grid]
            path = self.workdir / f"refiner_step_{'x'.join(map(str, grid))}.onnx"
            export_onnx(self.module, path, grid)
            self._backends[grid] = backend = OnnxBackend(path, threads=self.threads)
            return backend

    def prepare(self, x_src, bev, lidar):
        grid = tuple(int(v) for v in x_src.shape[2:])
        return grid, self._backend(grid).prepare(x_src, bev, lidar)

    def step(self, x_t, t, cond, first: bool = False) -> torch.Tensor:
        grid, feeds = cond
        return self._backend(grid).step(x_t, t, feeds, first)
