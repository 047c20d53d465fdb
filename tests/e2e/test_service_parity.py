"""A real uvicorn process on loopback, the full 256 x 256 x 32 grid, a real sweep (08/000000 from
../shared/data/real): httpx on the REST route and the official Triton client on the Open Inference
Protocol get labels identical to the pipeline run in this process on the same models."""

from __future__ import annotations

import httpx
import numpy as np
import pytest

from models.semkitti import GRID_SHAPE, PACKED_BYTES, read_bits
from support_service import BASE_NAME, OCTET_STREAM, REFINER_NAME

pytestmark = pytest.mark.slow
TIMEOUT_S = 300


@pytest.fixture(scope="module")
def sweep(mini_root) -> np.ndarray:
    return read_bits(mini_root / "sequences" / "08" / "voxels" / "000000.bin")


@pytest.fixture(scope="module")
def expected(sweep, tiny_repository_full_grid):
    """The pipeline in this process, composed directly from the checkpoints (no service code)."""
    import torch

    from models.backends import TorchBackend
    from models.checkpoints import load_checkpoint
    from models.pipeline import RefinementPipeline
    from models.schedulers import DiffusionSchedule

    torch.set_num_threads(2)  # the server runs with torch_threads=2 too
    base, _ = load_checkpoint(tiny_repository_full_grid / BASE_NAME)
    refiner, card = load_checkpoint(tiny_repository_full_grid / REFINER_NAME)
    pipe = RefinementPipeline(TorchBackend(refiner), base, DiffusionSchedule.from_dict(card.schedule))
    return pipe(occupancy=sweep, steps=1)


def test_httpx_gets_the_in_process_labels(live_service, sweep, expected):
    response = httpx.post(
        f"{live_service.url}/v1/complete",
        content=np.packbits(sweep.reshape(-1)).tobytes(),
        params={"outputs": "labels,bev", "steps": 1},
        timeout=TIMEOUT_S,
        headers=OCTET_STREAM,
    )
    assert response.status_code == 200, response.text
    assert response.headers["x-gssc-outputs"] == "labels:uint8:256x256x32,bev:uint8:256x256"
    body = response.content
    labels = np.frombuffer(body[: 256 * 256 * 32], dtype=np.uint8).reshape(GRID_SHAPE)
    bev = np.frombuffer(body[256 * 256 * 32 :], dtype=np.uint8).reshape(GRID_SHAPE[:2])
    assert (labels > 0).sum() > 0
    np.testing.assert_array_equal(labels, expected.labels)
    np.testing.assert_array_equal(bev, expected.bev)
    assert response.headers["x-gssc-model"] == REFINER_NAME


def test_triton_client_gets_the_in_process_labels(live_service, sweep, expected):
    import tritonclient.http as triton

    client = triton.InferenceServerClient(
        url=f"127.0.0.1:{live_service.port}", network_timeout=TIMEOUT_S, connection_timeout=TIMEOUT_S
    )
    try:
        assert client.is_server_live() and client.is_server_ready() and client.is_model_ready(REFINER_NAME)
        metadata = client.get_model_metadata(REFINER_NAME)
        assert metadata["name"] == REFINER_NAME
        packed = np.packbits(sweep.reshape(-1))[None, :]
        assert packed.shape == (1, PACKED_BYTES)
        occupancy = triton.InferInput("occupancy", list(packed.shape), "UINT8")
        occupancy.set_data_from_numpy(packed, binary_data=True)
        outputs = [
            triton.InferRequestedOutput("labels", binary_data=True),
            triton.InferRequestedOutput("bev", binary_data=True),
        ]
        result = client.infer(REFINER_NAME, [occupancy], outputs=outputs, parameters={"steps": 1})
        labels, bev = result.as_numpy("labels"), result.as_numpy("bev")
        assert labels.shape == (1, *GRID_SHAPE) and labels.dtype == np.uint8
        np.testing.assert_array_equal(labels[0], expected.labels)
        np.testing.assert_array_equal(bev[0], expected.bev)
        assert result.get_response()["parameters"]["model"] == REFINER_NAME
        with pytest.raises(triton.InferenceServerException, match="known models"):
            client.infer("no-such-model", [occupancy])
    finally:
        client.close()
