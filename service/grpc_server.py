"""The KServe v2 / Triton gRPC protocol (``inference.GRPCInferenceService``) beside REST, in the same
process and on the same event loop as uvicorn (``grpc.aio``), so the official ``tritonclient.grpc``
(or Triton's C++ gRPC client) works against the service unchanged.

A thin adapter over the protocol-neutral core (:class:`service.dataplane.DataPlane`), as the HTTP
routes are (it imports none of them): a ``ModelInferRequest``'s tensors go straight to arrays
(``raw_input_contents`` viewed in place, typed ``contents`` from their lists) and into an
:class:`~service.dataplane.InferRequest`, so inputs (:mod:`service.inputs`), parameters (``steps``,
``tta``, ``base``, ``encoding``) and outputs (:mod:`models.outputs`) are the HTTP protocol's.
The protocol definitions are the generated modules ``tritonclient[grpc]`` ships.

RPCs: ServerLive, ServerReady, ModelReady, ServerMetadata, ModelMetadata, ModelConfig, ModelInfer
(``raw_input_contents`` or typed ``contents``; answers ``raw_output_contents``) and ModelStreamInfer
(bidirectional: results in request order, a failed request answered with ``error_message`` while the
stream goes on), RepositoryIndex, ModelStatistics and LogSettings (Triton's extensions, the answers
of the HTTP routes), plus the standard ``grpc.health.v1.Health`` service (never behind the token).

Errors are gRPC status codes: INVALID_ARGUMENT (bad input, the same message as the HTTP 400/422),
NOT_FOUND (unknown model), RESOURCE_EXHAUSTED (queue full; trailing metadata ``retry-after`` in
seconds), DEADLINE_EXCEEDED (the client's deadline, or the service's ``request_deadline_s``, passed
before the work started: the queued work is skipped), UNAVAILABLE (loading, draining; ``retry-after``),
UNAUTHENTICATED (a token is set and ``authorization: Bearer <token>`` metadata is missing or wrong).
A message that does not decode as the RPC's request is INVALID_ARGUMENT (a stream item: its
``error_message``); the protocol's RPCs this service does not offer (loading and unloading models,
shared memory, trace settings) are UNIMPLEMENTED with a sentence naming the RPC and what is not offered
(:data:`service.dataplane.NOT_OFFERED`). Every call and stream
item is counted by its status (CANCELLED when the client left, DEADLINE_EXCEEDED when its deadline
passed).

:class:`GrpcServer` is one frontend of the app (``service.app.create_app`` starts it in its lifespan
when ``grpc_port`` is set): it listens from startup (answering UNAVAILABLE until the models are warm)
and stops after the app's drain at shutdown.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import logging
import time
from typing import Any, AsyncIterator

import grpc
import numpy as np
from google.protobuf import json_format
from google.protobuf.message import DecodeError
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_health.v1.health import aio as health_aio
from tritonclient.grpc import model_config_pb2 as mc
from tritonclient.grpc import service_pb2 as pb
from tritonclient.grpc import service_pb2_grpc as pb_grpc

from service.dataplane import (
    DATATYPES,
    MODEL_VERSION,
    NOT_OFFERED,
    DataPlane,
    InferRequest,
    array_from_bytes,
    check_parameters,
    check_request_id,
    check_shape,
    requested_outputs,
    response_parameters,
)
from service.errors import BadInput, ListenError, ServiceError
from service.settings import ServiceSettings

logger = logging.getLogger(__name__)

SERVICE_NAME = "inference.GRPCInferenceService"
STOP_GRACE_S = 5.0
"""Seconds the gRPC server's stop waits for calls still being answered (after the service's drain)."""
HEALTH_POLL_S = 0.1

_STATUS_CODES: dict[int, grpc.StatusCode] = {
    400: grpc.StatusCode.INVALID_ARGUMENT,
    422: grpc.StatusCode.INVALID_ARGUMENT,
    413: grpc.StatusCode.RESOURCE_EXHAUSTED,
    401: grpc.StatusCode.UNAUTHENTICATED,
    404: grpc.StatusCode.NOT_FOUND,
    429: grpc.StatusCode.RESOURCE_EXHAUSTED,
    503: grpc.StatusCode.UNAVAILABLE,
    504: grpc.StatusCode.DEADLINE_EXCEEDED,
    499: grpc.StatusCode.CANCELLED,
}
_CONTENTS: dict[str, str] = {
    "BOOL": "bool_contents",
    "UINT8": "uint_contents",
    "UINT16": "uint_contents",
    "UINT32": "uint_contents",
    "UINT64": "uint64_contents",
    "INT8": "int_contents",
    "INT16": "int_contents",
    "INT32": "int_contents",
    "INT64": "int64_contents",
    "FP32": "fp32_contents",
    "FP64": "fp64_contents",
}
"""The typed ``InferTensorContents`` field of each datatype (FP16 travels only as raw contents)."""


class GrpcError(Exception):
    """A gRPC status to answer: code, message, trailing metadata."""

    def __init__(self, code: grpc.StatusCode, message: str, trailing: tuple[tuple[str, str], ...] = ()):
        super().__init__(message)
        self.code, self.message, self.trailing = code, message, trailing


def grpc_error(exc: BaseException) -> GrpcError:
    """The gRPC status of a service error (anything else is INTERNAL, logged)."""
    if isinstance(exc, GrpcError):
        return exc
    if isinstance(exc, ServiceError):
        code = _STATUS_CODES.get(exc.status, grpc.StatusCode.INTERNAL)
        trailing = tuple((k.lower(), v) for k, v in exc.headers.items() if k.lower() == "retry-after")
        message = str(exc.message).encode("utf-8", "backslashreplace").decode("utf-8")
        return GrpcError(code, message, trailing)
    logger.error("unhandled error in a gRPC call", exc_info=exc)
    return GrpcError(grpc.StatusCode.INTERNAL, f"internal error: {type(exc).__name__}")


# ---------------------------------------------------------------------------------------------
# Messages <-> the protocol's request shape


def _parameter_value(parameter: pb.InferParameter) -> Any:
    kind = parameter.WhichOneof("parameter_choice")
    return None if kind is None else getattr(parameter, kind)


def _parameters(parameters) -> dict[str, Any]:
    return {key: _parameter_value(value) for key, value in parameters.items()}


def _set_parameter(parameters, key: str, value: Any) -> None:
    if isinstance(value, bool):
        parameters[key].bool_param = value
    elif isinstance(value, int):
        parameters[key].int64_param = value
    elif isinstance(value, float):
        parameters[key].double_param = value
    else:
        parameters[key].string_param = str(value)


def _tensors(request: pb.ModelInferRequest) -> list[tuple[str, str, np.ndarray]]:
    """The request's input tensors as (name, datatype, array of its shape): ``raw_input_contents``
    viewed in place, typed ``contents`` from their lists; 400 naming the input otherwise."""
    raw = request.raw_input_contents
    if raw and len(raw) != len(request.inputs):
        raise BadInput(
            f"raw_input_contents holds {len(raw)} tensors for {len(request.inputs)} inputs; "
            "send one raw tensor per input, in order"
        )
    tensors = []
    for index, tensor in enumerate(request.inputs):
        name, datatype = tensor.name, tensor.datatype
        shape = check_shape(name, list(tensor.shape))
        given = [field.name for field, _ in tensor.contents.ListFields()]
        if raw:
            if given:
                raise BadInput(
                    f"input {name!r}: both raw_input_contents and typed contents ({', '.join(given)}); send one of them"
                )
            tensors.append((name, datatype, array_from_bytes(name, datatype, shape, raw[index])))
            continue
        field = _CONTENTS.get(datatype)
        if field is None:
            if datatype in DATATYPES:
                raise BadInput(f"input {name!r}: {datatype} has no typed contents; send it in raw_input_contents")
            raise BadInput(f"input {name!r}: unsupported datatype {datatype!r}; known: {', '.join(DATATYPES)}")
        wrong = [g for g in given if g != field]
        if wrong:
            raise BadInput(
                f"input {name!r}: {datatype} data goes in contents.{field}, got contents.{', contents.'.join(wrong)}"
            )
        values = np.asarray(getattr(tensor.contents, field))
        count = int(np.prod(shape))
        if values.size != count:
            raise BadInput(f"input {name!r}: contents.{field} holds {values.size} values, shape {shape} needs {count}")
        dtype = DATATYPES[datatype]
        if (
            dtype.kind in "ui"
            and values.size
            and (values.min() < np.iinfo(dtype).min or values.max() > np.iinfo(dtype).max)
        ):
            raise BadInput(f"input {name!r}: values out of range for {datatype}")
        tensors.append((name, datatype, values.astype(dtype).reshape(shape)))
    return tensors


def infer_request(plane: DataPlane, request: pb.ModelInferRequest) -> InferRequest:
    """A ``ModelInferRequest`` as the core's request (400 naming the field otherwise)."""
    parameters = check_parameters(_parameters(request.parameters))
    inputs = plane.tensor_inputs(_tensors(request))
    outputs = [{"name": o.name, "parameters": _parameters(o.parameters)} for o in request.outputs]
    return InferRequest(
        inputs,
        model=request.model_name,
        version=request.model_version or None,
        base=parameters.get("base"),
        steps=parameters.get("steps"),
        tta=parameters.get("tta"),
        bev=parameters.get("bev"),
        encoding=parameters.get("encoding", "train"),
        outputs=tuple(name for name, _ in requested_outputs(outputs)),
        id=check_request_id(request.id or None),
    )


