"""The Open Inference Protocol v2 (KServe / Triton), with the binary tensor data extension, so the
official Triton client (``tritonclient.http``) works against the service unchanged.

Models are the served refiners. Inputs (any subset that makes a request, batch ``B`` first):

- ``occupancy``: UINT8 ``[B, X*Y*Z/8]`` packed bits, or BOOL ``[B, X, Y, Z]``;
- ``scan``: FP32 ``[N, 4]`` or ``[1, N, 4]`` (one raw velodyne scan, voxelised server-side);
- ``base_labels``: UINT8 ``[B, X, Y, Z]`` train ids or UINT16 raw ids (a client base prediction).

Request parameters: ``base``, ``steps``, ``tta``, ``encoding`` (``train``|``raw``).
Outputs: ``labels`` and ``bev`` (UINT8 train ids or UINT16 raw ids), ``base_labels``, ``confidence``
(FP32). Errors are ``{"error": "..."}``.
"""

from __future__ import annotations

import asyncio
import json
import math
import time
from typing import Any

import numpy as np
from fastapi import APIRouter, Depends, Request
from fastapi.responses import JSONResponse, Response

from service import codecs
from service.codecs import DecodedInput
from service.errors import BadInput, NotFound, UnprocessableInput
from service.inference import finish, resolve_key, run_inference
from service.routes.deps import State, label_model, parse_json_object, read_body, require_token

router = APIRouter(prefix="/v2", tags=["open inference protocol v2"], dependencies=[Depends(require_token)])

HEADER_LENGTH = "Inference-Header-Content-Length"
SERVER_NAME = "gssc-serve"
MODEL_VERSION = "1"
DATATYPES: dict[str, np.dtype] = {
    "BOOL": np.dtype(bool), "UINT8": np.dtype("u1"), "UINT16": np.dtype("<u2"), "UINT32": np.dtype("<u4"),
    "UINT64": np.dtype("<u8"), "INT8": np.dtype("i1"), "INT16": np.dtype("<i2"), "INT32": np.dtype("<i4"),
    "INT64": np.dtype("<i8"), "FP16": np.dtype("<f2"), "FP32": np.dtype("<f4"), "FP64": np.dtype("<f8"),
}
INPUT_NAMES = ("occupancy", "scan", "base_labels")
_REQUEST_PARAMETERS = {"base", "steps", "tta", "encoding", "binary_data_output", "timeout"}
_OUTPUT_DATATYPE = {"train": "UINT8", "raw": "UINT16"}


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
        "outputs": [
            {"name": "labels", "datatype": "UINT8", "shape": [-1, x, y, z]},
            {"name": "bev", "datatype": "UINT8", "shape": [-1, x, y]},
            {"name": "base_labels", "datatype": "UINT8", "shape": [-1, x, y, z]},
            {"name": "confidence", "datatype": "FP32", "shape": [-1, x, y, z]},
        ],
    }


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
        raise BadInput("an input has no name")
    if not isinstance(shape, list) or not all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape):
        raise BadInput(f"input {name!r}: shape must be a list of non-negative integers, got {shape!r}")
    if datatype not in DATATYPES:
        raise BadInput(f"input {name!r}: unsupported datatype {datatype!r}; known: {', '.join(DATATYPES)}")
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
            raise BadInput(f"input {name!r}: binary data truncated: needs {size} bytes at offset {offset}, "
                           f"the body holds {len(binary) - offset}")
        if size != count * dtype.itemsize:
            raise BadInput(f"input {name!r}: binary_data_size {size} does not match shape {shape} of {datatype} "
                           f"({count * dtype.itemsize} bytes)")
        array = np.frombuffer(binary[offset:offset + size], dtype=dtype).reshape(shape)
        return name, array, offset + size
    if "data" not in spec:
        raise BadInput(f"input {name!r}: no data (JSON 'data' or binary_data_size)")
    data = spec["data"]
    try:
        array = np.asarray(data)
    except ValueError:
        raise BadInput(f"input {name!r}: data is a ragged list") from None
    if array.dtype.kind not in "biuf" or array.size != count:
        raise BadInput(f"input {name!r}: data must hold {count} numbers for shape {shape}, got {array.size} "
                       f"values of kind {array.dtype.kind!r}")
    if dtype.kind in "ui" and array.dtype.kind == "f":
        raise BadInput(f"input {name!r}: {datatype} data holds non-integer numbers")
    if dtype.kind in "ui" and array.size and (array.min() < np.iinfo(dtype).min or array.max() > np.iinfo(dtype).max):
        raise BadInput(f"input {name!r}: values out of range for {datatype}")
    return name, array.astype(dtype).reshape(shape), offset


def _frames(name: str, array: np.ndarray, per_frame: tuple[int, ...], what: str) -> list[np.ndarray]:
    """Split ``[B, *per_frame]`` (or ``[B, prod(per_frame)]``) into B frames."""
    size = int(np.prod(per_frame))
    if array.ndim < 1 or array.shape[0] < 1 or array.size != array.shape[0] * size:
        raise BadInput(f"input {name!r}: shape {list(array.shape)} is not [B, {', '.join(map(str, per_frame))}] ({what})")
    return [array[b].reshape(-1) for b in range(array.shape[0])]


