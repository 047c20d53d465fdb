"""Cross-site requests, against a REAL ``gssc serve`` process (32 x 32 x 16 grid, random-weight
models), shaped as a browser sends them from another site's page with ``fetch(url, {method: "POST",
mode: "no-cors", body})``: no preflight, the page's ``Origin``, and no ``Content-Type`` (a Blob or an
ArrayBuffer body) or a simple one:

- a body-carrying request whose ``Origin`` is neither the service's own nor listed in
  ``GSSC_CORS_ORIGINS`` is 403, on ``/v1/complete`` and ``/v2/models/{m}/infer``, answered from the
  headers alone (the body is never sent: it was not read) and no model runs;
- a POST without ``Content-Type`` is 415 naming the accepted types, also from the headers alone;
  an OIP binary request without one is accepted when it carries ``Inference-Header-Content-Length``
  (not CORS-safelisted: a browser must preflight it), which is how the official ``tritonclient.http``
  sends it;
- the service's own origin (its pages) and a listed origin are served.
"""

from __future__ import annotations

import json
import socket

import httpx
import numpy as np
import pytest

from support_service import OCTET_STREAM, REFINER_NAME, SMALL_GRID, error_of, metric_value, sparse_occupancy

pytestmark = pytest.mark.slow

INFER = f"/v2/models/{REFINER_NAME}/infer"
EVIL = "https://evil.example"
APP_ORIGIN = "https://app.example"


@pytest.fixture(scope="module")
def service(start_service, tiny_repository_small_grid):
    return start_service(
        tiny_repository_small_grid,
        grid_shape=SMALL_GRID,
        warmup_runs=0,
        torch_threads=1,
        cors_origins=[APP_ORIGIN],
    )


@pytest.fixture(scope="module")
def packed() -> bytes:
    return np.packbits(sparse_occupancy(SMALL_GRID, seed=4).reshape(-1)).tobytes()


def oip_binary(packed: bytes) -> tuple[bytes, str]:
    """An OIP binary request (JSON header + tensor bytes) and its header length."""
    head = json.dumps(
        {
            "parameters": {"steps": 1},
            "inputs": [
                {
                    "name": "occupancy",
                    "shape": [1, len(packed)],
                    "datatype": "UINT8",
                    "parameters": {"binary_data_size": len(packed)},
                }
            ],
        }
    ).encode()
    return head + packed, str(len(head))


def answer_to_headers_only(service, path: str, headers: dict[str, str], length: int) -> tuple[int, dict]:
    """Send the request line and headers of a POST announcing ``length`` body bytes, none of the body:
    the answer the server gives without reading it (status, JSON)."""
    lines = [f"POST {path} HTTP/1.1", f"Host: 127.0.0.1:{service.port}", f"Content-Length: {length}"]
    lines += [f"{k}: {v}" for k, v in headers.items()]
    with socket.create_connection(("127.0.0.1", service.port), timeout=10) as sock:
        sock.sendall(("\r\n".join(lines) + "\r\n\r\n").encode())
        data = b""
        while b"\r\n\r\n" not in data or len(data.partition(b"\r\n\r\n")[2]) < _length(data):
            chunk = sock.recv(1 << 16)  # a timeout here: the server waited for the body
            assert chunk, data
            data += chunk
    head, _, body = data.partition(b"\r\n\r\n")
    return int(head.split()[1]), json.loads(body)


def _length(data: bytes) -> int:
    for line in data.partition(b"\r\n\r\n")[0].split(b"\r\n")[1:]:
        name, _, value = line.partition(b":")
        if name.strip().lower() == b"content-length":
            return int(value)
    return 1 << 30


def batches(service) -> float:
    return metric_value(httpx.get(f"{service.url}/metrics", timeout=10).text, "gssc_batch_size_count")


