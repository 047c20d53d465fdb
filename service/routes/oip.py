"""The Open Inference Protocol v2 (KServe / Triton) over HTTP, with the binary tensor data extension,
so the official Triton client (``tritonclient.http``) works against the service unchanged: a thin
adapter from the protocol's JSON header and binary data to :class:`service.dataplane.InferRequest`
and back.

Models are the served refiners; their inputs are :mod:`service.inputs`' (any subset that makes a
request, batch ``B`` first), their outputs :mod:`models.outputs`'. Request parameters: ``base``,
``steps``, ``tta``, ``bev`` (``base``|``zero``), ``encoding`` (``train``|``raw``). Errors are
``{"error": "..."}``.

Triton's extensions beside inference (:data:`service.dataplane.EXTENSIONS`): the repository index
(``POST /v2/repository/index``), statistics (``GET /v2/models[/{name}[/versions/{v}]]/stats``; an
unknown model is 400, as Triton answers it there), logging (``GET``/``POST /v2/logging``). What the
protocol defines and the service does not offer (trace settings, shared memory, loading and unloading
models) answers 404 with a sentence naming it (:data:`service.dataplane.NOT_OFFERED`).
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
from fastapi import APIRouter, Depends, Request
from fastapi.responses import Response

from service.dataplane import (
    MODEL_VERSION,
    NOT_OFFERED,
    InferRequest,
    InferResponse,
    array_from_bytes,
    check_datatype,
    check_parameters,
    check_request_id,
    check_shape,
    requested_outputs,
    reshape,
    response_parameters,
    short,
)
from service.errors import BadInput, NotFound, UnsupportedMediaType
from service.routes.deps import (
    SIMPLE_CONTENT_TYPES,
    Plane,
    json_array,
    json_bytes,
    json_response,
    label_model,
    media_type,
    off_loop,
    parse_json_object,
    read_body,
    refuse_simple_content_types,
    require_token,
)

router = APIRouter(prefix="/v2", tags=["open inference protocol v2"], dependencies=[Depends(require_token)])

HEADER_LENGTH = "Inference-Header-Content-Length"
_INFER_BODY = refuse_simple_content_types(f"application/json, or application/octet-stream with {HEADER_LENGTH}")


@router.get("", summary="Server metadata")
async def server_metadata(plane: Plane) -> dict:
    return plane.server_metadata()


# ---------------------------------------------------------------------------------------------
# Triton's extensions: repository index, statistics, logging; what is not offered


async def _json_body(request: Request, plane, what: str) -> dict:
    """The body as a JSON object ({} when empty: ``tritonclient.http`` posts the index request without
    one, and its requests carry no ``Content-Type``); 415 for the types a browser posts from any page."""
    if media_type(request) in SIMPLE_CONTENT_TYPES:
        raise UnsupportedMediaType(
            f"Content-Type {media_type(request)} is not accepted on {request.url.path}; send JSON"
        )
    body, _ = await read_body(request, plane.state)
    return parse_json_object(body, what) if body.strip() else {}


@router.post("/repository/index", summary="Repository index (Triton's model_repository extension)")
async def repository_index(request: Request, plane: Plane) -> list[dict]:
    """Every model of the repository with its version and state (``READY``, ``UNAVAILABLE`` and the
    reason); body ``{"ready": true}``: only the ready ones."""
    body = await _json_body(request, plane, "repository index request")
    unknown = sorted(set(body) - {"ready", "repository_name"})
    if unknown:
        raise BadInput(f"unknown fields {unknown} in the repository index request; known: ['ready', 'repository_name']")
    ready = body.get("ready", False)
    if not isinstance(ready, bool):
        raise BadInput(f"ready must be true or false, got {short(ready)}")
    return plane.repository_index(ready, body.get("repository_name", ""))


@router.post("/repository/models/{name}/load", summary="Load a model (not offered)", include_in_schema=False)
@router.post("/repository/models/{name}/unload", summary="Unload a model (not offered)", include_in_schema=False)
async def model_control(name: str) -> None:
    raise NotFound(NOT_OFFERED["model_control"])


def _statistics(plane, name: str, version: str | None) -> dict:
    try:
        return {"model_stats": plane.model_statistics(name, version)}
    except NotFound as exc:  # Triton's statistics extension answers an unknown model with 400
        raise BadInput(exc.message) from None


@router.get("/models/stats", summary="Statistics of every model (Triton's statistics extension)")
async def all_model_statistics(plane: Plane) -> dict:
    """Triton's statistics of every served model: counts and cumulative nanoseconds of its requests
    and pipeline batches (:mod:`service.model_statistics`)."""
    return _statistics(plane, "", None)


@router.get("/models/{name}/stats", summary="Statistics of a model")
@router.get("/models/{name}/versions/{version}/stats", summary="Statistics of a model version")
async def model_statistics(name: str, plane: Plane, version: str | None = None) -> dict:
    return _statistics(plane, name, version)


@router.get("/logging", summary="Log settings (Triton's logging extension)")
async def log_settings(plane: Plane) -> dict:
    return plane.log_settings()


@router.post("/logging", summary="Update the log settings")
async def update_log_settings(request: Request, plane: Plane) -> dict:
    """Body: the settings to change (``log_info``, ``log_warning``, ``log_error``, ``log_verbose_level``,
    ``log_level``, ...); answers every setting after the change (:mod:`service.log_settings`)."""
    return plane.update_log_settings(await _json_body(request, plane, "log settings"))


@router.api_route("/trace/setting", methods=["GET", "POST"], include_in_schema=False)
@router.api_route("/models/{name}/trace/setting", methods=["GET", "POST"], include_in_schema=False)
async def trace_setting() -> None:
    raise NotFound(NOT_OFFERED["trace"])


@router.api_route("/systemsharedmemory/{rest:path}", methods=["GET", "POST"], include_in_schema=False)
async def system_shared_memory(rest: str) -> None:
    raise NotFound(NOT_OFFERED["system_shared_memory"])


@router.api_route("/cudasharedmemory/{rest:path}", methods=["GET", "POST"], include_in_schema=False)
async def cuda_shared_memory(rest: str) -> None:
    raise NotFound(NOT_OFFERED["cuda_shared_memory"])


@router.get("/models/{name}", summary="Model metadata")
@router.get("/models/{name}/versions/{version}", summary="Model metadata (versioned)")
async def model_metadata(name: str, plane: Plane, version: str | None = None) -> dict:
    return plane.model_metadata(name, version)


@router.get("/models/{name}/config", summary="Model configuration (the Triton model configuration, JSON)")
@router.get(
    "/models/{name}/versions/{version}/config", summary="Model configuration (versioned)", include_in_schema=False
)
async def model_config(name: str, plane: Plane, version: str | None = None) -> dict:
    """What ``tritonclient.http``'s ``get_model_config`` reads: the configuration the gRPC
    ``ModelConfig`` RPC answers too (:meth:`service.dataplane.DataPlane.model_config`)."""
    return plane.model_config(name, version)


@router.get("/models/{name}/ready", summary="Model readiness")
@router.get("/models/{name}/versions/{version}/ready", summary="Model readiness (versioned)")
async def model_ready(name: str, plane: Plane, version: str | None = None) -> dict:
    plane.check_model(name, version)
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


def _tensor(spec: Any, binary: memoryview, offset: int) -> tuple[str, str, np.ndarray, int]:
    """One input tensor of the JSON header -> (name, datatype, array, new binary offset)."""
    if not isinstance(spec, dict):
        raise BadInput("each input must be a JSON object with name, shape, datatype and data")
    name, shape, datatype = spec.get("name"), spec.get("shape"), spec.get("datatype")
    if not isinstance(name, str):
        raise BadInput("an input has no name (a string)")
    check_shape(name, shape)
    dtype = check_datatype(name, datatype)
    count = math.prod(shape)
    parameters = spec.get("parameters") or {}
    if not isinstance(parameters, dict):
        raise BadInput(f"input {name!r}: parameters must be an object")
    if "binary_data_size" in parameters:
        if "data" in spec:  # as gRPC refuses raw and typed contents at once (Triton refuses both ways)
            raise BadInput(f"input {name!r}: both JSON data and binary_data_size; send one of them")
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
        return name, datatype, array_from_bytes(name, datatype, shape, binary[offset : offset + size]), offset + size
    if "data" not in spec:
        raise BadInput(f"input {name!r}: no data (JSON 'data' or binary_data_size)")
    try:
        array = np.asarray(spec["data"])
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
    return name, datatype, reshape(name, array.astype(dtype), shape), offset


def _infer_request(plane, body: bytes, header_length: str | None, name: str, version: str | None) -> tuple:
    """The body (the protocol's JSON header and binary data) as (the core's request, output binary
    flags); 400 naming the field otherwise (worker-thread side of :func:`infer`)."""
    header, binary = _split_body(body, header_length)
    request_id = check_request_id(header.get("id"))
    parameters = check_parameters(header.get("parameters"))
    raw_inputs = header.get("inputs")
    if not isinstance(raw_inputs, list) or not raw_inputs:
        raise BadInput("inputs must be a non-empty list of tensors")
    tensors, offset, data = [], 0, memoryview(binary)
    for spec in raw_inputs:
        input_name, datatype, array, offset = _tensor(spec, data, offset)
        tensors.append((input_name, datatype, array))
    inputs = plane.tensor_inputs(tensors)
    if offset != len(binary):
        raise BadInput(f"{len(binary) - offset} bytes of binary data belong to no input")
    requested = requested_outputs(header.get("outputs"), parameters.get("binary_data_output", False))
    request = InferRequest(
        inputs,
        model=name,
        version=version,
        base=parameters.get("base"),
        steps=parameters.get("steps"),
        tta=parameters.get("tta"),
        bev=parameters.get("bev"),
        encoding=parameters.get("encoding", "train"),
        outputs=tuple(n for n, _ in requested),
        id=request_id,
    )
    return request, dict(requested)


def _encode_outputs(response: InferResponse, binary: dict[str, bool]) -> tuple[list[dict], list[bytes]]:
    """The response's output specs (JSON ``data`` lists or ``binary_data_size``) and binary chunks
    (runs in a worker thread: :func:`service.routes.deps.off_loop`)."""
    out_specs, chunks = [], []
    for out_name, datatype, array in response.tensors():
        spec: dict[str, Any] = {"name": out_name, "datatype": datatype, "shape": list(array.shape)}
        if binary[out_name]:
            data = np.ascontiguousarray(array).tobytes()
            spec["parameters"] = {"binary_data_size": len(data)}
            chunks.append(data)
        else:
            spec["data"] = json_array(array)  # chunked: the event loop gets the GIL between chunks
        out_specs.append(spec)
    return out_specs, chunks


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
async def infer(name: str, request: Request, plane: Plane, version: str | None = None) -> Response:
    started = time.monotonic()
    plane.check_model(name, version)
    body, _ = await read_body(request, plane.state)
    infer_request, binary_outputs = await off_loop(
        _infer_request, plane, body, request.headers.get(HEADER_LENGTH), name, version
    )
    infer_request.started = started
    response = await plane.infer(
        infer_request, on_model=lambda model: label_model(request, model), is_disconnected=request.is_disconnected
    )

    encode_started = time.monotonic()
    out_specs, chunks = await off_loop(_encode_outputs, response, binary_outputs)  # a JSON tensor can be 44 MB
    meta, headers = plane.finish(response, time.monotonic() - encode_started)
    response_header = {
        "model_name": name,
        "model_version": MODEL_VERSION,
        "outputs": out_specs,
        "parameters": response_parameters(meta),
    }
    if infer_request.id is not None:  # a string of valid UTF-8 (check_request_id)
        response_header["id"] = infer_request.id
    if not chunks:
        return await json_response(response_header, headers)
    head = await off_loop(json_bytes, response_header)  # JSON tensors may sit beside the binary ones
    headers[HEADER_LENGTH] = str(len(head))
    return Response(head + b"".join(chunks), media_type="application/octet-stream", headers=headers)
