"""Closed by default, against a REAL uvicorn process (small 32 x 32 x 16 grid, random-weight models,
bound to 127.0.0.1 as every test server is):

- ``Host``: only the loopback names (any port) are answered on a loopback bind, on every route
  health included; another ``Host`` (a DNS-rebinding page's own domain) is 400 naming the host and
  ``GSSC_ALLOWED_HOSTS``; ``GSSC_ALLOWED_HOSTS`` adds names and ``*.suffix`` patterns;
- CORS: off by default (a preflight is 403 naming the origin and ``GSSC_CORS_ORIGINS``, not 405);
  ``GSSC_CORS_ORIGINS`` answers the listed origins' preflights and marks their answers;
- the body routes refuse the content types a browser POSTs cross-origin without a preflight
  (``text/plain``, ``application/x-www-form-urlencoded``, ``multipart/form-data``) with 415 naming the
  accepted types; ``application/octet-stream`` still works, no ``Content-Type`` is 415 too (but for
  an OIP binary request, whose ``Inference-Header-Content-Length`` a browser must preflight);
- with a token set, ``/docs``, ``/redoc``, ``/openapi.json`` and every ``/viewer`` route need it
  (header, ``?token=`` which sets an HttpOnly cookie, or that cookie); health and ``/metrics`` stay
  open; the cookie never opens the API routes;
- ``/viewer`` with ``GSSC_VIEWER_SAMPLES`` names no filesystem path, only keys relative to the root;
- ``/docs`` and ``/redoc`` load their assets from the service itself (no CDN); ``GSSC_API_DOCS=0``
  turns them off and keeps ``/openapi.json``.
"""

from __future__ import annotations

import re
import time

import httpx
import numpy as np
import pytest

from support_service import OCTET_STREAM, REFINER_NAME, SMALL_GRID, error_of, sparse_occupancy

TOKEN = "closed-by-default-token"
INFER = f"/v2/models/{REFINER_NAME}/infer"
SIMPLE_TYPES = [
    "text/plain",
    "text/plain; charset=utf-8",
    "application/x-www-form-urlencoded",
    "multipart/form-data; boundary=xyz",
]
APP_ORIGIN = "http://app.example"


@pytest.fixture(scope="module")
def packed() -> bytes:
    return np.packbits(sparse_occupancy(SMALL_GRID, seed=3).reshape(-1)).tobytes()


@pytest.fixture(scope="module")
def service(start_service, tiny_repository_small_grid):
    """The defaults: no token, no CORS, docs on, loopback bind."""
    return start_service(tiny_repository_small_grid, grid_shape=SMALL_GRID, warmup_runs=0, torch_threads=1)


@pytest.fixture(scope="module")
def client(service):
    with httpx.Client(base_url=service.url, timeout=60) as c:
        yield c


@pytest.fixture(scope="module")
def samples_root(tmp_path_factory) -> str:
    root = tmp_path_factory.mktemp("viewer-samples-secret-dir")
    voxels = root / "sequences" / "08" / "voxels"
    voxels.mkdir(parents=True)
    packed_bytes = SMALL_GRID[0] * SMALL_GRID[1] * SMALL_GRID[2] // 8
    (voxels / "000000.bin").write_bytes(b"\0" * packed_bytes)
    (voxels / "000001.bin").write_bytes(b"\0" * packed_bytes)
    (voxels / "000001.label").write_bytes(b"\0\0" * packed_bytes * 8)
    return str(root)


@pytest.fixture(scope="module")
def token_service(start_service, tiny_repository_small_grid, samples_root):
    return start_service(
        tiny_repository_small_grid,
        grid_shape=SMALL_GRID,
        warmup_runs=0,
        torch_threads=1,
        api_token=TOKEN,
        env={"GSSC_VIEWER_SAMPLES": samples_root},
    )


@pytest.fixture(scope="module")
def configured_service(start_service, tiny_repository_small_grid):
    """CORS on for one origin, extra host names, docs off (names as an operator writes them)."""
    return start_service(
        tiny_repository_small_grid,
        grid_shape=SMALL_GRID,
        warmup_runs=0,
        torch_threads=1,
        env={
            "GSSC_CORS_ORIGINS": f"{APP_ORIGIN}, https://other.example:8443",
            "GSSC_ALLOWED_HOSTS": "gssc.example.com,*.svc.cluster.local",
            "GSSC_API_DOCS": "0",
        },
    )


