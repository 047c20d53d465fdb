"""Hostile input against a REAL uvicorn process (small 32 x 32 x 16 grid, random-weight models): every
way an outside test found to a 500 now gets a 4xx JSON error naming the problem, with no traceback
in the server log, and the server keeps answering good requests afterwards:

- JSON nested 50,000 deep on ``/v1`` and ``/v2`` (was RecursionError) -> 400 "JSON nested too deep";
- OIP ``datatype`` a list or object, ``parameters.encoding`` a list, ``outputs[].parameters`` a
  string, an ``id`` with a lone surrogate (was TypeError / AttributeError / UnicodeEncodeError after
  inference) -> 400 before any work;
- a client closing the connection mid-body -> counted as ``status="499"``, no traceback;
- unknown ``/v1`` query parameters (``?step=100``) -> 400; gzip / zstd bodies with trailing garbage
  after the compressed stream -> 400;
- a seeded type-confusion fuzz over OIP (and ``/v1`` JSON) bodies: every field of a valid request
  replaced by every JSON type, plus random multi-field mutations, >= 1,000 cases, 0 answers 500;
- schemathesis over the OpenAPI this process serves, every operation, then stateful runs chained by
  the links between operations: 0 answers 500.
"""

from __future__ import annotations

import gzip
import json
import random
import socket
import time
import zlib

import httpx
import numpy as np
import pytest
import schemathesis
import zstandard
from hypothesis import HealthCheck, given, settings
from schemathesis.checks import not_a_server_error

from support_corpus import (
    DEEP,
    JSON_HEADERS,
    encode_body,
    exhaustive_mutations,
    oip_templates,
    random_mutations,
    scan_request,
    v1_template,
)
from support_service import OCTET_STREAM, REFINER_NAME, SMALL_GRID, error_of, metric_value, sparse_occupancy

PACKED = SMALL_GRID[0] * SMALL_GRID[1] * SMALL_GRID[2] // 8
INFER = f"/v2/models/{REFINER_NAME}/infer"


@pytest.fixture(scope="module")
def service(start_service, tiny_repository_small_grid):
    return start_service(
        tiny_repository_small_grid,
        grid_shape=SMALL_GRID,
        warmup_runs=0,
        torch_threads=1,
        max_body_bytes=1 << 20,
        max_decompressed_bytes=1 << 20,
    )


@pytest.fixture(scope="module")
def client(service):
    with httpx.Client(base_url=service.url, timeout=60) as c:
        yield c


@pytest.fixture(scope="module")
def packed() -> bytes:
    return np.packbits(sparse_occupancy(SMALL_GRID, seed=1).reshape(-1)).tobytes()


def assert_serving(client: httpx.Client, packed: bytes) -> None:
    """A good request still gets its answer."""
    response = client.post(
        "/v1/complete", content=packed, params={"outputs": "labels,bev", "steps": 1}, headers=OCTET_STREAM
    )
    assert response.status_code == 200, response.text[:500]
    assert response.headers["x-gssc-outputs"] == "labels:uint8:32x32x16,bev:uint8:32x32"
    assert len(response.content) == PACKED * 8 + 32 * 32


def assert_clean_log(service) -> None:
    log = service.log()
    assert "Traceback" not in log and "unhandled error" not in log, log[-4000:]


def post_json_text(client, path: str, text: str, **kwargs) -> httpx.Response:
    return client.post(path, content=text.encode("utf-8", "surrogatepass"), headers=JSON_HEADERS, **kwargs)


# ---------------------------------------------------------------------------------------------
# 1. deep nesting


@pytest.mark.parametrize(
    "path,binary_header", [("/v1/complete", False), ("/v1/evaluate", False), (INFER, False), (INFER, True)]
)
def test_json_nested_50000_deep_is_400(client, service, packed, path, binary_header):
    body = ('{"inputs": ' + DEEP + "}").encode() if path == INFER else ('{"occupancy": ' + DEEP + "}").encode()
    headers = dict(JSON_HEADERS)
    if binary_header:  # the binary tensor extension: the JSON header first, then the tensors
        headers["Inference-Header-Content-Length"] = str(len(body))
        headers["Content-Type"] = "application/octet-stream"
    message = error_of(client.post(path, content=body, headers=headers), 400)
    assert "JSON nested too deep" in message and "50001 levels" in message and "at most 64" in message
    assert_serving(client, packed)
    assert_clean_log(service)


