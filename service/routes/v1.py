"""The REST API: ``POST /v1/complete`` (binary in and out, or JSON), ``GET /v1/models``,
``POST /v1/evaluate``.

Binary ``/v1/complete``: the body is one input (``input=occupancy|scan|base``, see
``service.codecs``); the answer body is the requested outputs concatenated in the order named by
the ``X-GSSC-Outputs`` header (``name:dtype:XxYxZ`` entries), labels first by default.
JSON ``/v1/complete`` (``Content-Type: application/json``): inputs as base64 fields, outputs as
base64 fields with dtype and shape. Timings, the end-to-end rate and the DW-VRU-IoU estimate come
in the JSON body and, for both, in response headers (``Server-Timing``, ``X-GSSC-*``).
"""

from __future__ import annotations

import time
from typing import Annotated, Literal

import numpy as np
from fastapi import APIRouter, Depends, Query, Request
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from models.metrics import SSCConfusion, dw_iou, dw_vru_iou
from models.outputs import encode_labels
from models.semkitti import CLASS_NAMES, VRU_CLASSES
from models.tta import TTA_MODES
from service import codecs
from service.codecs import DecodedInput
from service.errors import BadInput, UnprocessableInput
from service.inference import check_outputs, finish, resolve_key, run_inference
from service.repository import card_summary
from service.routes.deps import (
    State,
    json_response,
    label_model,
    media_type,
    off_loop,
    parse_json_object,
    read_body,
    refuse_simple_content_types,
    reject_unknown_query,
    require_token,
)
from service.telemetry import DW_WINDOWS_S, window_label

# unknown query parameters are 400 (a typo such as ?step=100 must not silently run the default)
router = APIRouter(prefix="/v1", tags=["v1"], dependencies=[Depends(require_token), Depends(reject_unknown_query)])

BINARY = "application/octet-stream"


class CompleteJSONRequest(BaseModel):
    """The JSON variant of ``/v1/complete``: base64 inputs; parameters as in the query."""

    model_config = ConfigDict(extra="forbid", protected_namespaces=())

    occupancy: str | None = Field(None, description="base64 of the packed sweep occupancy (X*Y*Z/8 bytes)")
    occupancy_dtype: Literal["packed", "uint8"] = "packed"
    scan: str | None = Field(None, description="base64 of a float32 N x 4 velodyne scan (voxelised server-side)")
    base_labels: str | None = Field(None, description="base64 of a base prediction")
    base_dtype: Literal["uint16", "uint8"] = Field("uint8", description="uint16 raw ids or uint8 train ids")
    model: str | None = None
    base: str | None = None
    steps: int | None = Field(None, ge=0, le=100)
    tta: Literal[TTA_MODES] | None = None
    bev: Literal["base", "zero"] | None = None
    outputs: list[str] | None = None
    encoding: Literal["train", "raw"] | None = None


class EvaluateRequest(CompleteJSONRequest):
    """``/v1/evaluate``: a completion request plus its ground truth."""

    target: str = Field(..., description="base64 of the ground-truth voxel labels, uint16 raw ids (a .label file)")
    invalid: str | None = Field(None, description="base64 of the packed .invalid mask (X*Y*Z/8 bytes)")


_BINARY_BODY = {
    "content": {
        BINARY: {"schema": {"type": "string", "format": "binary"}},
        "application/json": {"schema": CompleteJSONRequest.model_json_schema()},
    },
    "required": True,
}


def _params(model, base, steps, tta, outputs, encoding, bev=None):
    return {
        "model": model,
        "base": base,
        "steps": steps,
        "tta": tta,
        "outputs": outputs,
        "encoding": encoding,
        "bev": bev,
    }


