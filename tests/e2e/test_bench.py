"""`gssc bench` against a real server process: it prints and writes its figures, and its request
count equals the increase of the server's own counter on /metrics (read here, independently)."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys

import httpx
import pytest

from support_service import FIXTURE_VRU_IOU_PERCENT, SMALL_GRID

pytestmark = pytest.mark.slow

COUNTER = re.compile(r'^gssc_requests_total\{(?P<labels>[^}]*)\}\s+(?P<value>[0-9.eE+]+)$')


def completed_requests(url: str) -> int:
    """Sum of gssc_requests_total over every status for route /v1/complete, from the raw text."""
    total = 0.0
    for line in httpx.get(f"{url}/metrics", timeout=10).text.splitlines():
        m = COUNTER.match(line)
        if m and 'route="/v1/complete"' in m["labels"]:
            total += float(m["value"])
    return int(total)


@pytest.fixture(scope="module")
def small_service(start_service, tiny_repository_small_grid):
    return start_service(tiny_repository_small_grid, grid_shape=SMALL_GRID, warmup_runs=0)


def _bench(url, out, *args):
    cmd = [
        sys.executable,
        "-m",
        "clients.cli",
        "bench",
        "--server",
        url,
        "--synthetic",
        "0.05",
        "--out",
        str(out),
        *args,
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return proc.stdout, json.loads((out / "bench.json").read_text())


def _dw_vru(rate_fps: float, window_s: float) -> float:
    """docs/method.md, "Metrics (DW-IoU)": mean over the three VRU classes of 1 - (1 - IoU)^(R * T_w)."""
    ious = [v / 100 for v in FIXTURE_VRU_IOU_PERCENT.values()]
    return sum(1 - (1 - i) ** (rate_fps * window_s) for i in ious) / len(ious)


def test_closed_loop_figures_and_count_match_metrics(small_service, tmp_path):
    before = completed_requests(small_service.url)
    stdout, report = _bench(small_service.url, tmp_path, "--concurrency", "2", "--requests", "8")
    after = completed_requests(small_service.url)
    assert report["sent"] == 8 == after - before
    assert report["server"]["requests"] == 8 and report["server_count_matches"] is True
    assert sum(report["status_counts"].values()) == 8
    ok = report["status_counts"].get("200", 0)
    assert ok >= 1 and len(report["latencies_s"]) == ok
    lat = report["latency_s"]
    assert 0 < lat["p50"] <= lat["p95"] <= lat["p99"] <= lat["max"]
    assert report["throughput_fps"] == pytest.approx(ok / report["wall_s"])
    stages = report["server"]["stages"]
    assert {"queue", "decode", "base", "refiner_step", "total"} <= set(stages)
    assert stages["total"]["observations"] == ok
    for window, value in report["dw_vru_iou"].items():
        assert value == pytest.approx(_dw_vru(report["throughput_fps"], float(window)), rel=1e-9)
    for text in ("p50", "p95", "p99", "throughput", "server counted 8 (matches)", "DW-VRU-IoU", "refiner_step"):
        assert text in stdout, (text, stdout)
    png = (tmp_path / "bench.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000


def test_open_loop_at_a_rate(small_service, tmp_path):
    before = completed_requests(small_service.url)
    stdout, report = _bench(small_service.url, tmp_path, "--rate", "4", "--requests", "4")
    assert report["config"]["mode"] == "open-loop" and report["sent"] == 4
    assert completed_requests(small_service.url) - before == 4
    assert "open-loop" in stdout


def test_paired_comparison_of_two_servers(small_service, start_service, tiny_repository_small_grid, tmp_path):
    """`--reference URL`: the same requests to both servers, one at a time, interleaved: one row per
    pair, each server's own counter rises by exactly the pairs, the ratio is the rows' latencies'."""
    other = start_service(tiny_repository_small_grid, grid_shape=SMALL_GRID, warmup_runs=0)
    before = (completed_requests(small_service.url), completed_requests(other.url))
    cmd = [
        sys.executable,
        "-m",
        "clients.cli",
        "bench",
        "--server",
        small_service.url,
        "--reference",
        other.url,
        "--synthetic",
        "0.05",
        "--requests",
        "4",
        "--steps",
        "1",
        "--out",
        str(tmp_path),
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    report = json.loads((tmp_path / "paired.json").read_text())
    assert report["pairs"] == 4 and [r["first"] for r in report["rows"]] == ["candidate", "reference"] * 2
    ratios = [r["candidate"]["latency_s"] / r["reference"]["latency_s"] for r in report["rows"]]
    assert report["ratio_median"] == pytest.approx(sorted(ratios)[1] / 2 + sorted(ratios)[2] / 2)
    assert (completed_requests(small_service.url), completed_requests(other.url)) == (before[0] + 4, before[1] + 4)
    assert {"base", "refiner", "decode", "encode"} <= set(report["candidate"]["stages_mean_s"])
    machine = report["client_machine"]  # the machine the figures belong to
    assert machine["cpu_count"] == os.cpu_count() and set(machine["cpu_flags"]) <= {
        "avx2",
        "avx512f",
        "avx512_bf16",
        "amx_bf16",
    }
    assert "interleaved pairs" in proc.stdout and "refiner" in proc.stdout
    bad = subprocess.run(
        cmd[:-2] + ["--concurrency", "2", "--out", str(tmp_path)], capture_output=True, text=True, timeout=120
    )
    assert bad.returncode == 2 and "one at a time" in bad.stderr


def test_bench_takes_host_port_as_tritons_tools_do(small_service, tmp_path):
    """``--server 127.0.0.1:PORT`` (no scheme) is the same server as ``http://127.0.0.1:PORT``."""
    before = completed_requests(small_service.url)
    stdout, report = _bench(f"127.0.0.1:{small_service.port}", tmp_path / "hostport", "--requests", "2")
    assert report["sent"] == 2 == completed_requests(small_service.url) - before, stdout
    assert report["server_count_matches"] is True and report["status_counts"] == {"200": 2}
