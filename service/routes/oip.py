"""The Open Inference Protocol v2 (KServe / Triton), with the binary tensor data extension, so the
official Triton client (``tritonclient.http``) works against the service unchanged.

Models are the served refiners. Inputs (any subset that makes a request, batch ``B`` first):

- ``occupancy``: UINT8 ``[B, X*Y*Z/8]`` packed bits, or BOOL ``[B, X, Y, Z]``;
- ``scan``: FP32 ``[N, 4]`` or ``[1, N, 4]`` (one raw velodyne scan, voxelised server-side);
- ``base_labels``: UINT8 ``[B, X, Y, Z]`` train ids or UINT16 raw ids (a client base prediction).

Request parameters: ``base``, ``steps``, ``tta``, ``bev`` (``base``|``zero``), ``encoding`` (``train``|``raw``).
Outputs: ``labels`` and ``bev`` (UINT8 train ids or UINT16 raw ids), ``base_labels``, ``confidence``
(FP32). Errors are ``{"error": "..."}``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any, Awaitable, Callable

import numpy as np
from fastapi import APIRouter, Depends, Request
from fastapi.responses import Response

from models.outputs import LABEL_ENCODINGS, OUTPUTS, output_names
from service import codecs
from service.codecs import DecodedInput
from service.errors import BadInput, NotFound
from service.inference import BatchKey, InferenceResult, check_outputs, finish, resolve_key, run_inferences
from service.routes.deps import (
    State,
    json_array,
    json_bytes,
    json_response,
    label_model,
    off_loop,
    parse_json_object,
    read_body,
    refuse_simple_content_types,
    require_token,
)

router = APIRouter(prefix="/v2", tags=["open inference protocol v2"], dependencies=[Depends(require_token)])

HEADER_LENGTH = "Inference-Header-Content-Length"
_INFER_BODY = refuse_simple_content_types(f"application/json, or application/octet-stream with {HEADER_LENGTH}")
SERVER_NAME = "gssc-serve"
MODEL_VERSION = "1"
DATATYPES: dict[str, np.dtype] = {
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
INPUT_NAMES = ("occupancy", "scan", "base_labels")
_REQUEST_PARAMETERS = {"base", "steps", "tta", "bev", "encoding", "binary_data_output", "timeout"}
_PARAMETER_TYPES: dict[str, tuple[tuple[type, ...], str]] = {
    "base": ((str,), "a string"),
    "steps": ((int,), "an integer"),
    "tta": ((str,), "a string"),
    "bev": ((str,), "a string"),
    "encoding": ((str,), "a string"),
    "binary_data_output": ((bool,), "true or false"),
    "timeout": ((int, float), "a number"),
}
MAX_DIMS = 8  # the inputs are at most [B, X, Y, Z]
MAX_DIM = 2**31 - 1


def _server_version() -> str:
    try:
        from importlib.metadata import version

        return version("gssc-serve")
    except Exception:  # not installed as a distribution (source checkout)
        return "0.0.0"


@router.get("", summary="Server metadata")
async def server_metadata() -> dict:
    return {"name": SERVER_NAME, "version": _server_version(), "extensions": ["binary_tensor_data"]}


def _check_model(state, name: str, version: str | None) -> None:
    repository = state.repository_or_503()
    if name not in repository.refiner_names():
        raise NotFound(f"unknown model {name!r}; known models: {', '.join(repository.refiner_names())}")
    if version not in (None, "", MODEL_VERSION):
        raise NotFound(f"model {name!r} has no version {version!r}; known versions: {MODEL_VERSION}")


@router.get("/models/{name}", summary="Model metadata")
@router.get("/models/{name}/versions/{version}", summary="Model metadata (versioned)")
async def model_metadata(name: str, state: State, version: str | None = None) -> dict:
    _check_model(state, name, version)
    x, y, z = state.grid.shape
    return {
        "name": name,
        "versions": [MODEL_VERSION],
        "platform": "pytorch",
        "inputs": [
            {"name": "occupancy", "datatype": "UINT8", "shape": [-1, state.grid.packed_bytes]},
            {"name": "scan", "datatype": "FP32", "shape": [-1, 4]},
            {"name": "base_labels", "datatype": "UINT8", "shape": [-1, x, y, z]},
        ],
        "outputs": [OUTPUTS.get(n).metadata(state.grid.shape) for n in output_names()],
    }


# int64/uint64 fields of the configuration: numbers in Triton's JSON (proto3 JSON would quote them)
_CONFIG_INTEGERS = {"dims", "preferred_batch_size", "max_queue_delay_microseconds"}


def _triton_json(value, key: str = ""):
    if isinstance(value, dict):
        return {k: _triton_json(v, k) for k, v in value.items()}
    if isinstance(value, list):
        return [_triton_json(v, key) for v in value]
    return int(value) if key in _CONFIG_INTEGERS and isinstance(value, str) else value


@router.get("/models/{name}/config", summary="Model configuration (the Triton model configuration, JSON)")
@router.get(
    "/models/{name}/versions/{version}/config", summary="Model configuration (versioned)", include_in_schema=False
)
async def model_config(name: str, state: State, version: str | None = None) -> dict:
    """What ``tritonclient.http``'s ``get_model_config`` reads: the same ``ModelConfig`` the gRPC
    ``ModelConfig`` RPC answers (``service.grpc_server.model_config``), as Triton writes it in JSON."""
    from google.protobuf import json_format

    from service.grpc_server import model_config as triton_model_config

    config = triton_model_config(await model_metadata(name, state, version), state.settings)
    return _triton_json(json_format.MessageToDict(config, preserving_proto_field_name=True))


@router.get("/models/{name}/ready", summary="Model readiness")
@router.get("/models/{name}/versions/{version}/ready", summary="Model readiness (versioned)")
async def model_ready(name: str, state: State, version: str | None = None) -> dict:
    _check_model(state, name, version)
    return {"name": name, "ready": True}


# ---------------------------------------------------------------------------------------------
# Request decoding


def _split_body(body: bytes, header_length: str | None) -> tuple[dict, bytes]:
    if header_length is None:
        return parse_json_object(body, "inference request"), b""
    try:
        length = int(header_length)
    except ValueError:
        raise BadInput(f"{HEADER_LENGTH} {header_length!r} is not a number") from None
    if not 0 <= length <= len(body):
        raise BadInput(f"{HEADER_LENGTH} {length} does not fit in a body of {len(body)} bytes")
    return parse_json_object(body[:length], "inference request header"), body[length:]


def _tensor(spec: Any, binary: bytes, offset: int) -> tuple[str, np.ndarray, int]:
    """One input tensor spec -> (name, array, new binary offset)."""
    if not isinstance(spec, dict):
        raise BadInput("each input must be a JSON object with name, shape, datatype and data")
    name, shape, datatype = spec.get("name"), spec.get("shape"), spec.get("datatype")
    if not isinstance(name, str):
        raise BadInput("an input has no name (a string)")
    if (
        not isinstance(shape, list)
        or len(shape) > MAX_DIMS
        or not all(isinstance(d, int) and not isinstance(d, bool) and 0 <= d <= MAX_DIM for d in shape)
    ):
        raise BadInput(
            f"input {name!r}: shape must be a list of at most {MAX_DIMS} integers in 0..{MAX_DIM}, got {_short(shape)}"
        )
    if not isinstance(datatype, str) or datatype not in DATATYPES:
        raise BadInput(
            f"input {name!r}: unsupported datatype {_short(datatype)} (a string); known: {', '.join(DATATYPES)}"
        )
    dtype = DATATYPES[datatype]
    count = math.prod(shape)
    parameters = spec.get("parameters") or {}
    if not isinstance(parameters, dict):
        raise BadInput(f"input {name!r}: parameters must be an object")
    if "binary_data_size" in parameters:
        size = parameters["binary_data_size"]
        if not isinstance(size, int) or isinstance(size, bool) or size < 0:
            raise BadInput(f"input {name!r}: binary_data_size must be a non-negative integer")
        if offset + size > len(binary):
            raise BadInput(
                f"input {name!r}: binary data truncated: needs {size} bytes at offset {offset}, "
                f"the body holds {len(binary) - offset}"
            )
        if size != count * dtype.itemsize:
            raise BadInput(
                f"input {name!r}: binary_data_size {size} does not match shape {shape} of {datatype} "
                f"({count * dtype.itemsize} bytes)"
            )
        array = _reshape(name, np.frombuffer(binary[offset : offset + size], dtype=dtype), shape)
        return name, array, offset + size
    if "data" not in spec:
        raise BadInput(f"input {name!r}: no data (JSON 'data' or binary_data_size)")
    data = spec["data"]
    try:
        array = np.asarray(data)
    except ValueError:
        raise BadInput(f"input {name!r}: data is a ragged list") from None
    if array.dtype.kind not in "biuf" or array.size != count:
        raise BadInput(
            f"input {name!r}: data must hold {count} numbers for shape {shape}, got {array.size} "
            f"values of kind {array.dtype.kind!r}"
        )
    if dtype.kind in "ui" and array.dtype.kind == "f" and array.size:  # [] parses as float64: no numbers at all
        raise BadInput(f"input {name!r}: {datatype} data holds non-integer numbers")
    if dtype.kind in "ui" and array.size and (array.min() < np.iinfo(dtype).min or array.max() > np.iinfo(dtype).max):
        raise BadInput(f"input {name!r}: values out of range for {datatype}")
    return name, _reshape(name, array.astype(dtype), shape), offset


def _reshape(name: str, array: np.ndarray, shape: list[int]) -> np.ndarray:
    try:  # a shape with a zero may still name more elements than numpy can index
        return array.reshape(shape)
    except ValueError as exc:
        raise BadInput(f"input {name!r}: shape {shape} is not a valid array shape ({exc})") from None


def _short(value: Any, limit: int = 200) -> str:
    """``repr(value)`` cut to ``limit`` characters, for messages that quote client input."""
    text = repr(value)
    return text if len(text) <= limit else text[:limit] + f"... ({len(text):,} characters)"


def _frames(name: str, array: np.ndarray, per_frame: tuple[int, ...], what: str) -> list[np.ndarray]:
    """Split ``[B, *per_frame]`` (or ``[B, prod(per_frame)]``) into B frames."""
    size = int(np.prod(per_frame))
    if array.ndim >= 1 and array.shape[0] == 0:
        raise BadInput(f"input {name!r}: shape {list(array.shape)} is a batch of 0 frames; B must be at least 1")
    if array.ndim < 1 or array.size != array.shape[0] * size:
        raise BadInput(
            f"input {name!r}: shape {list(array.shape)} is not [B, {', '.join(map(str, per_frame))}] ({what})"
        )
    return [array[b].reshape(-1) for b in range(array.shape[0])]


def _decode_inputs(state, inputs: dict[str, tuple[str, np.ndarray]]) -> list[DecodedInput]:
    grid = state.grid
    frames: list[DecodedInput] | None = None
    if "scan" in inputs:
        datatype, array = inputs["scan"]
        if datatype != "FP32":
            raise BadInput(f"input 'scan' must be FP32 (x, y, z, remission), got {datatype}")
        points = (
            array.reshape(-1, 4)
            if array.ndim in (2, 3) and array.shape[-1] == 4 and (array.ndim == 2 or array.shape[0] == 1)
            else None
        )
        if points is None:
            raise BadInput(f"input 'scan': shape {list(array.shape)} is not [N, 4] or [1, N, 4]")
        points = codecs.decode_scan_points(np.ascontiguousarray(points).tobytes(), state.settings.max_scan_points)
        frames = [DecodedInput(occupancy=codecs.scan_to_occupancy(points, grid), scan=points)]
    if "occupancy" in inputs:
        if frames is not None:
            raise BadInput("send either 'occupancy' or 'scan', not both")
        datatype, array = inputs["occupancy"]
        if datatype == "UINT8":
            chunks = _frames("occupancy", array, (grid.packed_bytes,), "packed bits")
            frames = [DecodedInput(occupancy=codecs.decode_occupancy(c.tobytes(), grid, "packed")) for c in chunks]
        elif datatype == "BOOL":
            chunks = _frames("occupancy", array, grid.shape, "one bool a voxel")
            frames = [DecodedInput(occupancy=c.reshape(grid.shape).copy()) for c in chunks]
        else:
            raise BadInput(f"input 'occupancy' must be UINT8 (packed bits) or BOOL (per voxel), got {datatype}")
    if "base_labels" in inputs:
        datatype, array = inputs["base_labels"]
        dtypes = {"UINT8": "uint8", "UINT16": "uint16"}
        if datatype not in dtypes:
            raise BadInput(f"input 'base_labels' must be UINT8 (train ids) or UINT16 (raw ids), got {datatype}")
        chunks = _frames("base_labels", array, grid.shape, "voxel labels")
        labels = [
            codecs.decode_base_labels(
                np.ascontiguousarray(c).astype(DATATYPES[datatype]).tobytes(), grid, dtypes[datatype]
            )
            for c in chunks
        ]
        if frames is None:
            frames = [DecodedInput() for _ in labels]
        if len(frames) != len(labels):
            raise BadInput(f"{len(labels)} base predictions for {len(frames)} sweeps")
        for frame, lab in zip(frames, labels):
            frame.base_labels = lab
    if frames is None:
        raise BadInput(f"the request holds none of the inputs {', '.join(INPUT_NAMES)}")
    return frames


def _requested_outputs(header: dict) -> list[tuple[str, bool]]:
    default_binary = (header.get("parameters") or {}).get("binary_data_output", False)
    outputs = header.get("outputs")
    if outputs is None or outputs == []:  # none named: labels (parse_outputs' default)
        return [("labels", default_binary)]
    if not isinstance(outputs, list) or not all(
        isinstance(o, dict) and isinstance(o.get("name"), str) for o in outputs
    ):
        raise BadInput("outputs must be a list of objects with a name (a string)")
    names = codecs.parse_outputs([o["name"] for o in outputs])
    binary = {}
    for o in outputs:
        params = o.get("parameters")
        if params is None:
            params = {}
        if not isinstance(params, dict):
            raise BadInput(f"output {o['name']!r}: parameters must be a JSON object, got {type(params).__name__}")
        unknown = sorted(set(params) - {"binary_data"})
        if unknown:
            raise BadInput(f"output {o['name']!r}: unknown parameters {unknown}; known: ['binary_data']")
        flag = params.get("binary_data", default_binary)
        if not isinstance(flag, bool):
            raise BadInput(f"output {o['name']!r}: parameter binary_data must be true or false, got {_short(flag)}")
        binary[o["name"]] = flag
    return [(n, binary[n]) for n in names]


def _check_header(header: dict) -> dict:
    """The request's ``id`` and ``parameters`` checked before any work: types as the protocol and
    this service define them, 400 naming the field otherwise. Returns the parameters."""
    request_id = header.get("id")
    if request_id is not None:
        if not isinstance(request_id, str):
            raise BadInput(f"id must be a string, got {type(request_id).__name__}")
        try:
            request_id.encode("utf-8")
        except UnicodeEncodeError:
            raise BadInput(f"id {_short(request_id)} is not valid UTF-8 text (it holds a lone surrogate)") from None
    parameters = header.get("parameters")
    if parameters is None:
        parameters = {}
    if not isinstance(parameters, dict):
        raise BadInput(f"parameters must be a JSON object, got {type(parameters).__name__}")
    unknown = sorted(set(parameters) - _REQUEST_PARAMETERS)
    if unknown:
        raise BadInput(f"unknown request parameters {_short(unknown)}; known: {sorted(_REQUEST_PARAMETERS)}")
    for key, (types, what) in _PARAMETER_TYPES.items():
        value = parameters.get(key)
        if value is not None and (not isinstance(value, types) or (bool not in types and isinstance(value, bool))):
            raise BadInput(f"parameter {key} must be {what}, got {_short(value)}")
    encoding = parameters.get("encoding", "train")
    if encoding not in LABEL_ENCODINGS:
        raise BadInput(f"parameter encoding must be 'train' or 'raw', got {_short(encoding)}")
    return parameters


def _flat_parameters(meta: dict) -> dict:
    """Response parameters: scalars only, as the protocol asks."""
    params: dict[str, Any] = {k: meta[k] for k in ("model", "base", "steps", "tta", "batch_size")}
    for stage, seconds in meta["timings_s"].items():
        params[f"timing_{stage}_s"] = round(float(seconds), 6)
    if meta["end_to_end_fps"] is not None:
        params["end_to_end_fps"] = meta["end_to_end_fps"]
    for window, value in (meta["dw_vru_iou"] or {}).items():
        params[f"dw_vru_iou_{window}s"] = value
    return params


@dataclass
class PreparedInference:
    """A checked, decoded inference request: what to run and which outputs to answer. The HTTP route
    and the gRPC service (service.grpc_server) both build it from the protocol's request shape."""

    key: BatchKey
    frames: list[DecodedInput]
    outputs: list[tuple[str, bool]]  # (output name, as binary data)
    encoding: str  # "train" | "raw"


