"""Python client of the gssc service: sync (:class:`GSSCClient`) and async (:class:`AsyncGSSCClient`).

Two protocols:
- REST ``POST /v1/complete`` in its binary form (the sweep or the base prediction as the raw body;
  the answer's outputs concatenated as named by the ``X-GSSC-Outputs`` header);
- the Open Inference Protocol v2 (``/v2/models/{name}/infer``) with the binary tensor extension
  (``Inference-Header-Content-Length``), for any model's named tensors.

Both retry 429 (queue full) and 503 (not ready / overloaded) with exponential backoff, waiting at
least what the server's ``Retry-After`` asks; connection failures are retried the same way. Any
other error raises :class:`GSSCError` carrying the status and the server's ``{"error": ...}``.

Arrays: ``occupancy`` bool ``[X, Y, Z]``; ``base_labels`` uint8 train ids ``[X, Y, Z]``; ``scan``
float32 ``[N, 4]``. Results carry ``labels`` uint8 train ids ``[X, Y, Z]``, ``bev`` uint8 ``[X, Y]``,
optional ``confidence`` float32 ``[X, Y, Z]`` and ``base_labels``, plus the server's telemetry.
"""

from __future__ import annotations

import asyncio
import dataclasses
import email.utils
import itertools
import json
import logging
import random
import time
from typing import Any, Iterable, Mapping

import httpx
import numpy as np

from models.outputs import OIP_DATATYPES
from models.semkitti import NUM_CLASSES, train_to_raw

log = logging.getLogger(__name__)

RETRY_STATUSES = (429, 503)
HTTP_SCHEMES = ("http", "https")


def server_url(url: str) -> str:
    """The base URL of a server: ``http(s)://host[:port][/prefix]`` as given, or ``host:port`` (the form
    Triton's tools take) as ``http://host:port``. Raises ``ValueError`` at once for an address no HTTP
    request can reach (another scheme, no host, a port that is not a number), instead of a server that
    is merely "not ready"."""
    from urllib.parse import urlsplit

    text = str(url).strip()
    parts = urlsplit(text if "://" in text else f"http://{text}")
    if parts.scheme not in HTTP_SCHEMES:
        raise ValueError(f"server {url!r}: {parts.scheme}:// is not HTTP; give http://HOST:PORT or HOST:PORT")
    try:
        parts.port  # noqa: B018  (raises for a port that is not a number)
    except ValueError:
        raise ValueError(f"server {url!r}: the port is not a number; give http://HOST:PORT or HOST:PORT") from None
    if not parts.hostname:
        raise ValueError(f"server {url!r} names no host; give http://HOST:PORT or HOST:PORT")
    return parts.geturl().rstrip("/")


BINARY = "application/octet-stream"
OUTPUT_DTYPES = {"uint8": np.uint8, "uint16": np.dtype("<u2"), "float32": np.dtype("<f4")}


class GSSCError(RuntimeError):
    """The server answered an error: ``status`` (HTTP) and ``message`` (its ``{"error": ...}``)."""

    def __init__(self, status: int, message: str, url: str = ""):
        self.status, self.message, self.url = status, message, url
        super().__init__(f"HTTP {status} from {url}: {message}" if url else f"HTTP {status}: {message}")


