"""The REST API: ``POST /v1/complete`` (binary in and out, or JSON), ``GET /v1/models``,
``POST /v1/evaluate``; a thin adapter from its bodies and query to
:class:`service.dataplane.InferRequest` and back.

Binary ``/v1/complete``: the body is one input of :mod:`service.inputs` (``input=occupancy|scan|base``
and ``dtype=`` name it and its form; a base prediction may be followed by its packed sweep); the answer body is the requested outputs concatenated in the order named by
the ``X-GSSC-Outputs`` header (``name:dtype:XxYxZ`` entries), labels first by default.
JSON ``/v1/complete`` (``Content-Type: application/json``): inputs as base64 fields (one per input of
:mod:`service.inputs`, with a ``<input>_dtype`` field where it has several forms), outputs as
base64 fields with dtype and shape. Timings, the end-to-end rate and the DW-VRU-IoU estimate come
in the JSON body and, for both, in response headers (``Server-Timing``, ``X-GSSC-*``).
"""

from __future__ import annotations

import functools
import time
from typing import Annotated, Literal

import numpy as np
from fastapi import APIRouter, Depends, Query, Request
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel, ConfigDict, Field, ValidationError, create_model

from models.metrics import SSCConfusion, dw_iou, dw_vru_iou
from models.outputs import encode_labels
from models.semkitti import CLASS_NAMES, VRU_CLASSES
from models.tta import TTA_MODES
from service import codecs
from service.dataplane import InferRequest
from service.errors import BadInput, UnprocessableInput
from service.inputs import INPUTS, InferInput, InputSpec, bytes_input, input_names, v1_binary_inputs, v1_spec
from service.repository import card_summary
from service.routes.deps import (
    Plane,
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


class CompleteParameters(BaseModel):
    """The parameters of the JSON variant of ``/v1/complete``, as in the query."""

    model_config = ConfigDict(extra="forbid", protected_namespaces=())

    model: str | None = None
    base: str | None = None
    steps: int | None = Field(None, ge=0, le=100)
    tta: Literal[TTA_MODES] | None = None
    bev: Literal["base", "zero"] | None = None
    outputs: list[str] | None = None
    encoding: Literal["train", "raw"] | None = None


class EvaluateFields(BaseModel):
    """What ``/v1/evaluate`` adds to a completion request: its ground truth."""

    model_config = ConfigDict(extra="forbid", protected_namespaces=())

    target: str = Field(..., description="base64 of the ground-truth voxel labels, uint16 raw ids (a .label file)")
    invalid: str | None = Field(None, description="base64 of the packed .invalid mask (X*Y*Z/8 bytes)")


def _input_fields(spec: InputSpec) -> dict:
    """The JSON fields of one input (:mod:`service.inputs`): its base64 data and, with more than one
    ``/v1`` form, the field naming the form."""
    fields: dict = {spec.name: (str | None, Field(None, description=f"base64 of {spec.description}"))}
    if spec.dtype_field is not None:
        dtypes = tuple(f.dtype for f in spec.v1_forms())
        forms = ", ".join(f"{f.dtype}: {f.what}" for f in spec.v1_forms())
        fields[spec.dtype_field] = (Literal[dtypes], Field(dtypes[0], description=forms))
    return fields


@functools.lru_cache(maxsize=8)
def _json_models(specs: tuple[InputSpec, ...]) -> tuple[type[BaseModel], type[BaseModel]]:
    fields: dict = {}
    for spec in specs:
        fields.update(_input_fields(spec))
    complete = create_model("CompleteJSONRequest", __base__=CompleteParameters, **fields)
    complete.__doc__ = "The JSON variant of ``/v1/complete``: base64 inputs; parameters as in the query."
    evaluate = create_model("EvaluateRequest", __base__=(complete, EvaluateFields))
    evaluate.__doc__ = "``/v1/evaluate``: a completion request plus its ground truth."
    return complete, evaluate


def json_models() -> tuple[type[BaseModel], type[BaseModel]]:
    """(the ``/v1/complete`` JSON body, the ``/v1/evaluate`` body) for the registered inputs."""
    return _json_models(tuple(INPUTS.get(n) for n in input_names()))


CompleteJSONRequest, EvaluateRequest = json_models()  # the OpenAPI schema's; requests use json_models()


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


def _json_inputs(req: BaseModel, grid: codecs.Grid) -> list[InferInput]:
    """The base64 inputs of a JSON body, each in the form its dtype field names."""
    inputs = []
    for name in input_names():
        spec = INPUTS.get(name)
        text = getattr(req, spec.name, None)
        if text is None:
            continue
        form = spec.v1_form(getattr(req, spec.dtype_field) if spec.dtype_field else None)
        inputs.append(bytes_input(spec, form, codecs.b64decode(text, spec.name), grid))
    if not inputs:
        raise BadInput(f"the request holds no input: send one of {', '.join(input_names())}")
    return inputs


def _validate(model_cls, data: dict):
    try:
        return model_cls.model_validate(data)
    except ValidationError as exc:
        problems = "; ".join(f"{'.'.join(str(p) for p in e['loc']) or 'body'}: {e['msg']}" for e in exc.errors())
        raise UnprocessableInput(f"invalid request: {problems}") from None


def _json_outputs(arrays: list[tuple[str, np.ndarray]]) -> dict[str, dict]:
    return {
        name: {"dtype": str(arr.dtype), "shape": list(arr.shape), "data": codecs.b64encode(arr.tobytes())}
        for name, arr in arrays
    }


def _complete_request(
    request: Request, plane, body: bytes, query: dict, binary_kind: str, binary_dtype: str | None
) -> tuple[InferRequest, bool]:
    """(the core's request, is_json) of a ``/v1/complete`` body (runs in a worker thread:
    :func:`off_loop`, so no body holds the event loop while it is parsed)."""
    is_json = media_type(request) == "application/json"
    grid = plane.state.grid
    if is_json:
        req = _validate(json_models()[0], parse_json_object(body, "/v1/complete"))
        params = {k: (getattr(req, k) if getattr(req, k) is not None else v) for k, v in query.items()}
        sent = [INPUTS.get(n) for n in input_names() if getattr(req, n, None) is not None]
    else:
        params, req = dict(query), None
        sent = [v1_spec(binary_kind)]
    infer_request = InferRequest(
        [],
        model=params["model"],
        base=params["base"],
        steps=params["steps"],
        tta=params["tta"],
        bev=params["bev"],
        encoding=params["encoding"] or "train",
        outputs=codecs.parse_outputs(params["outputs"]),
    )
    # names first: an unknown model is a 404 (counted under no model) before any decoding work
    infer_request.key = plane.resolve(infer_request, any("base_labels" in spec.fills for spec in sent))
    label_model(request, infer_request.key.refiner)
    if req is not None:
        infer_request.inputs = _json_inputs(req, grid)
    else:
        infer_request.inputs = v1_binary_inputs(body, binary_kind, binary_dtype, grid)
    return infer_request, is_json


@router.post(
    "/complete",
    openapi_extra={"requestBody": _BINARY_BODY},
    dependencies=[refuse_simple_content_types(f"{BINARY} or application/json")],
    summary="Complete one sweep: dense labels (+ BEV, confidence), binary or JSON",
    responses={200: {"content": {BINARY: {}, "application/json": {}}}},
)
async def complete(
    request: Request,
    plane: Plane,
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
        str, Query(description=f"what the binary body holds: {', '.join(INPUTS.get(n).v1 for n in input_names())}")
    ] = "occupancy",
    dtype: Annotated[
        str | None,
        Query(
            description="; ".join(
                f"{INPUTS.get(n).v1}: {'|'.join(f.dtype for f in INPUTS.get(n).v1_forms())}" for n in input_names()
            )
        ),
    ] = None,
) -> Response:
    started = time.monotonic()
    body, _ = await read_body(request, plane.state)
    query = _params(model, base, steps, tta, outputs, encoding, bev)
    infer_request, is_json = await off_loop(_complete_request, request, plane, body, query, input, dtype)
    infer_request.started = started
    response = await plane.infer(
        infer_request, on_model=lambda name: label_model(request, name), is_disconnected=request.is_disconnected
    )
    encode_started = time.monotonic()
    encoding = infer_request.encoding
    arrays = [(name, response.arrays(name)[0]) for name in infer_request.outputs]
    if is_json:
        payload = await off_loop(_json_outputs, arrays)  # base64 of every output, in a worker thread
        meta, headers = plane.finish(response, time.monotonic() - encode_started)
        return await json_response({**meta, "encoding": encoding, "outputs": payload}, headers)
    data = b"".join(arr.tobytes() for _, arr in arrays)
    data, content_encoding = await off_loop(codecs.encode_content, data, request.headers.get("accept-encoding"))
    meta, headers = plane.finish(response, time.monotonic() - encode_started)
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
async def list_models(plane: Plane) -> dict:
    repository = plane.repository()
    defaults = {repository.default_base, repository.default_refiner}
    return {
        "default_refiner": repository.default_refiner,
        "default_base": repository.default_base,
        "grid": list(plane.state.grid.shape),
        "models": [
            card_summary(m, m.name in defaults, repository.execution_path_of(m.name))
            for _, m in sorted(repository.models.items())
        ],
    }