def max_message_bytes(settings: ServiceSettings) -> tuple[int, int]:
    """(receive, send) limits that cover the largest request and response: a request of one sweep
    with every input as typed contents (occupancy one bool a voxel, base labels up to 3 varint bytes
    a voxel, the largest scan), or the HTTP body limit if larger; a response of every output of a
    full batch (labels and base labels UINT16, confidence FP32, the BEV), with 1 MiB for the rest."""
    x, y, _ = settings.grid_shape
    one_sweep = 4 * settings.num_voxels + 4 * 5 * settings.max_scan_points + (1 << 20)
    receive = max(settings.max_body_bytes, settings.max_decompressed_bytes, one_sweep)
    per_frame = (2 + 2 + 4) * settings.num_voxels + 2 * x * y
    return receive, settings.queue_size * per_frame + (1 << 20)


# ---------------------------------------------------------------------------------------------
# The service


# The client's own timer fires first: the deadline travels as a relative ``grpc-timeout``, so the
# server's copy ends one request latency later, and the client's cancel can arrive while a few
# milliseconds remain here. A cancel this close to the deadline is the deadline passing.
DEADLINE_SLACK_S = 0.5


def cancelled_code(context) -> grpc.StatusCode:
    """The status of a call cancelled under the service: its deadline passing, or the client leaving."""
    remaining = context.time_remaining()
    if remaining is not None and remaining <= DEADLINE_SLACK_S:
        return grpc.StatusCode.DEADLINE_EXCEEDED
    return grpc.StatusCode.CANCELLED


