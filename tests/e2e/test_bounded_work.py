"""Bounded work per request, against a REAL uvicorn process (small 32 x 32 x 16 grid, random-weight
models): no body holds the event loop. The JSON nesting pre-check is linear in the body's length and
every body is parsed in a worker thread, so the body that froze the server for 41 s (``{"a":"`` then
64,000 escaped quotes) is answered 400 at once, and ``/livez`` keeps answering while a 1 MiB hostile
body is checked."""

from __future__ import annotations

import json
import select
import socket
import time

import httpx
import pytest

from support_service import REFINER_NAME, SMALL_GRID, error_of

INFER = f"/v2/models/{REFINER_NAME}/infer"
LOOP_BOUND_S = 0.050
ESCAPED_QUOTES_128K = b'{"a":"' + b'\\"' * 64_000 + b"}"
ESCAPED_QUOTES_1M = b'{"a":"' + b'\\"' * (1 << 19) + b"}"


@pytest.fixture(scope="module")
def service(start_service, tiny_repository_small_grid):
    return start_service(tiny_repository_small_grid, grid_shape=SMALL_GRID, warmup_runs=0, torch_threads=1)


@pytest.fixture(scope="module")
def client(service):
    with httpx.Client(base_url=service.url, timeout=60) as c:
        c.get("/livez")  # the connection is open and each route has run once before anything is timed
        for path in ("/v1/complete", INFER):
            c.post(path, content=b"{", headers={"Content-Type": "application/json"})
        yield c


def timed(call) -> tuple[httpx.Response, float]:
    started = time.perf_counter()
    response = call()
    return response, time.perf_counter() - started


@pytest.mark.parametrize("path", ["/v1/complete", INFER])
def test_the_128_kb_escaped_quote_body_is_answered_at_once(client, path):
    response, seconds = timed(
        lambda: client.post(path, content=ESCAPED_QUOTES_128K, headers={"Content-Type": "application/json"})
    )
    assert "malformed JSON" in error_of(response, 400)
    assert seconds < LOOP_BOUND_S, f"{seconds * 1000:.1f} ms"


@pytest.mark.parametrize(
    "body",
    [ESCAPED_QUOTES_1M, b"[" * (1 << 20), b'{"a":[' + b"0," * ((1 << 19) - 4) + b"0]}"],
    ids=["escaped-quotes", "brackets", "numbers"],
)
def test_livez_answers_while_a_1_mib_hostile_body_is_checked(service, client, body):
    """The body goes out over a raw socket but for its last byte; that byte starts the server's check,
    and ``/livez`` is probed over another connection until the hostile request's answer arrives."""
    head = (
        f"POST /v1/complete HTTP/1.1\r\nHost: 127.0.0.1:{service.port}\r\nContent-Type: application/json\r\n"
        f"Content-Length: {len(body)}\r\n\r\n"
    ).encode()
    with socket.create_connection(("127.0.0.1", service.port), timeout=30) as sock:
        sock.sendall(head + body[:-1])
        client.get("/livez")  # the upload is under way: the server has read the headers
        sock.sendall(body[-1:])
        probes = []
        while True:
            response, seconds = timed(lambda: client.get("/livez", timeout=5))
            assert response.status_code == 200
            probes.append(seconds)
            if select.select([sock], [], [], 0)[0]:
                break
        answer = sock.recv(1 << 16)
    assert answer.startswith(b"HTTP/1.1 4"), answer[:300]
    assert "error" in json.loads(answer.partition(b"\r\n\r\n")[2])
    assert max(probes) < LOOP_BOUND_S, [f"{p * 1000:.1f} ms" for p in probes]
