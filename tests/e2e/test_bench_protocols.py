"""`gssc bench --protocol rest|oip|grpc` against one real server serving HTTP and gRPC: the same
sweeps over each protocol, every request counted by the server on that protocol's route, the
server-side model time and each protocol's overhead as a ratio to it."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from support_service import SMALL_GRID

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def service(start_service, tiny_repository_small_grid):
    return start_service(tiny_repository_small_grid, grid_shape=SMALL_GRID, warmup_runs=1, torch_threads=1, grpc=True)


@pytest.mark.parametrize("protocol", ["rest", "oip", "grpc"])
def test_bench_each_protocol(service, tmp_path, protocol):
    cmd = [
        sys.executable,
        "-m",
        "clients.cli",
        "bench",
        "--server",
        service.url,
        "--synthetic",
        "0.05",
        "--requests",
        "6",
        "--steps",
        "2",
        "--protocol",
        protocol,
        "--out",
        str(tmp_path),
    ]
    if protocol == "grpc":
        cmd += ["--grpc", f"grpc://127.0.0.1:{service.settings['grpc_port']}"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    report = json.loads((tmp_path / "bench.json").read_text())
    assert report["protocol"] == protocol and report["sent"] == 6 and report["status_counts"] == {"200": 6}
    assert report["server"]["requests"] == 6 and report["server_count_matches"] is True
    expected_status = "OK" if protocol == "grpc" else "200"
    assert report["server"]["requests_by_status"] == {expected_status: 6}
    assert report["server"]["stages"]["refiner_step"]["observations"] == 12  # 2 steps x 6 requests
    assert 0 < report["model_s"] < report["latency_s"]["mean"]
    assert report["overhead_ratio"] == pytest.approx(
        (report["latency_s"]["mean"] - report["model_s"]) / report["model_s"]
    )
    assert f"protocol {protocol}: model" in proc.stdout


def test_grpc_bench_needs_a_reachable_grpc_server(service, tmp_path):
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "clients.cli",
            "bench",
            "--server",
            service.url,
            "--synthetic",
            "0.05",
            "--requests",
            "1",
            "--protocol",
            "grpc",
            "--grpc",
            "127.0.0.1:1",
            "--out",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2 and "grpc://HOST:PORT" in proc.stderr
