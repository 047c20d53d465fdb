"""Execution paths of the bases (the ``BASE_PATHS`` registry), gated like the refiner's.

A base path turns a float32 base module (``forward(occupancy [B,1,X,Y,Z], scans) -> float32 logits``)
into a :class:`BaseRunner` with the same call. Paths:

- ``eager``: the module as it is, float32 (the reference);
- ``channels_last``: the module's 3D heads on channels-last activations (bases that offer
  ``use_channels_last``; float32, the same function up to summation order);
- ``compile``: ``torch.compile`` of the float32 module (static shapes: one graph per batch size);
- ``compile_freeze``: the same with inductor's freezing: the weights become constants of the graph,
  BatchNorm is folded into the preceding conv and the convolutions run as oneDNN-prepacked kernels
  with their ReLU / addition fused (float32, the same function up to summation order). Freezing
  applies only with autograd off and outside inference mode, so the call runs under ``no_grad`` with
  inference mode switched off; the FX graph cache is off for it (a frozen graph loaded from that cache
  ran at eager speed, 2.7-3.1 s against 1.55 s compiled afresh, LMSCNet at 256x256x32 on the EPYC);
- ``bf16_autocast``: CPU autocast to bfloat16 (convolutions and matmuls in bf16, logits back to float32);
- ``compile_bf16``: ``torch.compile`` under the same autocast.

``auto`` (:func:`select_base_path`) takes the fastest path that a gate record for the very weights
loaded measured and passed (:mod:`models.bases.gate`: >= 99.9 % label agreement and |ΔmIoU| <= 0.05 pp
against ``eager`` on real sweeps and synthetic scenes); with no record, ``eager``. A path named
explicitly (the setting ``base_execution_path``) is used as named.
"""

from __future__ import annotations

import copy
import logging
from dataclasses import dataclass
from typing import Any, Callable

import torch
from torch import nn

from models.labels import NO_LABEL, first_max_labels
from models.registry import Registry

log = logging.getLogger(__name__)

AUTO = "auto"
REFERENCE = "eager"


class _Labels(nn.Module):
    """``module``'s labels: :func:`first_max_labels` of its logits (compiled as one graph with it)."""

    def __init__(self, module: nn.Module):
        super().__init__()
        self.module = module

    def forward(self, occupancy: torch.Tensor, scans=None) -> torch.Tensor:
        logits = self.module(occupancy, scans)
        return first_max_labels(logits) if logits.shape[1] < NO_LABEL else logits.argmax(dim=1)


class BaseRunner:
    """A base on one execution path: ``runner(occupancy, scans=None) -> float32 logits``; every other
    attribute (``needs_scan``, ``config``, ...) is the module's. ``labels_call`` (optional, a path that
    compiles): the path's labels straight from its graph (:meth:`labels`)."""

    def __init__(
        self,
        module: nn.Module,
        path: str,
        call: Callable[..., torch.Tensor] | None = None,
        labels_call: Callable[..., torch.Tensor] | None = None,
    ):
        self.module, self.path = module, path
        self._call = module if call is None else call
        self._labels_call = labels_call

    def __call__(self, occupancy: torch.Tensor, scans=None) -> torch.Tensor:
        return self._call(occupancy, scans).float()

    def labels(self, occupancy: torch.Tensor, scans=None) -> torch.Tensor | None:
        """``[B, X, Y, Z]`` uint8 = ``argmax`` of the logits over classes, computed inside the path's
        compiled graph (one pass over the logits instead of their own argmax); None where the path has no
        such graph or the logits hold NaN (the caller then takes the logits)."""
        if self._labels_call is None:
            return None
        labels = self._labels_call(occupancy, scans)
        if labels.dtype == torch.uint8 and bool((labels == NO_LABEL).any()):
            return None
        return labels

    def eval(self) -> "BaseRunner":
        self.module.eval()
        return self

    def __getattr__(self, name: str) -> Any:  # only for what the runner itself does not have
        return getattr(self.__dict__["module"], name)


@dataclass(frozen=True)
class BasePath:
    """``build(module) -> callable(occupancy, scans)``. ``compiles``: a compilation per input shape on
    first use."""

    name: str
    build: Callable[[nn.Module], Callable[..., torch.Tensor]]
    description: str
    compiles: bool = False
    applies: Callable[[nn.Module], bool] = lambda module: True
    labels: Callable[[nn.Module], Callable[..., torch.Tensor]] | None = None  # its graph with the argmax
    bf16: bool = False  # computes in bfloat16: ``auto`` takes it only where the CPU has native bfloat16


def _autocast_bf16(call):
    def run(occupancy, scans=None):
        with torch.autocast("cpu", dtype=torch.bfloat16):
            return call(occupancy, scans)

    return run