def prepare_inference(
    state, header: dict, binary: bytes, model: str, on_model: Callable[[str], None] | None = None
) -> PreparedInference:
    """Check an inference request (the protocol's JSON header, its binary tensor data) and decode its
    inputs for ``model``: 400 naming the field otherwise, 404/422 from the model and parameter checks;
    ``on_model`` learns the refiner as soon as it is resolved (before the inputs are decoded)."""
    parameters = _check_header(header)
    raw_inputs = header.get("inputs")
    if not isinstance(raw_inputs, list) or not raw_inputs:
        raise BadInput("inputs must be a non-empty list of tensors")
    inputs: dict[str, tuple[str, np.ndarray]] = {}
    offset = 0
    for spec in raw_inputs:
        input_name, array, offset = _tensor(spec, binary, offset)
        if input_name not in INPUT_NAMES:
            raise BadInput(f"unknown input {input_name!r}; known inputs: {', '.join(INPUT_NAMES)}")
        if input_name in inputs:
            raise BadInput(f"input {input_name!r} given twice")
        inputs[input_name] = (spec["datatype"], array)
    if offset != len(binary):
        raise BadInput(f"{len(binary) - offset} bytes of binary data belong to no input")
    requested = _requested_outputs(header)
    encoding = parameters.get("encoding", "train")
    key = resolve_key(
        state,
        model,
        parameters.get("base"),
        parameters.get("steps"),
        parameters.get("tta"),
        "base_labels" in inputs,
        parameters.get("bev"),
    )
    if on_model is not None:
        on_model(key.refiner)
    check_outputs(tuple(name for name, _ in requested), key)
    frames = _decode_inputs(state, inputs)
    if len(frames) > state.settings.queue_size:
        raise BadInput(
            f"{len(frames)} frames in one request exceed the queue size of {state.settings.queue_size}; split the batch"
        )
    return PreparedInference(key, frames, requested, encoding)