@dataclasses.dataclass
class CompletionResult:
    """One completed sweep.

    ``labels`` uint8 train ids [X,Y,Z]; ``bev`` uint8 [X,Y] or None; ``confidence`` float32 [X,Y,Z]
    or None; ``base_labels`` uint8 [X,Y,Z] or None. ``timings_s``: stage -> seconds (queue, decode,
    base, bev, refiner, tta, encode, total) as the server measured them; ``latency_s``: this
    client's wall time for the request (retries included); ``end_to_end_fps`` the server's rolling
    rate; ``dw_vru_iou``: reaction window (s, as text) -> DW-VRU-IoU fraction. ``outputs``: every
    output the server sent, by name (:mod:`models.outputs` defines them; the named fields above are
    the four it always had)."""

    labels: np.ndarray
    bev: np.ndarray | None = None
    confidence: np.ndarray | None = None
    base_labels: np.ndarray | None = None
    model: str | None = None
    base: str | None = None
    steps: int | None = None
    tta: str | None = None
    timings_s: dict[str, float] = dataclasses.field(default_factory=dict)
    end_to_end_fps: float | None = None
    dw_vru_iou: dict[str, float] | None = None
    latency_s: float = 0.0
    attempts: int = 1
    outputs: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)

    @property
    def raw_labels(self) -> np.ndarray:
        """uint16 raw SemanticKITTI ids [X,Y,Z] (what prediction files and the evaluator hold)."""
        return train_to_raw(self.labels)


@dataclasses.dataclass
class V2Tensor:
    """An Open Inference Protocol tensor: ``name``, ``datatype`` (e.g. ``UINT8``), ``data`` (numpy)."""

    name: str
    data: np.ndarray
    datatype: str | None = None

    def __post_init__(self):
        if self.datatype is None:
            self.datatype = next((k for k, v in OIP_DATATYPES.items() if np.dtype(v) == self.data.dtype), None)
            if self.datatype is None:
                raise ValueError(f"tensor {self.name!r}: no inference-protocol datatype for numpy {self.data.dtype}")


# ---------------------------------------------------------------------------------------------
# Request building and response parsing (shared by the sync and async clients)


def _check_grid(name: str, array: np.ndarray, dtype, ndim: int = 3) -> np.ndarray:
    array = np.asarray(array)
    if array.ndim != ndim:
        raise ValueError(f"{name} must be a {ndim}-D grid [X, Y, Z], got shape {array.shape}")
    return array.astype(dtype, copy=False)


def build_complete_request(
    occupancy=None,
    base_labels=None,
    scan=None,
    *,
    model=None,
    base=None,
    steps=None,
    tta=None,
    outputs: Iterable[str] = ("labels", "bev"),
) -> tuple[dict, bytes]:
    """(query parameters, body) of a binary ``POST /v1/complete``."""
    outputs = tuple(outputs)
    if "labels" not in outputs:
        outputs = ("labels",) + outputs
    params: dict[str, Any] = {"outputs": ",".join(outputs), "encoding": "train"}
    for k, v in (("model", model), ("base", base), ("steps", steps), ("tta", tta)):
        if v is not None:
            params[k] = v
    if base_labels is not None:
        labels = _check_grid("base_labels", base_labels, np.uint8)
        if labels.size and int(labels.max()) >= NUM_CLASSES:
            raise ValueError(f"base_labels must be train ids 0..{NUM_CLASSES - 1}, found {int(labels.max())}")
        body = np.ascontiguousarray(labels).tobytes()
        if occupancy is not None:
            occ = _check_grid("occupancy", occupancy, bool)
            if occ.shape != labels.shape:
                raise ValueError(f"occupancy {occ.shape} and base_labels {labels.shape} differ in shape")
            body += np.packbits(occ.reshape(-1)).tobytes()
        params.update(input="base", dtype="uint8", base=base or "client")
        return params, body
    if scan is not None:
        if occupancy is not None:
            raise ValueError("send either occupancy or scan, not both")
        points = np.asarray(scan, dtype="<f4")
        if points.ndim != 2 or points.shape[1] != 4:
            raise ValueError(f"scan must be float32 [N, 4], got shape {points.shape}")
        params.update(input="scan", dtype="float32")
        return params, np.ascontiguousarray(points).tobytes()
    if occupancy is None:
        raise ValueError("nothing to send: give occupancy, scan or base_labels")
    occ = _check_grid("occupancy", occupancy, bool)
    params.update(input="occupancy", dtype="packed")
    return params, np.packbits(occ.reshape(-1)).tobytes()


