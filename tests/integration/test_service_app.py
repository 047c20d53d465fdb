"""The app in-process (FastAPI TestClient, lifespan included) on a tiny random-weight repository at a
32 x 32 x 16 grid: every route answers, the answers equal the pipeline run directly, bad input gets
a 4xx that names the problem, and the metrics count what happened."""

from __future__ import annotations

import base64
import gzip
import json
import zlib

import numpy as np
import pytest
import zstandard
from fastapi.testclient import TestClient

from models.semkitti import TRAIN_TO_RAW
from service.app import create_app
from service.settings import ServiceSettings
from support_service import (
    BASE_NAME,
    FIXTURE_VRU_IOU_PERCENT,
    OCTET_STREAM,
    REFINER_NAME,
    SMALL_GRID,
    build_tiny_repository,
    metric_value,
    sparse_occupancy,
    wait_until_ready,
)

PACKED = SMALL_GRID[0] * SMALL_GRID[1] * SMALL_GRID[2] // 8
VOXELS = SMALL_GRID[0] * SMALL_GRID[1] * SMALL_GRID[2]


@pytest.fixture(scope="module")
def repository(tmp_path_factory):
    return build_tiny_repository(tmp_path_factory.mktemp("repo"), SMALL_GRID)


@pytest.fixture(scope="module")
def client(repository):
    settings = ServiceSettings(
        model_repository=repository,
        grid_shape=SMALL_GRID,
        max_body_bytes=64 * 1024,
        max_decompressed_bytes=64 * 1024,
        max_batch_size=2,
        max_wait_ms=2,
    )
    with TestClient(create_app(settings), base_url="http://localhost", raise_server_exceptions=False) as c:
        wait_until_ready(c)
        yield c


@pytest.fixture(scope="module")
def reference(repository):
    """The same models, loaded and composed directly (no service code)."""
    from models.backends import TorchBackend
    from models.checkpoints import load_checkpoint
    from models.pipeline import RefinementPipeline
    from models.schedulers import DiffusionSchedule

    base, _ = load_checkpoint(repository / BASE_NAME)
    refiner, card = load_checkpoint(repository / REFINER_NAME)
    return RefinementPipeline(TorchBackend(refiner), base, DiffusionSchedule.from_dict(card.schedule))


@pytest.fixture(scope="module")
def occupancy():
    return sparse_occupancy(SMALL_GRID, seed=3)


def split_outputs(response) -> dict[str, np.ndarray]:
    out, offset = {}, 0
    for entry in response.headers["x-gssc-outputs"].split(","):
        name, dtype, shape = entry.split(":")
        shape = tuple(int(s) for s in shape.split("x"))
        count = int(np.prod(shape))
        out[name] = np.frombuffer(response.content, dtype=dtype, count=count, offset=offset).reshape(shape)
        offset += count * np.dtype(dtype).itemsize
    assert offset == len(response.content)
    return out


def test_binary_complete_equals_the_pipeline_run_directly(client, reference, occupancy):
    response = client.post(
        "/v1/complete",
        content=np.packbits(occupancy).tobytes(),
        params={"outputs": "labels,bev,confidence,base_labels", "steps": 2},
        headers=OCTET_STREAM,
    )
    assert response.status_code == 200, response.text
    expected = reference(occupancy=occupancy, steps=2)
    out = split_outputs(response)
    np.testing.assert_array_equal(out["labels"], expected.labels)
    np.testing.assert_array_equal(out["bev"], expected.bev)
    np.testing.assert_array_equal(out["base_labels"], expected.base_labels)
    np.testing.assert_allclose(out["confidence"], expected.confidence, rtol=0, atol=1e-6)
    assert response.headers["x-gssc-model"] == REFINER_NAME and response.headers["x-gssc-base"] == BASE_NAME
    stages = {part.split(";")[0].strip() for part in response.headers["server-timing"].split(",")}
    assert {"queue", "decode", "base", "bev", "refiner", "encode", "total"} <= stages
    assert float(response.headers["x-gssc-end-to-end-fps"]) > 0


