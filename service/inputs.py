"""What a request may send, defined once (the ``INPUTS`` registry), as :mod:`models.outputs` defines
what it returns (Triton's model configuration declares inputs just as outputs).

Each input has a name (the Open Inference Protocol tensor, the ``/v1`` JSON field), the forms it may
travel in (a ``/v1`` ``dtype=`` name and/or a protocol datatype, one frame's shape on the grid, and
the decoding of one frame into :class:`service.DecodedInput` fields), whether it is batched
(``[B, *frame]``) or one frame, and the ``/v1`` ``input=`` name. ``/v1/complete`` (binary and
JSON), the inference protocol over HTTP and gRPC, the model metadata and the Triton model
configuration are all derived from here: a new input is one :class:`InputSpec` registered here.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Callable, NamedTuple

import numpy as np

from models.registry import Registry
from service import codecs
from service.codecs import DecodedInput, Grid
from service.errors import BadInput, UnprocessableInput

DECODED_FIELDS = tuple(f.name for f in dataclasses.fields(DecodedInput))
ANY = -1  # an axis of any length in a frame shape (a scan's points)


class Limits(NamedTuple):
    """What a frame's decoding needs beside its array: the grid and the request limits."""

    grid: Grid
    max_scan_points: int


@dataclass(frozen=True)
class InputForm:
    """One way of sending an input. ``dtype``: its ``/v1`` name (``dtype=``, the JSON ``<input>_dtype``;
    None: not offered there); ``datatype``: its inference-protocol datatype (None: not offered there);
    ``wire``: the numpy dtype of its bytes; ``frame(grid)``: one frame's shape (:data:`ANY` for an axis
    of any length); ``decode(array, limits)``: one frame's array, in that shape, to the
    :class:`~service.DecodedInput` fields it gives (``service.errors`` 4xx naming the problem)."""

    what: str
    wire: str
    frame: Callable[[Grid], tuple[int, ...]]
    decode: Callable[[np.ndarray, Limits], dict[str, np.ndarray]]
    dtype: str | None = None
    datatype: str | None = None

    @property
    def wire_dtype(self) -> np.dtype:
        return np.dtype(self.wire)

    def frame_shape(self, grid: Grid) -> tuple[int, ...]:
        return tuple(self.frame(grid))

    def frame_bytes(self, grid: Grid) -> int | None:
        """Bytes of one frame (None when an axis has any length)."""
        shape = self.frame_shape(grid)
        return None if ANY in shape else int(np.prod(shape)) * self.wire_dtype.itemsize


@dataclass(frozen=True)
class InputSpec:
    """One input. ``fills``: the :class:`~service.DecodedInput` fields it gives (two inputs
    that fill one field exclude each other); ``batched``: ``[B, *frame]``, else one frame with an
    optional leading axis of 1; ``v1_name``: its ``input=`` name and JSON dtype-field prefix on
    ``/v1`` (default: ``name``); ``followed_by``: an input whose first ``/v1`` form may follow this
    one's bytes in one ``/v1`` binary body (a base prediction and its sweep)."""

    name: str
    description: str
    forms: tuple[InputForm, ...]
    fills: tuple[str, ...]
    batched: bool = True
    v1_name: str = ""
    followed_by: str | None = None

    def __post_init__(self):
        unknown = sorted(set(self.fills) - set(DECODED_FIELDS))
        if not self.fills or unknown:
            raise ValueError(f"input {self.name}: fills must name fields of {DECODED_FIELDS}, got {self.fills}")
        if not any(f.datatype for f in self.forms) or not any(f.dtype for f in self.forms):
            raise ValueError(f"input {self.name}: needs a form with a protocol datatype and one with a /v1 dtype")

    @property
    def v1(self) -> str:
        return self.v1_name or self.name

    @property
    def dtype_field(self) -> str | None:
        """The ``/v1`` JSON field naming the form (None when the input has one ``/v1`` form)."""
        return f"{self.v1}_dtype" if len(self.v1_forms()) > 1 else None

    def v1_forms(self) -> tuple[InputForm, ...]:
        return tuple(f for f in self.forms if f.dtype)

    def tensor_forms(self) -> tuple[InputForm, ...]:
        return tuple(f for f in self.forms if f.datatype)

    def v1_form(self, dtype: str | None) -> InputForm:
        """The ``/v1`` form named ``dtype`` (None: the first); 400 naming the known ones otherwise."""
        forms = self.v1_forms()
        if dtype is None:
            return forms[0]
        for form in forms:
            if form.dtype == dtype:
                return form
        raise BadInput(
            f"{self.name} dtype {dtype!r} is not supported; use one of {[f'{f.dtype} ({f.what})' for f in forms]}"
        )

    def tensor_form(self, datatype: str) -> InputForm:
        """The protocol form of ``datatype``; 400 naming the accepted datatypes otherwise."""
        forms = self.tensor_forms()
        for form in forms:
            if form.datatype == datatype:
                return form
        accepted = " or ".join(f"{f.datatype} ({f.what})" for f in forms)
        raise BadInput(f"input {self.name!r} must be {accepted}, got {datatype}")

    def metadata(self, grid: Grid) -> dict:
        """The input's entry in the inference protocol's model metadata (its first protocol form;
        batch axis ``-1``)."""
        form = self.tensor_forms()[0]
        frame = list(form.frame_shape(grid))
        shape = [-1, *frame] if self.batched else frame
        return {"name": self.name, "datatype": form.datatype, "shape": shape}