class Undecodable:
    """A request message that did not decode (what the RPC's handler gets instead of the message)."""

    def __init__(self, message_name: str, error: Exception):
        self.message = f"the request is not a valid {message_name} message ({error}); send a serialized {message_name}"


def _decoder(message_class):
    """A request deserializer that returns :class:`Undecodable` instead of raising (grpc would answer
    UNKNOWN and log a traceback)."""

    def decode(data: bytes):
        try:
            return message_class.FromString(data)
        except (DecodeError, RuntimeWarning, ValueError) as exc:
            return Undecodable(message_class.DESCRIPTOR.full_name, exc)

    return decode


class InferenceServicer(pb_grpc.GRPCInferenceServiceServicer):
    """``inference.GRPCInferenceService`` over the core (:class:`~service.dataplane.DataPlane`) the HTTP
    routes hold too."""

    def __init__(self, plane: DataPlane):
        self.plane = plane
        self.state = plane.state

    # --- plumbing
    def _authorize(self, context: grpc.aio.ServicerContext) -> None:
        token = self.state.settings.api_token
        if token is None:
            return
        metadata = dict(context.invocation_metadata() or ())
        scheme, _, value = str(metadata.get("authorization", "")).partition(" ")
        if scheme.lower() != "bearer" or not value.strip():
            raise GrpcError(
                grpc.StatusCode.UNAUTHENTICATED, "missing bearer token: send metadata 'authorization: Bearer <token>'"
            )
        if not hmac.compare_digest(value.strip().encode(), token.get_secret_value().encode()):
            raise GrpcError(grpc.StatusCode.UNAUTHENTICATED, "invalid bearer token")

    async def _call(
        self, method: str, context, handler, *, authorize: bool = True, model: str = "", labels: dict | None = None
    ):
        """Run ``handler()``, answer its error as a gRPC status, count the call (its model label is
        ``model``, or ``labels["model"]`` when the call ends: the handler may resolve it)."""
        labels = {"model": model} if labels is None else labels
        code = grpc.StatusCode.OK
        try:
            if authorize:
                self._authorize(context)
            return await handler()
        except asyncio.CancelledError:  # the client left or its deadline passed: its queued work is skipped
            code = cancelled_code(context)
            raise
        except Exception as exc:
            error = grpc_error(exc)
            code = error.code
            if error.trailing:
                context.set_trailing_metadata(error.trailing)
            await context.abort(error.code, error.message)
        finally:
            self.state.telemetry.count_request(f"/{SERVICE_NAME}/{method}", labels["model"], code.name, protocol="grpc")

    def _known_model(self, name: str) -> str:
        """``name`` for the telemetry label if it names a served refiner, else ''."""
        repository = self.state.repository
        return name if repository is not None and name in repository.refiner_names() else ""

    async def undecodable(self, method: str, request: Undecodable, context):
        """INVALID_ARGUMENT for a message that did not decode (after the token check), counted."""

        async def handler():
            raise GrpcError(grpc.StatusCode.INVALID_ARGUMENT, request.message)

        return await self._call(method, context, handler, authorize=method not in _OPEN_METHODS)

    async def unimplemented(self, method: str, context):
        """UNIMPLEMENTED naming the RPC and what is not offered (after the token check), counted, no
        traceback."""

        async def handler():
            what = NOT_OFFERED.get(_NOT_OFFERED_METHODS.get(method, ""), "it is not offered by gssc-serve")
            raise GrpcError(
                grpc.StatusCode.UNIMPLEMENTED,
                f"{SERVICE_NAME}/{method}: {what}. It implements {', '.join(IMPLEMENTED_METHODS)}",
            )

        return await self._call(method, context, handler)

    # --- health and metadata
    async def ServerLive(self, request, context):
        return await self._call(
            "ServerLive", context, lambda: _value(pb.ServerLiveResponse(live=True)), authorize=False
        )

    async def ServerReady(self, request, context):
        async def handler():
            return pb.ServerReadyResponse(ready=self.plane.ready().ready)

        return await self._call("ServerReady", context, handler, authorize=False)

    async def ModelReady(self, request, context):
        async def handler():
            return pb.ModelReadyResponse(ready=self.plane.model_ready(request.name, request.version or None))

        return await self._call("ModelReady", context, handler, model=self._known_model(request.name))

    async def ServerMetadata(self, request, context):
        async def handler():
            meta = self.plane.server_metadata()
            return pb.ServerMetadataResponse(name=meta["name"], version=meta["version"], extensions=meta["extensions"])

        return await self._call("ServerMetadata", context, handler)

    async def ModelMetadata(self, request, context):
        async def handler():
            meta = self.plane.model_metadata(request.name, request.version or None)
            tensors = lambda specs: [pb.ModelMetadataResponse.TensorMetadata(**s) for s in specs]  # noqa: E731
            return pb.ModelMetadataResponse(
                name=meta["name"],
                versions=meta["versions"],
                platform=meta["platform"],
                inputs=tensors(meta["inputs"]),
                outputs=tensors(meta["outputs"]),
            )

        return await self._call("ModelMetadata", context, handler, model=self._known_model(request.name))

    async def ModelConfig(self, request, context):
        async def handler():
            config = self.plane.model_config(request.name, request.version or None)
            return pb.ModelConfigResponse(config=json_format.ParseDict(config, mc.ModelConfig()))

        return await self._call("ModelConfig", context, handler, model=self._known_model(request.name))

    # --- Triton's extensions: repository index, statistics, log settings
    async def RepositoryIndex(self, request, context):
        async def handler():
            models = self.plane.repository_index(request.ready, request.repository_name)
            return pb.RepositoryIndexResponse(models=[pb.RepositoryIndexResponse.ModelIndex(**m) for m in models])

        return await self._call("RepositoryIndex", context, handler)

    async def ModelStatistics(self, request, context):
        async def handler():
            stats = self.plane.model_statistics(request.name, request.version or None)
            return json_format.ParseDict({"model_stats": stats}, pb.ModelStatisticsResponse())

        return await self._call("ModelStatistics", context, handler, model=self._known_model(request.name))

    async def LogSettings(self, request, context):
        """An empty request reads the settings; one naming settings changes them (``bool_param``,
        ``uint32_param``, ``string_param`` as ``tritonclient.grpc`` sends them). Either way: every
        setting after it."""

        async def handler():
            changes = {key: _parameter_value(value) for key, value in request.settings.items()}
            settings = self.plane.update_log_settings(changes) if changes else self.plane.log_settings()
            response = pb.LogSettingsResponse()
            for key, value in settings.items():
                if isinstance(value, bool):
                    response.settings[key].bool_param = value
                elif isinstance(value, int):
                    response.settings[key].uint32_param = value
                else:
                    response.settings[key].string_param = str(value)
            return response

        return await self._call("LogSettings", context, handler)

    # --- inference
    async def _infer(self, request: pb.ModelInferRequest, context, labels: dict) -> tuple[pb.ModelInferResponse, dict]:
        """One inference: (the response, the HTTP route's response headers)."""
        started = time.monotonic()
        plane = self.plane
        plane.check_model(request.model_name, request.model_version or None)
        infer = infer_request(plane, request)
        infer.started = started
        # cancelled with the call; the call's own deadline stops its work too (within a step once it runs)
        answer = await plane.infer(
            infer, on_model=lambda model: labels.__setitem__("model", model), deadline_s=context.time_remaining()
        )
        encode_started = time.monotonic()
        response = pb.ModelInferResponse(model_name=request.model_name, model_version=MODEL_VERSION, id=request.id)
        for name, datatype, array in answer.tensors():
            response.outputs.add(name=name, datatype=datatype, shape=list(array.shape))
            response.raw_output_contents.append(np.ascontiguousarray(array).tobytes())
        meta, headers = plane.finish(answer, time.monotonic() - encode_started)
        for key, value in response_parameters(meta).items():
            _set_parameter(response.parameters, key, value)
        return response, headers

    async def ModelInfer(self, request, context):
        labels = {"model": ""}

        async def handler():
            response, headers = await self._infer(request, context, labels)
            context.set_trailing_metadata(tuple((k.lower(), v) for k, v in headers.items()))
            return response

        labels["model"] = self._known_model(request.model_name)
        return await self._call("ModelInfer", context, handler, labels=labels)

    async def ModelStreamInfer(self, request_iterator: AsyncIterator[pb.ModelInferRequest], context):
        """Requests are queued as they arrive (so a stream's sweeps share batches) and answered in
        their order; a failed request is answered with its ``error_message`` and the stream goes on."""
        try:
            self._authorize(context)
        except GrpcError as error:
            self.state.telemetry.count_request(
                f"/{SERVICE_NAME}/ModelStreamInfer", "", error.code.name, protocol="grpc"
            )
            await context.abort(error.code, error.message)
        pending: asyncio.Queue = asyncio.Queue(maxsize=self.state.settings.queue_size)

        async def one(request) -> pb.ModelStreamInferResponse:
            if isinstance(request, Undecodable):
                request, error = pb.ModelInferRequest(), GrpcError(grpc.StatusCode.INVALID_ARGUMENT, request.message)
            else:
                error = None
            labels = {"model": self._known_model(request.model_name)}
            code = grpc.StatusCode.OK
            try:
                if error is not None:
                    raise error
                response, _ = await self._infer(request, context, labels)
                return pb.ModelStreamInferResponse(infer_response=response)
            except asyncio.CancelledError:  # the stream ended under it: the client left or its deadline passed
                code = cancelled_code(context)
                raise
            except Exception as exc:
                error = grpc_error(exc)
                code = error.code
                return pb.ModelStreamInferResponse(
                    error_message=f"{error.code.name}: {error.message}",
                    infer_response=pb.ModelInferResponse(model_name=request.model_name, id=request.id),
                )
            finally:
                self.state.telemetry.count_request(
                    f"/{SERVICE_NAME}/ModelStreamInfer", labels["model"], code.name, protocol="grpc"
                )

        async def read() -> None:
            try:
                async for request in request_iterator:
                    await pending.put(asyncio.ensure_future(one(request)))
            finally:
                await pending.put(None)

        reader = asyncio.ensure_future(read())
        try:
            while True:
                task = await pending.get()
                if task is None:
                    break
                yield await task
            await reader  # a broken request stream is the call's error
        finally:
            reader.cancel()
            while not pending.empty():
                task = pending.get_nowait()
                if task is not None:
                    task.cancel()