def test_brackets_inside_strings_do_not_count_as_nesting(client):
    response = client.post(INFER, json=scan_request(id="[" * 1000 + "{" * 1000))
    assert response.status_code == 200, response.text[:500]
    assert response.json()["id"] == "[" * 1000 + "{" * 1000
    # 64 levels in all are allowed (they reach the parser, and the tensor check names the real
    # problem), 65 are not: body object, inputs list, input object + the data's own nesting
    ok = {"inputs": [{"name": "scan", "shape": [2, 4], "datatype": "FP32", "data": json.loads("[" * 61 + "]" * 61)}]}
    message = error_of(client.post(INFER, json=ok), 400)
    assert "nested too deep" not in message and "data must hold 8 numbers" in message
    ok["inputs"][0]["data"] = json.loads("[" * 62 + "]" * 62)
    assert "nested too deep: 65 levels" in error_of(client.post(INFER, json=ok), 400)


# ---------------------------------------------------------------------------------------------
# 2-5. OIP type confusion found by hand


@pytest.mark.parametrize("datatype", [["FP32"], {"FP32": 1}])
def test_oip_datatype_not_a_string_is_400(client, service, packed, datatype):
    body = scan_request()
    body["inputs"][0]["datatype"] = datatype
    message = error_of(client.post(INFER, json=body), 400)
    assert "datatype" in message and "unsupported" in message and "FP32" in message
    assert_serving(client, packed)


@pytest.mark.parametrize("encoding", [["train"], {"train": 1}])
def test_oip_encoding_not_a_string_is_400(client, packed, encoding):
    message = error_of(client.post(INFER, json=scan_request(parameters={"steps": 0, "encoding": encoding})), 400)
    assert "parameter encoding" in message
    assert_serving(client, packed)


@pytest.mark.parametrize("parameters", ["binary_data", ["binary_data"], 5])
def test_oip_output_parameters_not_an_object_is_400(client, packed, parameters):
    body = scan_request(outputs=[{"name": "bev", "parameters": parameters}])
    message = error_of(client.post(INFER, json=body), 400)
    assert "output 'bev': parameters must be a JSON object" in message
    message = error_of(
        client.post(INFER, json=scan_request(outputs=[{"name": "bev", "parameters": {"binary_data": "yes"}}])), 400
    )
    assert "binary_data must be true or false" in message
    assert_serving(client, packed)


@pytest.mark.parametrize("datatype,shape", [("UINT8", [0, PACKED]), ("BOOL", [0, *SMALL_GRID])])
def test_oip_batch_of_zero_frames_is_named_as_such(client, packed, datatype, shape):
    """Shape [0, N] with data [] was answered "UINT8 data holds non-integer numbers" (an empty JSON list
    parses as float64); the message now names the empty batch."""
    request = {"inputs": [{"name": "occupancy", "datatype": datatype, "shape": shape, "data": []}]}
    message = error_of(client.post(INFER, json=request), 400)
    assert "batch of 0 frames" in message and "non-integer" not in message
    assert_serving(client, packed)


def queue_observations(client) -> float:
    return metric_value(client.get("/metrics").text, "gssc_stage_latency_seconds_count", stage="queue")


@pytest.mark.parametrize("id_text", ['"\\ud800"', '"ok\\udfff"', '"\\udc00\\ud800"'])
def test_oip_id_with_lone_surrogate_is_400_before_inference(client, service, packed, id_text):
    before = queue_observations(client)
    body = json.dumps(scan_request(id="PLACEHOLDER")).replace('"PLACEHOLDER"', id_text)
    message = error_of(post_json_text(client, INFER, body), 400)
    assert "id" in message and "lone surrogate" in message
    assert queue_observations(client) == before, "the request was queued for inference before it was refused"
    # the same id as raw (invalid UTF-8) bytes: Python's JSON parser also yields a lone surrogate
    raw = json.dumps(scan_request(id="PLACEHOLDER")).encode().replace(b'"PLACEHOLDER"', b'"\xed\xa0\x80"')
    assert "lone surrogate" in error_of(client.post(INFER, content=raw, headers=JSON_HEADERS), 400)
    message = error_of(client.post(INFER, json=scan_request(id=7)), 400)
    assert "id must be a string" in message
    assert queue_observations(client) == before
    good = client.post(INFER, json=scan_request(id="caf\u00e9 \u2603"))
    assert good.status_code == 200 and good.json()["id"] == "caf\u00e9 \u2603"
    assert_serving(client, packed)
    assert_clean_log(service)


