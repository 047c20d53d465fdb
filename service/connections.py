"""Connection limits: uvicorn's httptools protocol with the bounds a production HTTP server in front
of an inference server enforces (nginx's ``client_header_timeout``, ``keepalive_timeout``,
``large_client_header_buffers``, ``limit_conn``; Envoy's ``request_headers_timeout``, ``idle_timeout``,
``max_request_headers_kb``, ``max_headers_count``), so no client holds a socket, a buffer or the
parser for long without sending a request:

- a connection with no request under way (a new one before its first byte, or one kept alive between
  requests) is closed after ``keep_alive_timeout_s`` (uvicorn arms that timer only after a response,
  so a connection that never sent a byte was held for ever);
- a request's line and headers must be complete within ``header_timeout_s`` of its first byte: else
  408 and the connection closes (a header block trickled one line per 10 s was never cut);
- the request line and headers may hold at most ``max_header_bytes`` bytes and ``max_header_count``
  header fields: else 431, counted on the wire as they arrive, so a 64 MB header is refused after
  about ``max_header_bytes`` (plus one read) instead of being buffered;
- at most ``max_connections`` connections are open: one more is answered 503 with ``Retry-After``
  and closed at once (it was accepted until the process ran out of descriptors);
- every answer here is a JSON ``{"error": ...}`` with ``Connection: close``, uvicorn's own 400 for
  an unparsable request too, counted in ``gssc_requests_total`` (route ``connection``);
- a refused connection is closed the way nginx's lingering close does it: the answer, then a FIN
  (``write_eof``), reading paused, and the socket closed :data:`LINGER_S` later. Closing at once while
  the client is still sending (the rest of a 64 MB header) makes the kernel answer with a reset that
  can reach the client before it has read the refusal; with reading paused, the client's sends stall
  on a full window instead of being buffered.

The second ``Host`` header is refused by :class:`service.security.RequestGuard` (400, JSON).
"""

from __future__ import annotations

import json
from asyncio import TimerHandle
from dataclasses import dataclass
from typing import Callable

from uvicorn.protocols.http.httptools_impl import STATUS_LINE, HttpToolsProtocol

from service.settings import ServiceSettings

CONNECTION_ROUTE = "connection"
"""The ``route`` label of the answers this module gives (no route ever saw the request)."""
_LINE_OVERHEAD = 4  # ": " and CRLF of a header line, the spaces and CRLF of the request line
LINGER_S = 1.0
"""How long a refused connection stays half-closed (the answer sent, reading paused) before it closes."""


@dataclass(frozen=True)
class ConnectionLimits:
    header_timeout_s: float
    keep_alive_timeout_s: float
    max_header_bytes: int
    max_header_count: int
    max_connections: int

    @classmethod
    def from_settings(cls, settings: ServiceSettings) -> "ConnectionLimits":
        return cls(
            header_timeout_s=settings.header_timeout_s,
            keep_alive_timeout_s=settings.keep_alive_timeout_s,
            max_header_bytes=settings.max_header_bytes,
            max_header_count=settings.max_header_count,
            max_connections=settings.max_connections,
        )


class _HeaderLimit(Exception):
    """Raised from a parser callback to stop parsing (httptools then raises HttpParserCallbackError)."""


