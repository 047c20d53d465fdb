"""`gssc refine --server` through a real server process (HTTP and grpc://), and the Python client's two protocols:
the server path writes the same bytes as the in-process run of the same refiner (batch of one,
same thread count), and /v1/complete and the inference protocol return the same labels."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from clients.client import GSSCClient
from models.bases.precomputed import PredictionFolder
from models.semkitti import RAW_TO_TRAIN, read_bits, read_labels
from support_refine import make_base_predictions, make_dataset, make_tiny_refiner
from support_service import BASE_NAME, FULL_GRID, build_tiny_repository

REFINER_NAME = "s2d2-refine-test"

pytestmark = pytest.mark.slow

REPO_ROOT = Path(__file__).resolve().parents[2]


def _refine(tmp: Path, output: str, *extra: str) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO_ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    cmd = [
        sys.executable,
        "-m",
        "clients.cli",
        "refine",
        "--dataset",
        str(tmp / "kitti"),
        "--base-predictions",
        str(tmp / "base"),
        "--output",
        str(tmp / output),
        "--split",
        "test",
        "--sequences",
        "11",
        *extra,
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def live_service(start_service, tmp_path_factory):
    """A full-grid server whose refiner is the one the other refine tests use (random weights)."""
    repo = build_tiny_repository(tmp_path_factory.mktemp("refine-repo"), FULL_GRID)
    make_tiny_refiner(repo / REFINER_NAME)
    (repo / "deployment.json").write_text(json.dumps({"base": BASE_NAME, "refiner": REFINER_NAME}))
    return start_service(repo, warmup_runs=0, torch_threads=2, grpc=True)


@pytest.fixture(scope="module")
def served(live_service, tmp_path_factory, mini_root):
    """One frame refined through the server: (folder, frame keys)."""
    tmp_path = tmp_path_factory.mktemp("served")
    keys = make_dataset(mini_root, tmp_path / "kitti", {"11": 1})
    make_base_predictions(tmp_path / "kitti", tmp_path / "base", keys)
    assert _refine(tmp_path, "remote", "--server", live_service.url, "--model", REFINER_NAME)["ok"]
    return tmp_path, keys


def test_server_path_matches_the_local_run_and_v2_matches_rest(live_service, served):
    tmp_path, keys = served
    threads = str(live_service.settings["torch_threads"])
    local = _refine(tmp_path, "local", "--model", str(live_service.repository / REFINER_NAME), "--threads", threads)
    assert local["ok"]
    rel = Path("sequences/11/predictions") / f"{keys[0].split('/')[1]}.label"
    assert (tmp_path / "remote" / rel).read_bytes() == (tmp_path / "local" / rel).read_bytes()

    occupancy = read_bits(tmp_path / "kitti" / "sequences" / "11" / "voxels" / rel.name.replace(".label", ".bin"))
    base = PredictionFolder(tmp_path / "base").read(keys[0])
    with GSSCClient(live_service.url) as client:
        v2 = client.complete_v2(REFINER_NAME, occupancy=occupancy, base_labels=base, outputs=("labels", "bev"))
    expected = RAW_TO_TRAIN[read_labels(tmp_path / "remote" / rel)]
    assert np.array_equal(v2.labels, expected)
    # BEV: topmost class > 0 per column, recomputed here by brute force on a few columns
    for x, y in [(0, 0), (40, 128), (100, 30), (255, 255)]:
        column = expected[x, y]
        nz = np.nonzero(column)[0]
        assert v2.bev[x, y] == (column[nz[-1]] if nz.size else 0)


def test_render_through_the_server_draws_the_served_labels(live_service, served):
    """`gssc render --server` refines the sweep + base on the server; its refined panel equals the
    panel drawn from the labels `gssc refine --server` wrote for the same frame."""
    from clients.cli import main

    tmp_path, keys = served
    seq, fid = keys[0].split("/")
    sweep = tmp_path / "kitti" / "sequences" / seq / "voxels" / f"{fid}.bin"
    base = tmp_path / "base" / "sequences" / seq / "predictions" / f"{fid}.label"
    refined = tmp_path / "remote" / "sequences" / seq / "predictions" / f"{fid}.label"
    assert (
        main(
            [
                "render",
                "--sweep",
                str(sweep),
                "--base",
                str(base),
                "--server",
                live_service.url,
                "--out",
                str(tmp_path / "served"),
            ]
        )
        == 0
    )
    assert (
        main(
            [
                "render",
                "--sweep",
                str(sweep),
                "--base",
                str(base),
                "--refined",
                str(refined),
                "--out",
                str(tmp_path / "files"),
            ]
        )
        == 0
    )
    for panel in ("sweep.png", "base.png", "refined.png"):
        assert (tmp_path / "served" / panel).read_bytes() == (tmp_path / "files" / panel).read_bytes(), panel


def test_refine_through_grpc_writes_the_same_bytes(live_service, served):
    """`gssc refine --server grpc://HOST:PORT`: the gRPC protocol's ModelInfer, the same bytes as
    through /v1/complete; the protocol names the model, so --model is required."""
    tmp_path, keys = served
    server = f"grpc://127.0.0.1:{live_service.settings['grpc_port']}"
    assert _refine(tmp_path, "grpc", "--server", server, "--model", REFINER_NAME)["ok"]
    rel = Path("sequences/11/predictions") / f"{keys[0].split('/')[1]}.label"
    assert (tmp_path / "grpc" / rel).read_bytes() == (tmp_path / "remote" / rel).read_bytes()
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "clients.cli",
            "refine",
            "--dataset",
            str(tmp_path / "kitti"),
            "--base-predictions",
            str(tmp_path / "base"),
            "--output",
            str(tmp_path / "no-model"),
            "--split",
            "test",
            "--sequences",
            "11",
            "--server",
            server,
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode != 0 and "give --model" in proc.stderr
