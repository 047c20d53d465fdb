"""Dependencies the routes share: the service state and its core (:mod:`service.dataplane`), the bearer-token checks (API routes; browser
pages), the refusal of the content types a browser sends cross-origin without asking, bounded body
reading."""

from __future__ import annotations

import asyncio
import hmac
import json
import secrets
import time
from typing import Annotated, Any

import numpy as np
from fastapi import Depends, Request, Response
from starlette.requests import ClientDisconnect

from service.codecs import decode_content
from service.dataplane import DataPlane
from service.errors import (
    BadInput,
    ClientGone,
    NotReady,
    PayloadTooLarge,
    RequestTimeout,
    Unauthorized,
    UnsupportedMediaType,
)
from service.inference import ServiceState
from service.routes.json_text import JSONTooDeep, parse_json
from service.security import TOKEN_QUERY, query_token

MAX_JSON_DEPTH = 64
"""The deepest JSON nesting (objects and arrays) a request body may hold; deeper is 400. Python's
parser recurses per level (a body nested 50,000 deep would raise RecursionError), and no valid
request needs more than a handful of levels (OIP ``data`` of a ``[B, X, Y, Z]`` tensor: 6)."""


def get_state(request: Request) -> ServiceState:
    return request.app.state.service


State = Annotated[ServiceState, Depends(get_state)]


def get_dataplane(request: Request) -> DataPlane:
    return request.app.state.dataplane


Plane = Annotated[DataPlane, Depends(get_dataplane)]


TOKEN_COOKIE = "gssc_token"
SIMPLE_CONTENT_TYPES = ("text/plain", "application/x-www-form-urlencoded", "multipart/form-data")
"""The content types of a CORS "simple request": a browser POSTs them to any origin without a
preflight, so a route that accepted them could be driven by any web page."""


def _check_token(presented: str | None, state: ServiceState, missing: str) -> None:
    token = state.settings.api_token
    if token is None:
        return
    if not presented:
        raise Unauthorized(missing)
    if not hmac.compare_digest(presented.strip().encode(), token.get_secret_value().encode()):
        raise Unauthorized("invalid bearer token")


def _bearer(request: Request) -> str | None:
    scheme, _, value = request.headers.get("authorization", "").partition(" ")
    return value if scheme.lower() == "bearer" and value else None


def require_token(request: Request, state: State) -> None:
    """401 unless the configured bearer token is presented (no token configured: open)."""
    _check_token(_bearer(request), state, "missing bearer token: send 'Authorization: Bearer <token>'")


def require_page_token(request: Request, state: State) -> None:
    """The token check of the browser pages (``/docs``, ``/redoc``, ``/openapi.json``, ``/viewer``):
    the bearer header, or the ``token`` query parameter (a link a browser can open), or the
    ``gssc_token`` cookie that :func:`remember_token` sets after a query-parameter visit."""
    presented = _bearer(request) or _query_token(request) or request.cookies.get(TOKEN_COOKIE)
    _check_token(
        presented,
        state,
        "missing bearer token: send 'Authorization: Bearer <token>', or open "
        f"{request.url.path}?{TOKEN_QUERY}=<token> in a browser",
    )


def _query_token(request: Request) -> str | None:
    return query_token(request.scope.get("query_string", b"").decode("latin-1"))


def remember_token(request: Request, response: Response) -> Response:
    """After a page was opened with ``?token=`` (already checked), keep the token in an HttpOnly,
    SameSite=Strict cookie so the page's own requests (scripts, the OpenAPI document) carry it."""
    token = _query_token(request)
    if token and request.app.state.service.settings.api_token is not None:
        response.set_cookie(
            TOKEN_COOKIE, token, httponly=True, samesite="strict", path="/", secure=request.url.scheme == "https"
        )
    return response


def media_type(request: Request) -> str:
    """The request's ``Content-Type`` without parameters, lower case ('' when absent)."""
    return (request.headers.get("content-type") or "").split(";")[0].strip().lower()


