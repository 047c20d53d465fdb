"""The Python client against a scripted transport: request encoding, output parsing, retries on
429/503 that honour Retry-After, errors carrying the server's message, the v2 binary extension."""

from __future__ import annotations

import asyncio
import json

import httpx
import numpy as np
import pytest

from clients import client as client_mod
from clients.client import AsyncGSSCClient, GSSCClient, GSSCError, V2Tensor

GRID = (16, 16, 8)


def _answer(labels: np.ndarray, bev: np.ndarray) -> httpx.Response:
    return httpx.Response(
        200,
        content=labels.tobytes() + bev.tobytes(),
        headers={
            "X-GSSC-Outputs": f"labels:uint8:{'x'.join(map(str, labels.shape))},bev:uint8:{'x'.join(map(str, bev.shape))}",
            "Server-Timing": "queue;dur=1.50, refiner;dur=20.00, total;dur=30.00",
            "X-GSSC-Model": "s2d2-x",
            "X-GSSC-Base": "client",
            "X-GSSC-Steps": "1",
            "X-GSSC-TTA": "none",
            "X-GSSC-End-To-End-FPS": "3.2300",
            "X-GSSC-DW-VRU-IoU": "0.5=0.2960;1=0.4990",
        },
    )


@pytest.fixture()
def sleeps(monkeypatch):
    waited = []
    monkeypatch.setattr(client_mod.time, "sleep", waited.append)
    return waited


def test_complete_sends_base_and_sweep_and_parses_outputs(sleeps):
    rng = np.random.default_rng(0)
    base = rng.integers(0, 20, GRID, dtype=np.uint8)
    occ = rng.random(GRID) < 0.1
    seen = {}

    def handler(request: httpx.Request) -> httpx.Response:
        seen["params"], seen["body"] = dict(request.url.params), request.content
        return _answer(base[::-1].copy(), base.max(axis=2))

    with GSSCClient("http://svc", transport=httpx.MockTransport(handler)) as c:
        result = c.complete(occupancy=occ, base_labels=base, steps=1)
    assert (
        seen["params"]["input"] == "base" and seen["params"]["dtype"] == "uint8" and seen["params"]["base"] == "client"
    )
    assert seen["body"][: base.size] == base.tobytes()
    assert np.array_equal(
        np.unpackbits(np.frombuffer(seen["body"][base.size :], np.uint8)).reshape(GRID).astype(bool), occ
    )
    assert np.array_equal(result.labels, base[::-1]) and result.bev.shape == GRID[:2]
    assert result.timings_s == pytest.approx({"queue": 0.0015, "refiner": 0.02, "total": 0.03})
    assert result.end_to_end_fps == pytest.approx(3.23) and result.dw_vru_iou == {"0.5": 0.296, "1": 0.499}
    assert result.model == "s2d2-x" and result.steps == 1 and result.attempts == 1
    assert result.raw_labels.dtype == np.uint16
    assert sleeps == []


def test_retries_429_and_503_honouring_retry_after(sleeps):
    labels = np.zeros(GRID, np.uint8)
    script = [
        httpx.Response(429, json={"error": "queue full"}, headers={"Retry-After": "2"}),
        httpx.Response(503, json={"error": "not ready"}, headers={"Retry-After": "7"}),
        _answer(labels, labels.max(axis=2)),
    ]
    with GSSCClient("http://svc", transport=httpx.MockTransport(lambda r: script.pop(0)), backoff_s=0.01) as c:
        result = c.complete(occupancy=np.zeros(GRID, bool))
    assert result.attempts == 3
    assert len(sleeps) == 2 and sleeps[0] >= 2.0 and sleeps[1] >= 7.0


def test_gives_up_after_max_retries_with_the_server_message(sleeps):
    transport = httpx.MockTransport(lambda r: httpx.Response(429, json={"error": "queue full (16 waiting)"}))
    with GSSCClient("http://svc", transport=transport, max_retries=2, backoff_s=0.01) as c:
        with pytest.raises(GSSCError, match=r"HTTP 429 .*queue full \(16 waiting\)") as info:
            c.complete(occupancy=np.zeros(GRID, bool))
    assert info.value.status == 429 and len(sleeps) == 2


def test_other_errors_are_not_retried(sleeps):
    calls = []

    def handler(request):
        calls.append(1)
        return httpx.Response(404, json={"error": "unknown model 'nope'; known: s2d2-x"})

    with GSSCClient("http://svc", transport=httpx.MockTransport(handler)) as c:
        with pytest.raises(GSSCError, match="unknown model 'nope'"):
            c.complete(occupancy=np.zeros(GRID, bool), model="nope")
    assert len(calls) == 1 and sleeps == []


def test_bad_arrays_are_refused_before_sending():
    with GSSCClient("http://svc", transport=httpx.MockTransport(lambda r: pytest.fail("sent"))) as c:
        with pytest.raises(ValueError, match="train ids 0..19"):
            c.complete(base_labels=np.full(GRID, 40, np.uint8))
        with pytest.raises(ValueError, match=r"float32 \[N, 4\]"):
            c.complete(scan=np.zeros((5, 3), np.float32))
        with pytest.raises(ValueError, match="nothing to send"):
            c.complete()


def test_async_client_retries_and_parses(monkeypatch):
    waited = []

    async def fake_sleep(s):
        waited.append(s)

    monkeypatch.setattr(client_mod.asyncio, "sleep", fake_sleep)
    labels = np.ones(GRID, np.uint8)
    script = [
        httpx.Response(503, headers={"Retry-After": "1"}, json={"error": "warming up"}),
        _answer(labels, labels.max(axis=2)),
    ]

    async def main():
        async with AsyncGSSCClient("http://svc", transport=httpx.MockTransport(lambda r: script.pop(0))) as c:
            return await c.complete(occupancy=np.zeros(GRID, bool))

    result = asyncio.run(main())
    assert result.attempts == 2 and waited and waited[0] >= 1.0 and result.labels.sum() == labels.size


def test_v2_binary_extension_round_trip():
    """The request carries Inference-Header-Content-Length and the raw tensor bytes after the JSON."""
    x = np.arange(24, dtype=np.float32).reshape(2, 3, 4)

    def handler(request: httpx.Request) -> httpx.Response:
        n = int(request.headers["Inference-Header-Content-Length"])
        header = json.loads(request.content[:n])
        assert header["inputs"][0] == {
            "name": "x",
            "shape": [2, 3, 4],
            "datatype": "FP32",
            "parameters": {"binary_data_size": 96},
        }
        data = np.frombuffer(request.content[n:], np.float32).reshape(2, 3, 4)
        out = (data * 2).astype(np.float32).tobytes()
        head = json.dumps(
            {
                "model_name": "m",
                "outputs": [
                    {"name": "y", "datatype": "FP32", "shape": [2, 3, 4], "parameters": {"binary_data_size": len(out)}}
                ],
            }
        ).encode()
        return httpx.Response(200, content=head + out, headers={"Inference-Header-Content-Length": str(len(head))})

    with GSSCClient("http://svc", transport=httpx.MockTransport(handler)) as c:
        out = c.infer_v2("m", [V2Tensor("x", x)], outputs=["y"])
    assert np.array_equal(out["y"], x * 2)
