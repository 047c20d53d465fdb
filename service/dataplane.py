"""The protocol-neutral core every frontend holds (as KServe's ``DataPlane``): readiness as a bool
with its reason, server and model metadata, the Triton model configuration, the repository index,
the per-model statistics (:mod:`service.model_statistics`), the log settings
(:mod:`service.log_settings`), and ``infer``.

The frontends are thin adapters around it that never import each other: ``routes/v1.py`` (REST),
``routes/oip.py`` (the Open Inference Protocol over HTTP), ``routes/health.py`` and the gRPC
servicer (``service/grpc_server.py``). Each turns its own wire format into an :class:`InferRequest`
(inputs as arrays of a form :mod:`service.inputs` declares, the parameters, the output names) and
the :class:`InferResponse` back into its wire format; everything between (model and parameter
checks, decoding the frames, queueing, waiting, telemetry) happens here once.

The inference protocol's own request rules (its datatypes, parameters, ``id``, requested outputs
and flat response parameters), shared by its HTTP and gRPC frontends, live here too.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from dataclasses import dataclass, field
from typing import Any, Awaitable, Callable, NamedTuple

import numpy as np

from models.outputs import OIP_DATATYPES, OUTPUTS, output_names
from service import codecs
from service.errors import BadInput, NotFound, NotReady
from service.inference import (
    BatchKey,
    InferenceResult,
    ServiceState,
    check_outputs,
    finish,
    resolve_key,
    run_inferences,
)
from service.inputs import INPUTS, InferInput, Limits, fills_base_labels, frames_of, input_names, tensor_input
from service.log_settings import LogSettings
from service.parameters import PARAMETER_TYPES, check_parameters, short  # noqa: F401  (re-exported)
from service.repository import ModelRepository

logger = logging.getLogger(__name__)

SERVER_NAME = "gssc-serve"
MODEL_VERSION = "1"
BACKEND = "python"
"""The Triton backend that runs what this service runs: its models are PyTorch modules (eager, compiled
with ``torch.compile``, or onnxruntime sessions) driven from a Python process, which Triton calls the
``python`` backend (``gssc export triton --pipeline`` writes that model, and a real Triton reads it back
as ``backend: "python"``). ``platform: "pytorch_libtorch"`` would claim a TorchScript file that Triton's
C++ libtorch backend runs, which no model here is."""
EXTENSIONS = (
    "model_repository",
    "model_configuration",
    "binary_tensor_data",
    "parameters",
    "statistics",
    "logging",
)
"""The Triton protocol extensions served, by Triton's names (``GET /v2``, gRPC ServerMetadata):
``model_repository`` the index (models load at start: loading and unloading are :data:`NOT_OFFERED`,
as in Triton's model control mode ``none``), ``model_configuration`` ``/config``,
``binary_tensor_data``, ``parameters`` (request and response parameters), ``statistics``,
``logging``. Not served: ``classification``, ``schedule_policy``, ``sequence``, ``trace``,
``system_shared_memory``, ``cuda_shared_memory``."""
NOT_OFFERED = {
    "trace": "trace settings (Triton's trace extension) are not offered by gssc-serve; per-stage timings come "
    "with every answer (Server-Timing, timing_*_s) and in /metrics",
    "system_shared_memory": "system shared memory (Triton's system_shared_memory extension) is not offered by "
    "gssc-serve; send tensors in the request (the binary tensor extension, raw_input_contents)",
    "cuda_shared_memory": "CUDA shared memory (Triton's cuda_shared_memory extension) is not offered by "
    "gssc-serve; send tensors in the request (the binary tensor extension, raw_input_contents)",
    "model_control": "loading and unloading models is not offered by gssc-serve: it loads its model repository "
    "at start (Triton's model control mode none); restart it with another model_repository",
}
"""What the protocol defines and this service does not offer: the sentence both frontends answer with
(HTTP 404, gRPC UNIMPLEMENTED)."""
DATATYPES: dict[str, np.dtype] = OIP_DATATYPES
"""The inference protocol's tensor datatypes and their little-endian numpy dtypes (one table, shared with the
clients: :data:`models.outputs.OIP_DATATYPES`)."""
MAX_DIMS = 8  # the inputs are at most [B, X, Y, Z]
MAX_DIM = 2**31 - 1


class Readiness(NamedTuple):
    ready: bool
    reason: str  # why not ('' when ready)


# ---------------------------------------------------------------------------------------------
# Requests and responses


@dataclass
class InferRequest:
    """One inference request from any frontend. ``model`` None: the deployment's default refiner
    (``/v1``; the protocol frontends check the model and version first, :meth:`DataPlane.check_model`); ``inputs``: as sent (:func:`service.inputs.tensor_input`, :func:`~service.inputs.bytes_input`);
    ``outputs``: the requested output names, in order; ``started``: when the request arrived
    (``time.monotonic()``; its decode stage runs from then to the hand-over to the batcher)."""

    inputs: list[InferInput]
    model: str | None = None
    version: str | None = None
    base: str | None = None
    steps: int | None = None
    tta: str | None = None
    bev: str | None = None
    encoding: str = "train"
    outputs: tuple[str, ...] = ("labels",)
    id: str | None = None
    started: float = field(default_factory=time.monotonic)
    key: BatchKey | None = None  # resolved already (DataPlane.resolve), before the inputs were read


@dataclass
class InferResponse:
    """What ``infer`` answers: the batch key it ran under and one result a frame."""

    request: InferRequest
    key: BatchKey
    results: list[InferenceResult]

    def arrays(self, name: str) -> list[np.ndarray]:
        """Output ``name`` of every frame as sent (:mod:`models.outputs`, the request's encoding)."""
        return [codecs.encode_output(name, r.output, self.request.encoding) for r in self.results]

    def tensors(self) -> list[tuple[str, str, np.ndarray]]:
        """(name, protocol datatype, array ``[B, ...]``) of every requested output, in request order."""
        return [
            (name, OUTPUTS.get(name).datatype(self.request.encoding), np.stack(self.arrays(name)))
            for name in self.request.outputs
        ]


# ---------------------------------------------------------------------------------------------
# The inference protocol's request rules (its HTTP and gRPC frontends)


def check_request_id(request_id: Any) -> str | None:
    if request_id is None:
        return None
    if not isinstance(request_id, str):
        raise BadInput(f"id must be a string, got {type(request_id).__name__}")
    try:
        request_id.encode("utf-8")
    except UnicodeEncodeError:
        raise BadInput(f"id {short(request_id)} is not valid UTF-8 text (it holds a lone surrogate)") from None
    return request_id


def requested_outputs(outputs: Any, default_binary: bool = False) -> list[tuple[str, bool]]:
    """The requested outputs (a list of ``{"name", "parameters"}``) as (name, as binary data); none
    named: labels."""
    if outputs is None or outputs == []:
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
            raise BadInput(f"output {o['name']!r}: parameter binary_data must be true or false, got {short(flag)}")
        binary[o["name"]] = flag
    return [(n, binary[n]) for n in names]


def check_shape(name: str, shape: Any) -> list[int]:
    if (
        not isinstance(shape, list)
        or len(shape) > MAX_DIMS
        or not all(isinstance(d, int) and not isinstance(d, bool) and 0 <= d <= MAX_DIM for d in shape)
    ):
        raise BadInput(
            f"input {name!r}: shape must be a list of at most {MAX_DIMS} integers in 0..{MAX_DIM}, got {short(shape)}"
        )
    return shape


def check_datatype(name: str, datatype: Any) -> np.dtype:
    if not isinstance(datatype, str) or datatype not in DATATYPES:
        raise BadInput(
            f"input {name!r}: unsupported datatype {short(datatype)} (a string); known: {', '.join(DATATYPES)}"
        )
    return DATATYPES[datatype]


def array_from_bytes(name: str, datatype: str, shape: list[int], data: bytes | memoryview) -> np.ndarray:
    """A tensor's raw bytes (the binary extension, gRPC ``raw_input_contents``) as an array of its
    datatype and shape, without a copy; 400 when the sizes disagree."""
    dtype = check_datatype(name, datatype)
    expected = math.prod(check_shape(name, shape)) * dtype.itemsize
    if len(data) != expected:
        raise BadInput(
            f"input {name!r}: a data size of {len(data)} bytes does not match shape {shape} of {datatype} "
            f"({expected} bytes)"
        )
    return reshape(name, np.frombuffer(data, dtype=dtype), shape)


def reshape(name: str, array: np.ndarray, shape: list[int]) -> np.ndarray:
    try:  # a shape with a zero may still name more elements than numpy can index
        return array.reshape(shape)
    except ValueError as exc:
        raise BadInput(f"input {name!r}: shape {shape} is not a valid array shape ({exc})") from None


def response_parameters(meta: dict) -> dict:
    """Response parameters: scalars only, as the protocol asks."""
    params: dict[str, Any] = {k: meta[k] for k in ("model", "base", "steps", "tta", "batch_size")}
    for stage, seconds in meta["timings_s"].items():
        params[f"timing_{stage}_s"] = round(float(seconds), 6)
    if meta["end_to_end_fps"] is not None:
        params["end_to_end_fps"] = meta["end_to_end_fps"]
    for window, value in (meta["dw_vru_iou"] or {}).items():
        params[f"dw_vru_iou_{window}s"] = value
    return params


# ---------------------------------------------------------------------------------------------
# The core


class DataPlane:
    """Readiness, metadata, configuration and inference over one :class:`~service.inference.ServiceState`."""

    def __init__(self, state: ServiceState):
        self.state = state
        self.logs = LogSettings()

    @property
    def statistics(self):
        return self.state.statistics

    # --- health
    def ready(self) -> Readiness:
        state = self.state
        if state.shutting_down:
            return Readiness(False, "the service is shutting down")
        if state.load_error is not None:
            return Readiness(False, f"the model repository failed to load: {state.load_error}")
        if not state.ready:
            return Readiness(False, "the models are still loading and warming up")
        return Readiness(True, "")

    @property
    def loading(self) -> bool:
        """Not ready yet, and not for good (worth a ``Retry-After``)."""
        state = self.state
        return not (state.ready or state.shutting_down or state.load_error is not None)

    def repository(self) -> ModelRepository:
        """The loaded repository (503 while loading or draining)."""
        return self.state.repository_or_503()

    # --- metadata
    def server_metadata(self) -> dict:
        return {"name": SERVER_NAME, "version": _server_version(), "extensions": list(EXTENSIONS)}

    def check_model(self, name: str, version: str | None = None) -> None:
        """404 unless ``name`` (and ``version``) is a served refiner (503 while not ready)."""
        repository = self.repository()
        if name not in repository.refiner_names():
            known = f"known models: {', '.join(repository.refiner_names())}"
            if name in repository.base_names():
                raise NotFound(f"{name!r} is a base: it runs inside a refiner's pipeline (parameter base); {known}")
            raise NotFound(f"unknown model {name!r}; {known}")
        if version not in (None, "", MODEL_VERSION):
            raise NotFound(f"model {name!r} has no version {version!r}; known versions: {MODEL_VERSION}")

    def model_ready(self, name: str, version: str | None = None) -> bool:
        """Whether ``name`` serves now (404 for a model the loaded repository does not hold)."""
        try:
            self.check_model(name, version)
        except NotReady:
            return False
        return self.ready().ready

    def model_metadata(self, name: str, version: str | None = None) -> dict:
        """The inference protocol's model metadata: the inputs (:mod:`service.inputs`) and outputs
        (:mod:`models.outputs`), batch axis first."""
        self.check_model(name, version)
        grid = self.state.grid
        return {
            "name": name,
            "versions": [MODEL_VERSION],
            "platform": BACKEND,  # Triton's metadata names a backend model's backend here
            "inputs": [INPUTS.get(n).metadata(grid) for n in input_names()],
            "outputs": [OUTPUTS.get(n).metadata(grid.shape) for n in output_names()],
        }

    def model_config(self, name: str, version: str | None = None) -> dict:
        """The Triton model configuration of a served refiner, as Triton writes it in JSON (proto3 JSON:
        fields at their default left out): every input optional (a request sends a subset), the batch
        dimension first, ``max_batch_size`` the largest batch the batcher forms, dynamic batching as the
        batcher's settings say: its wait (``max_queue_delay_microseconds``), its queue (``max_queue_size``,
        frames) and the request deadline (``default_timeout_microseconds``, the default action REJECT:
        a request not started by then is refused)."""
        meta = self.model_metadata(name, version)
        settings = self.state.settings

        def tensors(specs: list[dict], optional: bool) -> list[dict]:
            return [
                {
                    "name": s["name"],
                    "data_type": f"TYPE_{s['datatype']}",
                    "dims": s["shape"][1:],
                    **({"optional": True} if optional else {}),
                }
                for s in specs
            ]

        batching: dict[str, Any] = {}
        delay_us = int(settings.max_wait_ms * 1000)
        if delay_us:  # proto3 JSON leaves a zero out
            batching["max_queue_delay_microseconds"] = delay_us
        batching["default_queue_policy"] = {
            "default_timeout_microseconds": int(settings.request_deadline_s * 1e6),
            "max_queue_size": settings.queue_size,
        }
        return {
            "name": meta["name"],
            "backend": BACKEND,
            "max_batch_size": settings.max_batch_size,
            "input": tensors(meta["inputs"], True),
            "output": tensors(meta["outputs"], False),
            "dynamic_batching": batching,
        }

    # --- the repository, statistics, log settings (Triton's extensions)
    def repository_index(self, ready: bool = False, repository_name: Any = "") -> list[dict]:
        """Triton's repository index: every model of the repository (refiners and bases) with its
        version, state (``READY``, ``UNAVAILABLE``) and, when not ready, the reason; ``ready``: only the
        ready ones; ``repository_name``: '' (there is one repository; 400 otherwise). A base is
        ``UNAVAILABLE``: it is no model a request names, it runs inside a refiner's pipeline. 503 while
        the repository is still loading or failed to load."""
        if repository_name != "":
            raise BadInput(
                f"repository_name: the service serves one repository; send '' or leave it out, got "
                f"{short(repository_name)}"
            )
        repository = self.state.repository
        if repository is None:
            repository = self.repository()  # raises the 503 with its reason
        readiness = self.ready()
        index = []
        for name in sorted(repository.models):
            if name in repository.refiner_names():
                state, reason = ("READY", "") if readiness.ready else ("UNAVAILABLE", readiness.reason)
            else:
                state, reason = "UNAVAILABLE", "a base: it runs inside a refiner's pipeline (parameter base)"
            if ready and state != "READY":
                continue
            entry = {"name": name, "version": MODEL_VERSION, "state": state}
            if reason:  # as Triton (and proto3 JSON) leave an empty reason out
                entry["reason"] = reason
            index.append(entry)
        return index

    def model_statistics(self, name: str = "", version: str | None = None) -> list[dict]:
        """Triton's ``model_stats``: of ``name`` (404 unless a served refiner and version), or of every
        served refiner when ``name`` is empty (:mod:`service.model_statistics`)."""
        if name:
            self.check_model(name, version)
            names = [name]
        else:
            if version not in (None, ""):
                raise BadInput("a version needs a model name")
            names = self.repository().refiner_names()
        return [self.statistics.model_stats(n, MODEL_VERSION) for n in names]

    def log_settings(self) -> dict[str, Any]:
        """Triton's log settings (:mod:`service.log_settings`)."""
        return self.logs.current()

    def update_log_settings(self, changes: dict[str, Any]) -> dict[str, Any]:
        """Apply the named log settings (400 naming the setting otherwise); the settings after it."""
        return self.logs.update(changes)

    # --- inference
    def limits(self) -> Limits:
        return Limits(self.state.grid, self.state.settings.max_scan_points)

    def tensor_inputs(self, tensors: list[tuple[str, str, np.ndarray]]) -> list[InferInput]:
        """The inference protocol's tensors (name, datatype, array of its shape) as request inputs:
        400 for an unknown input, one given twice, or a datatype or shape the input does not take."""
        inputs: dict[str, InferInput] = {}
        for name, datatype, array in tensors:
            if name in inputs:
                raise BadInput(f"input {name!r} given twice")
            inputs[name] = tensor_input(name, datatype, array, self.state.grid)
        return list(inputs.values())

    def resolve(self, request: InferRequest, client_base: bool) -> BatchKey:
        """The batch key of ``request`` (``client_base``: it sends its own base prediction): 503 while
        not ready, 404 for unknown names, 422 for parameters out of range or over the compute budget."""
        return resolve_key(
            self.state, request.model, request.base, request.steps, request.tta, client_base, request.bev
        )

    async def infer(
        self,
        request: InferRequest,
        *,
        on_model: Callable[[str], None] | None = None,
        is_disconnected: Callable[[], Awaitable[bool]] | None = None,
        deadline_s: float | None = None,
    ) -> InferResponse:
        """Resolve the model and parameters (404/422), decode the frames (400; in a worker thread),
        queue them together and wait for every result (429/503/504 on the way). ``on_model`` learns the
        refiner as soon as it is resolved; ``is_disconnected``, ``deadline_s``: the caller gone, the
        caller's own deadline (a gRPC call's) when sooner than ``request_deadline_s``."""
        state = self.state
        key = request.key or self.resolve(request, fills_base_labels(request.inputs))
        if on_model is not None:
            on_model(key.refiner)
        try:
            check_outputs(request.outputs, key)
            count = len(request.inputs[0].frames) if request.inputs else 0
            if count > state.settings.queue_size:
                raise BadInput(
                    f"{count} frames in one request exceed the queue size of {state.settings.queue_size}; "
                    "split the batch"
                )
            frames = await asyncio.to_thread(frames_of, request.inputs, self.limits())  # no body holds the loop
            decode_s = time.monotonic() - request.started
            results = await run_inferences(state, key, frames, decode_s, is_disconnected, deadline_s)
        except BaseException:  # bad frames, a full queue, a deadline, the client gone: the model's fail count
            self.statistics.record_failure(key.refiner, time.monotonic() - request.started)
            raise
        return InferResponse(request, key, results)

    def finish(self, response: InferResponse, encode_s: float) -> tuple[dict, dict[str, str]]:
        """Record the end-to-end latency and the model's statistics; (the response's metadata, its HTTP
        headers / gRPC trailers)."""
        results = response.results
        meta, headers = finish(self.state, results[0], encode_s, response.request.started)
        # the frames of one request may run in one batch or several: each batch's time counts once
        batches = {r.batch_started_at: float(r.timings.get("total", 0.0)) for r in results}
        self.statistics.record_success(
            response.key.refiner,
            frames=len(results),
            total_s=meta["timings_s"]["total"],
            queue_s=max(r.queue_s for r in results),
            compute_input_s=results[0].decode_s,
            compute_infer_s=sum(batches.values()),
            compute_output_s=encode_s,
        )
        logger.debug("inference %s: %d frames, %s", response.key.refiner, len(results), short(meta["timings_s"], 400))
        return meta, headers


def _server_version() -> str:
    try:
        from importlib.metadata import version

        return version("gssc-serve")
    except Exception:  # not installed as a distribution (source checkout)
        return "0.0.0"