# ---------------------------------------------------------------------------------------------
# The inputs of a completion


def _packed_occupancy(bits: np.ndarray, limits: Limits) -> dict:
    return {"occupancy": codecs.unpack_occupancy(bits, limits.grid)}


def _uint8_occupancy(values: np.ndarray, limits: Limits) -> dict:
    return {"occupancy": codecs.occupancy_from_uint8(values, limits.grid)}


def _bool_occupancy(values: np.ndarray, limits: Limits) -> dict:
    return {"occupancy": values.reshape(limits.grid.shape).copy()}


def _scan(points: np.ndarray, limits: Limits) -> dict:
    points = codecs.check_scan_points(points, limits.max_scan_points)
    return {"scan": points, "occupancy": codecs.scan_to_occupancy(points, limits.grid)}


def _train_ids(values: np.ndarray, limits: Limits) -> dict:
    return {"base_labels": codecs.train_ids_from_uint8(values, limits.grid)}


def _raw_ids(values: np.ndarray, limits: Limits) -> dict:
    return {"base_labels": codecs.train_ids_from_raw(values, limits.grid)}


def _packed(grid: Grid) -> tuple[int, ...]:
    return (grid.packed_bytes,)


def _voxels(grid: Grid) -> tuple[int, ...]:
    return tuple(grid.shape)


def _points(grid: Grid) -> tuple[int, ...]:
    return (ANY, 4)


INPUTS: Registry[InputSpec] = Registry("input")
for _spec in (
    InputSpec(
        "occupancy",
        "the sweep's occupancy: packed bits (1 a voxel, most significant bit first), or one value a voxel",
        (
            InputForm("packed bits", "u1", _packed, _packed_occupancy, dtype="packed", datatype="UINT8"),
            InputForm("one byte a voxel, 0 or 1", "u1", _voxels, _uint8_occupancy, dtype="uint8"),
            InputForm("one bool a voxel", "bool", _voxels, _bool_occupancy, datatype="BOOL"),
        ),
        fills=("occupancy",),
    ),
    InputSpec(
        "scan",
        "one raw velodyne scan (x, y, z, remission), voxelised server-side",
        (InputForm("x, y, z, remission", "<f4", _points, _scan, dtype="float32", datatype="FP32"),),
        fills=("scan", "occupancy"),
        batched=False,
    ),
    InputSpec(
        "base_labels",
        "a client base prediction: train ids 0..19, or raw SemanticKITTI ids",
        (
            InputForm("train ids", "u1", _voxels, _train_ids, dtype="uint8", datatype="UINT8"),
            InputForm("raw ids", "<u2", _voxels, _raw_ids, dtype="uint16", datatype="UINT16"),
        ),
        fills=("base_labels",),
        v1_name="base",
        followed_by="occupancy",
    ),
):
    INPUTS.register(_spec.name, _spec)


def input_names() -> tuple[str, ...]:
    """The registered inputs, in declaration order."""
    return tuple(INPUTS.in_order())


def v1_spec(kind: str) -> InputSpec:
    """The input a ``/v1`` ``input=`` names; 422 naming the known ones otherwise."""
    for name in input_names():
        if INPUTS.get(name).v1 == kind:
            return INPUTS.get(name)
    known = [INPUTS.get(n).v1 for n in input_names()]
    raise UnprocessableInput(f"input must be one of {known}, got {kind!r}")


# ---------------------------------------------------------------------------------------------
# Arrays to frames


@dataclass
class InferInput:
    """One input of a request, as sent: its spec, the form it came in, and its frames
    ``[B, *frame]`` (the wire dtype)."""

    spec: InputSpec
    form: InputForm
    frames: np.ndarray

    def decode(self, limits: Limits) -> list[dict[str, np.ndarray]]:
        return [self.form.decode(frame, limits) for frame in self.frames]


def _dims(shape) -> str:
    return ", ".join("N" if d == ANY else str(d) for d in shape)


