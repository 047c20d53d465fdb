"""Connection limits of a REAL ``gssc serve`` process (``service.connections``; 32 x 32 x 16 grid,
random-weight models), with short timeouts set by the test:

- 3,000 idle connections (opened, never a byte sent) are closed by the server after
  ``keep_alive_timeout_s``, not before, while a normal request is served meanwhile;
- a header block trickled one line at a time is cut with 408 after ``header_timeout_s``;
- a second ``Host`` header is 400; a header block over ``max_header_bytes`` or ``max_header_count``
  is 431, an 8 MiB header refused before it is all sent; an unparsable request is a JSON 400;
- one connection over ``max_connections`` is answered 503 with ``Retry-After`` and closed at once,
  and a connection is accepted again once one closes;
- each refusal is JSON, closes the connection and is counted (route ``connection``).
"""

from __future__ import annotations

import selectors
import socket
import threading
import time

import httpx
import numpy as np
import pytest

from support_service import SMALL_GRID, answer_of, metric_value, sparse_occupancy

pytestmark = [pytest.mark.slow, pytest.mark.serial]

IDLE_CONNECTIONS = 3000
KEEP_ALIVE_S = 4.0
HEADER_TIMEOUT_S = 2.0
SMALL_CAP = 20


@pytest.fixture(scope="module")
def service(start_service, tiny_repository_small_grid):
    return start_service(
        tiny_repository_small_grid,
        grid_shape=SMALL_GRID,
        warmup_runs=0,
        torch_threads=1,
        keep_alive_timeout_s=KEEP_ALIVE_S,
        header_timeout_s=HEADER_TIMEOUT_S,
        max_connections=IDLE_CONNECTIONS + 100,
    )


def connect(service) -> socket.socket:
    return socket.create_connection(("127.0.0.1", service.port), timeout=30)


def refused(service, request: bytes) -> tuple[int, dict, dict]:
    with connect(service) as sock:
        sock.sendall(request)
        return answer_of(sock)


def counted(service, status: int) -> float:
    text = httpx.get(f"{service.url}/metrics", timeout=10).text
    return metric_value(text, "gssc_requests_total", route="connection", model="", status=str(status), protocol="http")


def test_idle_connections_are_closed_after_the_timeout_while_a_request_is_served(service):
    packed = np.packbits(sparse_occupancy(SMALL_GRID, seed=2).reshape(-1)).tobytes()
    opened: dict[socket.socket, float] = {}
    selector = selectors.DefaultSelector()
    try:
        for _ in range(IDLE_CONNECTIONS):
            sock = connect(service)
            opened[sock] = time.monotonic()
            selector.register(sock, selectors.EVENT_READ)
        all_open = time.monotonic()
        # meanwhile, a normal request (a new connection) is served
        response = httpx.post(
            f"{service.url}/v1/complete",
            content=packed,
            params={"steps": 1},
            headers={"Content-Type": "application/octet-stream"},
            timeout=60,
        )
        assert response.status_code == 200, response.text
        assert httpx.get(f"{service.url}/livez", timeout=10).status_code == 200
        served = time.monotonic()
        assert served - min(opened.values()) < KEEP_ALIVE_S, "the test was too slow to show the request was served"
        assert not selector.select(timeout=0), "idle connections were closed before the timeout"
        closed: dict[socket.socket, float] = {}
        deadline = all_open + KEEP_ALIVE_S + 30
        while len(closed) < IDLE_CONNECTIONS and time.monotonic() < deadline:
            for key, _ in selector.select(timeout=1):
                assert key.fileobj.recv(1) == b"", "the server answered an idle connection"  # FIN, not data
                closed[key.fileobj] = time.monotonic()
                selector.unregister(key.fileobj)
        assert len(closed) == IDLE_CONNECTIONS, f"{IDLE_CONNECTIONS - len(closed)} idle connections still open"
        after = [closed[s] - opened[s] for s in closed]
        print(f"idle connections closed {min(after):.2f}-{max(after):.2f} s after they opened")
        assert min(after) >= KEEP_ALIVE_S - 0.1, min(after)
        assert max(after) <= KEEP_ALIVE_S + 10, max(after)
    finally:
        selector.close()
        for sock in opened:
            sock.close()
    assert httpx.get(f"{service.url}/livez", timeout=10).status_code == 200


