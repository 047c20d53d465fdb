"""The contributor page's "add an output" example (docs/contributing.md), done here: one
:class:`models.outputs.OutputSpec` registered, nothing else changed, and the new output is offered by
REST (``/v1/complete?outputs=``), listed in the inference protocol's model metadata and model
configuration, answered there over HTTP and gRPC (the official ``tritonclient.grpc``), and decoded by
the project's client. The service runs in-process (FastAPI TestClient, lifespan included: it starts
the gRPC frontend too) so that it sees the output registered by the fixture."""

from __future__ import annotations

import numpy as np
import pytest

from clients.client import GSSCClient, GSSCError
from models.outputs import OUTPUTS, OutputSpec
from support_service import (
    REFINER_NAME,
    SMALL_GRID,
    in_process_service,
    sparse_occupancy,
)


def column_heights(labels: np.ndarray) -> np.ndarray:
    """1 + the highest non-empty z of each column of the refined labels, 0 for an empty column."""
    z = np.arange(1, labels.shape[2] + 1, dtype=np.int64)
    return np.where(labels != 0, z, 0).max(axis=2).astype(np.uint8)


@pytest.fixture
def height_output():
    spec = OutputSpec(
        "height",
        "1 + the highest non-empty z of each column (0: empty)",
        rank="bev",
        labels=False,
        dtype="uint8",
        read=lambda out: column_heights(np.asarray(out.labels)),
    )
    OUTPUTS.register(spec.name, spec)
    yield spec
    OUTPUTS.unregister(spec.name)


@pytest.fixture
def service(tmp_path, height_output):
    with in_process_service(tmp_path / "repo", grpc=True) as http:
        yield http


def brute_force_heights(labels: np.ndarray) -> np.ndarray:
    """The same rule, one column at a time (the oracle)."""
    out = np.zeros(labels.shape[:2], dtype=np.uint8)
    for x in range(labels.shape[0]):
        for y in range(labels.shape[1]):
            filled = np.nonzero(labels[x, y])[0]
            out[x, y] = filled[-1] + 1 if filled.size else 0
    return out


def test_a_registered_output_appears_in_rest_oip_metadata_and_the_client(service):
    meta = service.get(f"/v2/models/{REFINER_NAME}").json()
    assert {"name": "height", "datatype": "UINT8", "shape": [-1, *SMALL_GRID[:2]]} in meta["outputs"]
    assert [o["name"] for o in meta["outputs"]][:4] == ["labels", "bev", "base_labels", "confidence"]

    occupancy = sparse_occupancy(SMALL_GRID, seed=3)
    with GSSCClient("http://localhost", transport=service._transport) as client:
        rest = client.complete(occupancy, steps=1, outputs=("labels", "height"))
        oip = client.complete_v2(REFINER_NAME, occupancy, steps=1, outputs=("height",))
    for result in (rest, oip):
        assert result.outputs["height"].dtype == np.uint8 and result.outputs["height"].shape == SMALL_GRID[:2]
        np.testing.assert_array_equal(result.outputs["height"], brute_force_heights(result.labels))
    assert rest.outputs["height"].any(), "an all-empty scene would not test the rule"


def test_a_registered_output_is_in_the_grpc_metadata_and_config_and_answered(service):
    import tritonclient.grpc as triton

    port = service.app.state.service.settings.grpc_port
    occupancy = sparse_occupancy(SMALL_GRID, seed=3)
    client = triton.InferenceServerClient(url=f"127.0.0.1:{port}")
    try:
        meta = client.get_model_metadata(REFINER_NAME, as_json=True)
        config = client.get_model_config(REFINER_NAME, as_json=True)["config"]
        packed = np.packbits(occupancy)[None]
        tensor = triton.InferInput("occupancy", list(packed.shape), "UINT8")
        tensor.set_data_from_numpy(packed)
        result = client.infer(
            REFINER_NAME,
            [tensor],
            outputs=[triton.InferRequestedOutput("labels"), triton.InferRequestedOutput("height")],
            parameters={"steps": 1},
        )
    finally:
        client.close()
    height = next(t for t in meta["outputs"] if t["name"] == "height")
    assert height["datatype"] == "UINT8" and [int(d) for d in height["shape"]] == [-1, *SMALL_GRID[:2]]
    configured = next(t for t in config["output"] if t["name"] == "height")
    assert configured["data_type"] == "TYPE_UINT8" and [int(d) for d in configured["dims"]] == list(SMALL_GRID[:2])
    heights, labels = result.as_numpy("height"), result.as_numpy("labels")
    assert heights.dtype == np.uint8 and heights.shape == (1, *SMALL_GRID[:2])
    np.testing.assert_array_equal(heights[0], brute_force_heights(labels[0]))
    assert heights.any(), "an all-empty scene would not test the rule"


def test_an_output_not_registered_is_refused_naming_the_known_ones(tmp_path):
    with in_process_service(tmp_path / "repo") as http:
        with GSSCClient("http://localhost", transport=http._transport) as client:
            with pytest.raises(GSSCError) as err:
                client.complete(sparse_occupancy(SMALL_GRID, seed=3), steps=0, outputs=("labels", "height"))
    assert err.value.status == 400 and "height" in str(err.value) and "confidence" in str(err.value)
