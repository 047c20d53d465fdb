"""The gRPC transport of the clients (:class:`GrpcClient`, :class:`AsyncGrpcClient`): the KServe v2 / Triton ``inference.GRPCInferenceService`` (the
generated stubs ``tritonclient[grpc]`` ships) on ``grpc.aio``, with the same tensors, parameters
and results as the HTTP inference-protocol client (:func:`clients.client.v2_completion_request`,
:func:`~clients.client.v2_completion_result`). Errors are :class:`clients.client.GSSCError` with the
HTTP status the service answers for the same error on HTTP (RESOURCE_EXHAUSTED 429, UNAVAILABLE
503, DEADLINE_EXCEEDED 504, ...), so callers count both transports alike.

``grpc://HOST:PORT`` names a gRPC server (:func:`grpc_target`).
"""

from __future__ import annotations

import time
from typing import Iterable

import numpy as np

from clients.client import CompletionResult, GSSCError, v2_completion_request, v2_completion_result
from models.outputs import OIP_DATATYPES

GRPC_SCHEME = "grpc://"
MAX_MESSAGE_BYTES = 2**31 - 1  # what tritonclient.grpc allows: a full batch of full-grid outputs fits
HTTP_STATUS = {
    "INVALID_ARGUMENT": 400,
    "UNAUTHENTICATED": 401,
    "NOT_FOUND": 404,
    "RESOURCE_EXHAUSTED": 429,
    "CANCELLED": 499,
    "UNAVAILABLE": 503,
    "DEADLINE_EXCEEDED": 504,
}
"""gRPC status code -> the HTTP status of the same service error (anything else: 500)."""


def is_grpc_url(url: str) -> bool:
    return url.startswith(GRPC_SCHEME)


def grpc_target(url: str) -> str:
    """``grpc://HOST:PORT`` -> ``HOST:PORT`` (the channel target); ValueError otherwise."""
    if not is_grpc_url(url):
        raise ValueError(f"{url!r} is not a gRPC server URL grpc://HOST:PORT")
    target = url[len(GRPC_SCHEME) :].rstrip("/")
    host, sep, port = target.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise ValueError(f"{url!r}: give grpc://HOST:PORT")
    return target


def infer_request(model: str, inputs, outputs: Iterable[str], parameters: dict):
    """A ``ModelInferRequest``: the tensors as ``raw_input_contents``, the parameters typed."""
    from tritonclient.grpc import service_pb2

    request = service_pb2.ModelInferRequest(model_name=model)
    for tensor in inputs:
        request.inputs.add(name=tensor.name, datatype=tensor.datatype, shape=list(tensor.data.shape))
        request.raw_input_contents.append(np.ascontiguousarray(tensor.data).tobytes())
    for name in outputs:
        request.outputs.add(name=name)
    for key, value in parameters.items():
        if isinstance(value, bool):
            request.parameters[key].bool_param = value
        elif isinstance(value, int):
            request.parameters[key].int64_param = value
        else:
            request.parameters[key].string_param = str(value)
    return request


def completion_result(response, model: str, latency_s: float) -> CompletionResult:
    arrays = {
        out.name: np.frombuffer(raw, dtype=np.dtype(OIP_DATATYPES[out.datatype])).reshape(list(out.shape))
        for out, raw in zip(response.outputs, response.raw_output_contents)
    }
    result = v2_completion_result(arrays)
    result.latency_s, result.model = latency_s, model
    return result


def _error(exc, target: str) -> GSSCError:
    code = exc.code().name
    return GSSCError(HTTP_STATUS.get(code, 500), f"{code}: {exc.details()}", f"{GRPC_SCHEME}{target}")


def _channel_options() -> list[tuple[str, int]]:
    return [("grpc.max_receive_message_length", MAX_MESSAGE_BYTES), ("grpc.max_send_message_length", MAX_MESSAGE_BYTES)]


class _GrpcBase:
    """The channel (blocking or ``grpc.aio``), stub, bearer metadata and deadline of a client."""

    _aio = False

    def __init__(self, url: str, *, token: str | None = None, timeout_s: float = 300.0):
        import grpc
        from tritonclient.grpc import service_pb2_grpc

        self._grpc = grpc
        self.target = grpc_target(url)
        self.timeout_s = timeout_s
        self.metadata = (("authorization", f"Bearer {token}"),) if token else ()
        open_channel = grpc.aio.insecure_channel if self._aio else grpc.insecure_channel
        self.channel = open_channel(self.target, options=_channel_options())
        self.stub = service_pb2_grpc.GRPCInferenceServiceStub(self.channel)


class GrpcClient(_GrpcBase):
    """Blocking inference over gRPC: ``complete_v2`` as :meth:`clients.client.GSSCClient.complete_v2`."""

    def close(self) -> None:
        self.channel.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def complete_v2(
        self,
        model: str,
        occupancy=None,
        base_labels=None,
        *,
        steps=None,
        tta=None,
        outputs: Iterable[str] = ("labels", "bev"),
    ) -> CompletionResult:
        inputs, names, parameters = v2_completion_request(occupancy, base_labels, steps=steps, tta=tta, outputs=outputs)
        t0 = time.perf_counter()
        try:
            response = self.stub.ModelInfer(
                infer_request(model, inputs, names, parameters), metadata=self.metadata, timeout=self.timeout_s
            )
        except self._grpc.RpcError as exc:
            raise _error(exc, self.target) from None
        return completion_result(response, model, time.perf_counter() - t0)


class AsyncGrpcClient(_GrpcBase):
    """Inference over gRPC: ``complete_v2`` as :meth:`clients.client.AsyncGSSCClient.complete_v2`."""

    _aio = True

    async def aclose(self) -> None:
        await self.channel.close()

    async def __aenter__(self):
        return self

    async def __aexit__(self, *exc):
        await self.aclose()

    async def complete_v2(
        self,
        model: str,
        occupancy=None,
        base_labels=None,
        *,
        steps=None,
        tta=None,
        outputs: Iterable[str] = ("labels", "bev"),
    ) -> CompletionResult:
        inputs, names, parameters = v2_completion_request(occupancy, base_labels, steps=steps, tta=tta, outputs=outputs)
        t0 = time.perf_counter()
        try:
            response = await self.stub.ModelInfer(
                infer_request(model, inputs, names, parameters), metadata=self.metadata, timeout=self.timeout_s
            )
        except self._grpc.aio.AioRpcError as exc:
            raise _error(exc, self.target) from None
        return completion_result(response, model, time.perf_counter() - t0)
