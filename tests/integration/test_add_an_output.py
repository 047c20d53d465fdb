"""The contributor page's "add an output" example (docs/contributing.md), done here: one
:class:`models.outputs.OutputSpec` registered, nothing else changed, and the new output is offered by
REST (``/v1/complete?outputs=``), listed in the inference protocol's model metadata, answered there,
and decoded by the project's client. The service runs in-process (FastAPI TestClient, lifespan
included) so that it sees the output registered by the fixture."""

from __future__ import annotations

import numpy as np
import pytest
from fastapi.testclient import TestClient

from clients.client import GSSCClient, GSSCError
from models.outputs import OUTPUTS, OutputSpec
from service.app import create_app
from service.settings import ServiceSettings
from support_service import REFINER_NAME, SMALL_GRID, build_tiny_repository, sparse_occupancy, wait_until_ready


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
    settings = ServiceSettings(
        model_repository=build_tiny_repository(tmp_path / "repo", SMALL_GRID), grid_shape=SMALL_GRID
    )
    with TestClient(create_app(settings), base_url="http://localhost") as http:
        wait_until_ready(http)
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


def test_an_output_not_registered_is_refused_naming_the_known_ones(tmp_path):
    settings = ServiceSettings(
        model_repository=build_tiny_repository(tmp_path / "repo", SMALL_GRID), grid_shape=SMALL_GRID
    )
    with TestClient(create_app(settings), base_url="http://localhost") as http:
        wait_until_ready(http)
        with GSSCClient("http://localhost", transport=http._transport) as client:
            with pytest.raises(GSSCError) as err:
                client.complete(sparse_occupancy(SMALL_GRID, seed=3), steps=0, outputs=("labels", "height"))
    assert err.value.status == 400 and "height" in str(err.value) and "confidence" in str(err.value)