def test_lone_surrogate_in_quoted_names_gets_a_json_error(client, packed):
    """Error messages that quote client text stay valid UTF-8 JSON."""
    message = error_of(post_json_text(client, "/v1/complete", '{"\\ud800": 1, "occupancy": "AA=="}'), 422)
    assert "invalid request" in message
    response = post_json_text(client, "/v1/complete", '{"model": "\\ud800", "occupancy": "AA=="}')
    assert response.status_code in (404, 422) and "model" in response.json()["error"]
    text = json.dumps(scan_request(parameters={"base": "PLACEHOLDER", "steps": 0})).replace(
        '"PLACEHOLDER"', '"\\ud800"'
    )
    assert "\\ud800" in error_of(post_json_text(client, INFER, text), 404)
    assert_serving(client, packed)


# ---------------------------------------------------------------------------------------------
# 6. client closing mid-body


def requests_with_status(client, route: str, status: str) -> float:
    text = client.get("/metrics").text
    return sum(
        metric_value(text, "gssc_requests_total", route=route, model=model, status=status)
        for model in ("", REFINER_NAME)
    )


@pytest.mark.parametrize("route,path", [("/v1/complete", "/v1/complete"), ("/v2/models/{name}/infer", INFER)])
def test_client_closing_mid_body_is_499_without_traceback(client, service, packed, route, path):
    before = requests_with_status(client, route, "499")
    with socket.create_connection(("127.0.0.1", service.port), timeout=10) as sock:
        sock.sendall(
            (
                f"POST {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/octet-stream\r\n"
                f"Content-Length: {PACKED}\r\n\r\n"
            ).encode()
            + packed[:100]
        )
        time.sleep(0.3)
    deadline = time.monotonic() + 15
    while requests_with_status(client, route, "499") == before and time.monotonic() < deadline:
        time.sleep(0.1)
    assert requests_with_status(client, route, "499") == before + 1, client.get("/metrics").text
    assert requests_with_status(client, route, "500") == 0
    assert_clean_log(service)
    assert_serving(client, packed)


# ---------------------------------------------------------------------------------------------
# 7. strictness: query parameters, trailing garbage after a compressed body


def test_unknown_v1_query_parameters_are_400(client, packed):
    message = error_of(client.post("/v1/complete", content=packed, params={"step": 100}, headers=OCTET_STREAM), 400)
    assert "unknown query parameters ['step']" in message
    for known in ("steps", "model", "base", "tta", "outputs", "encoding", "input", "dtype"):
        assert f"'{known}'" in message
    message = error_of(client.get("/v1/models", params={"verbose": 1}), 400)
    assert "unknown query parameters ['verbose']" in message and "known: none" in message
    assert "['a', 'b']" in error_of(client.post("/v1/evaluate", json={}, params={"b": 1, "a": 2}), 400)
    assert client.get("/v1/models").status_code == 200
    assert_serving(client, packed)


def test_compressed_bodies_with_trailing_garbage_are_400(client, packed):
    good = gzip.compress(packed)
    message = error_of(
        client.post("/v1/complete", content=good + b"garbage", headers={**OCTET_STREAM, "Content-Encoding": "gzip"}),
        400,
    )
    assert "gzip" in message and "trailing garbage" in message
    message = error_of(
        client.post(
            "/v1/complete",
            content=zlib.compress(packed) + b"\0",
            headers={**OCTET_STREAM, "Content-Encoding": "deflate"},
        ),
        400,
    )
    assert "deflate" in message and "trailing garbage" in message
    frame = zstandard.ZstdCompressor().compress(packed)
    for tail in (b"x", b"garbage!" * 4, b"\0\0\0"):
        message = error_of(
            client.post("/v1/complete", content=frame + tail, headers={**OCTET_STREAM, "Content-Encoding": "zstd"}), 400
        )
        assert "zstd body is corrupt" in message
    # what RFC 1952 and the zstd format allow still works: several gzip members, several zstd frames
    half = len(packed) // 2
    for coding, body in (
        ("gzip", gzip.compress(packed[:half]) + gzip.compress(packed[half:])),
        (
            "zstd",
            zstandard.ZstdCompressor().compress(packed[:half]) + zstandard.ZstdCompressor().compress(packed[half:]),
        ),
    ):
        response = client.post("/v1/complete", content=body, headers={**OCTET_STREAM, "Content-Encoding": coding})
        assert response.status_code == 200, (coding, response.text)
    assert_serving(client, packed)


# ---------------------------------------------------------------------------------------------
# type-confusion fuzz


ALLOWED = {200, 400, 404, 413, 422}


def _templates(packed: bytes) -> list[tuple[str, str, dict, bytes]]:
    """(name, route, JSON body, binary tail): valid, tiny requests (each answers 200 as it is)."""
    return [*oip_templates(packed), v1_template()]