def assert_serving(client: httpx.Client, packed: bytes, **kwargs) -> None:
    kwargs["headers"] = {**OCTET_STREAM, **kwargs.get("headers", {})}
    response = client.post("/v1/complete", content=packed, params={"steps": 1}, **kwargs)
    assert response.status_code == 200, response.text[:500]
    assert response.headers["x-gssc-outputs"] == "labels:uint8:32x32x16"


# ---------------------------------------------------------------------------------------------
# Host


@pytest.mark.parametrize("path", ["/v1/models", "/livez", "/v2/health/ready", "/metrics", "/viewer", "/docs"])
@pytest.mark.parametrize(
    "host", ["attacker.example", "attacker.example:8000", "127.0.0.1.nip.io", "localhost.attacker.example"]
)
def test_a_foreign_host_header_is_400_on_every_route(client, service, path, host):
    message = error_of(client.get(path, headers={"Host": host}), 400)
    assert f"Host {host!r} is not an allowed host name" in message and "DNS-rebinding" in message
    assert "GSSC_ALLOWED_HOSTS" in message


@pytest.mark.parametrize("host", ["localhost", "LOCALHOST:1234", "127.0.0.1", "[::1]", "[::1]:8000", "localhost."])
def test_the_loopback_names_with_any_port_are_answered(client, service, host, packed):
    assert client.get("/v1/models", headers={"Host": host}).status_code == 200
    assert_serving(client, packed, headers={"Host": host})


def test_a_malformed_host_header_is_400(client, service):
    for host in ["::1", "127.0.0.1:80x", "[::1"]:
        message = error_of(client.get("/livez", headers={"Host": host}), 400)
        assert repr(host) in message and "GSSC_ALLOWED_HOSTS" in message


def test_allowed_hosts_adds_names_and_suffix_patterns(configured_service):
    with httpx.Client(base_url=configured_service.url, timeout=60) as c:
        for host in [
            "gssc.example.com",
            "gssc.example.com:443",
            "gssc-serve.ml.svc.cluster.local:80",
            "127.0.0.1",
            "localhost:9",
        ]:  # the loopback names are always kept
            response = c.get("/v1/models", headers={"Host": host})
            assert response.status_code == 200, (host, response.text[:300])
        for host in ["other.example.com", "svc.cluster.local", "example.com", "gssc.example.com.evil"]:
            message = error_of(c.get("/v1/models", headers={"Host": host}), 400)
            assert repr(host) in message and "GSSC_ALLOWED_HOSTS" in message


# ---------------------------------------------------------------------------------------------
# CORS


@pytest.mark.parametrize("path", ["/v1/complete", INFER, "/v1/models"])
def test_cors_is_off_by_default_and_a_preflight_is_403(client, service, path):
    headers = {
        "Origin": "http://attacker.example",
        "Access-Control-Request-Method": "POST",
        "Access-Control-Request-Headers": "content-type",
    }
    message = error_of(client.options(path, headers=headers), 403)
    assert message == (
        "cross-origin requests from origin 'http://attacker.example' are not allowed: "
        "CORS is off (GSSC_CORS_ORIGINS is not set)"
    )
    assert "access-control-allow-origin" not in {k.lower() for k in client.options(path, headers=headers).headers}
    # a cross-origin GET is answered (same-origin callers need no CORS) but never marked readable
    response = client.get("/v1/models", headers={"Origin": "http://attacker.example"})
    assert response.status_code == 200 and "access-control-allow-origin" not in response.headers


def test_cors_origins_answers_the_listed_origins_only(configured_service, packed):
    with httpx.Client(base_url=configured_service.url, timeout=60) as c:
        preflight = c.options(
            "/v1/complete",
            headers={
                "Origin": APP_ORIGIN,
                "Access-Control-Request-Method": "POST",
                "Access-Control-Request-Headers": "authorization, content-type",
            },
        )
        assert preflight.status_code == 200, preflight.text
        assert preflight.headers["access-control-allow-origin"] == APP_ORIGIN
        assert "POST" in preflight.headers["access-control-allow-methods"]
        assert "authorization" in preflight.headers["access-control-allow-headers"].lower()
        response = c.post(
            "/v1/complete",
            content=packed,
            params={"steps": 1},
            headers={"Origin": APP_ORIGIN, "Content-Type": "application/octet-stream"},
        )
        assert response.status_code == 200, response.text[:300]
        assert response.headers["access-control-allow-origin"] == APP_ORIGIN
        assert "x-gssc-outputs" in response.headers["access-control-expose-headers"].lower()
        other = c.options(
            "/v1/complete", headers={"Origin": "https://other.example:8443", "Access-Control-Request-Method": "POST"}
        )
        assert other.status_code == 200 and other.headers["access-control-allow-origin"] == "https://other.example:8443"
        message = error_of(
            c.options(
                "/v1/complete", headers={"Origin": "http://attacker.example", "Access-Control-Request-Method": "POST"}
            ),
            403,
        )
        assert message == (
            "cross-origin requests from origin 'http://attacker.example' are not allowed: "
            "GSSC_CORS_ORIGINS does not list it"
        )
        response = c.get("/v1/models", headers={"Origin": "http://attacker.example"})
        assert response.status_code == 200 and "access-control-allow-origin" not in response.headers


