"""Dependencies the routes share: the service state, the bearer-token check, bounded body reading."""

from __future__ import annotations

import hmac
import json
import time
from typing import Annotated, Any

from fastapi import Depends, Request

from service.codecs import decode_content
from service.errors import BadInput, PayloadTooLarge, Unauthorized
from service.inference import ServiceState


def get_state(request: Request) -> ServiceState:
    return request.app.state.service


State = Annotated[ServiceState, Depends(get_state)]


def require_token(request: Request, state: State) -> None:
    """401 unless the configured bearer token is presented (no token configured: open)."""
    token = state.settings.api_token
    if token is None:
        return
    header = request.headers.get("authorization", "")
    scheme, _, value = header.partition(" ")
    if scheme.lower() != "bearer" or not value:
        raise Unauthorized("missing bearer token: send 'Authorization: Bearer <token>'")
    if not hmac.compare_digest(value.strip().encode(), token.get_secret_value().encode()):
        raise Unauthorized("invalid bearer token")


def label_model(request: Request, model: str) -> None:
    """Name the model a request used, for the ``model`` label of the request counter."""
    request.scope.setdefault("gssc", {})["model"] = model


async def read_body(request: Request, state: ServiceState) -> tuple[bytes, float]:
    """The request body, decoded from its content coding, within the size limits (413 otherwise).
    Returns (body, seconds spent reading and decoding)."""
    started = time.monotonic()
    limit = state.settings.max_body_bytes
    declared = request.headers.get("content-length")
    if declared is not None:
        try:
            declared_bytes = int(declared)
        except ValueError:
            raise BadInput(f"Content-Length {declared!r} is not a number") from None
        if declared_bytes > limit:
            raise PayloadTooLarge(f"body of {declared_bytes:,} bytes exceeds the limit of {limit:,} bytes")
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > limit:
            raise PayloadTooLarge(f"body exceeds the limit of {limit:,} bytes")
        chunks.append(chunk)
    body = decode_content(b"".join(chunks), request.headers.get("content-encoding"),
                          state.settings.max_decompressed_bytes)
    return body, time.monotonic() - started


def parse_json_object(body: bytes, what: str) -> dict[str, Any]:
    """A JSON object from ``body``; 400 naming the problem otherwise."""
    try:
        data = json.loads(body)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise BadInput(f"{what}: malformed JSON ({exc})") from None
    if not isinstance(data, dict):
        raise BadInput(f"{what}: expected a JSON object, got {type(data).__name__}")
    return data