@pytest.mark.parametrize("path", ["/v1/complete", INFER])
@pytest.mark.parametrize("content_type", [None, "text/plain;charset=UTF-8", "application/octet-stream"])
def test_a_no_cors_post_from_another_origin_is_403_before_its_body(service, packed, path, content_type):
    before = batches(service)
    headers = {"Origin": EVIL} if content_type is None else {"Origin": EVIL, "Content-Type": content_type}
    status, body = answer_to_headers_only(service, path, headers, len(packed))
    assert status == 403, body
    assert body["error"] == (
        f"cross-origin requests from origin {EVIL!r} are not allowed: GSSC_CORS_ORIGINS does not list it"
    )
    status, body = answer_to_headers_only(service, path, {**headers, "Origin": "null"}, len(packed))
    assert status == 403, body  # a sandboxed frame or a file:// page
    assert batches(service) == before


@pytest.mark.parametrize(
    "path,accepted",
    [
        ("/v1/complete", "send application/octet-stream or application/json"),
        (INFER, "send application/json, or application/octet-stream with Inference-Header-Content-Length"),
    ],
)
def test_a_post_without_content_type_is_415_before_its_body(service, packed, path, accepted):
    before = batches(service)
    for headers in ({}, {"Origin": APP_ORIGIN}, {"Origin": f"http://127.0.0.1:{service.port}"}):
        status, body = answer_to_headers_only(service, path, headers, len(packed))
        assert status == 415, body
        assert body["error"] == (
            f"a body without Content-Type is not accepted on {path} (a browser may send one from any web page "
            f"without asking); {accepted}"
        )
    assert batches(service) == before


def test_the_services_own_and_a_listed_origin_are_served(service, packed):
    port = service.port
    for origin, host in (
        (f"http://127.0.0.1:{port}", f"127.0.0.1:{port}"),  # the viewer's own POSTs
        (f"http://LOCALHOST:{port}", f"localhost:{port}"),
        (APP_ORIGIN, f"127.0.0.1:{port}"),
    ):
        response = httpx.post(
            f"http://127.0.0.1:{service.port}/v1/complete",
            content=packed,
            params={"steps": 1},
            headers={**OCTET_STREAM, "Origin": origin, "Host": host},
            timeout=60,
        )
        assert response.status_code == 200, (origin, response.text[:300])
    body, length = oip_binary(packed)
    response = httpx.post(
        f"{service.url}{INFER}",
        content=body,
        headers={"Origin": APP_ORIGIN, "Inference-Header-Content-Length": length, **OCTET_STREAM},
        timeout=60,
    )
    assert response.status_code == 200, response.text[:300]


def test_an_oip_binary_request_without_content_type_is_served(service, packed):
    """What ``tritonclient.http`` sends: the header length, no Content-Type (a browser could send that
    header only after a preflight, which an unlisted origin fails)."""
    body, length = oip_binary(packed)
    response = httpx.post(f"{service.url}{INFER}", content=body, headers={"Inference-Header-Content-Length": length})
    assert response.status_code == 200, response.text[:300]
    preflight = httpx.options(
        f"{service.url}{INFER}",
        headers={
            "Origin": EVIL,
            "Access-Control-Request-Method": "POST",
            "Access-Control-Request-Headers": "inference-header-content-length",
        },
    )
    assert "GSSC_CORS_ORIGINS does not list it" in error_of(preflight, 403)


def test_tritonclient_http_infers_unchanged(service, packed):
    triton = pytest.importorskip("tritonclient.http", reason="tritonclient[http] is a test extra")
    client = triton.InferenceServerClient(url=f"127.0.0.1:{service.port}")
    try:
        occupancy = triton.InferInput("occupancy", [1, len(packed)], "UINT8")
        occupancy.set_data_from_numpy(np.frombuffer(packed, np.uint8)[None], binary_data=True)
        result = client.infer(
            REFINER_NAME,
            [occupancy],
            outputs=[triton.InferRequestedOutput("labels", binary_data=True)],
            parameters={"steps": 1},
        )
        assert result.as_numpy("labels").shape == (1, *SMALL_GRID)
    finally:
        client.close()