PREFLIGHTED_HEADERS = ("inference-header-content-length",)
"""Headers a browser sends cross-origin only after a preflight (they are not CORS-safelisted): a
request carrying one is no ``no-cors`` request, so it may come without a ``Content-Type`` (the
official ``tritonclient.http`` sends binary OIP requests so: its header length and no type)."""


def refuse_simple_content_types(accepted: str):
    """A dependency: 415 naming ``accepted`` for a body of one of :data:`SIMPLE_CONTENT_TYPES`, and for
    a body without ``Content-Type`` unless a :data:`PREFLIGHTED_HEADERS` header comes with it: a
    browser's ``fetch(..., {mode: "no-cors"})`` of a Blob or an ArrayBuffer sends none, without asking."""

    def check(request: Request) -> None:
        media = media_type(request)
        if media in SIMPLE_CONTENT_TYPES:
            raise UnsupportedMediaType(
                f"Content-Type {media} is not accepted on {request.url.path} (a browser may send it from any "
                f"web page without asking); send {accepted}"
            )
        if not media and not any(name in request.headers for name in PREFLIGHTED_HEADERS):
            raise UnsupportedMediaType(
                f"a body without Content-Type is not accepted on {request.url.path} (a browser may send one from "
                f"any web page without asking); send {accepted}"
            )

    return Depends(check)


def reject_unknown_query(request: Request) -> None:
    """400 naming the query parameters the matched route does not declare (and the ones it does), so
    a typo such as ``?step=100`` is an error instead of silently running the default."""
    if not request.query_params:
        return
    known = _declared_query(request.scope.get("route"))
    unknown = sorted(set(request.query_params.keys()) - known)
    if unknown:
        raise BadInput(f"unknown query parameters {unknown}; known: {sorted(known) if known else 'none'}")


def _declared_query(route: Any) -> frozenset[str]:
    """The aliases of every query parameter ``route`` (its endpoint and dependencies) declares
    (collected once, kept on the route)."""
    known = getattr(route, "_gssc_query_params", None)
    if known is None:
        names: set[str] = set()
        stack = [getattr(route, "dependant", None)]
        while stack:
            dependant = stack.pop()
            if dependant is None:
                continue
            names.update(getattr(f, "alias", None) or f.name for f in dependant.query_params)
            stack.extend(dependant.dependencies)
        known = frozenset(names)
        if route is not None:
            route._gssc_query_params = known
    return known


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
    stall_s = state.settings.body_read_timeout_s
    stream = request.stream()
    try:
        while True:
            chunk = await _next_chunk(stream, state, stall_s, size)
            if chunk is None:
                break
            size += len(chunk)
            if size > limit:
                raise PayloadTooLarge(f"body exceeds the limit of {limit:,} bytes")
            chunks.append(chunk)
    except ClientDisconnect:  # closed mid-body: a client event (499), not a server error
        raise ClientGone(f"the client disconnected after {size:,} bytes of the body") from None
    body = await off_loop(  # a 24 MiB zstd body decodes in a worker thread, not on the event loop
        decode_content, b"".join(chunks), request.headers.get("content-encoding"), state.settings.max_decompressed_bytes
    )
    return body, time.monotonic() - started


DRAIN_POLL_S = 0.1
"""How often a body read that is waiting for bytes looks whether the service began to drain."""


async def _next_chunk(stream, state: ServiceState, stall_s: float, size: int) -> bytes | None:
    """The body's next chunk (None at its end). A stalled client (part of a body, then nothing) gets 408
    after ``stall_s``; a body still uploading when the service begins to drain gets 503 at once (it is
    not accepted work yet, and waiting for it would hold the shutdown up to ``stall_s``)."""
    pending = asyncio.ensure_future(anext(stream))
    stalled_at = time.monotonic() + stall_s
    try:
        while True:
            if state.draining:
                raise NotReady(
                    f"the service is shutting down: the request body was still uploading "
                    f"({size:,} bytes so far); retry (another replica)"
                )
            left = stalled_at - time.monotonic()
            if left <= 0:
                raise RequestTimeout(
                    f"the request body stalled: no bytes for {stall_s:g} s after {size:,} bytes "
                    "(setting body_read_timeout_s)"
                )
            done, _ = await asyncio.wait({pending}, timeout=min(DRAIN_POLL_S, left))
            if done:
                try:
                    return pending.result()
                except StopAsyncIteration:
                    return None
    finally:
        if not pending.done():
            pending.cancel()


