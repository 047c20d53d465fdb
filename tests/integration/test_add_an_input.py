"""An input added in one place: one :class:`service.inputs.InputSpec` registered, nothing else
changed, and ``/v1/complete`` (binary ``input=`` and JSON), the Open Inference Protocol over HTTP, gRPC
(the official ``tritonclient.grpc``), the model metadata and the model configuration all take it.

The input: ``voxel_indices``, INT32 ``[N, 3]``, the (x, y, z) of each occupied voxel of one sweep. The
oracle is the same sweep sent as its packed occupancy, built here with numpy from the indices: every
transport must answer the labels that sweep gets. The service runs in-process (FastAPI TestClient,
lifespan included: it starts the gRPC frontend too), so it sees the input registered by the fixture."""

from __future__ import annotations

import base64
import json

import numpy as np
import pytest

from service.errors import BadInput
from service.inputs import ANY, INPUTS, InputForm, InputSpec
from support_service import (
    OCTET_STREAM,
    REFINER_NAME,
    SMALL_GRID,
    in_process_service,
    sparse_occupancy,
)

NAME = "voxel_indices"


def indices_to_occupancy(indices: np.ndarray, limits) -> dict:
    grid = limits.grid.shape
    if indices.size and ((indices < 0).any() or (indices >= np.array(grid)).any()):
        raise BadInput(f"{NAME}: indices outside the grid {grid}")
    occupancy = np.zeros(grid, dtype=bool)
    occupancy[tuple(indices.T)] = True
    return {"occupancy": occupancy}


@pytest.fixture
def voxel_indices_input():
    spec = InputSpec(
        NAME,
        "the (x, y, z) index of each occupied voxel of one sweep",
        (InputForm("x, y, z voxel indices", "<i4", lambda grid: (ANY, 3), indices_to_occupancy, "int32", "INT32"),),
        fills=("occupancy",),
        batched=False,
    )
    INPUTS.register(spec.name, spec)
    yield spec
    INPUTS.unregister(spec.name)


@pytest.fixture
def service(tmp_path, voxel_indices_input):
    with in_process_service(tmp_path / "repo", grpc=True) as http:
        yield http


@pytest.fixture
def sweep():
    occupancy = sparse_occupancy(SMALL_GRID, seed=11)
    indices = np.argwhere(occupancy).astype(np.int32)
    expected = np.zeros(SMALL_GRID, dtype=bool)  # the oracle: the sweep rebuilt from its indices
    for x, y, z in indices:
        expected[x, y, z] = True
    assert indices.shape[0] > 50 and (expected == occupancy).all()
    return indices, np.packbits(expected.reshape(-1))


def v1_labels(response) -> np.ndarray:
    assert response.status_code == 200, response.text
    return np.frombuffer(response.content, np.uint8).reshape(SMALL_GRID)


