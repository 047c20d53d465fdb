"""The hostile-input corpus of the inference protocol: named, generated, deterministic cases for OIP
over HTTP (method, path, headers, body) and over gRPC (an RPC and its request as bytes, so a message
that does not decode is a case like any other), with the sending and the classification of answers.

Used by tests/e2e/test_service_hardening.py (the type-confusion fuzz: :data:`REPLACEMENTS`,
:func:`exhaustive_mutations`, :func:`random_mutations`), tests/e2e/test_error_corpus.py (a sample,
against the real Triton and a real ``gssc serve``) and deploy/error_corpus.py (all of it, into
docs/results/error_corpus/). Every case is named after what it sends; the same arguments give the
same cases in the same order.

Answer classes: HTTP ``2xx``, the 4xx code (``400``, ``404``, ...), ``5xx:<code>``, ``hang`` (no
answer within the timeout), ``connection error``, ``crash`` (the server process died on the case);
gRPC the status code's name (``OK``, ``INVALID_ARGUMENT``, ...), ``hang``, ``connection error`` and
``crash`` likewise.
"""

from __future__ import annotations

import base64
import copy
import dataclasses
import gzip
import json
import random
import time
import zlib
from dataclasses import dataclass

import numpy as np

from support_service import REFINER_NAME, SMALL_GRID, sparse_occupancy

JSON_HEADERS = {"Content-Type": "application/json"}
HEADER_LENGTH = "Inference-Header-Content-Length"
# two points in front of the sensor: a tiny scan the server voxelises itself
SCAN = [[10.0, 1.0, -1.0, 0.5], [12.0, -2.0, 0.0, 0.2]]
DEEP = "[" * 50_000 + "]" * 50_000
DATATYPES = ("BOOL", "UINT8", "UINT16", "UINT32", "UINT64", "INT8", "INT16", "INT32", "INT64", "FP16", "FP32", "FP64")
ITEMSIZE = {"BOOL": 1, "UINT8": 1, "INT8": 1, "UINT16": 2, "INT16": 2, "FP16": 2}  # the others: 4 or 8
GRPC_METHOD = "/inference.GRPCInferenceService/"
CORRUPT = b"\x0a\xff"  # field 1 (model_name), a length that runs past the end
CLIENT_ERRORS = frozenset(
    {
        "INVALID_ARGUMENT",
        "NOT_FOUND",
        "FAILED_PRECONDITION",
        "OUT_OF_RANGE",
        "ALREADY_EXISTS",
        "PERMISSION_DENIED",
        "UNAUTHENTICATED",
        "RESOURCE_EXHAUSTED",
        "UNIMPLEMENTED",
    }
)
"""The gRPC codes that say the request was at fault (as a 4xx does)."""
SERVER_FAULTS = frozenset({"INTERNAL", "UNKNOWN", "DATA_LOSS", "hang", "connection error", "crash"})
"""The gRPC answers that say the server was (as a 5xx, a hang or a dropped connection does)."""


def packed_bits(grid: tuple[int, int, int] = SMALL_GRID) -> bytes:
    """A sparse occupancy of ``grid`` as packed bits (seed 1)."""
    return np.packbits(sparse_occupancy(grid, seed=1).reshape(-1)).tobytes()


def itemsize(datatype: str) -> int:
    return ITEMSIZE.get(datatype, 8 if datatype.endswith("64") else 4)


# ---------------------------------------------------------------------------------------------
# the type-confusion fuzz over JSON bodies


class Huge:
    """A JSON integer of 5,000 digits: more than Python converts (json.dumps cannot write it)."""


HUGE_TEXT = "9" * 5000
# one representative of each JSON type for the exhaustive pass; variants for the random pass
REPLACEMENTS = {
    "null": [None],
    "bool": [True, False],
    "int": [0, 1, -1, 7, 2**31],
    "huge int": [10**30, -(10**40), Huge()],
    "float": [1.5, -0.0, 1e308, float("nan"), float("inf")],
    "string": ["x", "", "FP32", "labels"],
    "lone surrogate": ["\ud800", "a\udfffb"],
    "list": [[], [1, "a", None], [[0, 0]]],
    "object": [{}, {"k": 1}, {"name": "scan"}],
    "deep nesting": [
        json.loads("[" * 100 + "]" * 100),
        json.loads("[" * 40 + "]" * 40),
        json.loads('{"a":' * 80 + "1" + "}" * 80),
    ],
}


def dumps(value) -> bytes:
    """``value`` as JSON bytes: NaN and infinities as Python writes them, :class:`Huge` as 5,000
    digits, lone surrogates as their (invalid) UTF-8 bytes."""
    text = json.dumps(value, default=lambda o: "__HUGE__" if isinstance(o, Huge) else o)
    return text.replace('"__HUGE__"', HUGE_TEXT).encode("utf-8", "surrogatepass")


def paths(value, prefix=()):
    """Every path into a JSON value (the root included)."""
    yield prefix
    if isinstance(value, dict):
        for key, item in value.items():
            yield from paths(item, prefix + (key,))
    elif isinstance(value, list):
        for index, item in enumerate(value):
            yield from paths(item, prefix + (index,))


def replace(value, path, new):
    if not path:
        return copy.deepcopy(new)
    out = copy.deepcopy(value)
    target = out
    for step in path[:-1]:
        target = target[step]
    target[path[-1]] = copy.deepcopy(new)
    return out


def drop(value, path):
    out = copy.deepcopy(value)
    target = out
    for step in path[:-1]:
        target = target[step]
    del target[path[-1]]
    return out


def scan_request(scan_shape=(2, 4), **changes) -> dict:
    """A valid OIP JSON request: the two points of :data:`SCAN` (``scan_shape``: ``[N, 4]``, or ``[1, N,
    4]`` as Triton's batching model takes a one-frame tensor), base only, the BEV as JSON."""
    body = {
        "id": "hardening",
        "parameters": {"steps": 0, "encoding": "train"},
        "inputs": [{"name": "scan", "shape": list(scan_shape), "datatype": "FP32", "data": sum(SCAN, [])}],
        "outputs": [{"name": "bev", "parameters": {"binary_data": False}}],
    }
    body.update(changes)
    return body


