"""Selectable execution paths of the S2D2 denoiser (the ``EXECUTION_PATHS`` registry), and the default
choice per device.

An execution path turns a float32 :class:`models.refiner.S2D2Denoiser` into a backend: a stateless
step (:mod:`models.backends.base`: ``prepare(x_src, bev, lidar) -> cond`` once per request view,
``step(x_t, t, cond, first=...) -> logits`` per correction step) with a ``.name``. The service reads
the path from the setting ``GSSC_EXECUTION_PATH`` (``auto`` = :func:`select_default_path`), the
command line from ``--path`` / ``--paths``; both go through :func:`build_backend`.

Every path is declared in one list in this module with its traits (reference, exact float32 or gated,
compute dtype, compiles or not, device); importing other modules registers nothing. The variants'
code lives in :mod:`models.backends.torch_backend` (eager, channels_last, bf16_autocast, bf16,
compile, compile_bf16 through :mod:`models.backends.compiled_dense`), :mod:`models.backends.onnx_backend`
(onnxruntime) and :mod:`models.backends.fast_denoiser` (``fast``: the exact reformulation, float32;
``fast_bf16``; ``fast_compile`` / ``fast_bf16_compile``: its element-wise block tails compiled); each
plugs its pieces into the one U-Net walk :func:`models.refiner.unet.unet_step`.
GPU paths (only where CUDA is available): ``cuda_fp32``, ``cuda_fp16_graph``, ``cuda_bf16_graph``
(half precision + a captured CUDA graph of the dense U-Net; the sparse LiDAR encoder runs before it,
outside the graph), ``cuda_fast_bf16`` (the reformulation on the GPU), ``ort_cuda`` and ``ort_tensorrt``
(onnxruntime providers, when the onnxruntime build has them).

Every bfloat16 path guards oneDNN's stride-2 Conv3d bug (docs/method.md) by running such layers in
float32. A path that is not exact float32 arithmetic is chosen by default only after it passed the
fidelity gate (:mod:`models.fidelity`) for that model; :func:`select_default_path` reads the stored
gate results.
"""

from __future__ import annotations

import copy
import logging
import os
from dataclasses import dataclass, field
from typing import Any, Callable

import torch
from torch import nn

from models.backends.base import StepBackend
from models.backends.fast_denoiser import FastS2D2Denoiser
from models.registry import Registry

log = logging.getLogger(__name__)

# The service setting (ServiceSettings.execution_path) and its "choose for me" value.
EXECUTION_PATH_SETTING = "GSSC_EXECUTION_PATH"
AUTO = "auto"


def _always() -> tuple[bool, str]:
    return True, ""


@dataclass(frozen=True)
class ExecutionPath:
    """One way to run the denoiser.

    ``build(module, device="cpu", **options) -> backend``. ``reference``: the float32 eager reference of
    its device. ``exact``: float32 arithmetic computing the same function (only summation order differs),
    so the default selection may use it without a stored gate result. ``compute_dtype``: what its dense
    convs compute in (the profile compares it with that dtype's machine peak). ``available() -> (ok, why)``.
    ``compiles``: pays a compilation per grid shape on first use."""

    name: str
    build: Callable[..., Any]
    description: str = ""
    reference: bool = False
    device: str = "cpu"
    compute_dtype: torch.dtype = torch.float32
    exact: bool = False
    available: Callable[[], tuple[bool, str]] = field(default=_always)
    compiles: bool = False


def compute_dtype_of(name: str) -> torch.dtype:
    """What path ``name``'s dense convolutions compute in."""
    return EXECUTION_PATHS.get(name).compute_dtype


def is_exact(name: str) -> bool:
    """Float32 arithmetic of the same function (eager, channels-last, fp32 compile, onnxruntime fp32,
    the float32 reformulation): only the summation order differs from the reference."""
    path = EXECUTION_PATHS.get(name)
    return path.reference or path.exact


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


def _eval_copy(model: nn.Module, device: str) -> nn.Module:
    m = copy.deepcopy(model).eval().to(device)
    for p in m.parameters():
        p.requires_grad_(False)
    return m


# ---------------------------------------------------------------------------------------------------
# the backends this module builds (the torch and onnxruntime ones live in their modules)