def _send(client, route: str, body, tail: bytes) -> httpx.Response:
    headers, content = encode_body(body, tail)
    return client.post(route, content=content, headers=headers)


def test_type_confusion_fuzz_never_answers_500(client, service, packed):
    rng = random.Random(20240611)
    templates = _templates(packed)
    cases = exhaustive_mutations(templates)  # every field x every JSON type (the first variant of each)
    exhaustive = len(cases)
    cases += random_mutations(templates, rng, 700)  # random multi-field mutations: replace, drop, add a key
    assert len(cases) >= 1000

    statuses: dict[int, int] = {}
    failures = []
    for index, (label, route, body, tail) in enumerate(cases):
        try:
            response = _send(client, route, body, tail)
        except httpx.HTTPError as exc:
            failures.append((label, None, f"{type(exc).__name__}: {exc}"))
            continue
        statuses[response.status_code] = statuses.get(response.status_code, 0) + 1
        if response.status_code not in ALLOWED:
            failures.append((label, response.status_code, response.text[:300]))
        elif response.status_code != 200:
            try:
                assert isinstance(response.json()["error"], str)
            except Exception:  # noqa: BLE001 - collect every case that breaks the error contract
                failures.append((label, response.status_code, "not a JSON error: " + response.text[:300]))
        if index % 200 == 199:
            assert_serving(client, packed)
    print(f"{len(cases)} fuzz cases ({exhaustive} exhaustive): statuses {dict(sorted(statuses.items()))}")
    assert not failures, f"{len(failures)} of {len(cases)} cases broke the contract: {failures[:10]}"
    assert statuses.get(200, 0) > 0 and statuses.get(400, 0) > 0  # the fuzz reached both sides
    assert requests_with_status(client, "/v2/models/{name}/infer", "500") == 0
    assert requests_with_status(client, "/v1/complete", "500") == 0
    assert_serving(client, packed)
    assert_clean_log(service)


# ---------------------------------------------------------------------------------------------
# schemathesis against this process: every operation of the served OpenAPI, then stateful runs
# (sequences chained by the links schemathesis finds between operations: /v1/models -> /v2/models/{name}
# -> .../config, .../ready, .../infer)

HYPOTHESIS = dict(deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))


@pytest.fixture(scope="module")
def live_schema(service):
    return schemathesis.openapi.from_url(f"{service.url}/openapi.json")


def test_schemathesis_over_the_served_schema_gets_no_server_error(live_schema, client, packed):
    operations = [result.ok() for result in live_schema.get_all_operations()]
    assert len(operations) >= 15, [op.label for op in operations]
    statuses: dict[int, int] = {}
    for operation in operations:

        @given(case=operation.as_strategy())
        @settings(max_examples=10, **HYPOTHESIS)
        def check(case):
            response = case.call(timeout=60)
            statuses[response.status_code] = statuses.get(response.status_code, 0) + 1
            case.validate_response(response, checks=[not_a_server_error])
            assert response.status_code < 500, (case.method, case.formatted_path, response.text[:300])

        check()
    print(f"{len(operations)} operations, statuses {dict(sorted(statuses.items()))}")
    assert statuses.get(200, 0) > 0 and any(400 <= code < 500 for code in statuses)
    assert_serving(client, packed)


def test_stateful_schemathesis_runs_get_no_server_error(live_schema, client, service, packed):
    machine = live_schema.as_state_machine()
    links = [name for name in vars(machine) if "___200_" in name]  # transitions: "<source> 200 -> <target>"
    assert any(name.startswith("GET_v1_models") and "v2_models_name" in name for name in links), links
    calls: list[tuple[str, int]] = []

    class Checked(machine):
        def validate_response(self, response, case, additional_checks=None, **kwargs):
            calls.append((case.formatted_path, response.status_code))
            case.validate_response(response, checks=[not_a_server_error])

    Checked.run(settings=settings(max_examples=12, stateful_step_count=6, **HYPOTHESIS))
    chained = [path for path, status in calls if path.startswith("/v2/models/") and status == 200]
    print(f"{len(calls)} stateful calls; {len(chained)} answered 200 on /v2/models/{{name}}...")
    assert chained, calls[:20]  # the links led to the served models, not only to 404s
    assert_serving(client, packed)


def test_the_whole_file_left_no_500_and_no_traceback(client, service, packed):
    text = client.get("/metrics").text
    fives = [line for line in text.splitlines() if line.startswith("gssc_requests_total") and 'status="500"' in line]
    assert not fives, fives
    assert_clean_log(service)
    assert_serving(client, packed)