def oip_templates(packed: bytes, scan_shape=(2, 4)) -> list[tuple[str, str, dict, bytes]]:
    """(name, path, JSON body, binary tail): the two valid, tiny OIP requests the fuzz mutates (a JSON
    scan; packed occupancy in the binary tensor extension)."""
    infer = f"/v2/models/{REFINER_NAME}/infer"
    return [
        (
            "oip-json",
            infer,
            scan_request(
                scan_shape,
                parameters={"steps": 0, "tta": "none", "encoding": "train", "binary_data_output": False},
            ),
            b"",
        ),
        (
            "oip-binary",
            infer,
            {
                "id": "b",
                "parameters": {"steps": 0},
                "inputs": [
                    {
                        "name": "occupancy",
                        "shape": [1, len(packed)],
                        "datatype": "UINT8",
                        "parameters": {"binary_data_size": len(packed)},
                    }
                ],
                "outputs": [{"name": "bev", "parameters": {"binary_data": True}}],
            },
            packed,
        ),
    ]


def v1_template() -> tuple[str, str, dict, bytes]:
    """The ``/v1/complete`` JSON request of the fuzz (gssc's own API; Triton has none)."""
    scan_b64 = base64.b64encode(np.asarray(SCAN, dtype="<f4").tobytes()).decode()
    body = {"scan": scan_b64, "steps": 0, "tta": "none", "outputs": ["bev"], "encoding": "train", "model": REFINER_NAME}
    return "v1-json", "/v1/complete", body, b""


def exhaustive_mutations(templates) -> list[tuple[str, str, object, bytes]]:
    """Every field of every template (the root included) replaced by the first variant of every
    :data:`REPLACEMENTS` kind: (name, path, body, tail)."""
    cases = []
    for name, route, body, tail in templates:
        for path in paths(body):
            for kind, variants in REPLACEMENTS.items():
                cases.append((f"{name} {path} <- {kind}", route, replace(body, path, variants[0]), tail))
    return cases


def random_mutations(templates, rng: random.Random, count: int) -> list[tuple[str, str, object, bytes]]:
    """``count`` random multi-field mutations (replace, drop, add a key) of the templates, drawn from
    ``rng``: (name, path, body, tail); a tenth lose their binary tail."""
    cases = []
    while len(cases) < count:
        name, route, body, tail = rng.choice(templates)
        mutated, what = body, []
        for _ in range(rng.randint(1, 3)):
            path = rng.choice([p for p in paths(mutated) if p] or [()])
            action = rng.random()
            if action < 0.15 and path:
                mutated, label = drop(mutated, path), "drop"
            elif action < 0.25 and isinstance(mutated, dict):
                mutated, label = (
                    replace(
                        mutated,
                        (rng.choice(["extra", "\ud800", "outputs", "id"]),),
                        rng.choice(rng.choice(list(REPLACEMENTS.values()))),
                    ),
                    "add",
                )
            else:
                kind = rng.choice(list(REPLACEMENTS))
                mutated, label = replace(mutated, path, rng.choice(REPLACEMENTS[kind])), kind
            what.append(f"{path} {label}")
            if not isinstance(mutated, (dict, list)):
                break
        cases.append((f"{name} random {what}", route, mutated, tail if rng.random() < 0.9 else b""))
    return cases


def encode_body(body, tail: bytes) -> tuple[dict, bytes]:
    """(headers, bytes) of an OIP body: JSON, or the JSON header and the binary tail."""
    head = dumps(body)
    if not tail:
        return dict(JSON_HEADERS), head
    return {"Content-Type": "application/octet-stream", HEADER_LENGTH: str(len(head))}, head + tail


# ---------------------------------------------------------------------------------------------
# the HTTP corpus


@dataclass(frozen=True)
class HttpCase:
    name: str
    method: str
    path: str
    headers: tuple[tuple[str, str], ...]
    body: bytes = b""


def _case(name: str, method: str, path: str, headers: dict | None = None, body: bytes = b"") -> HttpCase:
    return HttpCase(name, method, path, tuple(sorted((headers or {}).items())), body)


def _json_case(name: str, body, tail: bytes = b"", path: str | None = None, **headers) -> HttpCase:
    head, data = encode_body(body, tail)
    head.update(headers)
    return _case(name, "POST", path or f"/v2/models/{REFINER_NAME}/infer", head, data)


def http_endpoint_cases(model: str = REFINER_NAME) -> list[HttpCase]:
    """The protocol's GET endpoints for the model, an unknown one, versions, wrong methods and odd names."""
    cases = [
        _case("GET /v2", "GET", "/v2"),
        _case("GET /v2/health/live", "GET", "/v2/health/live"),
        _case("GET /v2/health/ready", "GET", "/v2/health/ready"),
        _case("POST /v2/health/live", "POST", "/v2/health/live"),
        _case("GET /v2/health/unknown", "GET", "/v2/health/unknown"),
        _case("DELETE /v2", "DELETE", "/v2"),
    ]
    names = {
        "model": model,
        "unknown model": "no-such-model",
        "model name of 2000 characters": "m" * 2000,
        "model name with %00": "s2d2%00test",
        "model name with a space": "s2d2%20test",
        "model name ..": "..",
    }
    for what, name in names.items():
        for suffix in ("", "/ready", "/config"):
            cases.append(_case(f"GET {what}{suffix}", "GET", f"/v2/models/{name}{suffix}"))
    for version in ("1", "2", "0", "-1", "abc", "1.0", "9" * 30):
        for suffix in ("", "/ready", "/config"):
            cases.append(
                _case(f"GET model version {version!r}{suffix}", "GET", f"/v2/models/{model}/versions/{version}{suffix}")
            )
    for method, suffix in (("POST", ""), ("POST", "/ready"), ("POST", "/config"), ("GET", "/infer"), ("PUT", "")):
        cases.append(_case(f"{method} model{suffix}", method, f"/v2/models/{model}{suffix}"))
    cases.append(_case("GET /v2/models/", "GET", "/v2/models/"))
    return cases