def tensor_input(name: str, datatype: str, array: np.ndarray, grid: Grid) -> InferInput:
    """A protocol tensor (OIP over HTTP, gRPC), already of its datatype and shape, as an
    :class:`InferInput`: 400 for an unknown input, a datatype it does not take, a shape that is not
    ``[B, *frame]`` (or ``[B, prod(frame)]``), or a frame count of 0."""
    if name not in INPUTS:
        raise BadInput(f"unknown input {name!r}; known inputs: {', '.join(input_names())}")
    spec = INPUTS.get(name)
    form = spec.tensor_form(datatype)
    frame = form.frame_shape(grid)
    if not spec.batched:  # one frame: [*frame] or [1, *frame]
        ok = array.ndim in (len(frame), len(frame) + 1) and (array.ndim == len(frame) or array.shape[0] == 1)
        body = array.reshape(array.shape[-len(frame) :]) if ok else None
        ok = ok and all(d == ANY or d == n for d, n in zip(frame, body.shape))
        if not ok:
            raise BadInput(f"input {name!r}: shape {list(array.shape)} is not [{_dims(frame)}] or [1, {_dims(frame)}]")
        return InferInput(spec, form, np.ascontiguousarray(body)[None])
    size = int(np.prod(frame))
    if array.ndim >= 1 and array.shape[0] == 0:
        raise BadInput(f"input {name!r}: shape {list(array.shape)} is a batch of 0 frames; B must be at least 1")
    if array.ndim < 1 or array.size != array.shape[0] * size:
        raise BadInput(f"input {name!r}: shape {list(array.shape)} is not [B, {_dims(frame)}] ({form.what})")
    return InferInput(spec, form, array.reshape(array.shape[0], *frame))


def bytes_input(spec: InputSpec, form: InputForm, data: bytes | memoryview, grid: Grid) -> InferInput:
    """One frame of ``spec`` in ``form`` as raw bytes (a ``/v1`` body or base64 field): 400 when its
    size is not one frame's (naming the expected size)."""
    what = f"{spec.name} ({form.what}, {grid.shape})"
    itemsize = form.wire_dtype.itemsize
    expected = form.frame_bytes(grid)
    if expected is None:  # an axis of any length: whole rows
        row = int(np.prod([d for d in form.frame_shape(grid) if d != ANY])) * itemsize
        if len(data) == 0:
            raise BadInput(f"{spec.name}: empty body; expected {form.dtype} [{_dims(form.frame_shape(grid))}]")
        if len(data) % row:
            raise BadInput(f"{spec.name}: body truncated: {len(data):,} bytes is not a multiple of {row} ({form.what})")
        shape = tuple(len(data) // row if d == ANY else d for d in form.frame_shape(grid))
    else:
        codecs.check_size(data, expected, what)
        shape = form.frame_shape(grid)
    array = np.frombuffer(data, dtype=form.wire_dtype).reshape(shape)
    return InferInput(spec, form, array[None])


def v1_binary_inputs(body: bytes, kind: str, dtype: str | None, grid: Grid) -> list[InferInput]:
    """A ``/v1/complete`` binary body: the input named by ``input=`` (``kind``) in its ``dtype``,
    optionally followed by its ``followed_by`` input (a base prediction and its packed sweep)."""
    spec = v1_spec(kind)
    form = spec.v1_form(dtype)
    if spec.followed_by is not None and form.frame_bytes(grid) is not None:
        follower = INPUTS.get(spec.followed_by)
        follower_form = follower.v1_forms()[0]
        own, extra = form.frame_bytes(grid), follower_form.frame_bytes(grid)
        if extra is not None and len(body) == own + extra:
            return [
                bytes_input(spec, form, memoryview(body)[:own], grid),
                bytes_input(follower, follower_form, memoryview(body)[own:], grid),
            ]
        if len(body) > own:
            raise BadInput(
                f"{spec.name} ({form.dtype}): wrong size: got {len(body):,} bytes, expected {own:,} "
                f"({spec.name} only) or {own + (extra or 0):,} ({spec.name} + {follower.name} {follower_form.what})"
            )
    return [bytes_input(spec, form, body, grid)]


def frames_of(inputs: list[InferInput], limits: Limits) -> list[DecodedInput]:
    """Decode every frame of every input and join them frame by frame: 400 for two inputs that fill
    one field, frame counts that differ, or no input at all."""
    if not inputs:
        raise BadInput(f"the request holds none of the inputs {', '.join(input_names())}")
    filled: dict[str, str] = {}
    for given in inputs:
        for field in given.spec.fills:
            if field in filled and filled[field] != given.spec.name:
                raise BadInput(f"send either {filled[field]!r} or {given.spec.name!r}, not both")
            filled.setdefault(field, given.spec.name)
    counts = {given.spec.name: len(given.frames) for given in inputs}
    if len(set(counts.values())) > 1:
        raise BadInput(
            "the inputs hold different numbers of frames: "
            + ", ".join(f"{name} {count}" for name, count in counts.items())
        )
    frames = [DecodedInput() for _ in range(next(iter(counts.values())))]
    for given in inputs:
        for frame, fields in zip(frames, given.decode(limits)):
            for field, value in fields.items():
                setattr(frame, field, value)
    return frames


def fills_base_labels(inputs: list[InferInput]) -> bool:
    """Whether the request sends its own base prediction (the ``client`` base)."""
    return any("base_labels" in given.spec.fills for given in inputs)