def parse_server_timing(header: str | None) -> dict[str, float]:
    """``Server-Timing: base;dur=12.30, total;dur=40.1`` -> {stage: seconds}."""
    out: dict[str, float] = {}
    for part in (header or "").split(","):
        name, _, rest = part.strip().partition(";")
        for attr in rest.split(";"):
            key, _, value = attr.strip().partition("=")
            if key == "dur" and name:
                try:
                    out[name.strip()] = float(value) / 1000.0
                except ValueError:
                    pass
    return out


def parse_complete_response(response: httpx.Response) -> CompletionResult:
    """The binary answer of ``/v1/complete`` -> :class:`CompletionResult` (outputs split per
    ``X-GSSC-Outputs``: ``name:dtype:XxYxZ`` entries in body order)."""
    spec = response.headers.get("x-gssc-outputs")
    if not spec:
        raise GSSCError(response.status_code, "response lacks the X-GSSC-Outputs header", str(response.url))
    body, offset, arrays = response.content, 0, {}
    for entry in spec.split(","):
        name, dtype, shape_text = entry.strip().split(":")
        shape = tuple(int(s) for s in shape_text.split("x"))
        dt = np.dtype(OUTPUT_DTYPES.get(dtype, dtype)).newbyteorder("<")  # the wire is little-endian
        size = int(np.prod(shape)) * dt.itemsize
        if offset + size > len(body):
            raise GSSCError(response.status_code, f"response body too short for output {entry!r}", str(response.url))
        arrays[name] = np.frombuffer(body, dtype=dt, count=int(np.prod(shape)), offset=offset).reshape(shape).copy()
        offset += size
    if offset != len(body):
        raise GSSCError(
            response.status_code,
            f"response body holds {len(body) - offset} bytes beyond its outputs",
            str(response.url),
        )
    h = response.headers
    dw = None
    if h.get("x-gssc-dw-vru-iou"):
        dw = {k: float(v) for k, v in (p.split("=") for p in h["x-gssc-dw-vru-iou"].split(";") if "=" in p)}
    return CompletionResult(
        labels=arrays["labels"],
        bev=arrays.get("bev"),
        confidence=arrays.get("confidence"),
        base_labels=arrays.get("base_labels"),
        model=h.get("x-gssc-model"),
        base=h.get("x-gssc-base"),
        steps=int(h["x-gssc-steps"]) if h.get("x-gssc-steps") else None,
        tta=h.get("x-gssc-tta"),
        timings_s=parse_server_timing(h.get("server-timing")),
        end_to_end_fps=float(h["x-gssc-end-to-end-fps"]) if h.get("x-gssc-end-to-end-fps") else None,
        dw_vru_iou=dw,
        outputs=arrays,
    )


def build_v2_request(
    inputs: Iterable[V2Tensor],
    outputs: Iterable[str] | None,
    binary: bool = True,
    parameters: Mapping[str, Any] | None = None,
) -> tuple[dict[str, str], bytes]:
    """(headers, body) of an inference-protocol request; binary tensors follow the JSON header."""
    header: dict[str, Any] = {"inputs": []}
    blobs: list[bytes] = []
    for t in inputs:
        data = np.ascontiguousarray(t.data)
        entry: dict[str, Any] = {"name": t.name, "shape": list(data.shape), "datatype": t.datatype}
        if binary:
            blob = data.astype(OIP_DATATYPES[t.datatype], copy=False).tobytes()
            entry["parameters"] = {"binary_data_size": len(blob)}
            blobs.append(blob)
        else:
            entry["data"] = data.reshape(-1).tolist()
        header["inputs"].append(entry)
    if outputs is not None:
        header["outputs"] = [{"name": n, "parameters": {"binary_data": binary}} for n in outputs]
    if parameters:
        header["parameters"] = dict(parameters)
    head = json.dumps(header).encode()
    if not binary:
        return {"Content-Type": "application/json"}, head
    return ({"Content-Type": BINARY, "Inference-Header-Content-Length": str(len(head))}, head + b"".join(blobs))