async def _value(value):
    return value


_OPEN_METHODS = ("ServerLive", "ServerReady")  # answered without the token, as the HTTP health routes
_NOT_OFFERED_METHODS = {
    "RepositoryModelLoad": "model_control",
    "RepositoryModelUnload": "model_control",
    "SystemSharedMemoryStatus": "system_shared_memory",
    "SystemSharedMemoryRegister": "system_shared_memory",
    "SystemSharedMemoryUnregister": "system_shared_memory",
    "CudaSharedMemoryStatus": "cuda_shared_memory",
    "CudaSharedMemoryRegister": "cuda_shared_memory",
    "CudaSharedMemoryUnregister": "cuda_shared_memory",
    "TraceSetting": "trace",
}
"""Each RPC the service does not offer, and the entry of :data:`service.dataplane.NOT_OFFERED` saying why."""
_METHODS = pb.DESCRIPTOR.services_by_name["GRPCInferenceService"].methods
IMPLEMENTED_METHODS = tuple(
    m.name
    for m in _METHODS
    if getattr(InferenceServicer, m.name) is not getattr(pb_grpc.GRPCInferenceServiceServicer, m.name)
)


def _behaviour(servicer: InferenceServicer, method: str):
    """The handler grpc calls for ``method``: the servicer's own, or :meth:`InferenceServicer.unimplemented`;
    a message that did not decode goes to :meth:`InferenceServicer.undecodable`."""
    if method not in IMPLEMENTED_METHODS:

        async def refuse(request, context):
            return await servicer.unimplemented(method, context)

        return refuse
    implementation = getattr(servicer, method)

    async def call(request, context):  # grpc.aio awaits only a coroutine function's result
        if isinstance(request, Undecodable):
            return await servicer.undecodable(method, request, context)
        return await implementation(request, context)

    return call


