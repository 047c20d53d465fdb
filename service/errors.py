"""Service errors: one exception type carrying an HTTP status, and the handlers that turn every
error (ours, FastAPI's validation errors, Starlette's HTTP errors, anything unexpected) into a JSON
body ``{"error": "..."}`` — the shape the Open Inference Protocol prescribes, used on every route."""

from __future__ import annotations

import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect

logger = logging.getLogger(__name__)


class ServiceError(Exception):
    """An error answered with ``status`` and ``{"error": message}``; ``headers`` are added."""

    status: int = 400

    def __init__(self, message: str, *, status: int | None = None, headers: dict[str, str] | None = None):
        super().__init__(message)
        self.message = message
        if status is not None:
            self.status = status
        self.headers = headers or {}


class ListenError(OSError):
    """A frontend cannot listen on its address (the port is taken, the host is not this machine's); the
    message names the setting to change."""


class BadInput(ServiceError):
    """The request body or its parameters are malformed (wrong size, dtype, value range)."""

    status = 400


class UnprocessableInput(ServiceError):
    """Well-formed but unusable parameters (e.g. steps out of range)."""

    status = 422


class PayloadTooLarge(ServiceError):
    status = 413


class RequestTimeout(ServiceError):
    """The client stalled while sending its body; the connection closes after the answer (the rest
    of the body was never read)."""

    status = 408

    def __init__(self, message: str):
        super().__init__(message, headers={"Connection": "close"})


class UnsupportedMediaType(ServiceError):
    status = 415


class Unauthorized(ServiceError):
    status = 401

    def __init__(self, message: str):
        super().__init__(message, headers={"WWW-Authenticate": "Bearer"})


class NotFound(ServiceError):
    status = 404


class QueueFull(ServiceError):
    status = 429

    def __init__(self, message: str, retry_after_s: int):
        super().__init__(message, headers={"Retry-After": str(max(1, int(retry_after_s)))})


class NotReady(ServiceError):
    status = 503

    def __init__(self, message: str, retry_after_s: int = 1):
        super().__init__(message, headers={"Retry-After": str(max(1, int(retry_after_s)))})


class DeadlineExceeded(ServiceError):
    status = 504


class WorkStopped(ServiceError):
    """The pipeline stopped a running batch between two steps because nobody waited for it any more
    (each request then gets :class:`ClientGone` or :class:`DeadlineExceeded`)."""

    status = 499


class ClientGone(ServiceError):
    """The client disconnected before its answer was ready (its work was cancelled). The status is
    nginx's 499 convention; nobody reads this response, but the request still ends exactly once."""

    status = 499


def error_response(status: int, message: str, headers: dict[str, str] | None = None) -> JSONResponse:
    # a message may quote client text: lone surrogates (valid in JSON escapes, not in UTF-8) become
    # \udXXX escapes instead of failing the UTF-8 encoding of the error itself
    message = str(message).encode("utf-8", "backslashreplace").decode("utf-8")
    return JSONResponse({"error": message}, status_code=status, headers=headers)


def _describe_validation(exc: RequestValidationError) -> str:
    parts = []
    for err in exc.errors():
        where = ".".join(str(p) for p in err.get("loc", ()) if p != "body") or "request"
        parts.append(f"{where}: {err.get('msg', 'invalid')}")
    return "invalid request: " + "; ".join(parts)


def install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(ServiceError)
    async def _service_error(request: Request, exc: ServiceError) -> JSONResponse:
        return error_response(exc.status, exc.message, exc.headers)

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
        return error_response(422, _describe_validation(exc))

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        message = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
        if exc.status_code == 404 and message == "Not Found":
            message = f"no route {request.method} {request.url.path}"
        return error_response(exc.status_code, message, getattr(exc, "headers", None))

    @app.exception_handler(ClientDisconnect)
    async def _client_disconnect(request: Request, exc: ClientDisconnect) -> JSONResponse:
        # wherever the body was being read: a client event, counted as 499, without a traceback
        logger.info("client disconnected during %s %s", request.method, request.url.path)
        return error_response(ClientGone.status, "the client disconnected before the request was read")

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        logger.exception("unhandled error on %s %s", request.method, request.url.path)
        return error_response(500, f"internal error: {type(exc).__name__}")