# ---------------------------------------------------------------------------------------------
# content types of cross-origin simple requests


@pytest.mark.parametrize("content_type", SIMPLE_TYPES)
@pytest.mark.parametrize(
    "path,accepted",
    [
        ("/v1/complete", "send application/octet-stream or application/json"),
        ("/v1/evaluate", "send application/json"),
        (INFER, "send application/json, or application/octet-stream with Inference-Header-Content-Length"),
        (
            f"/v2/models/{REFINER_NAME}/versions/1/infer",
            "send application/json, or application/octet-stream with Inference-Header-Content-Length",
        ),
    ],
)
def test_simple_request_content_types_are_415(client, service, packed, path, content_type, accepted):
    body = packed if path == "/v1/complete" else b'{"inputs": []}'
    message = error_of(client.post(path, content=body, headers={"Content-Type": content_type}), 415)
    media = content_type.split(";")[0]
    assert message == (
        f"Content-Type {media} is not accepted on {path} (a browser may send it from any web "
        f"page without asking); {accepted}"
    )


def test_octet_stream_and_json_still_work(client, service, packed):
    assert_serving(client, packed, headers={"Content-Type": "application/octet-stream"})
    response = client.post(
        INFER,
        json={
            "inputs": [{"name": "occupancy", "shape": [1, len(packed)], "datatype": "UINT8", "data": list(packed)}],
            "parameters": {"steps": 0},
        },
    )
    assert response.status_code == 200, response.text[:300]


# ---------------------------------------------------------------------------------------------
# the token on the browser pages


PAGES = [
    "/docs",
    "/redoc",
    "/openapi.json",
    "/docs/assets/swagger-ui-bundle.js",
    "/viewer",
    "/viewer/palette",
    "/viewer/samples",
    "/viewer/samples/08/000000/sweep",
]


@pytest.mark.parametrize("path", PAGES)
def test_token_guards_docs_and_viewer(token_service, path):
    with httpx.Client(base_url=token_service.url, timeout=60) as c:
        message = error_of(c.get(path), 401)
        assert message == (
            f"missing bearer token: send 'Authorization: Bearer <token>', or open {path}?token=<token> in a browser"
        )
        assert error_of(c.get(path, headers={"Authorization": "Bearer wrong"}), 401) == "invalid bearer token"
        assert error_of(c.get(path, params={"token": "wrong"}), 401) == "invalid bearer token"
        assert c.get(path, headers={"Authorization": f"Bearer {TOKEN}"}).status_code == 200
        by_query = c.get(path, params={"token": TOKEN})
        assert by_query.status_code == 200
    if path in ("/docs", "/redoc", "/openapi.json"):
        cookie = by_query.headers["set-cookie"]
        assert cookie.startswith(f"gssc_token={TOKEN};") and "HttpOnly" in cookie and "SameSite=strict" in cookie
    with httpx.Client(base_url=token_service.url, timeout=60, cookies={"gssc_token": TOKEN}) as c:
        assert c.get(path).status_code == 200
    with httpx.Client(base_url=token_service.url, timeout=60, cookies={"gssc_token": "wrong"}) as c:
        assert error_of(c.get(path), 401) == "invalid bearer token"


def test_the_page_cookie_never_opens_the_api_and_health_stays_open(token_service, packed):
    with httpx.Client(base_url=token_service.url, timeout=60, cookies={"gssc_token": TOKEN}) as c:
        for path in ["/v1/models", f"/v2/models/{REFINER_NAME}"]:
            assert error_of(c.get(path), 401) == "missing bearer token: send 'Authorization: Bearer <token>'"
            assert error_of(c.get(path, params={"token": TOKEN}), 401).startswith("missing bearer token")
        assert error_of(c.post("/v1/complete", content=packed, headers=OCTET_STREAM), 401).startswith(
            "missing bearer token"
        )
    with httpx.Client(base_url=token_service.url, timeout=60) as c:
        for path in ["/livez", "/readyz", "/v2/health/live", "/v2/health/ready", "/metrics"]:
            assert c.get(path).status_code == 200, path
        assert_serving(c, packed, headers={"Authorization": f"Bearer {TOKEN}"})