def add_inference_service(servicer: InferenceServicer, server) -> None:
    """Register ``inference.GRPCInferenceService`` as ``service_pb2_grpc`` would, but with requests that
    fail to decode and RPCs not implemented answered by the servicer (a status and a sentence, counted)
    instead of grpc's UNKNOWN with an ERROR traceback."""
    handlers = {}
    for method in _METHODS:
        decode = _decoder(getattr(pb, method.input_type.name))
        encode = getattr(pb, method.output_type.name).SerializeToString
        if method.client_streaming and method.server_streaming:
            behaviour = servicer.ModelStreamInfer
            handlers[method.name] = grpc.stream_stream_rpc_method_handler(
                behaviour, request_deserializer=decode, response_serializer=encode
            )
        elif not (method.client_streaming or method.server_streaming):
            handlers[method.name] = grpc.unary_unary_rpc_method_handler(
                _behaviour(servicer, method.name), request_deserializer=decode, response_serializer=encode
            )
        else:  # no such RPC in the protocol today; grpc answers UNIMPLEMENTED for an unregistered one
            continue
    server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(SERVICE_NAME, handlers),))


class _CheckedHealthServicer(health_aio.HealthServicer):
    """grpc's health servicer whose ``Check`` first brings the status up to date (``refresh``), so a
    check right after readiness changed agrees with ``/v2/health/ready``; ``Watch`` streams follow the
    status as :class:`ReadinessHealth` polls it."""

    def __init__(self, refresh):
        super().__init__()
        self._refresh = refresh

    async def Check(self, request, context):  # noqa: N802 - the generated method name
        await self._refresh()
        return await super().Check(request, context)


