"""Closed by default: which ``Host`` names the service answers (DNS-rebinding defence) and which
origins may call it cross-origin (CORS, off unless ``cors_origins`` names them).

``RequestGuard`` is an ASGI middleware that runs before any route:

- a request with more than one ``Host`` header gets 400 ``{"error": ...}``;
- a request whose ``Host`` header is not an allowed name gets 400 ``{"error": ...}`` naming the host
  and ``GSSC_ALLOWED_HOSTS``. A DNS-rebinding page reaches a loopback service under the attacker's
  own domain name, which its browser sends as ``Host``; so on a loopback bind only the loopback names
  are accepted. Bound elsewhere, the default adds the bind address (a wildcard bind 0.0.0.0 / ::
  accepts any IP-address ``Host``, which no rebinding attack can send, and the machine's host name);
  other names, e.g. behind a proxy or a Kubernetes Service, are set with ``GSSC_ALLOWED_HOSTS``
  (which replaces the default but always keeps the loopback names: only a page served from this
  machine can send those, so local health checks keep working).
- a CORS preflight (``OPTIONS`` with ``Origin`` and ``Access-Control-Request-Method``) from an origin
  that ``cors_origins`` does not list gets 403 ``{"error": ...}`` naming the origin and
  ``GSSC_CORS_ORIGINS``; a listed origin's preflight is answered by Starlette's ``CORSMiddleware``.
- a request that carries a body (any method but GET, HEAD and OPTIONS, or a body on those) with an
  ``Origin`` that is neither the service's own (the ``Host`` it was sent to) nor listed in
  ``cors_origins`` gets 403 before its body is read: a page's ``fetch(..., {mode: "no-cors"})`` needs
  no preflight, and its answer, unreadable to the page, would still have cost the work.
"""

from __future__ import annotations

import ipaddress
import logging
import socket
import urllib.parse
from dataclasses import dataclass

from service.errors import error_response
from service.settings import ServiceSettings

LOOPBACK_NAMES = ("localhost", "127.0.0.1", "::1")
WILDCARD_BINDS = ("0.0.0.0", "::", "")
HOSTS_SETTING, ORIGINS_SETTING = "GSSC_ALLOWED_HOSTS", "GSSC_CORS_ORIGINS"
CORS_METHODS = ("GET", "POST")
CORS_REQUEST_HEADERS = (
    "Authorization",
    "Content-Type",
    "Content-Encoding",
    "Accept-Encoding",
    "Inference-Header-Content-Length",
)
CORS_EXPOSED_HEADERS = (
    "Server-Timing",
    "Retry-After",
    "X-GSSC-Outputs",
    "X-GSSC-End-To-End-FPS",
    "X-GSSC-DW-VRU-IoU",
    "Inference-Header-Content-Length",
    "Content-Encoding",
)


TOKEN_QUERY = "token"


def is_token_parameter(raw_name: str) -> bool:
    """Whether a query parameter's name as sent (``token``, ``%74oken``, ``TOKEN``...) names the token:
    the access log's redaction and the pages' token check (:func:`query_token`) use this one test."""
    return urllib.parse.unquote_plus(raw_name).lower() == TOKEN_QUERY


def query_token(query_string: str) -> str | None:
    """The first token query parameter's value (decoded), whatever the spelling of its name."""
    for name, value in urllib.parse.parse_qsl(query_string, keep_blank_values=True):
        if name.lower() == TOKEN_QUERY:
            return value
    return None


def redact_query(text: str) -> str:
    """``text`` (a path with its query) with the value of every token parameter replaced."""
    path, sep, query = text.partition("?")
    if not sep:
        return text
    parts = query.split("&")
    for index, part in enumerate(parts):
        name, _, _ = part.partition("=")
        if is_token_parameter(name):
            parts[index] = f"{name}=<redacted>"
    return f"{path}?{'&'.join(parts)}"


class RedactTokenFilter(logging.Filter):
    """Blanks the token query parameter (``?token=...`` in any spelling) in uvicorn's access log lines
    (a browser opens ``/viewer?token=<token>``; the token must not end up in the log)."""

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.args, tuple) and any(isinstance(a, str) and "?" in a for a in record.args):
            record.args = tuple(redact_query(a) if isinstance(a, str) else a for a in record.args)
        return True


def redact_tokens_in_access_log() -> None:
    """Install :class:`RedactTokenFilter` on uvicorn's access logger (once)."""
    access = logging.getLogger("uvicorn.access")
    if not any(isinstance(f, RedactTokenFilter) for f in access.filters):
        access.addFilter(RedactTokenFilter())


def host_name(value: str) -> str | None:
    """The name in a ``Host`` header value (port and IPv6 brackets dropped, lower case, no trailing
    dot), or None when it is not a well-formed host."""
    value = value.strip().lower()
    if value.startswith("["):
        name, sep, rest = value[1:].partition("]")
        if not sep or (rest and not (rest.startswith(":") and rest[1:].isdigit())):
            return None
        return name or None
    name, sep, port = value.rpartition(":")
    if sep and port.isdigit() and ":" not in name:
        value = name
    elif ":" in value:  # an IPv6 address must be bracketed in Host
        return None
    value = value.rstrip(".")
    return value or None