def _decode_json_inputs(req: CompleteJSONRequest, grid: codecs.Grid, max_points: int) -> DecodedInput:
    decoded = DecodedInput()
    if req.scan is not None:
        points = codecs.decode_scan_points(codecs.b64decode(req.scan, "scan"), max_points)
        decoded.scan = points
        decoded.occupancy = codecs.scan_to_occupancy(points, grid)
    if req.occupancy is not None:
        if req.scan is not None:
            raise BadInput("send either occupancy or scan, not both")
        decoded.occupancy = codecs.decode_occupancy(
            codecs.b64decode(req.occupancy, "occupancy"), grid, req.occupancy_dtype
        )
    if req.base_labels is not None:
        decoded.base_labels = codecs.decode_base_labels(
            codecs.b64decode(req.base_labels, "base_labels"), grid, req.base_dtype
        )
    if decoded.occupancy is None and decoded.base_labels is None:
        raise BadInput("the request holds no input: send occupancy, scan or base_labels")
    return decoded


def _validate(model_cls, data: dict):
    try:
        return model_cls.model_validate(data)
    except ValidationError as exc:
        problems = "; ".join(f"{'.'.join(str(p) for p in e['loc']) or 'body'}: {e['msg']}" for e in exc.errors())
        raise UnprocessableInput(f"invalid request: {problems}") from None


def _output_arrays(output, names: tuple[str, ...], encoding: str) -> list[tuple[str, np.ndarray]]:
    """(name, array) of each requested output (:mod:`models.outputs`), in request order."""
    return [(name, codecs.encode_output(name, output, encoding)) for name in names]


def _json_outputs(arrays: list[tuple[str, np.ndarray]]) -> dict[str, dict]:
    return {
        name: {"dtype": str(arr.dtype), "shape": list(arr.shape), "data": codecs.b64encode(arr.tobytes())}
        for name, arr in arrays
    }


async def _complete(
    request: Request, state, body: bytes, started: float, query: dict, binary_kind: str | None, binary_dtype: str | None
) -> tuple:
    """Decode, run and return (result, output names, encoding, is_json). The decode stage runs from
    ``started`` (the request's arrival: reading the body included) to the hand-over to the batcher;
    it runs in a worker thread (:func:`off_loop`), so no body holds the event loop while it is parsed."""
    key, decoded, outputs, encoding, is_json = await off_loop(
        _decode_complete, request, state, body, query, binary_kind, binary_dtype
    )
    decode_s = time.monotonic() - started
    result = await run_inference(state, key, decoded, decode_s, request.is_disconnected)
    return result, outputs, encoding, is_json


def _decode_complete(
    request: Request, state, body: bytes, query: dict, binary_kind: str | None, binary_dtype: str | None
) -> tuple:
    """Worker-thread side of :func:`_complete`: (batch key, decoded input, output names, encoding, is_json)."""
    is_json = media_type(request) == "application/json"
    if is_json:
        req = _validate(CompleteJSONRequest, parse_json_object(body, "/v1/complete"))
        params = {k: (getattr(req, k) if getattr(req, k) is not None else v) for k, v in query.items()}
    else:
        params, req = dict(query), None
    outputs = codecs.parse_outputs(params["outputs"])
    encoding = params["encoding"] or "train"
    grid = state.grid
    if req is not None:
        # names first: an unknown model is a 404 before any decoding work
        key = resolve_key(
            state,
            params["model"],
            params["base"],
            params["steps"],
            params["tta"],
            req.base_labels is not None,
            params["bev"],
        )
        label_model(request, key.refiner)
        decoded = _decode_json_inputs(req, grid, state.settings.max_scan_points)
    else:
        key = resolve_key(
            state, params["model"], params["base"], params["steps"], params["tta"], binary_kind == "base", params["bev"]
        )
        label_model(request, key.refiner)
        decoded = codecs.decode_binary_input(
            body, grid, binary_kind or "occupancy", binary_dtype, state.settings.max_scan_points
        )
    check_outputs(outputs, key)
    return key, decoded, outputs, encoding, is_json


