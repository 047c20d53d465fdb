"""A stalled client against a REAL uvicorn process, over a raw socket: headers and part of a body, then
nothing. The service answers 408 with a JSON message naming the stall and the setting
(``body_read_timeout_s``) once the body has stalled that long, closes the connection, counts the
request as 408 and keeps serving; a slow client that keeps sending is not cut off."""

from __future__ import annotations

import json
import socket
import time

import httpx
import numpy as np
import pytest

from support_service import REFINER_NAME, SMALL_GRID, metric_value, sparse_occupancy

pytestmark = pytest.mark.serial
STALL_S = 1.0


@pytest.fixture(scope="module")
def service(start_service, tiny_repository_small_grid):
    return start_service(
        tiny_repository_small_grid, grid_shape=SMALL_GRID, warmup_runs=0, torch_threads=1, body_read_timeout_s=STALL_S
    )


@pytest.fixture(scope="module")
def packed() -> bytes:
    return np.packbits(sparse_occupancy(SMALL_GRID, seed=3).reshape(-1)).tobytes()


def read_answer(sock: socket.socket, timeout_s: float) -> bytes:
    """Everything the server sends until it closes the connection (or ``timeout_s`` passes)."""
    sock.settimeout(timeout_s)
    data = b""
    try:
        while chunk := sock.recv(65536):
            data += chunk
    except socket.timeout:
        pass
    return data


def head(path: str, length: int, port: int, content_type: str = "application/octet-stream") -> bytes:
    return (
        f"POST {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nContent-Type: {content_type}\r\n"
        f"Content-Length: {length}\r\n\r\n"
    ).encode()


@pytest.mark.parametrize("path", ["/v1/complete", f"/v2/models/{REFINER_NAME}/infer"])
def test_a_stalled_body_gets_408_with_a_json_message(service, packed, path):
    with socket.create_connection(("127.0.0.1", service.port), timeout=10) as sock:
        content_type = "application/json" if "infer" in path else "application/octet-stream"
        sock.sendall(head(path, len(packed), service.port, content_type) + packed[:100])
        sent_at = time.monotonic()
        answer = read_answer(sock, timeout_s=STALL_S + 10)
        waited = time.monotonic() - sent_at
    status_line, _, rest = answer.partition(b"\r\n")
    assert status_line.startswith(b"HTTP/1.1 408"), answer[:300]
    headers, _, body = rest.partition(b"\r\n\r\n")
    assert b"content-type: application/json" in headers.lower() and b"connection: close" in headers.lower()
    message = json.loads(body)["error"]
    assert "stalled" in message and "after 100 bytes" in message and "body_read_timeout_s" in message
    assert STALL_S * 0.9 <= waited <= STALL_S + 5  # answered once the stall lasted the setting, and closed
    metrics = httpx.get(f"{service.url}/metrics", timeout=10).text
    assert metric_value(metrics, "gssc_requests_total", route=path.replace(REFINER_NAME, "{name}"), status="408") >= 1
    assert "Traceback" not in service.log()
    assert httpx.get(f"{service.url}/livez", timeout=5).status_code == 200


def test_a_slow_client_that_keeps_sending_is_not_cut_off(service, packed):
    with socket.create_connection(("127.0.0.1", service.port), timeout=10) as sock:
        sock.sendall(head("/v1/complete?steps=0", len(packed), service.port))
        pieces = [packed[i : i + 512] for i in range(0, len(packed), 512)]
        for piece in pieces:  # 4 pieces, 0.6 s apart: 1.8 s in all, each gap under the 1 s stall limit
            sock.sendall(piece)
            time.sleep(0.6)
        answer = read_answer(sock, timeout_s=3)
    assert answer.startswith(b"HTTP/1.1 200"), answer[:300]