def test_a_token_in_the_query_never_reaches_the_log(token_service):
    with httpx.Client(base_url=token_service.url, timeout=60) as c:
        assert c.get("/viewer", params={"token": TOKEN, "x": "1"}).status_code == 200
        assert c.get("/docs", params={"token": TOKEN}).status_code == 200
        assert c.get("/viewer/palette", params={"token": "guessed-token"}).status_code == 401
    deadline = time.monotonic() + 10
    while "/viewer/palette?token=" not in token_service.log() and time.monotonic() < deadline:
        time.sleep(0.1)
    log = token_service.log()
    assert '"GET /viewer?token=<redacted>&x=1 HTTP/1.1" 200' in log, log[-2000:]
    assert (
        '"GET /docs?token=<redacted> HTTP/1.1" 200' in log
        and '"GET /viewer/palette?token=<redacted> HTTP/1.1" 401' in log
    )
    assert TOKEN not in log and "guessed-token" not in log


# ---------------------------------------------------------------------------------------------
# the viewer names no filesystem path


def test_viewer_reveals_no_filesystem_path(token_service, samples_root):
    auth = {"Authorization": f"Bearer {TOKEN}"}
    with httpx.Client(base_url=token_service.url, timeout=60, headers=auth) as c:
        listed = c.get("/viewer/samples")
        assert listed.status_code == 200
        assert listed.json() == {
            "source": "GSSC_VIEWER_SAMPLES",
            "demo": "disabled",
            "samples": [
                {"key": "08/000000", "ground_truth": False, "base": False, "invalid": False, "points": False},
                {"key": "08/000001", "ground_truth": True, "base": False, "invalid": False, "points": False},
            ],
        }
        answers = [listed, c.get("/viewer"), c.get("/viewer/palette"), c.get("/viewer/samples/08/000001/ground_truth")]
        missing = [
            (c.get("/viewer/samples/08/000000/ground_truth"), "sample 08/000000 has no ground_truth file"),
            (c.get("/viewer/samples/08/000000/base"), "sample 08/000000 has no base file"),
            (c.get("/viewer/samples/09/000007/sweep"), "sample 09/000007 has no sweep file"),
            (
                c.get("/viewer/samples/..%2F..%2Fetc/000000/sweep"),
                "no route GET /viewer/samples/../../etc/000000/sweep",
            ),
            (
                c.get("/viewer/samples/08/000000/passwd"),
                "unknown sample file 'passwd'; known: sweep, ground_truth, base, invalid",
            ),
        ]
        for response, expected in missing:
            assert error_of(response, 404) == expected
    for response in answers + [m for m, _ in missing]:
        assert response.status_code in (200, 404)
        text = response.content.decode("latin-1") + repr(dict(response.headers))
        assert samples_root not in text and "viewer-samples-secret-dir" not in text, response.url
        assert not re.search(r'"/(tmp|home|root|work|usr|var)/', text), response.url


# ---------------------------------------------------------------------------------------------
# the API docs without a CDN


def test_docs_load_their_assets_from_the_service(client, service):
    for path, assets in [
        ("/docs", ["/docs/assets/swagger-ui-bundle.js", "/docs/assets/swagger-ui.css"]),
        ("/redoc", ["/docs/assets/redoc.standalone.js"]),
    ]:
        page = client.get(path)
        assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
        assert "'/openapi.json'" in page.text or '"/openapi.json"' in page.text
        assert not re.findall(r"(?:src|href)=[\"']?(?:https?:)?//", page.text), path
        assert "fonts.googleapis" not in page.text and "cdn" not in page.text.lower()
        for asset in assets:
            assert asset in page.text
            response = client.get(asset)
            assert response.status_code == 200 and len(response.content) > 100_000, asset
        assert '"validatorUrl": null' in page.text or path == "/redoc"
    schema = client.get("/openapi.json")
    assert schema.status_code == 200 and "/v1/complete" in schema.json()["paths"]
    assert "/docs" not in schema.json()["paths"] and "/openapi.json" not in schema.json()["paths"]
    assert error_of(client.get("/docs/assets/passwd"), 404).startswith("no docs asset 'passwd'")


def test_api_docs_off_keeps_openapi_json(configured_service):
    with httpx.Client(base_url=configured_service.url, timeout=60) as c:
        for path in ["/docs", "/redoc", "/docs/assets/swagger-ui-bundle.js"]:
            assert error_of(c.get(path), 404) == f"no route GET {path}"
        schema = c.get("/openapi.json")
        assert schema.status_code == 200 and "/v1/complete" in schema.json()["paths"]