async def off_loop(function, *args):
    """``function(*args)`` in a worker thread, so the event loop keeps serving (``/livez``, other
    requests) while a large answer (a 44 MB JSON one) is encoded; ``deploy/livez_during_encode.py``
    measures it against the code before."""
    return await asyncio.to_thread(function, *args)


JSON_ARRAY_CHUNK = 16_384
"""Elements encoded per call by :func:`json_array`: ``tolist()`` and ``json.dumps`` are single C calls
that hold the GIL throughout, so a 2-million-element tensor in one call would block the event loop
even from a worker thread; in chunks, the loop gets the GIL back between them."""


class RawJSON:
    """JSON text already encoded (:func:`json_array`), spliced into the answer by :func:`json_bytes`."""

    __slots__ = ("text",)

    def __init__(self, text: bytes):
        self.text = text


def json_array(array: np.ndarray) -> RawJSON:
    """A flat JSON list of ``array``'s numbers, the same text ``json.dumps(array.tolist())`` gives
    (compact), encoded :data:`JSON_ARRAY_CHUNK` elements at a time."""
    flat = array.reshape(-1)
    parts = [
        json.dumps(flat[i : i + JSON_ARRAY_CHUNK].tolist(), allow_nan=False, separators=(",", ":"))[1:-1].encode()
        for i in range(0, flat.size, JSON_ARRAY_CHUNK)
    ]
    return RawJSON(b"[" + b",".join(parts) + b"]")


def json_bytes(content: Any) -> bytes:
    """``content`` as the JSON bytes Starlette's ``JSONResponse`` sends (compact, UTF-8, no NaN), with
    every :class:`RawJSON` in it spliced in as its text."""
    raws: list[bytes] = []
    token = f"gssc-raw-{secrets.token_hex(8)}-"

    def placeholder(value: Any) -> str:
        if not isinstance(value, RawJSON):
            raise TypeError(f"{type(value).__name__} is not JSON serializable")
        raws.append(value.text)
        return f"{token}{len(raws) - 1}"

    text = json.dumps(
        content, ensure_ascii=False, allow_nan=False, indent=None, separators=(",", ":"), default=placeholder
    ).encode("utf-8")
    if not raws:
        return text
    pieces = text.split(f'"{token}'.encode())
    out = [pieces[0]]
    for piece in pieces[1:]:  # '<index>"<rest>'
        index, _, rest = piece.partition(b'"')
        out += [raws[int(index)], rest]
    return b"".join(out)


async def json_response(content: Any, headers: dict[str, str] | None = None) -> Response:
    """A JSON answer whose body is serialised off the event loop (:func:`off_loop`)."""
    return Response(await off_loop(json_bytes, content), media_type="application/json", headers=headers)


def parse_json_object(body: bytes, what: str) -> dict[str, Any]:
    """A JSON object from ``body``; 400 naming the problem otherwise (malformed, not UTF-8, nested
    deeper than :data:`MAX_JSON_DEPTH`, an integer of more digits than Python converts)."""
    try:  # json.loads in pieces: a worker thread running it keeps the GIL for no more than a few ms
        data = parse_json(body, MAX_JSON_DEPTH)
    except JSONTooDeep as exc:
        raise BadInput(f"{what}: {exc}") from None
    except (ValueError, RecursionError) as exc:  # JSONDecodeError, UnicodeDecodeError, int digit limit
        raise BadInput(f"{what}: malformed JSON ({exc})") from None
    if not isinstance(data, dict):
        raise BadInput(f"{what}: expected a JSON object, got {type(data).__name__}")
    return data
