"""Measured compute peaks of this machine: a large matmul and a large Conv3d, fp32 and bf16.

The profile reports each execution path's achieved GFLOP/s as a fraction of these, measured in the same
run (the machine's speed drifts: docs/method.md, "Timing on CPU"). Each figure is the best of a few
repetitions (a peak, not a typical value), in GFLOP/s = 2 * multiply-accumulates / seconds / 1e9.
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass

import torch

log = logging.getLogger(__name__)


@dataclass
class MachinePeaks:
    """Best observed GFLOP/s per kernel kind and dtype."""

    matmul_fp32: float
    matmul_bf16: float
    conv3d_fp32: float
    conv3d_bf16: float
    matmul_size: int
    conv3d_shape: list

    def for_dtype(self, dtype: torch.dtype) -> float:
        """The peak a path computing in ``dtype`` should be compared with: the larger of its matmul
        and Conv3d peaks (a path is bounded by the better of the two kernels it could use)."""
        if dtype == torch.bfloat16:
            return max(self.matmul_bf16, self.conv3d_bf16)
        return max(self.matmul_fp32, self.conv3d_fp32)

    def to_dict(self) -> dict:
        return asdict(self)


def _best_seconds(fn, repeats: int) -> float:
    fn()  # warm-up: oneDNN primitive creation, page faults
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def matmul_gflops(n: int = 2048, dtype: torch.dtype = torch.float32, repeats: int = 5) -> float:
    """GFLOP/s of an ``n x n @ n x n`` matmul in ``dtype`` (2 n^3 FLOP)."""
    gen = torch.Generator().manual_seed(0)
    a = torch.randn(n, n, generator=gen).to(dtype)
    b = torch.randn(n, n, generator=gen).to(dtype)
    with torch.inference_mode():
        seconds = _best_seconds(lambda: torch.mm(a, b), repeats)
    return 2.0 * n**3 / seconds / 1e9


def conv3d_gflops(
    shape: tuple[int, int, int, int] = (32, 128, 128, 32), dtype: torch.dtype = torch.float32, repeats: int = 3
) -> float:
    """GFLOP/s of a channels-last Conv3d(C -> C, k3, pad 1) on ``[1, C, X, Y, Z]`` in ``dtype``
    (the refiner's dominant layer; 2 * X*Y*Z * C*C*27 FLOP)."""
    channels, x, y, z = shape
    gen = torch.Generator().manual_seed(0)
    conv = torch.nn.Conv3d(channels, channels, 3, padding=1).to(dtype=dtype, memory_format=torch.channels_last_3d)
    inp = torch.randn(1, channels, x, y, z, generator=gen).to(dtype).contiguous(memory_format=torch.channels_last_3d)
    with torch.inference_mode():
        seconds = _best_seconds(lambda: conv(inp), repeats)
    return 2.0 * x * y * z * channels * channels * 27 / seconds / 1e9


def measure_peaks(
    matmul_size: int = 2048, conv3d_shape: tuple[int, int, int, int] = (32, 128, 128, 32)
) -> MachinePeaks:
    """Measure the four peaks (about 2-4 s on the 2-core CPU)."""
    peaks = MachinePeaks(
        matmul_fp32=matmul_gflops(matmul_size, torch.float32),
        matmul_bf16=matmul_gflops(matmul_size, torch.bfloat16),
        conv3d_fp32=conv3d_gflops(conv3d_shape, torch.float32),
        conv3d_bf16=conv3d_gflops(conv3d_shape, torch.bfloat16),
        matmul_size=matmul_size,
        conv3d_shape=list(conv3d_shape),
    )
    log.info("machine peaks (GFLOP/s): %s", peaks.to_dict())
    return peaks