def is_ip_address(name: str) -> bool:
    try:
        ipaddress.ip_address(name)
    except ValueError:
        return False
    return True


def _configured_name(entry: str) -> str | None:
    """A configured host (a setting or the bind address): an IPv6 address bracketed or not."""
    bare = entry.strip().lower().strip("[]")
    return bare if is_ip_address(bare) else host_name(entry)


def is_loopback_bind(host: str) -> bool:
    name = _configured_name(host)
    return name == "localhost" or (name is not None and is_ip_address(name) and ipaddress.ip_address(name).is_loopback)


@dataclass(frozen=True)
class HostPolicy:
    """Which ``Host`` names are answered: exact names, ``*.suffix`` patterns, any IP address, any."""

    names: frozenset[str]
    suffixes: tuple[str, ...] = ()
    any_ip_address: bool = False
    any_host: bool = False

    @classmethod
    def from_settings(cls, settings: ServiceSettings) -> "HostPolicy":
        if settings.allowed_hosts is not None:
            entries = settings.allowed_hosts
            if "*" in entries:
                return cls(frozenset(), any_host=True)
            suffixes = tuple(e[1:] for e in entries if e.startswith("*."))
            names = frozenset(filter(None, (_configured_name(e) for e in entries if not e.startswith("*."))))
            return cls(names | frozenset(LOOPBACK_NAMES), suffixes)
        bind = settings.host.strip().lower()
        if is_loopback_bind(bind):
            return cls(frozenset(LOOPBACK_NAMES))
        if bind in WILDCARD_BINDS:
            return cls(frozenset(LOOPBACK_NAMES + (socket.gethostname().lower(),)), any_ip_address=True)
        return cls(frozenset(LOOPBACK_NAMES + (_configured_name(bind) or bind,)))

    def allows(self, header: str | None) -> bool:
        if self.any_host:
            return True
        name = host_name(header or "")
        if name is None:
            return False
        return (
            name in self.names
            or any(name.endswith(s) for s in self.suffixes)
            or (self.any_ip_address and is_ip_address(name))
        )


_DEFAULT_PORTS = {"http": ":80", "https": ":443"}
_BODYLESS_METHODS = ("GET", "HEAD", "OPTIONS")


def same_origin(origin: str, host: str | None) -> bool:
    """Whether ``origin`` (``scheme://host[:port]``) names the ``Host`` the request was sent to (the
    service's own pages, e.g. the viewer, send their origin on every POST)."""
    scheme, sep, authority = origin.strip().lower().partition("://")
    if not sep or host is None:
        return False
    default = _DEFAULT_PORTS.get(scheme, "")
    host = host.strip().lower()
    return authority.removesuffix(default) == host.removesuffix(default)


def carries_body(scope) -> bool:
    if scope["method"] not in _BODYLESS_METHODS:
        return True
    length = _header(scope, b"content-length")
    return _header(scope, b"transfer-encoding") is not None or (length is not None and length.strip() not in ("", "0"))


def _header(scope, name: bytes) -> str | None:
    for key, value in scope.get("headers") or ():
        if key == name:
            return value.decode("latin-1")
    return None


class RequestGuard:
    """ASGI middleware: 400 for a ``Host`` the policy refuses, 403 for a CORS preflight from an
    origin ``cors_origins`` does not list (see the module docstring)."""

    def __init__(self, app, hosts: HostPolicy, cors_origins: tuple[str, ...]):
        self.app = app
        self.hosts = hosts
        self.cors_origins = frozenset(cors_origins)

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        host = _header(scope, b"host")
        hosts = sum(1 for key, _ in scope.get("headers") or () if key == b"host")
        if hosts > 1:  # which one a proxy, a cache or a route read is anyone's guess (request smuggling)
            message = f"{hosts} Host headers; a request carries exactly one (RFC 9112, section 3.2)"
            await error_response(400, message)(scope, receive, send)
            return
        if not self.hosts.allows(host):
            shown = "no Host header" if host is None else f"Host {host!r}"
            message = (
                f"{shown} is not an allowed host name for this service (DNS-rebinding protection); "
                f"an operator adds names with {HOSTS_SETTING} (comma-separated, '*' for any)"
            )
            await error_response(400, message)(scope, receive, send)
            return
        origin = _header(scope, b"origin")
        preflight = (
            scope["method"] == "OPTIONS"
            and origin is not None
            and _header(scope, b"access-control-request-method") is not None
        )
        if origin is not None and (preflight or carries_body(scope)) and not self._allows(origin, host):
            why = (
                f"{ORIGINS_SETTING} does not list it"
                if self.cors_origins
                else f"CORS is off ({ORIGINS_SETTING} is not set)"
            )
            message = f"cross-origin requests from origin {origin!r} are not allowed: {why}"
            await error_response(403, message)(scope, receive, send)
            return
        await self.app(scope, receive, send)

    def _allows(self, origin: str, host: str | None) -> bool:
        return "*" in self.cors_origins or origin.rstrip("/") in self.cors_origins or same_origin(origin, host)