class ReadinessHealth:
    """The standard ``grpc.health.v1.Health`` service: SERVING for the server ('') and the
    inference service once the models are warm, NOT_SERVING while loading or draining. ``Check``
    answers the readiness at the moment of the call; watchers get each change within
    ``HEALTH_POLL_S``."""

    def __init__(self, plane: DataPlane):
        self.plane = plane
        self.servicer = _CheckedHealthServicer(self.refresh)
        self._task: asyncio.Task | None = None
        self._current: bool | None = None

    def serving(self) -> bool:
        return self.plane.ready().ready

    async def _publish(self, serving: bool) -> None:
        status = health_pb2.HealthCheckResponse.SERVING if serving else health_pb2.HealthCheckResponse.NOT_SERVING
        for service in ("", SERVICE_NAME):
            await self.servicer.set(service, status)
        self._current = serving

    async def refresh(self) -> None:
        """Publish the readiness if it changed since the last publication (not after shutdown began:
        the servicer then answers NOT_SERVING for good)."""
        serving = self.serving()
        if serving != self._current:
            await self._publish(serving)

    async def _follow(self) -> None:
        while True:
            await self.refresh()
            await asyncio.sleep(HEALTH_POLL_S)

    async def start(self) -> None:
        await self._publish(False)
        self._task = asyncio.get_running_loop().create_task(self._follow(), name="gssc-grpc-health")

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        await self.servicer.enter_graceful_shutdown()


