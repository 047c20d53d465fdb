"""The CUDA-graph backend (paths ``cuda_fp16_graph``, ``cuda_bf16_graph``): the half-precision reference
network with its dense U-Net captured in a CUDA graph per input shape."""

from __future__ import annotations

import torch
from torch import nn

from models.backends.base import StepBackend
from models.backends.copies import eval_copy
from models.backends.declarations import ExecutionPath


class _StaticLidar(nn.Module):
    """Stands in for the LiDAR encoder inside a captured CUDA graph: returns the static buffers the
    real encoder's outputs are copied into before each replay."""

    def __init__(self, buffers: list[torch.Tensor]):
        super().__init__()
        self.static_outputs = buffers

    def forward(self, lidar):
        return self.static_outputs


class CudaGraphBackend(StepBackend):
    """Half-precision reference network with the dense U-Net captured in a CUDA graph per input shape.

    ``prepare`` runs the LiDAR encoder (data-dependent sparse sites) eagerly in float32 once per
    request; each ``step`` copies its outputs and the inputs into static buffers that a
    :class:`_StaticLidar` hands to the captured network, and replays the graph. Written for a GPU
    machine; this development machine has none, so it is exercised only by ``deploy/gpu_bench.py``."""

    def __init__(self, path: ExecutionPath, module: nn.Module):
        self.name, self.dtype = path.name, path.compute_dtype
        self.config = getattr(module, "config", None)
        self.encoder = eval_copy(module.lidar_encoder, "cuda")
        self.net = eval_copy(module, "cuda").to(self.dtype)
        self._graphs: dict[tuple, tuple] = {}

    def _capture(self, inputs, lidar_embs):
        static_in = [v.clone() for v in inputs]
        static_lidar = [e.clone() for e in lidar_embs]
        self.net.lidar_encoder = _StaticLidar(static_lidar)
        dummy = torch.zeros(static_in[0].shape[0], 1, *static_in[0].shape[2:], device="cuda", dtype=self.dtype)
        stream = torch.cuda.Stream()
        stream.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(stream), torch.inference_mode():
            for _ in range(2):  # warm-up outside the graph (cuDNN autotuning, allocator pools)
                self.net(*static_in, dummy)
        torch.cuda.current_stream().wait_stream(stream)
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph), torch.inference_mode():
            static_out = self.net(*static_in, dummy)
        return graph, static_in, static_lidar, static_out

    def prepare(self, x_src, bev, lidar):
        with torch.inference_mode():
            lidar_embs = [e.to(self.dtype) for e in self.encoder(lidar.to("cuda").float())]
            return x_src.to("cuda", self.dtype), bev.to("cuda", self.dtype), lidar_embs

    def step(self, x_t, t, cond, first: bool = False) -> torch.Tensor:
        x_src, bev, lidar_embs = cond
        with torch.inference_mode():
            inputs = (x_src if first else x_t.to("cuda", self.dtype), t.to("cuda"), x_src, bev)
            key = tuple(tuple(v.shape) for v in inputs)
            if key not in self._graphs:
                self._graphs[key] = self._capture(inputs, lidar_embs)
            graph, static_in, static_lidar, static_out = self._graphs[key]
            for dst, src in zip(static_in, inputs):
                dst.copy_(src)
            for dst, src in zip(static_lidar, lidar_embs):
                dst.copy_(src)
            graph.replay()
            return static_out.float()