@router.post(
    "/complete",
    openapi_extra={"requestBody": _BINARY_BODY},
    dependencies=[refuse_simple_content_types(f"{BINARY} or application/json")],
    summary="Complete one sweep: dense labels (+ BEV, confidence), binary or JSON",
    responses={200: {"content": {BINARY: {}, "application/json": {}}}},
)
async def complete(
    request: Request,
    state: State,
    model: Annotated[
        str | None, Query(description="refiner name (GET /v1/models); default from deployment.json")
    ] = None,
    base: Annotated[str | None, Query(description="base name, or 'client' with a base prediction in the body")] = None,
    steps: Annotated[int | None, Query(ge=0, le=100, description="refiner steps N (0 = base only)")] = None,
    tta: Annotated[Literal[TTA_MODES] | None, Query(description="test-time augmentation")] = None,
    bev: Annotated[
        Literal["base", "zero"] | None,
        Query(
            description="the refiner's BEV condition: base (derived from the base, the default) or zero (all zeros, as "
            "the official no-TTA script conditions)"
        ),
    ] = None,
    outputs: Annotated[str | None, Query(description="comma-separated: labels, bev, confidence, base_labels")] = None,
    encoding: Annotated[
        Literal["train", "raw"] | None, Query(description="labels as uint8 train ids or uint16 raw ids")
    ] = None,
    input: Annotated[
        Literal["occupancy", "scan", "base"], Query(description="what the binary body holds")
    ] = "occupancy",
    dtype: Annotated[
        str | None, Query(description="occupancy: packed|uint8; scan: float32; base: uint16|uint8")
    ] = None,
) -> Response:
    started = time.monotonic()
    body, _ = await read_body(request, state)
    result, names, encoding, is_json = await _complete(
        request, state, body, started, _params(model, base, steps, tta, outputs, encoding, bev), input, dtype
    )
    encode_started = time.monotonic()
    arrays = _output_arrays(result.output, names, encoding)
    if is_json:
        payload = await off_loop(_json_outputs, arrays)  # base64 of every output, in a worker thread
        encode_s = time.monotonic() - encode_started
        meta, headers = finish(state, result, encode_s, started)
        return await json_response({**meta, "encoding": encoding, "outputs": payload}, headers)
    data = b"".join(arr.tobytes() for _, arr in arrays)
    data, content_encoding = await off_loop(codecs.encode_content, data, request.headers.get("accept-encoding"))
    encode_s = time.monotonic() - encode_started
    meta, headers = finish(state, result, encode_s, started)
    headers["X-GSSC-Outputs"] = ",".join(f"{n}:{a.dtype.name}:{'x'.join(map(str, a.shape))}" for n, a in arrays)
    if content_encoding:
        headers["Content-Encoding"] = content_encoding
    return Response(data, media_type=BINARY, headers=headers)


def _model_link(path: str, method: str, field: str, description: str) -> dict:
    """An OpenAPI link from this listing to the OIP operation ``method path`` for the model it names in ``field``."""
    return {
        "operationRef": "#/paths/" + path.replace("~", "~0").replace("/", "~1") + "/" + method,
        "parameters": {"name": f"$response.body#/{field}"},
        "description": description,
    }


# The listing names the models the OIP routes take: links say so (API docs, schemathesis' stateful runs).
MODELS_RESPONSE = {
    200: {
        "description": "The default base and refiner, the grid, and each served model's card summary",
        "content": {
            "application/json": {
                "schema": {
                    "type": "object",
                    "required": ["default_refiner", "default_base", "grid", "models"],
                    "properties": {
                        "default_refiner": {"type": "string"},
                        "default_base": {"type": "string"},
                        "grid": {"type": "array", "items": {"type": "integer"}, "minItems": 3, "maxItems": 3},
                        "models": {"type": "array", "items": {"type": "object"}},
                    },
                }
            }
        },
        "links": {
            "DefaultRefinerMetadata": _model_link(
                "/v2/models/{name}", "get", "default_refiner", "OIP metadata of the default refiner"
            ),
            "DefaultBaseMetadata": _model_link(
                "/v2/models/{name}", "get", "default_base", "OIP metadata of the default base"
            ),
            "DefaultRefinerConfig": _model_link(
                "/v2/models/{name}/config", "get", "default_refiner", "its model configuration"
            ),
            "DefaultRefinerReady": _model_link("/v2/models/{name}/ready", "get", "default_refiner", "its readiness"),
            "InferWithDefaultRefiner": _model_link(
                "/v2/models/{name}/infer", "post", "default_refiner", "inference with it"
            ),
        },
    }
}