GRPC_PORT_SETTING = "setting grpc_port (GSSC_GRPC_PORT, gssc serve --grpc-port; 0: no gRPC)"


def grpc_listen_error(address: str, why: str) -> str:
    return f"cannot listen for gRPC on {address}: {why}; choose another port: {GRPC_PORT_SETTING}"


def _address(host: str, port: int) -> str:
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


class GrpcServer:
    """The gRPC listener of one service process."""

    def __init__(self, plane: DataPlane):
        self.state = plane.state
        settings = plane.state.settings
        receive, send = max_message_bytes(settings)
        self.server = grpc.aio.server(
            options=[
                ("grpc.max_receive_message_length", receive),
                ("grpc.max_send_message_length", send),
                # a taken port is an error, not a port two servers silently share (grpc's default on Linux)
                ("grpc.so_reuseport", 0),
            ]
        )
        add_inference_service(InferenceServicer(plane), self.server)
        self.health = ReadinessHealth(plane)
        health_pb2_grpc.add_HealthServicer_to_server(self.health.servicer, self.server)
        self.port: int | None = None

    async def start(self) -> int:
        settings = self.state.settings
        address = _address(settings.host, settings.grpc_port)
        try:
            self.port = self.server.add_insecure_port(address)
        except RuntimeError:
            self.port = 0
        if not self.port:
            raise ListenError(grpc_listen_error(address, "the port is in use or the address is not this machine's"))
        await self.server.start()
        await self.health.start()
        logger.info("gRPC (inference.GRPCInferenceService, grpc.health.v1) on %s", _address(settings.host, self.port))
        return self.port

    async def stop(self, grace_s: float = STOP_GRACE_S) -> None:
        await self.health.stop()
        await self.server.stop(grace_s)