def http_infer_cases(packed: bytes, model: str = REFINER_NAME, scan_shape=(1, 2, 4)) -> list[HttpCase]:
    """Hand-made malformed inference requests: framing, encodings, tensors, parameters, outputs."""
    infer = f"/v2/models/{model}/infer"
    size = len(packed)
    good_json = scan_request(scan_shape)
    binary = oip_templates(packed, scan_shape)[1][2]

    def occupancy(datatype="UINT8", shape=(1, size), data=None, **extra) -> dict:
        tensor = {"name": "occupancy", "datatype": datatype, "shape": list(shape), **extra}
        if data is not None:
            tensor["data"] = data
        return {"inputs": [tensor]}

    def with_binary(header_length: str, body: bytes, name: str) -> HttpCase:
        return _case(
            name, "POST", infer, {"Content-Type": "application/octet-stream", HEADER_LENGTH: header_length}, body
        )

    head = dumps(binary)
    gz = gzip.compress(dumps(good_json))
    cases = [
        _json_case("good JSON scan", good_json),
        _json_case("good binary occupancy", binary, packed),
        _json_case("good JSON scan to version 1", good_json, path=f"/v2/models/{model}/versions/1/infer"),
        _json_case("JSON scan to version 2", good_json, path=f"/v2/models/{model}/versions/2/infer"),
        _json_case("JSON scan to an unknown model", good_json, path="/v2/models/no-such-model/infer"),
        # framing
        _case("empty body", "POST", infer, JSON_HEADERS),
        _case("body 'null'", "POST", infer, JSON_HEADERS, b"null"),
        _case("body a JSON list", "POST", infer, JSON_HEADERS, b"[]"),
        _case("body not JSON", "POST", infer, JSON_HEADERS, b"not json"),
        _case("body truncated JSON", "POST", infer, JSON_HEADERS, dumps(good_json)[:-7]),
        _case("body JSON and trailing text", "POST", infer, JSON_HEADERS, dumps(good_json) + b" trailing"),
        _case("body invalid UTF-8", "POST", infer, JSON_HEADERS, b'{"id": "\xff\xfe"}'),
        _case("JSON nested 50000 deep", "POST", infer, JSON_HEADERS, ('{"inputs": ' + DEEP + "}").encode()),
        _case("JSON body without Content-Type", "POST", infer, {}, dumps(good_json)),
        _case("JSON body as text/plain", "POST", infer, {"Content-Type": "text/plain"}, dumps(good_json)),
        _case(
            "JSON body as form",
            "POST",
            infer,
            {"Content-Type": "application/x-www-form-urlencoded"},
            dumps(good_json),
        ),
        with_binary(str(len(head)), head, "binary header without its tensor"),
        with_binary(str(len(head) + size + 1), head + packed, "header length past the body"),
        with_binary(str(len(head) - 1), head + packed, "header length one short"),
        with_binary("-1", head + packed, "header length -1"),
        with_binary("abc", head + packed, "header length not a number"),
        with_binary("0", head + packed, "header length 0"),
        with_binary(str(len(head)), head + packed + b"\0", "one byte of binary data too many"),
        with_binary(str(len(head)), head + packed[:-1], "one byte of binary data too few"),
        # compressed bodies
        _case("gzip JSON body", "POST", infer, {**JSON_HEADERS, "Content-Encoding": "gzip"}, gz),
        _case(
            "gzip JSON body with trailing garbage",
            "POST",
            infer,
            {**JSON_HEADERS, "Content-Encoding": "gzip"},
            gz + b"garbage",
        ),
        _case(
            "deflate JSON body",
            "POST",
            infer,
            {**JSON_HEADERS, "Content-Encoding": "deflate"},
            zlib.compress(dumps(good_json)),
        ),
        _case("gzip header, plain body", "POST", infer, {**JSON_HEADERS, "Content-Encoding": "gzip"}, dumps(good_json)),
        _case("unknown Content-Encoding", "POST", infer, {**JSON_HEADERS, "Content-Encoding": "br"}, dumps(good_json)),
        # the request's fields
        _json_case("id a number", scan_request(scan_shape, id=7)),
        _json_case("id a lone surrogate", scan_request(scan_shape, id="\ud800")),
        _json_case("id of 10000 characters", scan_request(scan_shape, id="x" * 10_000)),
        _json_case("inputs empty", scan_request(scan_shape, inputs=[])),
        _json_case("inputs missing", {k: v for k, v in good_json.items() if k != "inputs"}),
        _json_case("inputs an object", scan_request(scan_shape, inputs={"name": "scan"})),
        _json_case("input without a name", {"inputs": [{"datatype": "UINT8", "shape": [1], "data": [0]}]}),
        _json_case("unknown input", {"inputs": [{**good_json["inputs"][0], "name": "points"}]}),
        _json_case("the same input twice", {"inputs": good_json["inputs"] * 2}),
        _json_case("datatype a list", {"inputs": [{**good_json["inputs"][0], "datatype": ["FP32"]}]}),
        _json_case("datatype lower case", {"inputs": [{**good_json["inputs"][0], "datatype": "fp32"}]}),
        _json_case("datatype unknown", {"inputs": [{**good_json["inputs"][0], "datatype": "FP8"}]}),
        _json_case("datatype BYTES", {"inputs": [{**good_json["inputs"][0], "datatype": "BYTES"}]}),
        _json_case("occupancy FP32", occupancy("FP32", data=[0.0] * size)),
        _json_case("occupancy of 7 bytes", occupancy(shape=(1, 7), data=[0] * 7)),
        _json_case("occupancy shape and data disagree", occupancy(shape=(1, size), data=[0] * 7)),
        _json_case("occupancy batch of 0 frames", occupancy(shape=(0, size), data=[])),
        _json_case("occupancy batch of 5 frames", occupancy(shape=(5, size), data=[0] * (5 * size))),
        _json_case("occupancy shape with -1", occupancy(shape=(-1, size), data=[0] * size)),
        _json_case("occupancy shape empty", occupancy(shape=(), data=[0])),
        _json_case("occupancy shape of 2**40", occupancy(shape=(2**40, size), data=[0] * size)),
        _json_case("occupancy values above 255", occupancy(data=[256] * size)),
        _json_case("occupancy values negative", occupancy(data=[-1] * size)),
        _json_case("occupancy values floats", occupancy(data=[0.5] * size)),
        _json_case("occupancy values booleans", occupancy(data=[True] * size)),
        _json_case("occupancy data nested", occupancy(data=[[0] * size])),
        _json_case("occupancy data ragged", occupancy(data=[[0] * 3, [0] * 2])),
        _json_case("occupancy data strings", occupancy(data=["0"] * size)),
        _json_case("occupancy data missing", occupancy()),
        _json_case("occupancy BOOL, data numbers", occupancy("BOOL", (1, *SMALL_GRID), [0] * (size * 8))),
        _json_case(
            "scan of 3 columns", {"inputs": [{**good_json["inputs"][0], "shape": [1, 2, 3], "data": [0.0] * 6}]}
        ),
        _json_case("scan of 0 points", {"inputs": [{**good_json["inputs"][0], "shape": [1, 0, 4], "data": []}]}),
        _json_case("scan holds NaN", {"inputs": [{**good_json["inputs"][0], "data": [float("nan")] * 8}]}),
        _json_case("scan in [N, 4]", scan_request((2, 4))),
        _json_case("input parameters a string", {"inputs": [{**good_json["inputs"][0], "parameters": "x"}]}),
        _json_case("binary_data_size negative", occupancy(parameters={"binary_data_size": -1}), packed),
        _json_case("binary_data_size a string", occupancy(parameters={"binary_data_size": "2048"}), packed),
        _json_case("binary_data_size too large", occupancy(parameters={"binary_data_size": size + 1}), packed),
        _json_case(
            "binary data and JSON data", occupancy(data=[0] * size, parameters={"binary_data_size": size}), packed
        ),
        # parameters
        _json_case("parameters a list", scan_request(scan_shape, parameters=[1])),
        _json_case("parameters null", scan_request(scan_shape, parameters=None)),
        _json_case("unknown parameter", scan_request(scan_shape, parameters={"steps": 0, "stepz": 1})),
        _json_case("steps a string", scan_request(scan_shape, parameters={"steps": "one"})),
        _json_case("steps a float", scan_request(scan_shape, parameters={"steps": 1.5})),
        _json_case("steps true", scan_request(scan_shape, parameters={"steps": True})),
        _json_case("steps -1", scan_request(scan_shape, parameters={"steps": -1})),
        _json_case("steps 1000", scan_request(scan_shape, parameters={"steps": 1000})),
        _json_case("steps 2**63", scan_request(scan_shape, parameters={"steps": 2**63})),
        _json_case("steps a list", scan_request(scan_shape, parameters={"steps": [0]})),
        _json_case("tta d8", scan_request(scan_shape, parameters={"steps": 0, "tta": "d8"})),
        _json_case("bev unknown", scan_request(scan_shape, parameters={"steps": 0, "bev": "sky"})),
        _json_case("encoding utf8", scan_request(scan_shape, parameters={"steps": 0, "encoding": "utf8"})),
        _json_case("encoding a list", scan_request(scan_shape, parameters={"steps": 0, "encoding": ["train"]})),
        _json_case("base unknown", scan_request(scan_shape, parameters={"steps": 0, "base": "no-such-base"})),
        _json_case(
            "base client without base labels", scan_request(scan_shape, parameters={"steps": 0, "base": "client"})
        ),
        _json_case("binary_data_output a string", scan_request(scan_shape, parameters={"binary_data_output": "yes"})),
        # outputs
        _json_case("outputs an object", scan_request(scan_shape, outputs={"name": "bev"})),
        _json_case("unknown output", scan_request(scan_shape, outputs=[{"name": "logits"}])),
        _json_case("the same output twice", scan_request(scan_shape, outputs=[{"name": "bev"}, {"name": "bev"}])),
        _json_case("output without a name", scan_request(scan_shape, outputs=[{"parameters": {}}])),
        _json_case(
            "output parameters a string", scan_request(scan_shape, outputs=[{"name": "bev", "parameters": "x"}])
        ),
        _json_case(
            "output binary_data a string",
            scan_request(scan_shape, outputs=[{"name": "bev", "parameters": {"binary_data": "yes"}}]),
        ),
        _json_case(
            "output unknown parameter",
            scan_request(scan_shape, outputs=[{"name": "bev", "parameters": {"classification": 3}}]),
        ),
        _json_case("confidence at steps 0", scan_request(scan_shape, outputs=[{"name": "confidence"}])),
    ]
    return cases


