"""Every execution path of the S2D2 denoiser, declared once (the ``EXECUTION_PATHS`` registry) with its
traits; this module builds nothing and imports no backend.

A declaration says which backend family runs it (``backend``: ``torch``
(:mod:`models.backends.torch_backend`), ``fast`` (:mod:`models.backends.fast_backend`), ``onnx`` and
``ort_gpu`` (:mod:`models.backends.onnx_backend`), ``cuda_graph`` (:mod:`models.backends.cuda_graph`))
and what the path computes: reference or exact float32 or gated, its dense convs' dtype, the activation
layout, autocast, compilation, its device and its measured speed rank. The backends read these traits
from the declaration; :mod:`models.backends.paths` builds and selects.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import torch

from models.registry import Registry

# The service setting (ServiceSettings.execution_path) and its "choose for me" value.
EXECUTION_PATH_SETTING = "GSSC_EXECUTION_PATH"
AUTO = "auto"


def _always() -> tuple[bool, str]:
    return True, ""


@dataclass(frozen=True)
class ExecutionPath:
    """One way to run the denoiser.

    ``backend``: the family that runs it. ``reference``: the float32 eager reference of its device.
    ``exact``: float32 arithmetic computing the same function (only summation order differs), so the
    default selection may use it without a stored gate result. ``compute_dtype``: what its dense convs
    compute in (the profile compares it with that dtype's machine peak). ``autocast``: float32 weights
    under bfloat16 autocast (else the weights are cast to ``compute_dtype``). ``channels_last``:
    channels-last 3D activations. ``compiles``: pays a compilation per input shape on first use;
    ``compile_pieces``: it compiles the dense pieces of :mod:`models.backends.compiled_dense` rather
    than the plain step. ``compile_tails``: the reformulation's element-wise block tails compiled.
    ``speed_rank``: its place among its device's paths, fastest first, as measured (docs/perf/log.md;
    ``gssc profile`` re-measures): :data:`SPEED_ORDER` is derived from it. ``available() -> (ok, why)``."""

    name: str
    backend: str
    description: str = ""
    reference: bool = False
    device: str = "cpu"
    compute_dtype: torch.dtype = torch.float32
    exact: bool = False
    available: Callable[[], tuple[bool, str]] = field(default=_always)
    compiles: bool = False
    autocast: bool = False
    channels_last: bool = False
    compile_pieces: bool = False
    compile_tails: bool = False
    speed_rank: int = 0


def _cuda() -> tuple[bool, str]:
    return (True, "") if torch.cuda.is_available() else (False, "no CUDA device")


def _compile_ok() -> tuple[bool, str]:
    try:
        import torch._inductor  # noqa: F401
    except Exception as exc:  # pragma: no cover - depends on the install
        return False, f"torch.compile unavailable: {exc}"
    return True, ""


def _ort(provider: str) -> Callable[[], tuple[bool, str]]:
    def check() -> tuple[bool, str]:
        try:
            import onnxruntime
        except ImportError:
            return False, "onnxruntime is not installed"
        providers = onnxruntime.get_available_providers()
        if provider not in providers:
            return False, f"onnxruntime has no {provider} (has: {', '.join(providers)})"
        if provider != "CPUExecutionProvider" and not torch.cuda.is_available():
            return False, "no CUDA device"
        return True, ""

    return check


_F32, _BF16, _F16 = torch.float32, torch.bfloat16, torch.float16

# The speed ranks are the order measured on this kind of machine (docs/perf/log.md). The CPU order
# holds where the CPU computes bfloat16 natively (AVX-512-BF16 or AMX: the Xeon the gates and profiles
# of docs/perf/log.md were taken on). Elsewhere (AVX2 only, e.g. AMD Zen 3) oneDNN emulates bfloat16
# and every bf16 path is far slower than float32 (fast_bf16 took 120.9 s per full-grid forward against
# eager float32's 6.5 s on an EPYC with AVX2): the automatic selection then skips them
# (models.backends.paths.native_bf16), and they stay available by name.
EXECUTION_PATHS: Registry[ExecutionPath] = Registry("execution path")
for _path in (
    # CPU, exact float32 (same function, only the summation order differs)
    ExecutionPath("eager", "torch", "torch eager float32, the reference", reference=True, exact=True, speed_rank=10),
    ExecutionPath(
        "channels_last", "torch", "torch float32, channels-last 3D", exact=True, channels_last=True, speed_rank=8
    ),
    ExecutionPath(
        "compile",
        "torch",
        "torch.compile of the float32 step",
        exact=True,
        available=_compile_ok,
        compiles=True,
        speed_rank=7,
    ),
    ExecutionPath("onnxruntime", "onnx", "onnxruntime CPU provider, full graph optimisation", exact=True, speed_rank=9),
    ExecutionPath(
        "fast",
        "fast",
        "exact reformulation (z-profile BEV, sparse LiDAR, folded "
        "time, per-request conditioning), float32 channels-last",
        exact=True,
        speed_rank=6,
    ),
    ExecutionPath(
        "fast_compile",
        "fast",
        "the exact reformulation in float32, element-wise block tails compiled",
        exact=True,
        available=_compile_ok,
        compiles=True,
        compile_tails=True,
        speed_rank=5,
    ),
    # CPU, bfloat16 (gated)
    ExecutionPath(
        "bf16_autocast",
        "torch",
        "torch CPU autocast bfloat16 + channels-last 3D",
        compute_dtype=_BF16,
        autocast=True,
        channels_last=True,
        speed_rank=4,
    ),
    ExecutionPath(
        "bf16",
        "torch",
        "torch bfloat16 weights and activations + channels-last 3D",
        compute_dtype=_BF16,
        channels_last=True,
        speed_rank=3,
    ),
    ExecutionPath(
        "compile_bf16",
        "torch",
        "torch.compile of the pure bfloat16 channels-last network",
        compute_dtype=_BF16,
        available=_compile_ok,
        compiles=True,
        channels_last=True,
        compile_pieces=True,
        speed_rank=0,
    ),
    ExecutionPath(
        "fast_bf16", "fast", "the reformulation in bfloat16, channels-last", compute_dtype=_BF16, speed_rank=2
    ),
    ExecutionPath(
        "fast_bf16_compile",
        "fast",
        "the reformulation in bfloat16, element-wise block tails compiled",
        compute_dtype=_BF16,
        available=_compile_ok,
        compiles=True,
        compile_tails=True,
        speed_rank=1,
    ),
    # CUDA
    ExecutionPath(
        "cuda_fp32",
        "torch",
        "CUDA float32 eager (the GPU reference)",
        reference=True,
        device="cuda",
        exact=True,
        available=_cuda,
        speed_rank=5,
    ),
    ExecutionPath(
        "cuda_fp16_graph",
        "cuda_graph",
        "CUDA float16 + CUDA graph of the dense U-Net",
        device="cuda",
        compute_dtype=_F16,
        available=_cuda,
        speed_rank=2,
    ),
    ExecutionPath(
        "cuda_bf16_graph",
        "cuda_graph",
        "CUDA bfloat16 + CUDA graph of the dense U-Net",
        device="cuda",
        compute_dtype=_BF16,
        available=_cuda,
        speed_rank=1,
    ),
    ExecutionPath(
        "cuda_fast_bf16",
        "fast",
        "the reformulation in bfloat16 on CUDA",
        device="cuda",
        compute_dtype=_BF16,
        available=_cuda,
        speed_rank=0,
    ),
    ExecutionPath(
        "ort_cuda",
        "ort_gpu",
        "onnxruntime CUDA provider (float32)",
        device="cuda",
        exact=True,
        available=_ort("CUDAExecutionProvider"),
        speed_rank=4,
    ),
    ExecutionPath(
        "ort_tensorrt",
        "ort_gpu",
        "onnxruntime TensorRT provider",
        device="cuda",
        available=_ort("TensorrtExecutionProvider"),
        speed_rank=3,
    ),
):
    EXECUTION_PATHS.register(_path.name, _path)

REFERENCE_PATH = {"cpu": "eager", "cuda": "cuda_fp32"}


def paths_for(device: str) -> list[str]:
    """Names of the registered paths for ``device`` ("cpu" or "cuda"), available or not."""
    kind = torch.device(device).type
    return [n for n in EXECUTION_PATHS.names() if EXECUTION_PATHS.get(n).device == kind]


# Fastest first per device kind, from the declarations' speed ranks.
SPEED_ORDER = {
    kind: sorted(paths_for(kind), key=lambda name: EXECUTION_PATHS.get(name).speed_rank) for kind in ("cpu", "cuda")
}


def paths_of_backend(backend: str) -> tuple[str, ...]:
    """The names of the paths run by the backend family ``backend``."""
    return tuple(n for n in EXECUTION_PATHS.names() if EXECUTION_PATHS.get(n).backend == backend)


def compute_dtype_of(name: str) -> torch.dtype:
    """What path ``name``'s dense convolutions compute in."""
    return EXECUTION_PATHS.get(name).compute_dtype


def is_exact(name: str) -> bool:
    """Float32 arithmetic of the same function (eager, channels-last, fp32 compile, onnxruntime fp32,
    the float32 reformulation): only the summation order differs from the reference."""
    path = EXECUTION_PATHS.get(name)
    return path.reference or path.exact
