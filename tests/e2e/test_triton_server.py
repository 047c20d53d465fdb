"""``gssc export triton --pipeline`` served by the REAL Triton Inference Server (the ``tritonserver``
2.51 that the ``nvidia-pytriton`` wheel ships; ``make install-test`` installs it), side by side with
``gssc serve`` on the same random-weight models and the same small grid, through the unchanged
``tritonclient.http`` and ``tritonclient.grpc``: the metadata and configuration Triton reads back,
labels equal to ``gssc serve``'s on the exact (eager) path, and Triton's own 4xx / INVALID_ARGUMENT
for a malformed request. Nothing here is skipped when Triton is missing: that is a failure.
"""

from __future__ import annotations

import time
from pathlib import Path

import httpx
import numpy as np
import pytest
import tritonclient.grpc as grpcclient
import tritonclient.http as httpclient
from tritonclient.utils import InferenceServerException

from support_servers import export_pipeline, start_triton
from support_service import REFINER_NAME, SMALL_GRID, build_tiny_repository, sparse_occupancy

pytestmark = pytest.mark.slow

THREADS = 2  # torch threads on both servers, so both run the same kernels (and use both CI cores)
OUTPUT_NAMES = ("labels", "bev", "base_labels", "confidence")
FULL_GRID_NAME = f"{REFINER_NAME}-full-grid"
REAL_SWEEPS = ("000000",)  # sequence 08 of the mini sample (a forward at the full grid costs seconds a server)


@pytest.fixture(scope="module")
def models(tmp_path_factory) -> Path:
    return build_tiny_repository(tmp_path_factory.mktemp("models"), SMALL_GRID)


@pytest.fixture(scope="module")
def triton(models, tiny_repository_full_grid, tmp_path_factory):
    """One Triton serving two exports: the small-grid pair as REFINER_NAME, and the session's full-grid
    pair as FULL_GRID_NAME (for the real sweeps)."""
    out = tmp_path_factory.mktemp("triton-repo")
    for name, repository in ((REFINER_NAME, models), (FULL_GRID_NAME, tiny_repository_full_grid)):
        export_pipeline(out, repository, name)
    server = start_triton(out, tmp_path_factory.mktemp("triton"), threads=THREADS)
    yield server
    server.stop()


@pytest.fixture(scope="module")
def gssc(start_service, models):
    return start_service(models, grid_shape=SMALL_GRID, warmup_runs=0, torch_threads=THREADS, grpc=True)


def http_client(port: int):
    return httpclient.InferenceServerClient(url=f"127.0.0.1:{port}", network_timeout=300, connection_timeout=300)


def grpc_client(port: int):
    return grpcclient.InferenceServerClient(url=f"127.0.0.1:{port}")


def packed(occupancy: np.ndarray) -> np.ndarray:
    return np.packbits(occupancy.reshape(-1))[None]


def infer(
    module, client, occupancy: np.ndarray, parameters: dict, names: tuple[str, ...], model: str = REFINER_NAME
) -> dict[str, np.ndarray]:
    """One request through ``module`` (tritonclient.http or .grpc): the outputs ``names``, as numpy."""
    tensor = module.InferInput("occupancy", list(packed(occupancy).shape), "UINT8")
    tensor.set_data_from_numpy(packed(occupancy))
    outputs = [module.InferRequestedOutput(n) for n in names]
    timeout = {"client_timeout": 300} if module is grpcclient else {}  # http: the client's network_timeout
    result = client.infer(model, [tensor], outputs=outputs, parameters=parameters, **timeout)
    return {n: result.as_numpy(n) for n in names}


def test_metadata_and_config_read_back_as_gssc_serves_them(triton, gssc):
    ours = http_client(gssc.port).get_model_metadata(REFINER_NAME)
    for client in (http_client(triton.port), grpc_client(triton.settings["grpc_port"])):
        grpc = isinstance(client, grpcclient.InferenceServerClient)
        meta = (
            client.get_model_metadata(REFINER_NAME, as_json=True) if grpc else client.get_model_metadata(REFINER_NAME)
        )
        for side in ("inputs", "outputs"):
            assert [(t["name"], t["datatype"]) for t in meta[side]] == [(t["name"], t["datatype"]) for t in ours[side]]
            # a batched tensor's shape is gssc's; the scan ([N, 4], sent as [1, N, 4]) gains Triton's batch axis
            for theirs, mine in zip(meta[side], ours[side]):
                shape = [int(d) for d in theirs["shape"]]
                assert shape == mine["shape"] or shape == [-1, *mine["shape"]], (theirs, mine)
    config = http_client(triton.port).get_model_config(REFINER_NAME)
    assert config["backend"] == "python"
    assert config["max_batch_size"] == 4
    assert "dynamic_batching" in config
    assert [g["kind"] for g in config["instance_group"]] == ["KIND_CPU"]
    assert all(t["optional"] for t in config["input"])
    grpc_config = grpc_client(triton.settings["grpc_port"]).get_model_config(REFINER_NAME, as_json=True)["config"]
    assert [t["name"] for t in grpc_config["output"]] == list(OUTPUT_NAMES)