def test_a_registered_input_is_taken_by_every_transport_and_listed(service, sweep):
    indices, packed = sweep
    reference = v1_labels(service.post("/v1/complete", content=packed.tobytes(), headers=OCTET_STREAM))
    assert (reference > 0).any()

    # REST, binary and JSON
    binary = service.post(
        "/v1/complete", content=indices.tobytes(), params={"input": NAME, "dtype": "int32"}, headers=OCTET_STREAM
    )
    np.testing.assert_array_equal(v1_labels(binary), reference)
    js = service.post("/v1/complete", json={NAME: base64.b64encode(indices.tobytes()).decode()})
    assert js.status_code == 200, js.text
    np.testing.assert_array_equal(
        np.frombuffer(base64.b64decode(js.json()["outputs"]["labels"]["data"]), np.uint8).reshape(SMALL_GRID),
        reference,
    )

    # the Open Inference Protocol over HTTP: JSON data and the binary extension
    request = {"inputs": [{"name": NAME, "datatype": "INT32", "shape": list(indices.shape), "data": indices.tolist()}]}
    response = service.post(f"/v2/models/{REFINER_NAME}/infer", json=request)
    assert response.status_code == 200, response.text
    out = response.json()["outputs"][0]
    np.testing.assert_array_equal(np.array(out["data"], np.uint8).reshape(SMALL_GRID), reference)
    head = json.dumps(
        {
            "inputs": [
                {
                    "name": NAME,
                    "datatype": "INT32",
                    "shape": [1, *indices.shape],
                    "parameters": {"binary_data_size": indices.nbytes},
                }
            ],
            "outputs": [{"name": "labels", "parameters": {"binary_data": True}}],
        }
    ).encode()
    response = service.post(
        f"/v2/models/{REFINER_NAME}/infer",
        content=head + indices.tobytes(),
        headers={**OCTET_STREAM, "Inference-Header-Content-Length": str(len(head))},
    )
    assert response.status_code == 200, response.text
    length = int(response.headers["inference-header-content-length"])
    np.testing.assert_array_equal(np.frombuffer(response.content[length:], np.uint8).reshape(SMALL_GRID), reference)

    # the metadata and configuration, over HTTP
    meta = service.get(f"/v2/models/{REFINER_NAME}").json()
    assert {"name": NAME, "datatype": "INT32", "shape": [-1, 3]} in meta["inputs"]
    config = service.get(f"/v2/models/{REFINER_NAME}/config").json()
    assert {"name": NAME, "data_type": "TYPE_INT32", "dims": [3], "optional": True} in config["input"]

    # gRPC: metadata, configuration and inference
    import tritonclient.grpc as triton

    client = triton.InferenceServerClient(url=f"127.0.0.1:{service.app.state.service.settings.grpc_port}")
    try:
        grpc_meta = client.get_model_metadata(REFINER_NAME, as_json=True)
        grpc_config = client.get_model_config(REFINER_NAME, as_json=True)["config"]
        tensor = triton.InferInput(NAME, list(indices.shape), "INT32")
        tensor.set_data_from_numpy(indices)
        result = client.infer(REFINER_NAME, [tensor], outputs=[triton.InferRequestedOutput("labels")])
    finally:
        client.close()
    listed = next(t for t in grpc_meta["inputs"] if t["name"] == NAME)
    assert listed["datatype"] == "INT32" and [int(d) for d in listed["shape"]] == [-1, 3]
    assert any(t["name"] == NAME and t["data_type"] == "TYPE_INT32" for t in grpc_config["input"])
    np.testing.assert_array_equal(result.as_numpy("labels")[0], reference)


def test_a_registered_input_is_checked_like_the_others(service, sweep):
    indices, packed = sweep
    # its decoder's own check, its shape, and the rule that two inputs filling the occupancy exclude each other
    outside = service.post(
        "/v1/complete",
        content=np.array([[0, 0, 99]], np.int32).tobytes(),
        params={"input": NAME, "dtype": "int32"},
        headers=OCTET_STREAM,
    )
    assert outside.status_code == 400 and "outside the grid" in outside.json()["error"]
    ragged = service.post("/v1/complete", content=indices.tobytes()[:-4], params={"input": NAME}, headers=OCTET_STREAM)
    assert ragged.status_code == 400 and "not a multiple of 12" in ragged.json()["error"]
    both = {
        "inputs": [
            {"name": NAME, "datatype": "INT32", "shape": list(indices.shape), "data": indices.tolist()},
            {"name": "occupancy", "datatype": "UINT8", "shape": [1, packed.size], "data": packed.tolist()},
        ]
    }
    response = service.post(f"/v2/models/{REFINER_NAME}/infer", json=both)
    assert response.status_code == 400 and "not both" in response.json()["error"]
    shape = {"inputs": [{"name": NAME, "datatype": "INT32", "shape": [2, 2], "data": [0, 0, 0, 0]}]}
    response = service.post(f"/v2/models/{REFINER_NAME}/infer", json=shape)
    assert response.status_code == 400 and "is not [N, 3]" in response.json()["error"]


def test_an_input_not_registered_is_refused_naming_the_known_ones(tmp_path):
    with in_process_service(tmp_path / "repo") as http:
        response = http.post("/v1/complete", content=b"\0" * 12, params={"input": NAME}, headers=OCTET_STREAM)
        assert response.status_code == 422 and "occupancy" in response.json()["error"]
        request = {"inputs": [{"name": NAME, "datatype": "INT32", "shape": [1, 3], "data": [0, 0, 0]}]}
        response = http.post(f"/v2/models/{REFINER_NAME}/infer", json=request)
        assert response.status_code == 400 and f"unknown input {NAME!r}" in response.json()["error"]
        assert NAME not in {t["name"] for t in http.get(f"/v2/models/{REFINER_NAME}").json()["inputs"]}