def test_raw_encoding_and_json_variant_carry_the_same_labels(client, reference, occupancy):
    expected = reference(occupancy=occupancy, steps=1).labels
    raw = client.post(
        "/v1/complete", content=np.packbits(occupancy).tobytes(), params={"encoding": "raw"}, headers=OCTET_STREAM
    )
    assert raw.status_code == 200, raw.text
    np.testing.assert_array_equal(split_outputs(raw)["labels"], TRAIN_TO_RAW[expected])
    body = {"occupancy": base64.b64encode(np.packbits(occupancy).tobytes()).decode(), "outputs": ["labels", "bev"]}
    js = client.post("/v1/complete", json=body)
    assert js.status_code == 200, js.text
    payload = js.json()
    labels = np.frombuffer(base64.b64decode(payload["outputs"]["labels"]["data"]), dtype=np.uint8)
    np.testing.assert_array_equal(labels.reshape(SMALL_GRID), expected)
    assert payload["outputs"]["labels"]["shape"] == list(SMALL_GRID)
    assert set(payload["timings_s"]) >= {"queue", "decode", "base", "refiner", "total"}
    assert payload["end_to_end_fps"] > 0 and set(payload["dw_vru_iou"]) == {"0.5", "1", "2", "2.5"}


def test_client_base_prediction_with_its_sweep_in_both_dtypes(client, reference, occupancy):
    rng = np.random.default_rng(5)
    base_train = np.where(occupancy, rng.integers(1, 20, SMALL_GRID), 0).astype(np.uint8)
    expected = reference(occupancy=occupancy, base_labels=base_train, steps=1).labels
    packed = np.packbits(occupancy).tobytes()
    train = client.post(
        "/v1/complete",
        content=base_train.tobytes() + packed,
        params={"input": "base", "dtype": "uint8"},
        headers=OCTET_STREAM,
    )
    raw = client.post(
        "/v1/complete",
        content=TRAIN_TO_RAW[base_train].astype("<u2").tobytes() + packed,
        params={"input": "base", "dtype": "uint16"},
        headers=OCTET_STREAM,
    )
    for response in (train, raw):
        assert response.status_code == 200, response.text
        assert response.headers["x-gssc-base"] == "client"
        np.testing.assert_array_equal(split_outputs(response)["labels"], expected)


def test_scan_is_voxelised_server_side(client, reference):
    from models.geometry import voxelize

    rng = np.random.default_rng(1)
    points = np.column_stack(
        [
            rng.uniform(0, 6.4, 3000),
            rng.uniform(-25.6, -19.2, 3000),
            rng.uniform(-2.0, 1.2, 3000),
            rng.uniform(0, 1, 3000),
        ]
    ).astype(np.float32)
    response = client.post("/v1/complete", content=points.tobytes(), params={"input": "scan"}, headers=OCTET_STREAM)
    assert response.status_code == 200, response.text
    occupancy = voxelize(points, version="v1.1", grid_shape=SMALL_GRID)
    assert occupancy.sum() > 100
    np.testing.assert_array_equal(split_outputs(response)["labels"], reference(occupancy=occupancy, steps=1).labels)


COMPRESSORS = {
    "zstd": lambda data: zstandard.ZstdCompressor(level=19).compress(data),
    "gzip": lambda data: gzip.compress(data, 9),
    "deflate": lambda data: zlib.compress(data, 9),
}


@pytest.mark.parametrize("coding", sorted(COMPRESSORS))
def test_compressed_request_body_is_decoded(client, reference, occupancy, coding):
    body = COMPRESSORS[coding](np.packbits(occupancy).tobytes())
    response = client.post("/v1/complete", content=body, headers={**OCTET_STREAM, "Content-Encoding": coding})
    assert response.status_code == 200, response.text
    np.testing.assert_array_equal(split_outputs(response)["labels"], reference(occupancy=occupancy, steps=1).labels)