def parse_v2_response(response: httpx.Response) -> dict[str, np.ndarray]:
    """An inference-protocol answer (JSON, or JSON header + binary tensors) -> {name: array}."""
    body = response.content
    length = response.headers.get("inference-header-content-length")
    head_len = int(length) if length is not None else len(body)
    header = json.loads(body[:head_len])
    offset, out = head_len, {}
    for t in header.get("outputs", []):
        dt = np.dtype(OIP_DATATYPES[t["datatype"]])
        shape = tuple(t["shape"])
        size = (t.get("parameters") or {}).get("binary_data_size")
        if size is not None:
            out[t["name"]] = np.frombuffer(body[offset : offset + size], dtype=dt).reshape(shape).copy()
            offset += size
        else:
            out[t["name"]] = np.asarray(t["data"], dtype=dt).reshape(shape)
    return out


def v2_completion_request(
    occupancy=None, base_labels=None, *, steps=None, tta=None, outputs: Iterable[str] = ("labels", "bev")
) -> tuple[list[V2Tensor], list[str], dict]:
    """The service's inference-protocol tensors for one sweep: ``occupancy`` as UINT8 packed bits
    ``[1, X*Y*Z/8]``, ``base_labels`` as UINT8 train ids ``[1, X, Y, Z]``; (inputs, outputs, parameters)."""
    inputs = []
    if occupancy is not None:
        packed = np.packbits(_check_grid("occupancy", occupancy, bool).reshape(-1))
        inputs.append(V2Tensor("occupancy", packed[None, :], "UINT8"))
    if base_labels is not None:
        inputs.append(V2Tensor("base_labels", _check_grid("base_labels", base_labels, np.uint8)[None], "UINT8"))
    if not inputs:
        raise ValueError("nothing to send: give occupancy or base_labels")
    parameters = {k: v for k, v in (("steps", steps), ("tta", tta)) if v is not None}
    return inputs, list(dict.fromkeys(("labels",) + tuple(outputs))), parameters


def v2_completion_result(arrays: dict[str, np.ndarray]) -> CompletionResult:
    """Batch-of-one inference-protocol outputs -> :class:`CompletionResult` (telemetry aside)."""
    first = {name: a[0] for name, a in arrays.items()}
    return CompletionResult(
        labels=first["labels"],
        bev=first.get("bev"),
        confidence=first.get("confidence"),
        base_labels=first.get("base_labels"),
        outputs=first,
    )


def _error_message(response: httpx.Response) -> str:
    try:
        payload = response.json()
        if isinstance(payload, dict) and "error" in payload:
            return str(payload["error"])
    except (ValueError, UnicodeDecodeError):
        pass
    return response.text[:500]


def retry_delay(attempt: int, response: httpx.Response | None, backoff_s: float, max_backoff_s: float) -> float:
    """Exponential backoff with jitter, never shorter than the server's ``Retry-After``."""
    delay = min(max_backoff_s, backoff_s * 2**attempt) * (0.5 + random.random() / 2)
    if response is not None and response.headers.get("retry-after"):
        value = response.headers["retry-after"].strip()
        try:
            asked = float(value)
        except ValueError:
            when = email.utils.parsedate_to_datetime(value)
            asked = when.timestamp() - time.time() if when else 0.0
        delay = max(delay, asked)
    return max(0.0, delay)


class _Base:
    def __init__(
        self, url: str, token: str | None, timeout_s: float, max_retries: int, backoff_s: float, max_backoff_s: float
    ):
        self.url = server_url(url)
        self.headers = {"Authorization": f"Bearer {token}"} if token else {}
        self.timeout_s, self.max_retries = timeout_s, max_retries
        self.backoff_s, self.max_backoff_s = backoff_s, max_backoff_s

    def _transport_failed(self, attempt: int, exc: Exception) -> None:
        """A connection failure: re-raise when no retry is left, else log it (None = retry)."""
        if attempt >= self.max_retries:
            raise exc
        log.debug("request failed (%s); retrying", exc)

    def _finished(self, attempt: int, response: httpx.Response | None) -> bool:
        """True when ``response`` is final: not 429/503, or no retry left."""
        if response is None:
            return False
        return response.status_code not in RETRY_STATUSES or attempt >= self.max_retries

    @staticmethod
    def _raise_for(response: httpx.Response) -> None:
        if response.status_code >= 400:
            raise GSSCError(response.status_code, _error_message(response), str(response.url))