class BoundedHttpProtocol(HttpToolsProtocol):
    """uvicorn's httptools protocol with :class:`ConnectionLimits` (see the module docstring);
    :func:`bounded_protocol` makes the class uvicorn is given."""

    limits: ConnectionLimits
    on_refusal: Callable[[int], None] = staticmethod(lambda status: None)

    def connection_made(self, transport) -> None:
        super().connection_made(transport)
        self._header_timer: TimerHandle | None = None
        self._refusal: tuple[int, str] | None = None
        self._refused = False
        self._awaiting_headers = True
        self._header_bytes = self._header_count = self._wire_bytes = 0
        if len(self.connections) > self.limits.max_connections:
            self._refuse(
                503,
                f"too many open connections (the limit is {self.limits.max_connections}, GSSC_MAX_CONNECTIONS); "
                "retry later",
                retry_after=1,
                linger=False,  # nothing was read: a close sends a FIN, not a reset
            )
            return
        # idle from the start, not only after a first response (uvicorn's keep-alive timer)
        self.timeout_keep_alive_task = self.loop.call_later(self.timeout_keep_alive, self.timeout_keep_alive_handler)

    def connection_lost(self, exc) -> None:
        self._cancel_header_timer()
        super().connection_lost(exc)

    def data_received(self, data: bytes) -> None:
        if self.transport.is_closing() or self._refused:
            return
        awaiting = self._awaiting_headers
        if awaiting:
            self._arm_header_timer()
        super().data_received(data)
        # a read that began and ended inside the header block was all header bytes, counted as they
        # arrive: the parser's callbacks see a header only once it is complete
        if awaiting and self._awaiting_headers and not self.transport.is_closing() and not self._refused:
            self._wire_bytes += len(data)
            if self._wire_bytes > self.limits.max_header_bytes:
                self._refuse(431, self._too_large())

    # --- parser callbacks
    def on_message_begin(self) -> None:
        super().on_message_begin()
        self._awaiting_headers = True
        self._header_bytes = self._header_count = self._wire_bytes = 0
        self._arm_header_timer()

    def on_url(self, url: bytes) -> None:
        self._count(len(url) + _LINE_OVERHEAD, fields=0)
        super().on_url(url)

    def on_header(self, name: bytes, value: bytes) -> None:
        self._count(len(name) + len(value) + _LINE_OVERHEAD, fields=1)
        super().on_header(name, value)

    def on_headers_complete(self) -> None:
        self._awaiting_headers = False
        self._cancel_header_timer()
        super().on_headers_complete()

    # --- limits
    def _count(self, size: int, fields: int) -> None:
        self._header_count += fields
        self._header_bytes += size
        if self._header_count > self.limits.max_header_count:
            self._refusal = (
                431,
                f"more than {self.limits.max_header_count} header fields (the limit, GSSC_MAX_HEADER_COUNT)",
            )
            raise _HeaderLimit
        if self._header_bytes > self.limits.max_header_bytes:
            self._refusal = (431, self._too_large())
            raise _HeaderLimit

    def _too_large(self) -> str:
        return (
            f"the request line and headers exceed {self.limits.max_header_bytes:,} bytes "
            "(the limit, GSSC_MAX_HEADER_BYTES)"
        )

    def _arm_header_timer(self) -> None:
        if self._header_timer is None:
            self._header_timer = self.loop.call_later(self.limits.header_timeout_s, self._headers_too_slow)

    def _cancel_header_timer(self) -> None:
        if self._header_timer is not None:
            self._header_timer.cancel()
            self._header_timer = None

    def _headers_too_slow(self) -> None:
        self._header_timer = None
        if self._awaiting_headers and not self.transport.is_closing() and not self._refused:
            self._refuse(
                408,
                f"the request line and headers were not complete within {self.limits.header_timeout_s:g} s "
                "(the limit, GSSC_HEADER_TIMEOUT_S)",
            )

    def send_400_response(self, msg: str) -> None:
        """uvicorn's answer to an unparsable request, or to a header limit a callback hit: JSON."""
        status, message = self._refusal or (400, f"{msg.rstrip('.')}: not a well-formed HTTP/1.1 request")
        self._refuse(status, message)

    def _refuse(self, status: int, message: str, retry_after: int | None = None, linger: bool = True) -> None:
        self._cancel_header_timer()
        self._unset_keepalive_if_required()
        body = json.dumps({"error": message}).encode()
        head = [STATUS_LINE[status]]
        for name, value in self.server_state.default_headers:
            head += [name, b": ", value, b"\r\n"]
        head += [
            b"content-type: application/json\r\n",
            b"content-length: %d\r\n" % len(body),
            b"connection: close\r\n",
        ]
        if retry_after is not None:
            head.append(b"retry-after: %d\r\n" % retry_after)
        self._refused = True
        self.transport.write(b"".join(head) + b"\r\n" + body)
        if linger and self.transport.can_write_eof():
            self.transport.pause_reading()
            self.transport.write_eof()
            self.loop.call_later(LINGER_S, self.transport.close)
        else:
            self.transport.close()
        self.on_refusal(status)


def bounded_protocol(settings: ServiceSettings, on_refusal: Callable[[int], None] | None = None) -> type:
    """The protocol class for ``uvicorn.Config(http=...)`` with the limits of ``settings``."""
    attributes = {"limits": ConnectionLimits.from_settings(settings)}
    if on_refusal is not None:
        attributes["on_refusal"] = staticmethod(on_refusal)
    return type("BoundedHttpProtocol", (BoundedHttpProtocol,), attributes)