class FastBackend(StepBackend):
    """Runs a :class:`FastS2D2Denoiser`: ``prepare`` / ``step`` of :mod:`models.backends.base`, logits
    ``[B, K, X, Y, Z]`` float32 on ``device``."""

    def __init__(
        self,
        name: str,
        module: nn.Module,
        device: str = "cpu",
        dtype: torch.dtype = torch.float32,
        compile_tails: bool = False,
    ):
        self.name, self.device = name, torch.device(device)
        self.fast = FastS2D2Denoiser(_eval_copy(module, str(self.device)), dtype, compile_tails=compile_tails)
        self.config = getattr(module, "config", None)

    def prepare(self, x_src, bev, lidar):
        d = self.device
        with torch.inference_mode():
            return self.fast.prepare(x_src.to(d), bev.to(d), lidar.to(d))

    def step(self, x_t, t, cond, first: bool = False) -> torch.Tensor:
        with torch.inference_mode():
            return self.fast.step(x_t.to(self.device), t.to(self.device), cond, first)

    def final_labels(self, x_t, t, cond, first: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """The last step to ``(labels, confidence)`` in one pass (:meth:`FastS2D2Denoiser.final_labels`),
        on the CPU; the pipeline calls it for a one-view request at temperature 1 that wants no
        probabilities (see ``models.backends.base``)."""
        with torch.inference_mode():
            labels, confidence = self.fast.final_labels(x_t.to(self.device), t.to(self.device), cond, first)
        return labels.cpu(), confidence.cpu()

    def __repr__(self) -> str:
        return f"FastBackend(name={self.name!r}, dtype={self.fast.compute_dtype}, device={str(self.device)!r})"


def _fast(name: str, dtype: torch.dtype, compile_tails: bool = False, cuda: bool = False):
    def build(module, device="cpu", **_):
        return FastBackend(name, module, "cuda" if cuda else device, dtype, compile_tails)

    return build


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

    def __init__(self, name: str, module: nn.Module, dtype: torch.dtype):
        self.name, self.dtype = name, dtype
        self.config = getattr(module, "config", None)
        self.encoder = _eval_copy(module.lidar_encoder, "cuda")
        self.net = _eval_copy(module, "cuda").to(dtype)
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


def _cuda_graph(name: str, dtype: torch.dtype):
    def build(module, device="cuda", **_):
        return CudaGraphBackend(name, module, dtype)

    return build


def _torch(path: str, device: str | None = None):
    """Builder of a :class:`TorchBackend` variant; on another device than the module's, a copy moves."""

    def build(module, device_=None, **_):
        from models.backends.torch_backend import TorchBackend

        target = device or device_ or "cpu"
        return TorchBackend(module if target == "cpu" else copy.deepcopy(module), target, path)

    return build


def _build_onnx(module, device="cpu", **_):
    from models.backends.onnx_backend import build_onnx

    return build_onnx(module, device)


def _ort_gpu(name: str, providers: list[str]):
    def build(module, device="cuda", grid=None, onnx_path=None, **_):
        from models.backends.onnx_backend import OnnxBackend
        from models.checkpoints import export_onnx

        if grid is None and onnx_path is None:
            raise ValueError(f"the {name} path needs grid=(X, Y, Z) to export at (or onnx_path=)")
        if onnx_path is None:
            import tempfile

            onnx_path = os.path.join(tempfile.mkdtemp(prefix="gssc-onnx-"), "refiner_step.onnx")
            export_onnx(module, onnx_path, grid)
        backend = OnnxBackend(onnx_path, providers=providers)
        backend.name = name
        return backend

    return build


# ---------------------------------------------------------------------------------------------------
# every path, declared here and only here

_F32, _BF16, _F16 = torch.float32, torch.bfloat16, torch.float16

EXECUTION_PATHS: Registry[ExecutionPath] = Registry("execution path")
for _path in (
    # CPU, exact float32 (same function, only the summation order differs)
    ExecutionPath("eager", _torch("eager"), "torch eager float32, the reference", reference=True, exact=True),
    ExecutionPath("channels_last", _torch("channels_last"), "torch float32, channels-last 3D", exact=True),
    ExecutionPath(
        "compile",
        _torch("compile"),
        "torch.compile of the float32 step",
        exact=True,
        available=_compile_ok,
        compiles=True,
    ),
    ExecutionPath("onnxruntime", _build_onnx, "onnxruntime CPU provider, full graph optimisation", exact=True),
    ExecutionPath(
        "fast",
        _fast("fast", _F32),
        "exact reformulation (z-profile BEV, sparse LiDAR, folded "
        "time, per-request conditioning), float32 channels-last",
        exact=True,
    ),
    ExecutionPath(
        "fast_compile",
        _fast("fast_compile", _F32, compile_tails=True),
        "the exact reformulation in float32, element-wise block tails compiled",
        exact=True,
        available=_compile_ok,
        compiles=True,
    ),
    # CPU, bfloat16 (gated)
    ExecutionPath(
        "bf16_autocast", _torch("bf16_autocast"), "torch CPU autocast bfloat16 + channels-last 3D", compute_dtype=_BF16
    ),
    ExecutionPath(
        "bf16", _torch("bf16"), "torch bfloat16 weights and activations + channels-last 3D", compute_dtype=_BF16
    ),
    ExecutionPath(
        "compile_bf16",
        _torch("compile_bf16"),
        "torch.compile of the pure bfloat16 channels-last network",
        compute_dtype=_BF16,
        available=_compile_ok,
        compiles=True,
    ),
    ExecutionPath(
        "fast_bf16", _fast("fast_bf16", _BF16), "the reformulation in bfloat16, channels-last", compute_dtype=_BF16
    ),
    ExecutionPath(
        "fast_bf16_compile",
        _fast("fast_bf16_compile", _BF16, compile_tails=True),
        "the reformulation in bfloat16, element-wise block tails compiled",
        compute_dtype=_BF16,
        available=_compile_ok,
        compiles=True,
    ),
    # CUDA
    ExecutionPath(
        "cuda_fp32",
        _torch("eager", "cuda"),
        "CUDA float32 eager (the GPU reference)",
        reference=True,
        device="cuda",
        exact=True,
        available=_cuda,
    ),
    ExecutionPath(
        "cuda_fp16_graph",
        _cuda_graph("cuda_fp16_graph", _F16),
        "CUDA float16 + CUDA graph of the dense U-Net",
        device="cuda",
        compute_dtype=_F16,
        available=_cuda,
    ),
    ExecutionPath(
        "cuda_bf16_graph",
        _cuda_graph("cuda_bf16_graph", _BF16),
        "CUDA bfloat16 + CUDA graph of the dense U-Net",
        device="cuda",
        compute_dtype=_BF16,
        available=_cuda,
    ),
    ExecutionPath(
        "cuda_fast_bf16",
        _fast("cuda_fast_bf16", _BF16, cuda=True),
        "the reformulation in bfloat16 on CUDA",
        device="cuda",
        compute_dtype=_BF16,
        available=_cuda,
    ),
    ExecutionPath(
        "ort_cuda",
        _ort_gpu("ort_cuda", ["CUDAExecutionProvider", "CPUExecutionProvider"]),
        "onnxruntime CUDA provider (float32)",
        device="cuda",
        exact=True,
        available=_ort("CUDAExecutionProvider"),
    ),
    ExecutionPath(
        "ort_tensorrt",
        _ort_gpu("ort_tensorrt", ["TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider"]),
        "onnxruntime TensorRT provider",
        device="cuda",
        available=_ort("TensorrtExecutionProvider"),
    ),
):
    EXECUTION_PATHS.register(_path.name, _path)

REFERENCE_PATH = {"cpu": "eager", "cuda": "cuda_fp32"}

# Fastest first, as measured on this kind of machine (docs/perf/log.md; `gssc profile` re-measures).
# The CPU order holds where the CPU computes bfloat16 natively (AVX-512-BF16 or AMX: the Xeon the gates
# and profiles of docs/perf/log.md were taken on). Elsewhere (AVX2 only, e.g. AMD Zen 3) oneDNN
# emulates bfloat16 and every bf16 path is far slower than float32 (fast_bf16 took 120.9 s per
# full-grid forward against eager float32's 6.5 s on an EPYC with AVX2): the automatic selection then
# skips them (see :func:`native_bf16`), and they stay available by name.
SPEED_ORDER = {
    "cpu": [
        "compile_bf16",
        "fast_bf16_compile",
        "fast_bf16",
        "bf16",
        "bf16_autocast",
        "fast_compile",
        "fast",
        "compile",
        "channels_last",
        "onnxruntime",
        "eager",
    ],
    "cuda": ["cuda_fast_bf16", "cuda_bf16_graph", "cuda_fp16_graph", "ort_tensorrt", "ort_cuda", "cuda_fp32"],
}


def native_bf16() -> tuple[bool, str]:
    """Whether this CPU computes bfloat16 natively (AVX-512-BF16 or AMX tiles, as torch's CPU capability
    checks report them), and the reason in words."""
    cpu = getattr(torch, "cpu", None)

    def check(name: str) -> bool:
        fn = getattr(cpu, name, None)
        try:
            return bool(fn()) if fn is not None else False
        except Exception:  # pragma: no cover - depends on the build
            return False

    found = [
        label
        for fn, label in (("_is_avx512_bf16_supported", "AVX-512-BF16"), ("_is_amx_tile_supported", "AMX"))
        if check(fn)
    ]
    if found:
        return True, f"native bfloat16 ({' and '.join(found)})"
    return False, "no native bfloat16 on this CPU (neither AVX-512-BF16 nor AMX): bf16 paths are emulated"


def paths_for(device: str) -> list[str]:
    """Names of the registered paths for ``device`` ("cpu" or "cuda"), available or not."""
    kind = torch.device(device).type
    return [n for n in EXECUTION_PATHS.names() if EXECUTION_PATHS.get(n).device == kind]


def select_default_path(
    device: str = "cpu",
    model: str | None = None,
    gate_results: dict | None = None,
    speed_order: list[str] | None = None,
    weights_sha256: str | None = None,
    native_bf16_cpu: bool | None = None,
    model_dir=None,
) -> str:
    """The fastest path for ``device`` that is available and allowed for ``model``.

    Allowed: an exact float32 path (:func:`is_exact`) unless a stored gate result says it failed; any
    other path only if the fidelity gate's stored result for ``model`` says it passed
    (``gate_results`` ``{path: {"passed": bool, ...}}``, read by :func:`models.fidelity.load_gate_results`
    when not given; with ``weights_sha256``, the checkpoint's, only a result measured on those weights
    counts). ``speed_order`` (fastest first) defaults to :data:`SPEED_ORDER` of the device kind.
    On a CPU without native bfloat16 (``native_bf16_cpu``, detected by :func:`native_bf16` when None)
    the bfloat16 CPU paths are skipped: emulated, they are slower than float32.
    Never returns a path that failed the gate or, unless exact, was never gated."""
    kind = torch.device(device).type
    if gate_results is None:
        from models.fidelity import load_gate_results

        gate_results = load_gate_results(model or "", weights_sha256=weights_sha256, model_dir=model_dir)
    if kind == "cpu" and native_bf16_cpu is None:
        native_bf16_cpu = native_bf16()[0]
    for name in speed_order or SPEED_ORDER.get(kind, []):
        if name not in EXECUTION_PATHS:
            continue
        path = EXECUTION_PATHS.get(name)
        if path.device != kind or not path.available()[0]:
            continue
        if kind == "cpu" and not native_bf16_cpu and compute_dtype_of(name) == torch.bfloat16:
            continue  # emulated bfloat16: slower than float32 here
        result = gate_results.get(name)
        if result is not None:
            if result.get("passed", False):
                return name
            continue  # failed the gate: never by default
        if is_exact(name):
            return name
    return REFERENCE_PATH.get(kind, "eager")


def path_for_card(name: str, card: Any, device: str = "cpu", model_dir=None) -> str:
    """The concrete path setting ``name`` means for the refiner of model card ``card`` (loaded from
    ``model_dir``, whose ``gate.json`` holds its gate): ``auto`` is :func:`select_default_path` by the
    card's name and the sha256 of the weights ``load_checkpoint`` loads (so only a gate measured on these
    weights counts); any other name must be registered."""
    if name == AUTO:
        from models.fidelity import card_weights_sha256

        return select_default_path(
            device, model=card.name, weights_sha256=card_weights_sha256(card), model_dir=model_dir
        )
    if name not in EXECUTION_PATHS:
        raise ValueError(f"unknown execution path {name!r}; known: {', '.join(EXECUTION_PATHS.names())} or {AUTO}")
    return name


def build_backend(
    name: str,
    module: nn.Module,
    device: str = "cpu",
    model: str | None = None,
    weights_sha256: str | None = None,
    model_dir=None,
    **options,
):
    """The backend of path ``name`` for the float32 ``module``; raises with the reason if it is
    unavailable. ``"auto"``: :func:`select_default_path` for ``device`` by the gate record of the model
    card name ``model`` or of the model directory ``model_dir`` (its ``gate.json``), for the weights'
    ``weights_sha256``; with neither, no record speaks for the module and only an exact path is chosen
    (a network's config carries no model name: :meth:`RefinementPipeline.from_pretrained` and
    :func:`path_for_card` know the card)."""
    if name == AUTO:
        if model is None and model_dir is None:
            log.info("execution path auto without a model name or directory: no gate record, exact paths only")
        name = select_default_path(str(device), model, weights_sha256=weights_sha256, model_dir=model_dir)
        log.info(
            "execution path auto -> %s (%s)", name, native_bf16()[1] if torch.device(device).type == "cpu" else device
        )
    path = EXECUTION_PATHS.get(name)
    kind = torch.device(device).type
    if path.device != kind:
        raise ValueError(f"execution path {name!r} runs on {path.device}, not on {device!r}")
    ok, why = path.available()
    if not ok:
        raise RuntimeError(f"execution path {name!r} is not available here: {why}")
    return path.build(module, device, **_accepted(path.build, options))


def _accepted(build: Callable, options: dict) -> dict:
    """The ``options`` a builder takes (all of them if it has ``**kwargs``): callers may pass options
    such as ``grid`` that only some paths use."""
    import inspect

    params = inspect.signature(build).parameters.values()
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params):
        return options
    names = {p.name for p in params}
    return {k: v for k, v in options.items() if k in names}