def _compile_freeze(module: nn.Module):
    import torch._inductor.config as inductor_config

    compiled = torch.compile(module, dynamic=False)

    def run(occupancy, scans=None):
        with (
            torch.inference_mode(False),
            torch.no_grad(),
            inductor_config.patch(freezing=True, fx_graph_cache=False),
        ):
            return compiled(occupancy, scans)

    return run


def _compile_freeze_labels(module: nn.Module):
    """The frozen graph of ``module`` with its argmax (:class:`_Labels`), compiled on first use."""
    return _compile_freeze(_Labels(module))


def _channels_last(module: nn.Module):
    return copy.deepcopy(module).use_channels_last(True)


BASE_PATHS: Registry[BasePath] = Registry("base execution path")
BASE_PATHS.register("eager", BasePath("eager", lambda m: m, "float32, the reference"))
BASE_PATHS.register(
    "channels_last",
    BasePath(
        "channels_last",
        _channels_last,
        "float32, 3D heads on channels-last activations",
        applies=lambda m: hasattr(m, "use_channels_last"),
    ),
)
BASE_PATHS.register(
    "compile", BasePath("compile", lambda m: torch.compile(m, dynamic=False), "float32 torch.compile", compiles=True)
)
BASE_PATHS.register(
    "compile_freeze",
    BasePath(
        "compile_freeze",
        _compile_freeze,
        "float32 torch.compile with inductor freezing (BatchNorm folded, prepacked oneDNN convs)",
        compiles=True,
        labels=_compile_freeze_labels,
    ),
)
BASE_PATHS.register(
    "bf16_autocast",
    BasePath("bf16_autocast", lambda m: _autocast_bf16(m), "CPU autocast to bfloat16, float32 logits", bf16=True),
)
BASE_PATHS.register(
    "compile_bf16",
    BasePath(
        "compile_bf16",
        lambda m: _autocast_bf16(torch.compile(m, dynamic=False)),
        "torch.compile under CPU bfloat16 autocast",
        compiles=True,
        bf16=True,
    ),
)


def paths_for(module: nn.Module) -> list[str]:
    """The registered paths that apply to ``module`` (``channels_last`` needs ``use_channels_last``)."""
    return [name for name in BASE_PATHS.names() if BASE_PATHS.get(name).applies(module)]


def build_base_runner(name: str, module: nn.Module, device: str = "cpu") -> BaseRunner:
    """``module`` (float32, eval) on path ``name`` (a registered name, not ``auto``)."""
    if name not in BASE_PATHS:
        raise ValueError(f"unknown base execution path {name!r}; known: {', '.join(BASE_PATHS.names())} or {AUTO}")
    path = BASE_PATHS.get(name)
    if not path.applies(module):
        raise ValueError(f"base execution path {name!r} does not apply to {type(module).__name__}")
    if torch.device(device).type != "cpu" and name != REFERENCE:
        raise ValueError(f"base execution path {name!r} is a CPU path; on {device} bases run eager")
    module = module.eval()
    call = path.build(module)
    return BaseRunner(module, name, None if call is module else call, path.labels(module) if path.labels else None)


def select_base_path(gate: dict | None, available: list[str], native_bf16: bool | None = None) -> str:
    """``auto``: the fastest path the gate record (``{path: result}`` for these weights) measured and
    passed, among ``available``; ``eager`` without a record. A bfloat16 path only where this CPU computes
    bfloat16 natively (``native_bf16``, default :func:`models.backends.paths.native_bf16`): emulated, it
    is many times slower than float32, whatever its record measured on another machine."""
    if native_bf16 is None:
        from models.backends.paths import native_bf16 as detect

        native_bf16 = detect()[0]
    passed = {
        name: r
        for name, r in (gate or {}).items()
        if r.get("passed")
        and name in available
        and r.get("seconds")
        and (native_bf16 or not (name in BASE_PATHS and BASE_PATHS.get(name).bf16))
    }
    if not passed:
        return REFERENCE
    return min(passed, key=lambda name: passed[name]["seconds"])


def resolve_base_path(setting: str, module: nn.Module, gate: dict | None, device: str = "cpu") -> str:
    """The path the setting means for this base: a registered name is itself (``eager``: exact float32),
    ``auto`` is :func:`select_base_path` (always ``eager`` off the CPU)."""
    if setting == AUTO:
        return select_base_path(gate, paths_for(module)) if torch.device(device).type == "cpu" else REFERENCE
    if setting not in BASE_PATHS:
        raise ValueError(f"unknown base execution path {setting!r}; known: {', '.join(BASE_PATHS.names())} or {AUTO}")
    return setting
