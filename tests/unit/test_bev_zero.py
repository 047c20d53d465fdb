"""``bev=zero`` (docs/bases.md, "The BEV condition"): the refiner is conditioned on an all-zero BEV, as
the official no-TTA script (``scripts/infer.py`` -> ``generate_predictions --algo2`` without
``--bev_from_*``) does; the default stays the BEV derived from the base. Checked on a hand-built scene
with a refiner that records its BEV input, then through the REST query parameter, the inference-protocol
parameter and ``gssc refine --bev zero``."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from models.backends.base import ForwardBackend
from models.pipeline import RefinementPipeline
from support_service import OCTET_STREAM

GRID = (16, 16, 16)


class RecordingRefiner(ForwardBackend):
    """Returns the base labels as logits (so the labels are the base's) and records each BEV input."""

    def __init__(self):
        self.bevs: list[torch.Tensor] = []

    def forward(self, x_t, t, x_src, bev, lidar):
        self.bevs.append(bev.detach().clone())
        return x_src * 10.0


def hand_built_scene() -> tuple[np.ndarray, np.ndarray]:
    """One column (3, 4) of road (9) at z 0..2 under a building (13) at z 5; one column (10, 11) of car
    (1) at z 0; every other column empty. Its base BEV: 13 at (3, 4), 1 at (10, 11), 0 elsewhere."""
    labels = np.zeros(GRID, dtype=np.uint8)
    labels[3, 4, 0:3] = 9
    labels[3, 4, 5] = 13
    labels[10, 11, 0] = 1
    return labels != 0, labels


@pytest.mark.parametrize("tta", ["none", "d4"])
def test_the_refiner_sees_the_base_bev_by_default_and_zeros_with_bev_zero(tta):
    occupancy, labels = hand_built_scene()
    refiner = RecordingRefiner()
    pipe = RefinementPipeline(refiner)
    default = pipe(occupancy=occupancy, base_labels=labels, steps=1, tta=tta)
    views = len(refiner.bevs)
    assert views == (8 if tta == "d4" else 1)
    if tta == "none":
        bev = refiner.bevs[0][0]  # [K, X, Y]
        assert bev.shape == (20, 16, 16)
        assert bev[13, 3, 4] == 1 and bev[1, 10, 11] == 1 and bev[0, 3, 4] == 0
        assert bev[0].sum() == 16 * 16 - 2  # every other column: class 0 (empty), one-hot
        assert bev.sum() == 16 * 16
    zero = pipe(occupancy=occupancy, base_labels=labels, steps=1, tta=tta, bev="zero")
    assert len(refiner.bevs) == 2 * views
    for bev in refiner.bevs[views:]:
        assert bev.shape == refiner.bevs[0].shape and bev.dtype == torch.float32
        assert not bev.any()
    # this refiner ignores the BEV: both rules give the base's labels (the rule changes only the input)
    np.testing.assert_array_equal(default.labels, labels)
    np.testing.assert_array_equal(zero.labels, labels)


def test_an_unknown_bev_rule_is_refused():
    occupancy, labels = hand_built_scene()
    with pytest.raises(ValueError, match="bev must be one of"):
        RefinementPipeline(RecordingRefiner())(occupancy=occupancy, base_labels=labels, bev="derived")


def test_requests_with_different_bev_rules_are_not_batched_together():
    from models.pipeline import PipelineRequest

    occupancy, labels = hand_built_scene()
    refiner = RecordingRefiner()
    RefinementPipeline(refiner).run_batch(
        [
            PipelineRequest(occupancy, labels, bev="zero"),
            PipelineRequest(occupancy, labels),
            PipelineRequest(occupancy, labels, bev="zero"),
        ]
    )
    assert [b.shape[0] for b in refiner.bevs] == [2, 1]
    assert not refiner.bevs[0].any() and refiner.bevs[1].sum() == 16 * 16


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    from fastapi.testclient import TestClient

    from service.app import create_app
    from service.settings import ServiceSettings
    from support_service import SMALL_GRID, build_tiny_repository, wait_until_ready

    repository = build_tiny_repository(tmp_path_factory.mktemp("repo"), SMALL_GRID)
    settings = ServiceSettings(model_repository=repository, grid_shape=SMALL_GRID, warmup_runs=0)
    with TestClient(create_app(settings), base_url="http://localhost") as client:
        wait_until_ready(client)
        yield client, repository


def in_process(repository, occupancy, bev):
    from models.checkpoints import load_checkpoint
    from models.schedulers import DiffusionSchedule
    from support_service import BASE_NAME, REFINER_NAME

    base, _ = load_checkpoint(repository / BASE_NAME)
    refiner, card = load_checkpoint(repository / REFINER_NAME)
    return RefinementPipeline(refiner, base, DiffusionSchedule.from_dict(card.schedule))(
        occupancy=occupancy, steps=1, bev=bev
    ).labels


def test_the_rest_and_oip_parameters_select_the_rule(client):
    from support_service import REFINER_NAME, SMALL_GRID, error_of, sparse_occupancy

    client, repository = client
    occupancy = sparse_occupancy(SMALL_GRID, 0.05, seed=3)
    body = np.packbits(occupancy.reshape(-1)).tobytes()
    expected = {bev: in_process(repository, occupancy, bev) for bev in ("base", "zero")}
    for bev in ("base", "zero"):
        params = {"outputs": "labels", "steps": 1} | ({"bev": bev} if bev != "base" else {})
        response = client.post("/v1/complete", content=body, params=params, headers=OCTET_STREAM)
        assert response.status_code == 200, response.text
        assert response.headers["x-gssc-bev"] == bev
        labels = np.frombuffer(response.content, np.uint8).reshape(SMALL_GRID)
        np.testing.assert_array_equal(labels, expected[bev])
        request = {
            "inputs": [{"name": "occupancy", "datatype": "UINT8", "shape": [1, len(body)], "data": list(body)}],
            "outputs": [{"name": "labels"}],
            "parameters": {"steps": 1, "bev": bev},
        }
        response = client.post(
            f"/v2/models/{REFINER_NAME}/infer",
            content=json.dumps(request),
            headers={"Content-Type": "application/json"},
        )
        assert response.status_code == 200, response.text
        out = response.json()["outputs"][0]
        np.testing.assert_array_equal(np.asarray(out["data"], np.uint8).reshape(SMALL_GRID), expected[bev])
    assert "bev must be one of" in error_of(
        client.post(
            f"/v2/models/{REFINER_NAME}/infer",
            content=json.dumps({**request, "parameters": {"bev": "derived"}}),
            headers={"Content-Type": "application/json"},
        ),
        422,
    )
    assert client.post("/v1/complete", content=body, params={"bev": "derived"}, headers=OCTET_STREAM).status_code == 422


def test_gssc_refine_bev_zero(tmp_path, mini_root):
    from clients.cli import main
    from models.semkitti import GRID_SHAPE, raw_to_train, read_bits, read_labels
    from support_refine import make_base_predictions, make_dataset, make_tiny_refiner

    dataset, base = tmp_path / "kitti", tmp_path / "base"
    keys = make_dataset(mini_root, dataset, {"08": 1})
    make_base_predictions(dataset, base, keys)
    model = make_tiny_refiner(tmp_path / "tiny")
    outputs = {}
    for bev in ("base", "zero"):
        assert (
            main(
                [
                    "refine",
                    "--dataset",
                    str(dataset),
                    "--base-predictions",
                    str(base),
                    "--output",
                    str(tmp_path / f"out-{bev}"),
                    "--sequences",
                    "08",
                    "--model",
                    str(model),
                    "--execution-path",
                    "eager",
                    "--bev",
                    bev,
                ]
            )
            == 0
        )
        outputs[bev] = raw_to_train(
            read_labels(tmp_path / f"out-{bev}" / "sequences" / "08" / "predictions" / "000000.label")
        )
    from models.checkpoints import load_checkpoint
    from models.schedulers import DiffusionSchedule

    refiner, card = load_checkpoint(model)
    pipe = RefinementPipeline(refiner, None, DiffusionSchedule.from_dict(card.schedule))
    occupancy = read_bits(dataset / "sequences" / "08" / "voxels" / "000000.bin")
    base_labels = raw_to_train(read_labels(base / "sequences" / "08" / "predictions" / "000000.label")).reshape(
        GRID_SHAPE
    )
    for bev in ("base", "zero"):
        expected = pipe(occupancy=occupancy, base_labels=base_labels, steps=1, bev=bev).labels
        np.testing.assert_array_equal(outputs[bev].reshape(GRID_SHAPE), expected)
    # the rules differ for this random refiner, so the comparison above tells them apart
    assert not np.array_equal(outputs["base"], outputs["zero"])
    assert (
        main(
            [
                "refine",
                "--dataset",
                str(dataset),
                "--base-predictions",
                str(base),
                "--output",
                str(tmp_path / "srv"),
                "--server",
                "http://127.0.0.1:9",
                "--bev",
                "zero",
            ]
        )
        == 2
    )