def _decode_inputs(state, inputs: dict[str, tuple[str, np.ndarray]]) -> list[DecodedInput]:
    grid = state.grid
    frames: list[DecodedInput] | None = None
    if "scan" in inputs:
        datatype, array = inputs["scan"]
        if datatype != "FP32":
            raise BadInput(f"input 'scan' must be FP32 (x, y, z, remission), got {datatype}")
        points = array.reshape(-1, 4) if array.ndim in (2, 3) and array.shape[-1] == 4 and (
            array.ndim == 2 or array.shape[0] == 1) else None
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
        labels = [codecs.decode_base_labels(np.ascontiguousarray(c).astype(DATATYPES[datatype]).tobytes(), grid,
                                            dtypes[datatype]) for c in chunks]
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
    default_binary = bool((header.get("parameters") or {}).get("binary_data_output", False))
    outputs = header.get("outputs")
    if outputs is None:
        return [("labels", default_binary)]
    if not isinstance(outputs, list) or not all(isinstance(o, dict) and isinstance(o.get("name"), str) for o in outputs):
        raise BadInput("outputs must be a list of objects with a name")
    names = codecs.parse_outputs([o["name"] for o in outputs])
    binary = {o["name"]: bool((o.get("parameters") or {}).get("binary_data", default_binary)) for o in outputs}
    return [(n, binary[n]) for n in names]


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


@router.post("/models/{name}/infer", summary="Inference (JSON tensors or the binary tensor extension)",
             openapi_extra={"requestBody": {"content": {"application/json": {"schema": {"type": "object"}},
                                                        "application/octet-stream": {"schema": {"type": "string", "format": "binary"}}},
                                            "required": True}})
@router.post("/models/{name}/versions/{version}/infer", summary="Inference (versioned)", include_in_schema=False)
async def infer(name: str, request: Request, state: State, version: str | None = None) -> Response:
    started = time.monotonic()
    _check_model(state, name, version)
    body, _ = await read_body(request, state)
    header, binary = _split_body(body, request.headers.get(HEADER_LENGTH))
    parameters = header.get("parameters") or {}
    if not isinstance(parameters, dict):
        raise BadInput("parameters must be a JSON object")
    unknown = sorted(set(parameters) - _REQUEST_PARAMETERS)
    if unknown:
        raise BadInput(f"unknown request parameters {unknown}; known: {sorted(_REQUEST_PARAMETERS)}")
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
    if encoding not in _OUTPUT_DATATYPE:
        raise BadInput(f"parameter encoding must be 'train' or 'raw', got {encoding!r}")
    steps = parameters.get("steps")
    if steps is not None and (not isinstance(steps, int) or isinstance(steps, bool)):
        raise BadInput(f"parameter steps must be an integer, got {steps!r}")
    key = resolve_key(state, name, parameters.get("base"), steps, parameters.get("tta"), "base_labels" in inputs)
    label_model(request, key.refiner)
    frames = _decode_inputs(state, inputs)
    if len(frames) > state.settings.queue_size:
        raise BadInput(f"{len(frames)} frames in one request exceed the queue size of {state.settings.queue_size}; "
                       "split the batch")
    decode_s = time.monotonic() - started
    results = await asyncio.gather(*(run_inference(state, key, f, decode_s, request.is_disconnected) for f in frames))

    encode_started = time.monotonic()
    out_specs, chunks = [], []
    for out_name, as_binary in requested:
        if out_name == "confidence":
            if any(r.output.confidence is None for r in results):
                raise UnprocessableInput("confidence needs at least one refiner step (steps >= 1)")
            array = np.stack([np.asarray(r.output.confidence, dtype="<f4") for r in results])
            datatype = "FP32"
        else:
            array = np.stack([codecs.encode_labels(np.asarray(getattr(r.output, out_name)), encoding) for r in results])
            datatype = _OUTPUT_DATATYPE[encoding]
        spec: dict[str, Any] = {"name": out_name, "datatype": datatype, "shape": list(array.shape)}
        if as_binary:
            data = np.ascontiguousarray(array).tobytes()
            spec["parameters"] = {"binary_data_size": len(data)}
            chunks.append(data)
        else:
            spec["data"] = array.reshape(-1).tolist()
        out_specs.append(spec)
    encode_s = time.monotonic() - encode_started
    meta, headers = finish(state, results[0], encode_s, started)
    response_header = {"model_name": name, "model_version": MODEL_VERSION, "outputs": out_specs,
                       "parameters": _flat_parameters(meta)}
    if isinstance(header.get("id"), str):
        response_header["id"] = header["id"]
    if not chunks:
        return JSONResponse(response_header, headers=headers)
    head = json.dumps(response_header).encode()
    headers[HEADER_LENGTH] = str(len(head))
    return Response(head + b"".join(chunks), media_type="application/octet-stream", headers=headers)