def test_a_slow_header_block_is_cut_after_the_header_timeout(service):
    before = counted(service, 408)
    with connect(service) as sock:
        started = time.monotonic()
        sock.sendall(f"GET /livez HTTP/1.1\r\nHost: 127.0.0.1:{service.port}\r\n".encode())
        for line in range(40):  # 20 s of trickle if nothing cut it
            if _readable(sock, 0.5):
                break
            sock.sendall(f"X-Trickle-{line}: 1\r\n".encode())
        status, headers, body = answer_of(sock)
        cut_after = time.monotonic() - started
    assert status == 408 and "GSSC_HEADER_TIMEOUT_S" in body["error"], body
    assert headers["connection"] == "close"
    assert HEADER_TIMEOUT_S - 0.1 <= cut_after <= HEADER_TIMEOUT_S + 1.5, cut_after
    assert counted(service, 408) == before + 1


def _readable(sock: socket.socket, timeout_s: float) -> bool:
    with selectors.DefaultSelector() as selector:
        selector.register(sock, selectors.EVENT_READ)
        return bool(selector.select(timeout=timeout_s))


def test_a_second_host_header_is_400(service):
    status, _, body = refused(
        service,
        f"GET /livez HTTP/1.1\r\nHost: 127.0.0.1:{service.port}\r\nHost: evil.example\r\nConnection: close\r\n\r\n".encode(),
    )
    assert status == 400 and "2 Host headers" in body["error"], body
    host = f"Host: 127.0.0.1:{service.port}\r\n"
    with connect(service) as sock:  # one Host is fine
        sock.sendall(f"GET /livez HTTP/1.1\r\n{host}Connection: close\r\n\r\n".encode())
        assert sock.recv(64).startswith(b"HTTP/1.1 200")


def test_oversized_header_blocks_are_431(service):
    host = f"Host: 127.0.0.1:{service.port}\r\n"
    before = counted(service, 431)
    status, headers, body = refused(service, f"GET /livez HTTP/1.1\r\n{host}X-Big: {'a' * 65536}\r\n\r\n".encode())
    assert status == 431 and "GSSC_MAX_HEADER_BYTES" in body["error"] and headers["connection"] == "close", body
    many = "".join(f"X-H{i}: 1\r\n" for i in range(101))
    status, _, body = refused(service, f"GET /livez HTTP/1.1\r\n{host}{many}\r\n".encode())
    assert status == 431 and "GSSC_MAX_HEADER_COUNT" in body["error"], body
    # 8 MiB of one header: refused once about the limit has arrived, not buffered to the end
    with connect(service) as sock:
        sent = {"bytes": 0}

        def push() -> None:
            try:
                sock.sendall(f"GET /livez HTTP/1.1\r\n{host}X-Huge: ".encode())
                for _ in range(128):
                    sock.sendall(b"a" * 65536)
                    sent["bytes"] += 65536
            except OSError:  # the server closed the connection: the point
                pass

        pusher = threading.Thread(target=push)
        pusher.start()
        status, _, body = answer_of(sock)
        pusher.join(30)
    assert status == 431 and "GSSC_MAX_HEADER_BYTES" in body["error"], body
    assert sent["bytes"] < 8 << 20, "the whole 8 MiB header went out before the refusal"
    assert counted(service, 431) == before + 3
    status, _, body = refused(service, b"NOT AN HTTP REQUEST\r\n\r\n")
    assert status == 400 and "not a well-formed HTTP/1.1 request" in body["error"], body
    assert httpx.get(f"{service.url}/livez", timeout=10).status_code == 200


def test_one_connection_over_the_cap_is_503_and_closed(start_service, tiny_repository_small_grid):
    capped = start_service(
        tiny_repository_small_grid, grid_shape=SMALL_GRID, warmup_runs=0, torch_threads=1, max_connections=SMALL_CAP
    )
    held = [connect(capped) for _ in range(SMALL_CAP)]
    try:
        # each held connection is accepted (the server's count reaches the cap); the next is refused
        host = f"Host: 127.0.0.1:{capped.port}\r\n"
        held[0].sendall(f"GET /livez HTTP/1.1\r\n{host}\r\n".encode())
        assert held[0].recv(64).startswith(b"HTTP/1.1 200")
        with connect(capped) as extra:
            status, headers, body = answer_of(extra)
        assert status == 503 and "GSSC_MAX_CONNECTIONS" in body["error"] and headers["retry-after"] == "1", body
        held.pop().close()
        deadline = time.monotonic() + 10
        while True:  # the server sees the close: a new connection is served again
            with connect(capped) as sock:
                sock.sendall(f"GET /livez HTTP/1.1\r\n{host}Connection: close\r\n\r\n".encode())
                if sock.recv(64).startswith(b"HTTP/1.1 200"):
                    break
            assert time.monotonic() < deadline, "no connection was accepted after one closed"
            time.sleep(0.05)
    finally:
        for sock in held:
            sock.close()
    assert "Traceback" not in capped.log()