@pytest.mark.parametrize(
    "parameters", [{"steps": 1, "tta": "none"}, {"steps": 2, "tta": "d4"}, {"steps": 0}], ids=["n1", "n2-d4", "n0"]
)
def test_outputs_equal_gssc_serve_over_http_and_grpc(triton, gssc, parameters):
    names = OUTPUT_NAMES if parameters["steps"] else OUTPUT_NAMES[:3]  # confidence needs a refiner step
    clients = ((httpclient, http_client(triton.port)), (grpcclient, grpc_client(triton.settings["grpc_port"])))
    # three scenes each; D4 runs 8 views x 2 steps a request, so one scene there
    for seed in range(1 if parameters.get("tta") == "d4" else 3):
        occupancy = sparse_occupancy(SMALL_GRID, fraction=0.05, seed=seed)
        ours = infer(httpclient, http_client(gssc.port), occupancy, parameters, names)
        for module, client in clients:
            theirs = infer(module, client, occupancy, parameters, names)
            for name in names:
                what = f"{module.__name__} {name} seed {seed}"
                assert (theirs[name].dtype, theirs[name].shape) == (ours[name].dtype, ours[name].shape), what
                if name == "confidence":
                    np.testing.assert_allclose(theirs[name], ours[name], atol=1e-5, err_msg=what)
                else:
                    np.testing.assert_array_equal(theirs[name], ours[name], err_msg=what)


def test_real_sweeps_give_gssc_serves_labels_over_http_and_grpc(
    triton, start_service, tiny_repository_full_grid, mini_root
):
    """A real sweep of sequence 08 at the full 256 x 256 x 32 grid, base + one refiner step on the
    exact float32 path (eager on both servers): Triton's labels over HTTP and over gRPC are gssc serve's."""
    from models.semkitti import read_bits

    gssc_full = start_service(tiny_repository_full_grid, warmup_runs=0, torch_threads=THREADS)
    names = ("labels", "base_labels")
    clients = ((httpclient, http_client(triton.port)), (grpcclient, grpc_client(triton.settings["grpc_port"])))
    for frame in REAL_SWEEPS:
        occupancy = read_bits(mini_root / "sequences" / "08" / "voxels" / f"{frame}.bin")
        ours = infer(httpclient, http_client(gssc_full.port), occupancy, {"steps": 1}, names)
        assert len(np.unique(ours["labels"])) > 1, frame  # random weights still vary over a real sweep
        for module, client in clients:
            theirs = infer(module, client, occupancy, {"steps": 1}, names, model=FULL_GRID_NAME)
            for name in names:
                np.testing.assert_array_equal(theirs[name], ours[name], err_msg=f"{module.__name__} {name} {frame}")


def send(module, client, tensors: dict[str, np.ndarray], parameters: dict) -> np.ndarray:
    """The labels of one request of ``tensors`` (name -> array of its datatype) through ``module``."""
    inputs = []
    for name, array in tensors.items():
        tensor = module.InferInput(name, list(array.shape), "FP32" if array.dtype == np.float32 else "UINT8")
        tensor.set_data_from_numpy(array)
        inputs.append(tensor)
    timeout = {"client_timeout": 300} if module is grpcclient else {}
    result = client.infer(
        REFINER_NAME, inputs, outputs=[module.InferRequestedOutput("labels")], parameters=parameters, **timeout
    )
    return result.as_numpy("labels")