def frame_shapes(grid) -> dict[str, list[int]]:
    """One frame's shape for each input: the packed occupancy, a two-point scan, the base labels."""
    return {"occupancy": [1, grid[0] * grid[1] * grid[2] // 8], "scan": [1, 2, 4], "base_labels": [1, *grid]}


def http_datatype_cases(grid=SMALL_GRID, model: str = REFINER_NAME) -> list[HttpCase]:
    """Every datatype for every input, as binary data of the right size for the input's frame shape."""
    frames = frame_shapes(grid)
    cases = []
    for name, shape in frames.items():
        for datatype in DATATYPES:
            data = bytes(int(np.prod(shape)) * itemsize(datatype))
            header = {
                "inputs": [
                    {"name": name, "datatype": datatype, "shape": shape, "parameters": {"binary_data_size": len(data)}}
                ]
            }
            cases.append(_json_case(f"binary {name} as {datatype}", header, data, path=f"/v2/models/{model}/infer"))
    return cases


def http_cases(
    *, grid=SMALL_GRID, model: str = REFINER_NAME, random_count: int = 200, seed: int = 20240611
) -> list[HttpCase]:
    """The whole HTTP corpus: the endpoints, hand-made inference requests, every datatype for every
    input, the exhaustive type-confusion pass over both OIP templates (a scan sent as ``[1, N, 4]``,
    which both servers take) and ``random_count`` random mutations (``seed``)."""
    packed = packed_bits(grid)
    templates = oip_templates(packed, (1, 2, 4))
    fuzz = exhaustive_mutations(templates) + random_mutations(templates, random.Random(seed), random_count)
    cases = http_endpoint_cases(model) + http_infer_cases(packed, model) + http_datatype_cases(grid, model)
    cases += [_json_case(f"fuzz {name}", body, tail, path=path) for name, path, body, tail in fuzz]
    return unique_names(cases)


def unique_names(cases: list) -> list:
    """``cases`` with ``#2``, ``#3``, ... after a name seen before (a random mutation drawn twice)."""
    seen: dict[str, int] = {}
    out = []
    for case in cases:
        seen[case.name] = seen.get(case.name, 0) + 1
        out.append(case if seen[case.name] == 1 else dataclasses.replace(case, name=f"{case.name} #{seen[case.name]}"))
    return out


# ---------------------------------------------------------------------------------------------
# the gRPC corpus


@dataclass(frozen=True)
class GrpcCase:
    name: str
    rpc: str  # a method of inference.GRPCInferenceService
    message: bytes  # the serialized request (or bytes that are not one)


def _pb():
    from tritonclient.grpc import service_pb2

    return service_pb2


def _infer(model: str = REFINER_NAME, **fields):
    return _pb().ModelInferRequest(model_name=model, **fields)


def _occupancy_request(packed: bytes, model: str = REFINER_NAME, datatype="UINT8", shape=None, raw=None, steps=0):
    request = _infer(model)
    request.inputs.add(name="occupancy", datatype=datatype, shape=shape or [1, len(packed)])
    request.raw_input_contents.append(packed if raw is None else raw)
    if steps is not None:
        request.parameters["steps"].int64_param = steps
    return request


def grpc_metadata_cases(model: str = REFINER_NAME) -> list[GrpcCase]:
    pb = _pb()
    cases = [
        GrpcCase("ServerLive", "ServerLive", pb.ServerLiveRequest().SerializeToString()),
        GrpcCase("ServerReady", "ServerReady", pb.ServerReadyRequest().SerializeToString()),
        GrpcCase("ServerMetadata", "ServerMetadata", pb.ServerMetadataRequest().SerializeToString()),
        GrpcCase("ServerLive undecodable", "ServerLive", CORRUPT),
    ]
    for rpc, message in (
        ("ModelMetadata", pb.ModelMetadataRequest),
        ("ModelReady", pb.ModelReadyRequest),
        ("ModelConfig", pb.ModelConfigRequest),
    ):
        for what, name, version in (
            ("model", model, ""),
            ("version 1", model, "1"),
            ("version 2", model, "2"),
            ("version abc", model, "abc"),
            ("unknown model", "no-such-model", ""),
            ("empty name", "", ""),
            ("name of 2000 characters", "m" * 2000, ""),
        ):
            cases.append(GrpcCase(f"{rpc} {what}", rpc, message(name=name, version=version).SerializeToString()))
        cases.append(GrpcCase(f"{rpc} undecodable", rpc, CORRUPT))
    return cases


def grpc_infer_cases(packed: bytes, model: str = REFINER_NAME) -> list[GrpcCase]:
    """Hand-made malformed ``ModelInfer`` requests: model and version, tensors, datatypes, shapes,
    ``raw_input_contents`` sizes and counts, typed contents, parameters, outputs, undecodable bytes."""
    size = len(packed)
    built: list[tuple[str, object]] = []

    def add(name: str, request) -> None:
        built.append((name, request))

    good = _occupancy_request(packed, model)
    add("good raw occupancy", good)
    for what, changed in (
        ("version 1", {"model_version": "1"}),
        ("version 2", {"model_version": "2"}),
        ("version abc", {"model_version": "abc"}),
        ("unknown model", {"model_name": "no-such-model"}),
        ("empty model name", {"model_name": ""}),
    ):
        request = copy.deepcopy(good)
        for key, value in changed.items():
            setattr(request, key, value)
        add(what, request)
    # datatypes and shapes of the occupancy
    add("occupancy FP32", _occupancy_request(packed, model, "FP32", raw=bytes(size * 4)))
    add("occupancy datatype unknown", _occupancy_request(packed, model, "FP8"))
    add("occupancy datatype empty", _occupancy_request(packed, model, ""))
    add("occupancy datatype lower case", _occupancy_request(packed, model, "uint8"))
    add("occupancy BYTES", _occupancy_request(packed, model, "BYTES"))
    add("occupancy of 7 bytes", _occupancy_request(packed, model, shape=[1, 7], raw=packed[:7]))
    add("occupancy shape empty", _occupancy_request(packed, model, shape=[], raw=packed[:1]))
    add("occupancy shape [size]", _occupancy_request(packed, model, shape=[size]))
    add("occupancy shape with -1", _occupancy_request(packed, model, shape=[-1, size]))
    add("occupancy shape with 0", _occupancy_request(packed, model, shape=[0, size], raw=b""))
    add("occupancy shape of 2**40", _occupancy_request(packed, model, shape=[2**40, size]))
    add("occupancy shape of 2**62 x 4", _occupancy_request(packed, model, shape=[2**62, 4]))
    add("occupancy shape of 9 axes", _occupancy_request(packed, model, shape=[1] * 8 + [size]))
    add("occupancy batch of 5 frames", _occupancy_request(packed, model, shape=[5, size], raw=packed * 5))
    add("occupancy batch of 2, one frame of bytes", _occupancy_request(packed, model, shape=[2, size]))
    # raw_input_contents sizes and counts
    add("raw contents one byte short", _occupancy_request(packed, model, raw=packed[:-1]))
    add("raw contents one byte long", _occupancy_request(packed, model, raw=packed + b"\0"))
    add("raw contents empty", _occupancy_request(packed, model, raw=b""))
    request = copy.deepcopy(good)
    request.raw_input_contents.append(packed)
    add("two raw contents for one input", request)
    request = copy.deepcopy(good)
    request.inputs.add(name="base_labels", datatype="UINT8", shape=[1, *SMALL_GRID])
    add("two inputs, one raw contents", request)
    request = _infer(model)
    request.inputs.add(name="occupancy", datatype="UINT8", shape=[1, size])
    add("no contents at all", request)
    request = _infer(model)
    add("no inputs", request)
    # typed contents
    request = _infer(model)
    request.inputs.add(name="occupancy", datatype="UINT8", shape=[1, size]).contents.uint_contents.extend([0] * size)
    add("typed uint_contents occupancy", request)
    request = _infer(model)
    request.inputs.add(name="occupancy", datatype="UINT8", shape=[1, 4]).contents.fp32_contents.extend([1, 2, 3, 4])
    add("typed contents in the wrong field", request)
    request = _infer(model)
    request.inputs.add(name="occupancy", datatype="UINT8", shape=[1, size]).contents.uint_contents.extend([0] * 7)
    add("typed contents of 7 values", request)
    request = _infer(model)
    request.inputs.add(name="occupancy", datatype="UINT8", shape=[1, size]).contents.uint_contents.extend([300] * size)
    add("typed contents above 255", request)
    request = copy.deepcopy(good)
    request.inputs[0].contents.uint_contents.extend([0] * size)
    add("raw and typed contents at once", request)
    request = _infer(model)
    request.inputs.add(name="occupancy", datatype="FP16", shape=[1, size]).contents.fp32_contents.extend([0.0] * size)
    add("FP16 typed contents", request)
    # names of inputs and outputs
    request = copy.deepcopy(good)
    request.inputs[0].name = "points"
    add("unknown input", request)
    request = copy.deepcopy(good)
    request.inputs[0].name = ""
    add("input without a name", request)
    request = copy.deepcopy(good)
    request.inputs.append(request.inputs[0])
    request.raw_input_contents.append(packed)
    add("the same input twice", request)
    request = _infer(model)
    request.inputs.add(name="scan", datatype="FP32", shape=[1, 2, 3])
    request.raw_input_contents.append(bytes(24))
    add("scan of 3 columns", request)
    request = _infer(model)
    request.inputs.add(name="scan", datatype="FP32", shape=[1, 2, 4])
    request.raw_input_contents.append(np.asarray(SCAN, "<f4").tobytes())
    request.parameters["steps"].int64_param = 0
    add("good raw scan", request)
    request = _infer(model)
    request.inputs.add(name="scan", datatype="FP32", shape=[1, 2, 4])
    request.raw_input_contents.append(np.full(8, np.nan, "<f4").tobytes())
    add("scan holds NaN", request)
    for what, output in (
        ("unknown output", "logits"),
        ("output without a name", ""),
    ):
        request = copy.deepcopy(good)
        request.outputs.add(name=output)
        add(what, request)
    request = copy.deepcopy(good)
    request.outputs.add(name="bev")
    request.outputs.add(name="bev")
    add("the same output twice", request)
    request = copy.deepcopy(good)
    request.outputs.add(name="bev").parameters["classification"].int64_param = 3
    add("output parameter classification", request)
    request = copy.deepcopy(good)
    request.outputs.add(name="bev").parameters["binary_data"].string_param = "yes"
    add("output parameter binary_data a string", request)
    request = copy.deepcopy(good)
    request.outputs.add(name="confidence")
    add("confidence at steps 0", request)
    # parameters
    for what, key, field, value in (
        ("unknown parameter", "stepz", "int64_param", 1),
        ("steps a string", "steps", "string_param", "one"),
        ("steps a number string", "steps", "string_param", "1"),
        ("steps true", "steps", "bool_param", True),
        ("steps a double", "steps", "double_param", 1.5),
        ("steps -1", "steps", "int64_param", -1),
        ("steps 1000", "steps", "int64_param", 1000),
        ("steps uint64 max", "steps", "uint64_param", 2**64 - 1),
        ("tta d8", "tta", "string_param", "d8"),
        ("tta a number", "tta", "int64_param", 8),
        ("bev unknown", "bev", "string_param", "sky"),
        ("encoding utf8", "encoding", "string_param", "utf8"),
        ("base unknown", "base", "string_param", "no-such-base"),
        ("base client without base labels", "base", "string_param", "client"),
        ("binary_data_output true", "binary_data_output", "bool_param", True),
        ("sequence_id", "sequence_id", "int64_param", 7),
        ("priority", "priority", "int64_param", 1),
        ("timeout", "timeout", "int64_param", 10**9),
    ):
        request = copy.deepcopy(good)
        setattr(request.parameters[key], field, value)
        add(what, request)
    request = copy.deepcopy(good)
    request.parameters["steps"].Clear()
    add("a parameter with no value", request)
    request = copy.deepcopy(good)
    request.inputs[0].parameters["binary_data_size"].int64_param = size
    add("input parameter binary_data_size", request)
    request = copy.deepcopy(good)
    request.id = "\u2603" * 1000
    add("id of 1000 snowmen", request)
    cases = [GrpcCase(f"ModelInfer {name}", "ModelInfer", message.SerializeToString()) for name, message in built]
    rng = random.Random(4711)
    whole = good.SerializeToString()
    cases += [
        GrpcCase("ModelInfer undecodable (a length past the end)", "ModelInfer", CORRUPT),
        GrpcCase("ModelInfer undecodable (0xff bytes)", "ModelInfer", b"\xff" * 16),
        GrpcCase("ModelInfer undecodable (random bytes)", "ModelInfer", rng.randbytes(64)),
        GrpcCase("ModelInfer truncated message", "ModelInfer", whole[: len(whole) // 2]),
        GrpcCase("ModelInfer empty message", "ModelInfer", b""),
        GrpcCase("ModelInfer invalid UTF-8 in model_name", "ModelInfer", b"\x0a\x02\xff\xfe"),
    ]
    return cases


def grpc_datatype_cases(grid=SMALL_GRID, model: str = REFINER_NAME) -> list[GrpcCase]:
    """Every datatype for every input, as raw contents of the right size for the input's frame shape."""
    frames = frame_shapes(grid)
    cases = []
    for name, shape in frames.items():
        for datatype in DATATYPES:
            request = _infer(model)
            request.inputs.add(name=name, datatype=datatype, shape=shape)
            request.raw_input_contents.append(bytes(int(np.prod(shape)) * itemsize(datatype)))
            request.parameters["steps"].int64_param = 0
            cases.append(GrpcCase(f"ModelInfer raw {name} as {datatype}", "ModelInfer", request.SerializeToString()))
    return cases


def grpc_cases(*, grid=SMALL_GRID, model: str = REFINER_NAME) -> list[GrpcCase]:
    """The whole gRPC corpus: the metadata RPCs, hand-made ModelInfer requests, every datatype for
    every input."""
    packed = packed_bits(grid)
    return unique_names(grpc_metadata_cases(model) + grpc_infer_cases(packed, model) + grpc_datatype_cases(grid, model))


# ---------------------------------------------------------------------------------------------
# sending and classifying


@dataclass(frozen=True)
class Answer:
    kind: str  # the answer class (module docstring)
    detail: str  # the error message (or the start of the body), for the record
    seconds: float


def http_class(status: int) -> str:
    if 200 <= status < 300:
        return "2xx"
    if 400 <= status < 500:
        return str(status)
    return f"5xx:{status}" if status >= 500 else str(status)


def send_http(client, case: HttpCase, timeout_s: float) -> Answer:
    """``case`` through ``client`` (an ``httpx.Client`` with the server's ``base_url``)."""
    import httpx

    started = time.monotonic()
    try:
        response = client.request(
            case.method, case.path, headers=dict(case.headers), content=case.body, timeout=timeout_s
        )
    except httpx.TimeoutException:
        return Answer("hang", f"no answer within {timeout_s:g} s", time.monotonic() - started)
    except httpx.HTTPError as exc:
        return Answer("connection error", f"{type(exc).__name__}: {exc}", time.monotonic() - started)
    detail = ""
    if response.status_code >= 300:
        try:
            detail = str(response.json().get("error", ""))
        except Exception:  # noqa: BLE001 - a body that is not a JSON error object is recorded as text
            detail = response.text
    return Answer(http_class(response.status_code), detail[:300], time.monotonic() - started)


def send_grpc(channel, case: GrpcCase, timeout_s: float) -> Answer:
    """``case`` through ``channel`` (a ``grpc.Channel``), its bytes as they are."""
    import grpc

    call = channel.unary_unary(GRPC_METHOD + case.rpc)  # no serializers: bytes in, bytes out
    started = time.monotonic()
    try:
        call(case.message, timeout=timeout_s)
        return Answer("OK", "", time.monotonic() - started)
    except grpc.RpcError as exc:
        seconds = time.monotonic() - started
        code = exc.code()
        if code == grpc.StatusCode.DEADLINE_EXCEEDED and seconds >= timeout_s * 0.95:
            return Answer("hang", f"no answer within {timeout_s:g} s", seconds)
        if code == grpc.StatusCode.UNAVAILABLE and "connect" in (exc.details() or "").lower():
            return Answer("connection error", exc.details() or "", seconds)
        return Answer(code.name, (exc.details() or "")[:300], seconds)


def is_client_error(kind: str) -> bool:
    """Whether an answer class says the request was at fault (a 4xx; a gRPC code of :data:`CLIENT_ERRORS`)."""
    return kind in CLIENT_ERRORS or (kind.isdigit() and 400 <= int(kind) < 500)


def is_server_fault(kind: str) -> bool:
    """Whether an answer class says the server failed (a 5xx; a hang; a dropped connection; gRPC
    INTERNAL, UNKNOWN, DATA_LOSS)."""
    return kind.startswith("5xx") or kind in SERVER_FAULTS


def agreement(triton: str, gssc: str) -> str:
    """``same``; ``both refuse`` (both a client error, different codes); ``differ``."""
    if triton == gssc:
        return "same"
    if is_client_error(triton) and is_client_error(gssc):
        return "both refuse"
    return "differ"


@dataclass(frozen=True)
class Row:
    """One case sent to both servers."""

    protocol: str  # "http" or "grpc"
    case: str
    triton: Answer
    gssc: Answer

    @property
    def agreement(self) -> str:
        return agreement(self.triton.kind, self.gssc.kind)

    @property
    def why(self) -> str:
        return why(self)


def run(
    http: list[HttpCase],
    grpc_: list[GrpcCase],
    triton,
    gssc,
    *,
    timeout_s: float = 10.0,
    restart_triton=None,
    progress=None,
) -> list[Row]:
    """Every case sent to ``triton`` and to ``gssc`` (:class:`support_servers.LiveService`, gRPC port
    in ``settings["grpc_port"]``), one at a time, Triton first: a list of :class:`Row`. A server whose
    process died on a case answered it ``crash``; ``restart_triton()`` (a new Triton) takes over from
    a dead Triton (without it, the rest of the cases find it dead). ``progress``: called with each row."""
    servers = {"triton": triton, "gssc": gssc}
    connections = {side: _Connections(server) for side, server in servers.items()}
    rows = []
    try:
        for protocol, case in [("http", c) for c in http] + [("grpc", c) for c in grpc_]:
            answers = {}
            for side, server in servers.items():
                answer = connections[side].send(protocol, case, timeout_s)
                if answer.kind in ("connection error", "hang") and _died(server):
                    answer = Answer("crash", f"the server process died ({answer.detail})", answer.seconds)
                answers[side] = answer
                if side == "triton" and _died(server, wait_s=0) and restart_triton is not None:
                    connections[side].close()
                    servers[side] = restart_triton()
                    connections[side] = _Connections(servers[side])
            rows.append(Row(protocol, case.name, answers["triton"], answers["gssc"]))
            if progress is not None:
                progress(rows[-1])
    finally:
        for connection in connections.values():
            connection.close()
    return rows


def _died(server, wait_s: float = 2.0) -> bool:
    """Whether ``server``'s process has exited (waiting up to ``wait_s`` for a dying one)."""
    import subprocess

    try:
        server.process.wait(wait_s)
    except subprocess.TimeoutExpired:
        return False
    return True


class _Connections:
    """One HTTP client and one gRPC channel to a server."""

    def __init__(self, server):
        import grpc
        import httpx

        self.http = httpx.Client(base_url=server.url)
        options = [("grpc.max_receive_message_length", 1 << 30), ("grpc.max_send_message_length", 1 << 30)]
        self.grpc = grpc.insecure_channel(f"127.0.0.1:{server.settings['grpc_port']}", options=options)

    def send(self, protocol: str, case, timeout_s: float) -> Answer:
        return send_http(self.http, case, timeout_s) if protocol == "http" else send_grpc(self.grpc, case, timeout_s)

    def close(self) -> None:
        self.http.close()
        self.grpc.close()


def sample(cases: list, count: int) -> list:
    """``count`` cases spread evenly over ``cases`` (every one when ``count >= len(cases)``): the same
    ones every time."""
    if count >= len(cases):
        return list(cases)
    step = len(cases) / count
    return [cases[int(i * step)] for i in range(count)]


# ---------------------------------------------------------------------------------------------
# the known differences, and why


def why(row: Row) -> str:
    """The reason for a known difference between the two servers' answers ('' where they agree or
    none is known)."""
    if row.agreement == "same":
        return ""
    for protocol, test, note in KNOWN_DIFFERENCES:
        if protocol in (row.protocol, "*") and test(row):
            return note
    return ""


def _named(*fragments: str):
    return lambda row: any(f in row.case for f in fragments)


def _classes(triton, gssc):
    """A test of both answer classes: each argument a class, a set of classes or a predicate."""

    def holds(test, kind: str) -> bool:
        if callable(test):
            return test(kind)
        return kind in test if isinstance(test, (set, frozenset)) else kind == test

    return lambda row: holds(triton, row.triton.kind) and holds(gssc, row.gssc.kind)


def _both(*tests):
    return lambda row: all(test(row) for test in tests)


def _is_2xx(kind: str) -> bool:
    return kind in ("2xx", "OK")


KNOWN_DIFFERENCES: list[tuple[str, object, str]] = [
    (
        "http",
        _classes("crash", is_client_error),
        "Triton's HTTP frontend sizes the tensor from its shape before any check: std::bad_alloc ends the "
        "process; gssc refuses a dimension above 2**31 - 1",
    ),
    (
        "grpc",
        _both(_named("undecodable", "truncated", "invalid UTF-8"), _classes("INTERNAL", "INVALID_ARGUMENT")),
        "Triton answers a message that does not decode INTERNAL ('Unable to parse request'); gssc "
        "INVALID_ARGUMENT naming the message",
    ),
    (
        "grpc",
        _classes("INTERNAL", "INVALID_ARGUMENT"),
        "Triton's batcher takes the first dimension as the batch size and fails INTERNAL; gssc refuses the dimension",
    ),
    (
        "http",
        _both(_named("Content-Encoding"), _classes("5xx:501", is_client_error)),
        "Triton answers 501 for an unknown Content-Encoding; gssc 415 names the ones it takes",
    ),
    (
        "http",
        _classes(lambda k: k.startswith("5xx"), is_client_error),
        "Triton's HTTP frontend answers 500 for a body it cannot parse or a JSON value of the wrong type; "
        "gssc refuses it as the request's fault",
    ),
    (
        "http",
        _classes(lambda k: k.startswith("5xx"), "2xx"),
        "Triton answers 500 for a JSON null where it wants a value (id, parameters, outputs) or true/false "
        "among numbers; gssc reads null as absent and true/false as 1/0",
    ),
    (
        "http",
        _both(_named("Content-Type", "text/plain", "as form"), _classes("2xx", "415")),
        "gssc refuses a body without Content-Type or of a type a browser may send from any page (cross-site "
        "requests); Triton reads any body as JSON",
    ),
    (
        "http",
        _named("trailing garbage"),
        "Triton ignores bytes after the gzip stream; gssc refuses them",
    ),
    (
        "*",
        _both(_named("above 255"), _classes(_is_2xx, is_client_error)),
        "Triton wraps an integer outside the datatype's range; gssc refuses it",
    ),
    (
        "http",
        _both(_named("huge int"), _named("'data'"), _classes("2xx", is_client_error)),
        "Triton reads an integer beyond 64 bits as a float; gssc refuses it",
    ),
    (
        "http",
        _both(_named("deep nesting"), _classes("2xx", is_client_error)),
        "gssc refuses JSON nested deeper than 64 levels anywhere in the body; Triton parses it (here in a "
        "field it ignores)",
    ),
    (
        "*",
        _both(_named("output", "'outputs', 0, 'parameters'"), _classes(_is_2xx, is_client_error)),
        "Triton ignores output parameters it does not know or cannot read; gssc refuses them, naming the "
        "one it takes (binary_data)",
    ),
    (
        "http",
        _both(_named("input parameters"), _classes("2xx", is_client_error)),
        "Triton ignores an input's parameters that are not an object; gssc refuses them",
    ),
    (
        "grpc",
        _named("two raw contents for one input"),
        "Triton ignores raw_input_contents beyond the inputs; gssc refuses a count that differs",
    ),
    (
        "grpc",
        _both(_named("sequence_id", "priority"), _classes("OK", is_client_error)),
        "Triton takes its own scheduling parameters (sequence_id, priority); gssc's parameters are a closed "
        "set and an unknown name is refused",
    ),
    (
        "*",
        _named("batch of 5 frames"),
        "the export lets a request hold at most max_batch_size (4) frames; gssc spreads a request's frames "
        "over its batches (up to the queue size)",
    ),
    (
        "http",
        _named("scan in [N, 4]"),
        "gssc takes a scan as [N, 4] (its model metadata) or [1, N, 4]; Triton's batching model needs the batch axis",
    ),
    (
        "*",
        _named("base_labels as UINT16"),
        "gssc takes base labels as UINT8 train ids or UINT16 raw ids; the export's config fixes UINT8 (here "
        "gssc refuses too where the request needs a sweep)",
    ),
    (
        "*",
        _named("base client without base labels"),
        "both refuse: the export checks the base's name first (unknown base), gssc the missing base prediction first",
    ),
    (
        "http",
        _classes("400", "422"),
        "both refuse: gssc answers 422 for a well-formed value the model does not take; Triton's Python "
        "backend can only say INVALID_ARG (400)",
    ),
    (
        "http",
        _both(_named("/ready"), _classes("400", "404")),
        "both refuse: Triton's model-ready answers 400 'Model version not ready' for an unknown model or "
        "version; gssc 404 names it",
    ),
    (
        "*",
        _both(_named("version"), _classes({"400", "INVALID_ARGUMENT"}, {"404", "NOT_FOUND"})),
        "both refuse: Triton cannot read the version as a 64-bit integer; gssc has no such version (not found)",
    ),
    (
        "grpc",
        _both(_named("ModelReady"), _classes("OK", "NOT_FOUND")),
        "Triton's ModelReady answers ready: false for an unknown model or version; gssc NOT_FOUND, as its "
        "other model RPCs",
    ),
]
"""(protocol or "*", test of a :class:`Row`, note): the first whose test holds explains a difference."""