async def run_prepared(
    state,
    prepared: PreparedInference,
    decode_s: float,
    is_disconnected: Callable[[], Awaitable[bool]] | None,
    deadline_s: float | None = None,
) -> list[InferenceResult]:
    """Queue every frame of ``prepared`` and wait for the results, in order (``deadline_s``: the
    caller's own deadline, a gRPC call's, when sooner than ``request_deadline_s``)."""
    return await run_inferences(  # all frames or none
        state, prepared.key, prepared.frames, decode_s, is_disconnected, deadline_s
    )


def output_tensors(
    results: list[InferenceResult], prepared: PreparedInference
) -> list[tuple[str, str, np.ndarray, bool]]:
    """(name, datatype, array ``[B, ...]``, as binary) of every requested output
    (:mod:`models.outputs`); 422 for one the request cannot give (confidence without a refiner step)."""
    tensors = []
    for out_name, as_binary in prepared.outputs:
        array = np.stack([codecs.encode_output(out_name, r.output, prepared.encoding) for r in results])
        tensors.append((out_name, OUTPUTS.get(out_name).datatype(prepared.encoding), array, as_binary))
    return tensors


def _encode_outputs(results: list[InferenceResult], prepared) -> tuple[list[dict], list[bytes]]:
    """The response's output specs (JSON ``data`` lists or ``binary_data_size``) and binary chunks
    (runs in a worker thread: :func:`service.routes.deps.off_loop`)."""
    out_specs, chunks = [], []
    for out_name, datatype, array, as_binary in output_tensors(results, prepared):
        spec: dict[str, Any] = {"name": out_name, "datatype": datatype, "shape": list(array.shape)}
        if as_binary:
            data = np.ascontiguousarray(array).tobytes()
            spec["parameters"] = {"binary_data_size": len(data)}
            chunks.append(data)
        else:
            spec["data"] = json_array(array)  # chunked: the event loop gets the GIL between chunks
        out_specs.append(spec)
    return out_specs, chunks