def test_open_inference_protocol_json_tensors(client, reference, occupancy):
    assert "binary_tensor_data" in client.get("/v2").json()["extensions"]
    assert client.get(f"/v2/models/{REFINER_NAME}/ready").status_code == 200
    meta = client.get(f"/v2/models/{REFINER_NAME}").json()
    assert {i["name"] for i in meta["inputs"]} == {"occupancy", "scan", "base_labels"}
    request = {
        "inputs": [
            {"name": "occupancy", "datatype": "UINT8", "shape": [1, PACKED], "data": np.packbits(occupancy).tolist()}
        ],
        "outputs": [{"name": "labels"}],
        "parameters": {"steps": 1},
    }
    response = client.post(f"/v2/models/{REFINER_NAME}/infer", json=request)
    assert response.status_code == 200, response.text
    out = response.json()["outputs"][0]
    assert out["name"] == "labels" and out["datatype"] == "UINT8" and out["shape"] == [1, *SMALL_GRID]
    np.testing.assert_array_equal(
        np.array(out["data"], dtype=np.uint8).reshape(SMALL_GRID), reference(occupancy=occupancy, steps=1).labels
    )


def test_models_lists_the_cards(client):
    listing = client.get("/v1/models").json()
    assert listing["default_refiner"] == REFINER_NAME and listing["default_base"] == BASE_NAME
    by_name = {m["name"]: m for m in listing["models"]}
    assert by_name[REFINER_NAME]["kind"] == "refiner" and by_name[BASE_NAME]["kind"] == "base"
    assert by_name[REFINER_NAME]["validated_vru_iou"] == pytest.approx(
        [v / 100 for v in FIXTURE_VRU_IOU_PERCENT.values()]
    )
    assert all(len(sha) == 64 for m in listing["models"] for sha in m["files"].values())


def test_evaluate_scores_like_a_brute_force_count(client, occupancy):
    predicted = split_outputs(
        client.post("/v1/complete", content=np.packbits(occupancy).tobytes(), headers=OCTET_STREAM)
    )["labels"]
    rng = np.random.default_rng(9)
    target_train = predicted.copy()
    flip = rng.random(SMALL_GRID) < 0.3
    target_train[flip] = rng.integers(0, 20, int(flip.sum()))
    invalid = rng.random(SMALL_GRID) < 0.1
    body = {
        "occupancy": base64.b64encode(np.packbits(occupancy).tobytes()).decode(),
        "target": base64.b64encode(TRAIN_TO_RAW[target_train].astype("<u2").tobytes()).decode(),
        "invalid": base64.b64encode(np.packbits(invalid).tobytes()).decode(),
    }
    response = client.post("/v1/evaluate", json=body)
    assert response.status_code == 200, response.text
    scores = response.json()["scores"]
    # brute force: per class TP / FP / FN over the valid voxels, mIoU over classes 1..19
    # (docs/method.md, "Official scoring")
    ious = []
    valid = ~invalid
    for c in range(1, 20):
        tp = int(((predicted == c) & (target_train == c) & valid).sum())
        fp = int(((predicted == c) & (target_train != c) & valid).sum())
        fn = int(((predicted != c) & (target_train == c) & valid).sum())
        ious.append(tp / (tp + fp + fn) if tp + fp + fn else 0.0)
    assert scores["miou"] == pytest.approx(100 * np.mean(ious), abs=1e-6)
    assert response.json()["dw_iou"]["rate_fps"] > 0


# ---------------------------------------------------------------------------------------------
# Bad input: one test each, every answer a 4xx with {"error": ...} naming the problem


def error_of(response, status: int) -> str:
    assert response.status_code == status, (response.status_code, response.text)
    return response.json()["error"]


def test_wrong_size_is_400_naming_the_expected_size(client):
    message = error_of(client.post("/v1/complete", content=bytes(PACKED + 1), headers=OCTET_STREAM), 400)
    assert "wrong size" in message and f"{PACKED:,}" in message


def test_wrong_dtype_is_400_on_rest_and_inference_protocol(client):
    message = error_of(
        client.post(
            "/v1/complete", content=bytes(VOXELS * 4), params={"input": "base", "dtype": "int32"}, headers=OCTET_STREAM
        ),
        400,
    )
    assert "int32" in message and "uint16" in message
    request = {"inputs": [{"name": "occupancy", "datatype": "FP32", "shape": [1, PACKED], "data": [0.0] * PACKED}]}
    message = error_of(client.post(f"/v2/models/{REFINER_NAME}/infer", json=request), 400)
    assert "occupancy" in message and "FP32" in message


