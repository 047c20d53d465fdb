"""Choosing and building an execution path of the S2D2 denoiser.

The paths and their traits are declared once in :mod:`models.backends.declarations` (re-exported here:
``EXECUTION_PATHS``, ``ExecutionPath``, ``SPEED_ORDER``, ...); the backends that run them live in their
modules (:mod:`models.backends.torch_backend`, :mod:`models.backends.fast_backend`,
:mod:`models.backends.onnx_backend`, :mod:`models.backends.cuda_graph`), each plugging its pieces into
the one U-Net walk :func:`models.refiner.unet.unet_step`. This module turns a float32
:class:`models.refiner.S2D2Denoiser` into the backend of a path (:func:`build_backend`: a stateless
step, :mod:`models.backends.base`, with a ``.name``) and picks the default path (:func:`select_default_path`,
:func:`path_for_card`). The service reads the path from the setting ``GSSC_EXECUTION_PATH`` (``auto``),
the command line from ``--path`` / ``--paths``; both come here.

Every bfloat16 path guards oneDNN's stride-2 Conv3d bug (docs/method.md) by running such layers in
float32. A path that is not exact float32 arithmetic is chosen by default only after it passed the
fidelity gate (:mod:`models.fidelity`) for that model; :func:`select_default_path` reads the stored
gate results.
"""

from __future__ import annotations

import copy
import inspect
import logging
import os
import tempfile
from typing import Any, Callable

import torch
from torch import nn

from models.backends.cuda_graph import CudaGraphBackend
from models.backends.declarations import (
    AUTO,
    EXECUTION_PATH_SETTING,
    EXECUTION_PATHS,
    REFERENCE_PATH,
    SPEED_ORDER,
    ExecutionPath,
    compute_dtype_of,
    is_exact,
    paths_for,
)
from models.backends.fast_backend import FastBackend
from models.backends.onnx_backend import OnnxBackend, build_onnx
from models.backends.torch_backend import TorchBackend

log = logging.getLogger(__name__)

__all__ = [
    "AUTO",
    "BUILDERS",
    "EXECUTION_PATH_SETTING",
    "EXECUTION_PATHS",
    "REFERENCE_PATH",
    "SPEED_ORDER",
    "ExecutionPath",
    "build_backend",
    "compute_dtype_of",
    "is_exact",
    "native_bf16",
    "path_for_card",
    "paths_for",
    "select_default_path",
]


# ---------------------------------------------------------------------------------------------------
# building: one builder per backend family, ``build(path, module, device, **options) -> backend``


def _build_torch(path: ExecutionPath, module: nn.Module, device: str = "cpu", **_):
    """A :class:`TorchBackend` of ``path``; on another device than the CPU, a copy of ``module`` moves."""
    target = path.device if path.device != "cpu" else (device or "cpu")
    return TorchBackend(module if target == "cpu" else copy.deepcopy(module), target, path)


def _build_fast(path: ExecutionPath, module: nn.Module, device: str = "cpu", **_):
    return FastBackend(path, module, "cuda" if path.device == "cuda" else device)


def _build_cuda_graph(path: ExecutionPath, module: nn.Module, device: str = "cuda", **_):
    return CudaGraphBackend(path, module)


def _build_onnx(path: ExecutionPath, module: nn.Module, device: str = "cpu", **_):
    return build_onnx(module, device)


ORT_PROVIDERS = {
    "ort_cuda": ["CUDAExecutionProvider", "CPUExecutionProvider"],
    "ort_tensorrt": ["TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider"],
}


def _build_ort_gpu(path: ExecutionPath, module: nn.Module, device: str = "cuda", grid=None, onnx_path=None, **_):
    from models.checkpoints import export_onnx  # checkpoints imports the refiner; only this builder needs it

    if grid is None and onnx_path is None:
        raise ValueError(f"the {path.name} path needs grid=(X, Y, Z) to export at (or onnx_path=)")
    if onnx_path is None:
        onnx_path = os.path.join(tempfile.mkdtemp(prefix="gssc-onnx-"), "refiner_step.onnx")
        export_onnx(module, onnx_path, grid)
    backend = OnnxBackend(onnx_path, providers=ORT_PROVIDERS[path.name])
    backend.name = path.name
    return backend


BUILDERS: dict[str, Callable[..., Any]] = {
    "torch": _build_torch,
    "fast": _build_fast,
    "cuda_graph": _build_cuda_graph,
    "onnx": _build_onnx,
    "ort_gpu": _build_ort_gpu,
}


# ---------------------------------------------------------------------------------------------------
# selection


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
    build = BUILDERS[path.backend]
    return build(path, module, device, **_accepted(build, options))


def _accepted(build: Callable, options: dict) -> dict:
    """The ``options`` a builder takes (all of them if it has ``**kwargs``): callers may pass options
    such as ``grid`` that only some paths use."""
    params = inspect.signature(build).parameters.values()
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params):
        return options
    names = {p.name for p in params}
    return {k: v for k, v in options.items() if k in names}
