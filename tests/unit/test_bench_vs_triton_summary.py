"""deploy/bench_vs_triton.py's summaries on hand-built results: gssc serve's compute is its total less its
own decode, queue and encode; the one-at-a-time summary's median, ratio of medians and bootstrap interval."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "deploy" / "bench_vs_triton.py"


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("bench_vs_triton", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_gssc_compute_is_its_total_less_decode_queue_and_encode(bench):
    params = {"timing_decode_s": 0.01, "timing_queue_s": 0.5, "timing_base_s": 4.0, "timing_refiner_s": 10.0}
    assert bench.pipeline_seconds(params) == pytest.approx(14.0)  # no total: the stages
    params["timing_encode_s"] = 0.02
    params["timing_total_s"] = 14.73  # 0.2 s of pipeline work between the stages
    assert bench.pipeline_seconds(params) == pytest.approx(14.2)


def test_the_one_at_a_time_summary(bench):
    pairs = []
    for i, (g, t) in enumerate([(10.0, 10.0), (11.0, 10.0), (9.0, 10.0), (12.0, 10.0), (10.5, 10.0)]):
        timings = {"timing_decode_s": 0.0, "timing_queue_s": 0.0, "timing_encode_s": 0.0, "timing_total_s": g - 0.1}
        pairs.append(
            {
                "sweep": str(i),
                "gssc": {"latency_s": g, "compute_s": 0.0, "overhead_s": 0.0, "timings_s": timings},
                "triton": {"latency_s": t, "compute_s": t - 0.02, "overhead_s": 0.02},
                "ratio": g / t,
            }
        )
    s = bench.summarize_pairs(pairs, resamples=2000)
    assert s["ratio_median"] == pytest.approx(1.05)  # of 1.0, 1.1, 0.9, 1.2, 1.05
    assert s["median_latency_ratio"] == pytest.approx(10.5 / 10.0)
    lo, hi = s["ratio_median_bootstrap_95"]
    assert 0.9 <= lo <= s["ratio_median"] <= hi <= 1.2
    assert s["gssc"]["overhead_median_s"] == pytest.approx(0.1)  # recomputed from the recorded timings
    assert s["triton"]["overhead_median_s"] == pytest.approx(0.02)
    assert s["compute_ratio_median"] == pytest.approx(10.4 / 9.98)