class GSSCClient(_Base):
    """Synchronous client. ``GSSCClient("http://127.0.0.1:8000").complete(occupancy=grid)``."""

    def __init__(
        self,
        url: str = "http://127.0.0.1:8000",
        *,
        token: str | None = None,
        timeout_s: float = 300.0,
        max_retries: int = 5,
        backoff_s: float = 0.25,
        max_backoff_s: float = 10.0,
        transport: httpx.BaseTransport | None = None,
    ):
        super().__init__(url, token, timeout_s, max_retries, backoff_s, max_backoff_s)
        self._http = httpx.Client(base_url=self.url, headers=self.headers, timeout=timeout_s, transport=transport)

    def close(self) -> None:
        self._http.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def request(self, method: str, path: str, **kw) -> tuple[httpx.Response, int]:
        """Send with retries on 429/503 and connection errors; returns (response, attempts)."""
        for attempt in itertools.count():
            try:
                response = self._http.request(method, path, **kw)
            except httpx.TransportError as exc:
                response = self._transport_failed(attempt, exc)
            if self._finished(attempt, response):
                return response, attempt + 1
            time.sleep(retry_delay(attempt, response, self.backoff_s, self.max_backoff_s))
        raise AssertionError("unreachable")

    def complete(
        self,
        occupancy=None,
        base_labels=None,
        scan=None,
        *,
        model=None,
        base=None,
        steps=None,
        tta=None,
        outputs: Iterable[str] = ("labels", "bev"),
    ) -> CompletionResult:
        """Complete one sweep through ``POST /v1/complete`` (see the module docstring for arrays)."""
        params, body = build_complete_request(
            occupancy, base_labels, scan, model=model, base=base, steps=steps, tta=tta, outputs=outputs
        )
        t0 = time.perf_counter()
        response, attempts = self.request(
            "POST", "/v1/complete", params=params, content=body, headers={"Content-Type": BINARY}
        )
        self._raise_for(response)
        result = parse_complete_response(response)
        result.latency_s, result.attempts = time.perf_counter() - t0, attempts
        return result

    def infer_v2(
        self,
        model: str,
        inputs: Iterable[V2Tensor],
        outputs: Iterable[str] | None = None,
        binary: bool = True,
        parameters: Mapping[str, Any] | None = None,
    ) -> dict[str, np.ndarray]:
        """``POST /v2/models/{model}/infer``: named tensors in, named tensors out."""
        headers, body = build_v2_request(inputs, outputs, binary, parameters)
        response, _ = self.request("POST", f"/v2/models/{model}/infer", content=body, headers=headers)
        self._raise_for(response)
        return parse_v2_response(response)

    def complete_v2(
        self,
        model: str,
        occupancy=None,
        base_labels=None,
        *,
        steps=None,
        tta=None,
        outputs: Iterable[str] = ("labels", "bev"),
    ) -> CompletionResult:
        """One sweep through the inference protocol (the route the Triton client uses)."""
        inputs, names, parameters = v2_completion_request(occupancy, base_labels, steps=steps, tta=tta, outputs=outputs)
        t0 = time.perf_counter()
        result = v2_completion_result(self.infer_v2(model, inputs, names, parameters=parameters))
        result.latency_s, result.model = time.perf_counter() - t0, model
        return result

    def models(self) -> dict:
        response, _ = self.request("GET", "/v1/models")
        self._raise_for(response)
        return response.json()

    def ready(self) -> bool:
        try:
            return self._http.get("/v2/health/ready").status_code == 200
        except httpx.TransportError:
            return False

    def wait_ready(self, timeout_s: float = 120.0, poll_s: float = 0.25) -> None:
        deadline = time.monotonic() + timeout_s
        while not self.ready():
            if time.monotonic() > deadline:
                raise TimeoutError(f"{self.url} not ready after {timeout_s:.0f} s")
            time.sleep(poll_s)

    def metrics(self) -> str:
        """The Prometheus exposition text of ``GET /metrics``."""
        response, _ = self.request("GET", "/metrics")
        self._raise_for(response)
        return response.text