def test_truncated_body_is_400(client):
    message = error_of(client.post("/v1/complete", content=bytes(PACKED - 100), headers=OCTET_STREAM), 400)
    assert "truncated" in message and f"{PACKED - 100:,}" in message
    cut = zstandard.ZstdCompressor().compress(bytes(range(256)) * 8)[:-6]
    message = error_of(
        client.post("/v1/complete", content=cut, headers={**OCTET_STREAM, "Content-Encoding": "zstd"}), 400
    )
    assert "zstd" in message and "truncated" in message


def test_oversized_body_is_413(client):
    message = error_of(client.post("/v1/complete", content=bytes(65 * 1024), headers=OCTET_STREAM), 413)
    assert "limit" in message and "65,536" in message


@pytest.mark.parametrize("coding", ["zstd", "gzip"])
def test_zstd_bomb_is_413(client, coding):
    bomb = COMPRESSORS[coding](bytes(64 << 20))  # 64 MiB of zeros in a few kB
    assert len(bomb) < 64 * 1024
    message = error_of(
        client.post("/v1/complete", content=bomb, headers={**OCTET_STREAM, "Content-Encoding": coding}), 413
    )
    assert "decompresses to more than the limit of 65,536 bytes" in message


def test_unknown_model_is_404_listing_the_known_names(client):
    message = error_of(
        client.post("/v1/complete", content=bytes(PACKED), params={"model": "nope"}, headers=OCTET_STREAM), 404
    )
    assert "nope" in message and REFINER_NAME in message
    message = error_of(client.post("/v2/models/nope/infer", json={"inputs": []}), 404)
    assert REFINER_NAME in message


def test_malformed_inference_protocol_json_is_400(client):
    message = error_of(
        client.post(
            f"/v2/models/{REFINER_NAME}/infer", content=b'{"inputs": [', headers={"Content-Type": "application/json"}
        ),
        400,
    )
    assert "malformed JSON" in message
    message = error_of(client.post(f"/v2/models/{REFINER_NAME}/infer", json={"inputs": [{"name": "occupancy"}]}), 400)
    assert "shape" in message
    head = json.dumps(
        {
            "inputs": [
                {
                    "name": "occupancy",
                    "datatype": "UINT8",
                    "shape": [1, PACKED],
                    "parameters": {"binary_data_size": PACKED},
                }
            ]
        }
    ).encode()
    message = error_of(
        client.post(
            f"/v2/models/{REFINER_NAME}/infer",
            content=head + bytes(10),
            headers={**OCTET_STREAM, "Inference-Header-Content-Length": str(len(head))},
        ),
        400,
    )
    assert "truncated" in message


def test_missing_token_is_401_when_one_is_configured(repository):
    settings = ServiceSettings(model_repository=repository, grid_shape=SMALL_GRID, api_token="s3cret", warmup_runs=0)
    with TestClient(create_app(settings), base_url="http://localhost") as c:
        assert c.get("/livez").status_code == 200  # health stays open for probes
        wait_until_ready(c)
        response = c.get("/v1/models")
        assert "bearer token" in error_of(response, 401) and response.headers["www-authenticate"] == "Bearer"
        assert error_of(c.get("/v1/models", headers={"Authorization": "Bearer wrong"}), 401) == "invalid bearer token"
        assert c.post(f"/v2/models/{REFINER_NAME}/infer", json={}).status_code == 401
        assert c.get("/v1/models", headers={"Authorization": "Bearer s3cret"}).status_code == 200


# ---------------------------------------------------------------------------------------------
# Telemetry