def _decode_infer(request: Request, state, body: bytes, name: str) -> tuple[dict, PreparedInference]:
    """Worker-thread side of :func:`infer`: the request's JSON header and its prepared inference."""
    header, binary = _split_body(body, request.headers.get(HEADER_LENGTH))
    prepared = prepare_inference(state, header, binary, name, on_model=lambda model: label_model(request, model))
    return header, prepared


@router.post(
    "/models/{name}/infer",
    summary="Inference (JSON tensors or the binary tensor extension)",
    openapi_extra={
        "requestBody": {
            "content": {
                "application/json": {"schema": {"type": "object"}},
                "application/octet-stream": {"schema": {"type": "string", "format": "binary"}},
            },
            "required": True,
        }
    },
    dependencies=[_INFER_BODY],
)
@router.post(
    "/models/{name}/versions/{version}/infer",
    summary="Inference (versioned)",
    include_in_schema=False,
    dependencies=[_INFER_BODY],
)
async def infer(name: str, request: Request, state: State, version: str | None = None) -> Response:
    started = time.monotonic()
    _check_model(state, name, version)
    body, _ = await read_body(request, state)
    header, prepared = await off_loop(_decode_infer, request, state, body, name)  # parsing holds no event loop
    decode_s = time.monotonic() - started
    results = await run_prepared(state, prepared, decode_s, request.is_disconnected)

    encode_started = time.monotonic()
    out_specs, chunks = await off_loop(_encode_outputs, results, prepared)  # a JSON tensor can be 44 MB
    encode_s = time.monotonic() - encode_started
    meta, headers = finish(state, results[0], encode_s, started)
    response_header = {
        "model_name": name,
        "model_version": MODEL_VERSION,
        "outputs": out_specs,
        "parameters": _flat_parameters(meta),
    }
    if header.get("id") is not None:  # a string of valid UTF-8 (_check_header)
        response_header["id"] = header["id"]
    if not chunks:
        return await json_response(response_header, headers)
    head = await off_loop(json_bytes, response_header)  # JSON tensors may sit beside the binary ones
    headers[HEADER_LENGTH] = str(len(head))
    return Response(head + b"".join(chunks), media_type="application/octet-stream", headers=headers)
