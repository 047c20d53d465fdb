"""The proxy settings in ``deploy/proxy`` (nginx, Envoy) carry the service's own connection and body
limits (``service.settings.ServiceSettings`` defaults, ``service.connections``): a deployment behind
the proxy is cut at the edge where the service would cut it, and the proxy closes idle upstream
connections before the service does."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import yaml

from service.settings import ServiceSettings

PROXY = Path(__file__).resolve().parents[2] / "deploy" / "proxy"
DEFAULTS = ServiceSettings()


def seconds(value: str) -> float:
    number, unit = re.fullmatch(r"(\d+(?:\.\d+)?)(ms|s|m)?", value).groups()
    return float(number) * {"ms": 0.001, "s": 1.0, "m": 60.0, None: 1.0}[unit]


def size_bytes(value: str) -> int:
    number, unit = re.fullmatch(r"(\d+)([kKmM])?", value).groups()
    return int(number) * {None: 1, "k": 1024, "K": 1024, "m": 1 << 20, "M": 1 << 20}[unit]


@pytest.fixture(scope="module")
def nginx() -> dict[str, list[list[str]]]:
    """Every directive of nginx.conf (comments dropped) and the arguments of each of its uses."""
    text = re.sub(r"#[^\n]*", "", (PROXY / "nginx.conf").read_text())
    directives: dict[str, list[list[str]]] = {}
    for statement in re.split(r"[;{}]", text):
        words = statement.split()
        if words:
            directives.setdefault(words[0], []).append(words[1:])
    return directives


def test_nginx_enforces_the_service_limits(nginx):
    assert seconds(nginx["client_header_timeout"][0][0]) == DEFAULTS.header_timeout_s
    count, each = nginx["large_client_header_buffers"][0]
    assert int(count) * size_bytes(each) == DEFAULTS.max_header_bytes
    http_keepalive, *upstream_keepalive = (seconds(args[0]) for args in nginx["keepalive_timeout"])
    assert http_keepalive == DEFAULTS.keep_alive_timeout_s
    assert upstream_keepalive and all(t < DEFAULTS.keep_alive_timeout_s for t in upstream_keepalive)
    assert size_bytes(nginx["client_max_body_size"][0][0]) == DEFAULTS.max_body_bytes
    assert seconds(nginx["client_body_timeout"][0][0]) == DEFAULTS.body_read_timeout_s
    for directive in ("proxy_read_timeout", "grpc_read_timeout"):
        assert seconds(nginx[directive][0][0]) > DEFAULTS.request_deadline_s
    assert all(int(args[1]) <= DEFAULTS.max_connections for args in nginx["limit_conn"])


def _find(node, key: str) -> list:
    found = []
    if isinstance(node, dict):
        for k, v in node.items():
            if k == key:
                found.append(v)
            found += _find(v, key)
    elif isinstance(node, list):
        for item in node:
            found += _find(item, key)
    return found


def test_envoy_enforces_the_service_limits():
    config = yaml.safe_load((PROXY / "envoy.yaml").read_text())
    manager = _find(config, "request_headers_timeout")
    assert [seconds(v) for v in manager] == [DEFAULTS.header_timeout_s]
    assert _find(config, "max_request_headers_kb") == [DEFAULTS.max_header_bytes // 1024]
    assert _find(config, "max_headers_count") == [DEFAULTS.max_header_count]
    downstream_idle, upstream_idle = (seconds(v) for v in _find(config, "idle_timeout"))
    assert downstream_idle == DEFAULTS.keep_alive_timeout_s and upstream_idle < DEFAULTS.keep_alive_timeout_s
    assert _find(config, "max_connections") == [DEFAULTS.max_connections]
    assert [seconds(v) for v in _find(config, "stream_idle_timeout")] == [DEFAULTS.body_read_timeout_s]
    assert _find(config, "max_request_bytes") == [DEFAULTS.max_body_bytes]
    assert all(seconds(v) > DEFAULTS.request_deadline_s for v in _find(config, "timeout"))