@router.get("/models", summary="The served models and their cards", responses=MODELS_RESPONSE)
async def list_models(state: State) -> dict:
    repository = state.repository_or_503()
    defaults = {repository.default_base, repository.default_refiner}
    return {
        "default_refiner": repository.default_refiner,
        "default_base": repository.default_base,
        "grid": list(state.grid.shape),
        "models": [
            card_summary(m, m.name in defaults, repository.execution_path_of(m.name))
            for _, m in sorted(repository.models.items())
        ],
    }


def _decode_evaluate(request: Request, state, body: bytes) -> tuple:
    """Worker-thread side of :func:`evaluate`: (batch key, decoded input, target raw ids, invalid mask)."""
    req = _validate(EvaluateRequest, parse_json_object(body, "/v1/evaluate"))
    grid = state.grid
    target_bytes = codecs.b64decode(req.target, "target")
    expected = grid.num_voxels * 2
    if len(target_bytes) != expected:
        raise BadInput(f"target: expected {expected:,} bytes of uint16 raw ids, got {len(target_bytes):,}")
    target = np.frombuffer(target_bytes, dtype="<u2").reshape(grid.shape)
    invalid = None
    if req.invalid is not None:
        invalid = codecs.decode_occupancy(codecs.b64decode(req.invalid, "invalid"), grid, "packed")
    key = resolve_key(state, req.model, req.base, req.steps, req.tta, req.base_labels is not None, req.bev)
    label_model(request, key.refiner)
    return key, _decode_json_inputs(req, grid, state.settings.max_scan_points), target, invalid


@router.post(
    "/evaluate",
    summary="Complete one sweep and score it against its ground truth",
    dependencies=[refuse_simple_content_types("application/json")],
    openapi_extra={
        "requestBody": {
            "content": {"application/json": {"schema": EvaluateRequest.model_json_schema()}},
            "required": True,
        }
    },
)
async def evaluate(request: Request, state: State) -> JSONResponse:
    """Per-frame IoU, mIoU, completion IoU and DW-IoU (docs/method.md, "Official scoring", "Metrics
    (DW-IoU)") of the refined labels. Scores are percent; DW values use the measured end-to-end rate."""
    started = time.monotonic()
    body, _ = await read_body(request, state)
    key, decoded, target, invalid = await off_loop(_decode_evaluate, request, state, body)
    decode_s = time.monotonic() - started
    result = await run_inference(state, key, decoded, decode_s, request.is_disconnected)
    encode_started = time.monotonic()
    confusion = SSCConfusion()
    prediction_raw = encode_labels(np.asarray(result.output.labels), "raw")
    try:
        confusion.add_raw(prediction_raw, target, invalid, source="target")
    except ValueError as exc:  # FormatError: a target that the official semantics cannot score
        raise BadInput(str(exc)) from None
    scores = confusion.compute()
    meta, headers = finish(state, result, time.monotonic() - encode_started, started)
    rate = meta["end_to_end_fps"]
    dw = None
    if rate:
        vru = [float(scores.per_class_iou[c]) for c in VRU_CLASSES]
        dw = {
            "rate_fps": rate,
            "per_class": {
                window_label(w): {CLASS_NAMES[c]: 100.0 * float(dw_iou(v, rate, w)) for c, v in zip(VRU_CLASSES, vru)}
                for w in DW_WINDOWS_S
            },
            "dw_vru_iou": {window_label(w): 100.0 * dw_vru_iou(vru, rate, w) for w in DW_WINDOWS_S},
        }
    return JSONResponse({**meta, "scores": scores.to_dict(), "dw_iou": dw}, headers=headers)
