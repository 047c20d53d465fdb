"""`gssc refine` as a real process on a small dataset in the SemanticKITTI layout (real sweeps, the
real pipeline, a tiny refiner with random weights at the full grid): killed part-way with SIGKILL and
resumed, its output equals an uninterrupted run byte for byte, and its zip passes an independent
check of the validator's rules (support_refine.validator_problems) and fails it with a frame missing."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import pytest

from support_refine import make_base_predictions, make_dataset, make_tiny_refiner, validator_problems

pytestmark = pytest.mark.slow

REPO_ROOT = Path(__file__).resolve().parents[2]
LAYOUT = {"11": 1, "12": 1}


def refine_cmd(tmp: Path, output: str, *extra: str) -> list[str]:
    return [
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
        *extra,
    ]


def run_env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO_ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def predictions(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted((root / "sequences").rglob("*.label"))}


@pytest.fixture(scope="module")
def job(tmp_path_factory, mini_root):
    tmp = tmp_path_factory.mktemp("refine")
    keys = make_dataset(mini_root, tmp / "kitti", LAYOUT)
    make_base_predictions(tmp / "kitti", tmp / "base", keys)
    make_tiny_refiner(tmp / "models" / "s2d2-tiny-test")
    proc = subprocess.run(
        refine_cmd(tmp, "reference", "--zip", str(tmp / "reference.zip")),
        capture_output=True,
        text=True,
        env=run_env(),
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return tmp, keys


def test_killed_and_resumed_equals_uninterrupted(job):
    tmp, keys = job
    done_log = tmp / "killed" / ".gssc-refine" / "done.jsonl"
    proc = subprocess.Popen(
        refine_cmd(tmp, "killed", "--zip", str(tmp / "killed.zip")),
        env=run_env(),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and proc.poll() is None:
            if done_log.is_file() and done_log.read_text().strip():
                break  # the first frame is recorded: kill in the middle of the second
            time.sleep(0.05)
        assert proc.poll() is None, "the run finished before it could be killed"
        proc.send_signal(signal.SIGKILL)
        assert proc.wait(30) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()
    recorded = [json.loads(line)["frame"] for line in done_log.read_text().splitlines() if line.strip()]
    assert 1 <= len(recorded) < len(keys)
    assert not (tmp / "killed.zip").exists()
    for path in (tmp / "killed" / "sequences").rglob("*.label"):  # never a truncated final file
        assert path.stat().st_size == 4_194_304

    resumed = subprocess.run(
        refine_cmd(tmp, "killed", "--resume", "--zip", str(tmp / "killed.zip")),
        capture_output=True,
        text=True,
        env=run_env(),
        timeout=600,
    )
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    summary = json.loads(resumed.stdout.strip().splitlines()[-1])
    assert summary["resumed"] == len(recorded) and summary["refined"] == len(keys) - len(recorded)
    assert predictions(tmp / "killed") == predictions(tmp / "reference")
    assert not list((tmp / "killed").rglob("*.tmp"))
    assert (tmp / "killed.zip").read_bytes() == (tmp / "reference.zip").read_bytes()


def test_zip_passes_the_validator_rules_and_fails_with_a_frame_missing(job, tmp_path):
    tmp, keys = job
    expected: dict[str, list[str]] = {}
    for key in keys:
        seq, fid = key.split("/")
        expected.setdefault(seq, []).append(fid)
    assert validator_problems(tmp / "reference.zip", expected) == []
    with zipfile.ZipFile(tmp / "reference.zip") as zf:
        for key in keys:
            seq, fid = key.split("/")
            assert (
                zf.read(f"sequences/{seq}/predictions/{fid}.label")
                == (tmp / "reference" / "sequences" / seq / "predictions" / f"{fid}.label").read_bytes()
            )
    dropped = f"sequences/{keys[-1].split('/')[0]}/predictions/{keys[-1].split('/')[1]}.label"
    broken = tmp_path / "missing-one.zip"
    with zipfile.ZipFile(tmp / "reference.zip") as src, zipfile.ZipFile(broken, "w") as dst:
        for info in src.infolist():
            if info.filename != dropped:
                dst.writestr(info, src.read(info))
    assert validator_problems(broken, expected) == [f"missing {dropped}"]


def test_a_frame_that_keeps_failing_is_reported_with_a_non_zero_exit(job):
    tmp, keys = job
    seq, fid = keys[-1].split("/")
    bad = tmp / "bad-base"
    make_base_predictions(tmp / "kitti", bad, keys)
    (bad / "sequences" / seq / "predictions" / f"{fid}.label").write_bytes(b"\x01\x00" * 2_097_152)  # raw 1 = outlier
    cmd = refine_cmd(tmp, "failing", "--retries", "1", "--zip", str(tmp / "failing.zip"))
    cmd[cmd.index("--base-predictions") + 1] = str(bad)
    cmd[cmd.index("--sequences") + 1 : cmd.index("--sequences") + 3] = [seq]  # only the failing frame's sequence
    proc = subprocess.run(cmd, capture_output=True, text=True, env=run_env(), timeout=600)
    assert proc.returncode == 1
    assert f"{keys[-1]}:" in proc.stderr and "FAILED" in proc.stderr and "map to no class" in proc.stderr
    assert not (tmp / "failing.zip").exists()
    assert not (tmp / "failing" / "sequences" / seq / "predictions" / f"{fid}.label").exists()
