"""`gssc refine --ray` on a local Ray instance (2 CPUs, 2 actors holding the loaded refiner) writes
predictions byte-identical to the local run with the same options, and its zip passes the
independent validator check."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from support_refine import make_base_predictions, make_dataset, make_tiny_refiner, validator_problems

pytestmark = pytest.mark.slow

REPO_ROOT = Path(__file__).resolve().parents[2]


def _refine(tmp: Path, output: str, *extra: str) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO_ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env["RAY_USAGE_STATS_ENABLED"] = "0"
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
        "12",
        "--model",
        str(tmp / "models" / "s2d2-tiny-test"),
        "--threads",
        "1",
        *extra,
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_ray_run_is_byte_identical_to_the_local_run(tmp_path, mini_root):
    keys = make_dataset(mini_root, tmp_path / "kitti", {"11": 1, "12": 1})
    make_base_predictions(tmp_path / "kitti", tmp_path / "base", keys)
    make_tiny_refiner(tmp_path / "models" / "s2d2-tiny-test")
    local = _refine(tmp_path, "local")
    ray = _refine(tmp_path, "ray", "--ray", "--ray-cpus", "2", "--workers", "2", "--zip", str(tmp_path / "ray.zip"))
    assert local["ok"] and ray["ok"] and ray["refined"] == len(keys)
    for key in keys:
        seq, fid = key.split("/")
        rel = Path("sequences") / seq / "predictions" / f"{fid}.label"
        assert (tmp_path / "ray" / rel).read_bytes() == (tmp_path / "local" / rel).read_bytes(), key
    expected: dict[str, list[str]] = {}
    for key in keys:
        seq, fid = key.split("/")
        expected.setdefault(seq, []).append(fid)
    assert validator_problems(tmp_path / "ray.zip", expected) == []
    # the Ray run's record lets a local run resume it: nothing left to do
    resumed = _refine(tmp_path, "ray", "--resume")
    assert resumed["resumed"] == len(keys) and resumed["refined"] == 0