def test_metrics_count_requests_and_estimate_dw_vru_iou(client):
    before = client.get("/metrics").text
    ok = metric_value(before, "gssc_requests_total", route="/v1/complete", model=REFINER_NAME, status="200")
    bad = metric_value(before, "gssc_requests_total", route="/v1/complete", model=REFINER_NAME, status="400")
    for _ in range(2):
        assert client.post("/v1/complete", content=bytes(PACKED), headers=OCTET_STREAM).status_code == 200
    assert client.post("/v1/complete", content=bytes(3), headers=OCTET_STREAM).status_code == 400
    text = client.get("/metrics").text
    assert metric_value(text, "gssc_requests_total", route="/v1/complete", model=REFINER_NAME, status="200") == ok + 2
    assert metric_value(text, "gssc_requests_total", route="/v1/complete", model=REFINER_NAME, status="400") == bad + 1
    for stage in ("queue", "decode", "base", "bev", "conditioning", "refiner_step", "encode", "total"):
        assert metric_value(text, "gssc_stage_latency_seconds_count", stage=stage, model=REFINER_NAME) > 0, stage
    assert metric_value(text, "gssc_batch_size_count") > 0
    assert metric_value(text, "gssc_requests_in_flight") == 0
    assert metric_value(text, "gssc_ready") == 1 and metric_value(text, "gssc_queue_depth") == 0
    assert metric_value(text, "gssc_queue_capacity") == ServiceSettings.model_fields["queue_size"].default
    objective = ServiceSettings.model_fields["latency_objective_s"].default
    assert metric_value(text, "gssc_latency_objective_seconds") == objective
    # tests pin eager (tests/conftest.py)
    assert metric_value(text, "gssc_refiner_execution_path", model=REFINER_NAME, path="eager") == 1
    rate = metric_value(text, "gssc_end_to_end_fps")
    assert rate > 0
    # computed here from the formula: mean over the VRU classes of 1 - (1 - IoU)^(R T)
    # (docs/method.md, "Metrics (DW-IoU)")
    for window in (0.5, 1.0, 2.0, 2.5):
        expected = np.mean([1 - (1 - v / 100) ** (rate * window) for v in FIXTURE_VRU_IOU_PERCENT.values()])
        got = metric_value(text, "gssc_dw_vru_iou", model=REFINER_NAME, window_s=f"{window:g}")
        assert got == pytest.approx(expected, rel=1e-9)


def test_open_inference_protocol_binary_extension_with_two_frames(client, reference):
    frames = [sparse_occupancy(SMALL_GRID, seed=s) for s in (21, 22)]
    packed = np.stack([np.packbits(f) for f in frames])
    rng = np.random.default_rng(4)
    base_train = np.stack([np.where(f, rng.integers(1, 20, SMALL_GRID), 0) for f in frames]).astype(np.uint8)
    inputs = [("occupancy", "UINT8", packed), ("base_labels", "UINT8", base_train)]
    header = {
        "id": "req-7",
        "parameters": {"steps": 1, "encoding": "raw"},
        "inputs": [
            {"name": n, "datatype": d, "shape": list(a.shape), "parameters": {"binary_data_size": a.nbytes}}
            for n, d, a in inputs
        ],
        "outputs": [{"name": "labels", "parameters": {"binary_data": True}}, {"name": "bev"}],
    }
    head = json.dumps(header).encode()
    response = client.post(
        f"/v2/models/{REFINER_NAME}/infer",
        content=head + b"".join(a.tobytes() for _, _, a in inputs),
        headers={"Inference-Header-Content-Length": str(len(head)), "Content-Type": "application/octet-stream"},
    )
    assert response.status_code == 200, response.text
    length = int(response.headers["inference-header-content-length"])
    meta = json.loads(response.content[:length])
    assert meta["id"] == "req-7" and meta["model_name"] == REFINER_NAME
    labels_spec, bev_spec = meta["outputs"]
    assert labels_spec["datatype"] == "UINT16" and labels_spec["shape"] == [2, *SMALL_GRID]
    labels = np.frombuffer(response.content[length:], dtype="<u2").reshape(2, *SMALL_GRID)
    assert labels_spec["parameters"]["binary_data_size"] == labels.nbytes == len(response.content) - length
    bev = np.array(bev_spec["data"], dtype=np.uint16).reshape(2, *SMALL_GRID[:2])
    # both frames were queued together, so they ran as one batch; compare with the same batch run
    # directly (a batch of 2 and two batches of 1 may differ in the last float bits)
    assert meta["parameters"]["batch_size"] == 2
    from models.pipeline import PipelineRequest

    batch = reference.run_batch(
        [PipelineRequest(occupancy=f, base_labels=base_train[b], steps=1) for b, f in enumerate(frames)]
    )
    for b, expected in enumerate(batch):
        np.testing.assert_array_equal(labels[b], TRAIN_TO_RAW[expected.labels])
        np.testing.assert_array_equal(bev[b], TRAIN_TO_RAW[expected.bev])