class AsyncGSSCClient(_Base):
    """Asynchronous client with the same methods as :class:`GSSCClient` (awaitable)."""

    def __init__(
        self,
        url: str = "http://127.0.0.1:8000",
        *,
        token: str | None = None,
        timeout_s: float = 300.0,
        max_retries: int = 5,
        backoff_s: float = 0.25,
        max_backoff_s: float = 10.0,
        max_connections: int = 64,
        transport: httpx.AsyncBaseTransport | None = None,
    ):
        super().__init__(url, token, timeout_s, max_retries, backoff_s, max_backoff_s)
        self._http = httpx.AsyncClient(
            base_url=self.url,
            headers=self.headers,
            timeout=timeout_s,
            limits=httpx.Limits(max_connections=max_connections),
            transport=transport,
        )

    async def aclose(self) -> None:
        await self._http.aclose()

    async def __aenter__(self):
        return self

    async def __aexit__(self, *exc):
        await self.aclose()

    async def request(self, method: str, path: str, **kw) -> tuple[httpx.Response, int]:
        for attempt in itertools.count():
            try:
                response = await self._http.request(method, path, **kw)
            except httpx.TransportError as exc:
                response = self._transport_failed(attempt, exc)
            if self._finished(attempt, response):
                return response, attempt + 1
            await asyncio.sleep(retry_delay(attempt, response, self.backoff_s, self.max_backoff_s))
        raise AssertionError("unreachable")

    async def complete(
        self,
        occupancy=None,
        base_labels=None,
        scan=None,
        *,
        model=None,
        base=None,
        steps=None,
        tta=None,
        outputs: Iterable[str] = ("labels", "bev"),
    ) -> CompletionResult:
        params, body = build_complete_request(
            occupancy, base_labels, scan, model=model, base=base, steps=steps, tta=tta, outputs=outputs
        )
        t0 = time.perf_counter()
        response, attempts = await self.request(
            "POST", "/v1/complete", params=params, content=body, headers={"Content-Type": BINARY}
        )
        self._raise_for(response)
        result = parse_complete_response(response)
        result.latency_s, result.attempts = time.perf_counter() - t0, attempts
        return result

    async def infer_v2(
        self,
        model: str,
        inputs: Iterable[V2Tensor],
        outputs: Iterable[str] | None = None,
        binary: bool = True,
        parameters: Mapping[str, Any] | None = None,
    ) -> dict[str, np.ndarray]:
        headers, body = build_v2_request(inputs, outputs, binary, parameters)
        response, _ = await self.request("POST", f"/v2/models/{model}/infer", content=body, headers=headers)
        self._raise_for(response)
        return parse_v2_response(response)

    async def complete_v2(
        self,
        model: str,
        occupancy=None,
        base_labels=None,
        *,
        steps=None,
        tta=None,
        outputs: Iterable[str] = ("labels", "bev"),
    ) -> CompletionResult:
        inputs, names, parameters = v2_completion_request(occupancy, base_labels, steps=steps, tta=tta, outputs=outputs)
        t0 = time.perf_counter()
        result = v2_completion_result(await self.infer_v2(model, inputs, names, parameters=parameters))
        result.latency_s, result.model = time.perf_counter() - t0, model
        return result

    async def models(self) -> dict:
        response, _ = await self.request("GET", "/v1/models")
        self._raise_for(response)
        return response.json()

    async def metrics(self) -> str:
        response, _ = await self.request("GET", "/metrics")
        self._raise_for(response)
        return response.text