def _evaluate_request(request: Request, plane, body: bytes) -> tuple[InferRequest, np.ndarray, np.ndarray | None]:
    """Worker-thread side of :func:`evaluate`: (the core's request, target raw ids, invalid mask)."""
    req = _validate(json_models()[1], parse_json_object(body, "/v1/evaluate"))
    grid = plane.state.grid
    target_bytes = codecs.b64decode(req.target, "target")
    expected = grid.num_voxels * 2
    if len(target_bytes) != expected:
        raise BadInput(f"target: expected {expected:,} bytes of uint16 raw ids, got {len(target_bytes):,}")
    target = np.frombuffer(target_bytes, dtype="<u2").reshape(grid.shape)
    invalid = None
    if req.invalid is not None:
        invalid = codecs.decode_occupancy(codecs.b64decode(req.invalid, "invalid"), grid, "packed")
    infer_request = InferRequest([], model=req.model, base=req.base, steps=req.steps, tta=req.tta, bev=req.bev)
    infer_request.key = plane.resolve(infer_request, req.base_labels is not None)
    label_model(request, infer_request.key.refiner)
    infer_request.inputs = _json_inputs(req, grid)
    return infer_request, target, invalid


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
async def evaluate(request: Request, plane: Plane) -> JSONResponse:
    """Per-frame IoU, mIoU, completion IoU and DW-IoU (docs/method.md, "Official scoring", "Metrics
    (DW-IoU)") of the refined labels. Scores are percent; DW values use the measured end-to-end rate."""
    started = time.monotonic()
    body, _ = await read_body(request, plane.state)
    infer_request, target, invalid = await off_loop(_evaluate_request, request, plane, body)
    infer_request.started = started
    response = await plane.infer(
        infer_request, on_model=lambda name: label_model(request, name), is_disconnected=request.is_disconnected
    )
    encode_started = time.monotonic()
    confusion = SSCConfusion()
    prediction_raw = encode_labels(np.asarray(response.results[0].output.labels), "raw")
    try:
        confusion.add_raw(prediction_raw, target, invalid, source="target")
    except ValueError as exc:  # FormatError: a target that the official semantics cannot score
        raise BadInput(str(exc)) from None
    scores = confusion.compute()
    meta, headers = plane.finish(response, time.monotonic() - encode_started)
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
