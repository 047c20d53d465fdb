"""What every execution path's backend is: a stateless denoiser step.

``cond = backend.prepare(x_src, bev, lidar)`` computes, once per request view, everything its correction
steps share; ``backend.step(x_t, t, cond, first=...)`` runs one denoiser evaluation. The caller (the
pipeline) holds ``cond`` and knows whether a step is the first (``x_t`` is then ``x_src``, the one-hot
base); the backend keeps no per-request state, so threads may share it. Inputs are as
:class:`models.refiner.S2D2Denoiser` takes them; ``step`` returns float32 logits ``[B, K, X, Y, Z]``
on the backend's device.

A backend may also offer ``final_labels(x_t, t, cond, first=...) -> (labels, confidence)`` (``[B, X, Y,
Z]`` uint8 / int64 and float32, on the CPU): the argmax and the maximum of ``softmax(step(...))``, the
sampler's last step at temperature 1, computed without materialising the probabilities. The pipeline
uses it for a one-view request (no TTA) at temperature 1 that asks for no probabilities.
"""

from __future__ import annotations

import abc
from typing import Any, Protocol, runtime_checkable

import torch


@runtime_checkable
class DenoiserBackend(Protocol):
    name: str

    def prepare(self, x_src: torch.Tensor, bev: torch.Tensor, lidar: torch.Tensor) -> Any: ...

    def step(self, x_t: torch.Tensor, t: torch.Tensor, cond: Any, first: bool = False) -> torch.Tensor: ...


class StepBackend(abc.ABC):
    """Shared conveniences over ``prepare`` / ``step`` (subclasses define both and ``name``)."""

    name = "backend"
    config = None

    @abc.abstractmethod
    def prepare(self, x_src: torch.Tensor, bev: torch.Tensor, lidar: torch.Tensor) -> Any: ...

    @abc.abstractmethod
    def step(self, x_t: torch.Tensor, t: torch.Tensor, cond: Any, first: bool = False) -> torch.Tensor: ...

    def __call__(
        self, x_t: torch.Tensor, t: torch.Tensor, x_src: torch.Tensor, bev: torch.Tensor, lidar: torch.Tensor
    ) -> torch.Tensor:
        """One evaluation of a one-off request (the denoiser's ``forward`` signature)."""
        return self.step(x_t, t, self.prepare(x_src, bev, lidar), first=False)

    def first_step(self, x_src: torch.Tensor, t: torch.Tensor, bev: torch.Tensor, lidar: torch.Tensor) -> torch.Tensor:
        """The first correction step of a fresh request (``x_t = x_src``), as the pipeline runs it."""
        return self.step(x_src, t, self.prepare(x_src, bev, lidar), first=True)


class ForwardBackend(StepBackend):
    """A backend over a plain ``forward(x_t, t, x_src, bev, lidar) -> logits`` (a stand-in, a network
    without prepared conditioning): ``prepare`` keeps the request's tensors, ``step`` calls ``forward``."""

    @abc.abstractmethod
    def forward(
        self, x_t: torch.Tensor, t: torch.Tensor, x_src: torch.Tensor, bev: torch.Tensor, lidar: torch.Tensor
    ) -> torch.Tensor: ...

    def prepare(self, x_src, bev, lidar):
        return x_src, bev, lidar

    def step(self, x_t, t, cond, first: bool = False) -> torch.Tensor:
        return self.forward(x_t, t, *cond)
