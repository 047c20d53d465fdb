"""What a completion can return, defined once (the ``OUTPUTS`` registry).

Each output has a name, a shape rule (the grid ``[X, Y, Z]`` or the top-down map ``[X, Y]``), how its
values are typed (class labels, sent as uint8 train ids or uint16 raw ids by the request's
``encoding``, or a fixed dtype), whether it needs a refiner step, and how it is read from a
:class:`models.pipeline.PipelineOutput`. The REST parameters (``outputs=``), the inference protocol's
model metadata and tensors, the gRPC outputs and the client's decoding all come from here: a new
output is one :class:`OutputSpec` registered here (and, if it needs new data, a field the pipeline
fills).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from models.registry import Registry
from models.semkitti import TRAIN_TO_RAW

LABEL_ENCODINGS = ("train", "raw")  # uint8 train ids | uint16 raw ids
# The Open Inference Protocol's tensor datatypes (its REST/gRPC spec, "Tensor Data Types"; BYTES aside)
# and the little-endian numpy dtype of each: the client's encoders and decoders read them here.
OIP_DATATYPES: dict[str, np.dtype] = {
    "BOOL": np.dtype(bool),
    "UINT8": np.dtype("u1"),
    "UINT16": np.dtype("<u2"),
    "UINT32": np.dtype("<u4"),
    "UINT64": np.dtype("<u8"),
    "INT8": np.dtype("i1"),
    "INT16": np.dtype("<i2"),
    "INT32": np.dtype("<i4"),
    "INT64": np.dtype("<i8"),
    "FP16": np.dtype("<f2"),
    "FP32": np.dtype("<f4"),
    "FP64": np.dtype("<f8"),
}
# numpy dtype name -> the inference protocol's datatype
DATATYPE_OF = {dtype.name: name for name, dtype in OIP_DATATYPES.items()}


class OutputUnavailable(ValueError):
    """The output cannot be produced for this request (e.g. it needs a refiner step and steps = 0)."""


@dataclass(frozen=True)
class OutputSpec:
    """One output. ``rank`` "grid" (``[X, Y, Z]``) or "bev" (``[X, Y]``); ``labels``: class labels
    (their dtype follows the request's encoding), else ``dtype`` (a numpy dtype name) is what is sent;
    ``needs_steps``: only with ``steps >= 1``; ``read(output) -> array or None`` takes it from a
    :class:`~models.pipeline.PipelineOutput` (default: the attribute of the output's name)."""

    name: str
    description: str
    rank: str = "grid"
    labels: bool = True
    dtype: str = "uint8"
    needs_steps: bool = False
    read: Callable[[Any], np.ndarray | None] | None = None

    def __post_init__(self):
        if self.rank not in ("grid", "bev"):
            raise ValueError(f"output {self.name}: rank must be 'grid' or 'bev', got {self.rank!r}")
        if not self.labels and self.dtype not in DATATYPE_OF:
            raise ValueError(f"output {self.name}: dtype {self.dtype!r} is not one of {sorted(DATATYPE_OF)}")

    def shape(self, grid: tuple[int, int, int]) -> tuple[int, ...]:
        """The shape of one frame's array on ``grid``."""
        return tuple(grid) if self.rank == "grid" else tuple(grid[:2])

    def wire_dtype(self, encoding: str = "train") -> np.dtype:
        """The little-endian dtype the output is sent in."""
        if self.labels:
            check_encoding(encoding)
            return np.dtype(np.uint8) if encoding == "train" else np.dtype("<u2")
        return np.dtype(self.dtype).newbyteorder("<")

    def datatype(self, encoding: str = "train") -> str:
        """The inference protocol's datatype of the output."""
        return DATATYPE_OF[self.wire_dtype(encoding).name]

    def metadata(self, grid: tuple[int, int, int]) -> dict:
        """The output's entry in the inference protocol's model metadata (batch axis ``-1``; labels in
        the default train-id encoding)."""
        return {"name": self.name, "datatype": self.datatype(), "shape": [-1, *self.shape(grid)]}

    def encode(self, output: Any, encoding: str = "train") -> np.ndarray:
        """One frame's array as sent, read from the pipeline ``output``; :class:`OutputUnavailable`
        when the request cannot give it."""
        value = self.read(output) if self.read is not None else getattr(output, self.name, None)
        if value is None:
            if self.needs_steps:
                raise OutputUnavailable(f"{self.name} needs at least one refiner step (steps >= 1)")
            raise OutputUnavailable(f"{self.name} is not available for this request")
        if self.labels:
            return encode_labels(np.asarray(value), encoding)
        return np.ascontiguousarray(value, dtype=self.wire_dtype(encoding))


def check_encoding(encoding: str) -> None:
    if encoding not in LABEL_ENCODINGS:
        raise ValueError(f"unknown label encoding {encoding!r}; use one of {LABEL_ENCODINGS}")


def encode_labels(labels: np.ndarray, encoding: str) -> np.ndarray:
    """uint8 train ids -> the requested encoding: uint8 train ids or uint16 raw ids."""
    check_encoding(encoding)
    if encoding == "train":
        return np.ascontiguousarray(labels, dtype=np.uint8)
    return np.ascontiguousarray(TRAIN_TO_RAW[labels.astype(np.int64)], dtype="<u2")


OUTPUTS: Registry[OutputSpec] = Registry("output")
for _spec in (
    OutputSpec("labels", "the refined labels (the base's where steps = 0)"),
    OutputSpec("bev", "the top-down map: the top-most non-empty label of each column", rank="bev"),
    OutputSpec("base_labels", "the base prediction the refiner started from"),
    OutputSpec(
        "confidence", "the fused probability of each voxel's label", labels=False, dtype="float32", needs_steps=True
    ),
):
    OUTPUTS.register(_spec.name, _spec)


def output_names() -> tuple[str, ...]:
    """The registered outputs, in declaration order."""
    return tuple(OUTPUTS.in_order())