def test_a_scan_and_a_client_base_give_gssc_serves_labels(triton, gssc):
    rng = np.random.default_rng(0)
    # a scan is one frame [N, 4], sent as [1, N, 4]: points in the KITTI volume (x ahead, y left, z up)
    points = np.stack(
        [
            rng.uniform(0, 51.2, 3000),
            rng.uniform(-25.6, 25.6, 3000),
            rng.uniform(-2, 4.4, 3000),
            rng.uniform(0, 1, 3000),
        ],
        axis=1,
    ).astype(np.float32)
    occupancy = sparse_occupancy(SMALL_GRID, fraction=0.05, seed=7)
    base = rng.integers(0, 20, SMALL_GRID, dtype=np.uint8) * occupancy
    requests = [
        ({"scan": points[None]}, {"steps": 1}),
        ({"occupancy": packed(occupancy), "base_labels": base[None].astype(np.uint8)}, {"steps": 1, "base": "client"}),
    ]
    clients = ((httpclient, http_client(triton.port)), (grpcclient, grpc_client(triton.settings["grpc_port"])))
    for tensors, parameters in requests:
        ours = send(httpclient, http_client(gssc.port), tensors, parameters)
        assert len(np.unique(ours)) > 1, "a request whose labels are one class compares nothing"
        for module, client in clients:
            np.testing.assert_array_equal(
                send(module, client, tensors, parameters), ours, err_msg=f"{module.__name__} {sorted(tensors)}"
            )


def test_requests_queued_behind_a_long_one_run_as_one_batch_with_their_own_answers(triton):
    from concurrent.futures import ThreadPoolExecutor

    def counts() -> tuple[int, int]:
        stats = http_client(triton.port).get_inference_statistics(REFINER_NAME)["model_stats"][0]
        return stats["inference_count"], stats["execution_count"]

    frames = [sparse_occupancy(SMALL_GRID, fraction=0.05, seed=seed) for seed in range(4)]
    settings = [{"steps": 20}, {"steps": 1}, {"steps": 2}, {"steps": 1, "tta": "d4"}]
    alone = [send(httpclient, http_client(triton.port), {"occupancy": packed(f)}, p) for f, p in zip(frames, settings)]
    before = counts()
    with ThreadPoolExecutor(4) as pool:
        slow = pool.submit(send, httpclient, http_client(triton.port), {"occupancy": packed(frames[0])}, settings[0])
        time.sleep(0.5)  # the three others queue while the one instance runs the 20-step request
        quick = [
            pool.submit(send, httpclient, http_client(triton.port), {"occupancy": packed(f)}, p)
            for f, p in zip(frames[1:], settings[1:])
        ]
        together = [slow.result(), *(q.result() for q in quick)]
    inferences, executions = (after - start for after, start in zip(counts(), before))
    assert inferences == 4
    assert executions < inferences, "Triton's dynamic batcher never put two requests in one execute()"
    for i, (a, b) in enumerate(zip(together, alone)):
        np.testing.assert_array_equal(a, b, err_msg=f"request {i} ({settings[i]})")


def test_a_malformed_request_is_a_4xx_and_invalid_argument(triton):
    url = f"http://127.0.0.1:{triton.port}/v2/models/{REFINER_NAME}/infer"
    size = SMALL_GRID[0] * SMALL_GRID[1] * SMALL_GRID[2] // 8
    wrong_datatype = {"inputs": [{"name": "occupancy", "datatype": "FP32", "shape": [1, size], "data": [0.0] * size}]}
    wrong_shape = {"inputs": [{"name": "occupancy", "datatype": "UINT8", "shape": [1, 7], "data": [0] * 7}]}
    for body in (wrong_datatype, wrong_shape):
        response = httpx.post(url, json=body, timeout=60)
        assert 400 <= response.status_code < 500, response.text
        assert response.json()["error"]
    client = grpc_client(triton.settings["grpc_port"])
    for datatype, array in (("FP32", np.zeros((1, size), np.float32)), ("UINT8", np.zeros((1, 7), np.uint8))):
        tensor = grpcclient.InferInput("occupancy", list(array.shape), datatype)
        tensor.set_data_from_numpy(array)
        with pytest.raises(InferenceServerException) as raised:
            client.infer(REFINER_NAME, [tensor], client_timeout=60)
        assert raised.value.status() == "StatusCode.INVALID_ARGUMENT", raised.value
    # what the model itself refuses (a parameter out of range) is INVALID_ARGUMENT too, with gssc's message
    tensor = grpcclient.InferInput("occupancy", [1, size], "UINT8")
    tensor.set_data_from_numpy(np.zeros((1, size), np.uint8))
    with pytest.raises(InferenceServerException) as raised:
        client.infer(REFINER_NAME, [tensor], parameters={"steps": 1000}, client_timeout=60)
    assert raised.value.status() == "StatusCode.INVALID_ARGUMENT", raised.value
    assert "steps must lie in" in raised.value.message()
