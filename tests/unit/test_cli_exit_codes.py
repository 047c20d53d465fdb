"""The exit codes of every `gssc` sub-command: 0 the job succeeded, 1 the job ran and failed, 2 bad usage
or bad input. A usage or input error is one stderr line ``gssc <command>: <message>`` and no traceback
(the sub-command raises ``clients.errors.UsageError``; ``clients.cli.main`` prints it)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import yaml

from clients.cli import main
from clients.errors import UsageError

LOG_LINE = re.compile(r"^\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d+ (DEBUG|INFO|WARNING) ")  # logging.basicConfig's format


def stderr_lines(capsys) -> list[str]:
    """The non-empty stderr lines of the last call, log records left out."""
    return [ln for ln in capsys.readouterr().err.splitlines() if ln.strip() and not LOG_LINE.match(ln)]


# (command as printed, argv with {tmp} for the test's folder, a fragment of the message)
USAGE_ERRORS = [
    ("synth", ["synth", "--scenes", "0", "--seed", "1", "--out", "{tmp}/synth"], "--scenes must be at least 1"),
    ("synth", ["synth", "--scenes", "1", "--seed", "-1", "--out", "{tmp}/synth"], "non-negative"),
    ("synth-pools", ["synth-pools", "--pools", "{tmp}/no-pools.yaml"], "no such file"),
    ("synth-pools", ["synth-pools", "--only", "no-such-pool", "--verify"], "unknown pools ['no-such-pool']"),
    ("synth-realism", ["synth-realism", "--real", "{tmp}/no-real"], "real data root not found"),
    ("heldout", ["heldout", "--scenes", "0", "--seed", "1"], "--scenes must be >= 1"),
    ("heldout", ["heldout", "--scenes", "2", "--seed", "1", "--subset", "3"], "--subset must lie in 0..--scenes"),
    ("heldout", ["heldout", "--scenes", "1", "--seed", "1", "--workers", "0"], "--workers must be >= 1"),
    ("heldout", ["heldout", "--scenes", "1", "--seed", "1", "--prepare-only"], "--prepare-only needs --cache"),
    ("heldout", ["heldout", "--scenes", "1", "--seed", "1", "--base", "no-such-base"], "unknown model 'no-such-base'"),
    ("dump-base", ["dump-base", "--root", "{tmp}", "--first", "-1", "--out", "{tmp}/dump"], "--first must be >= 0"),
    ("fit-bands", ["fit-bands", "--root", "{tmp}/no-root", "--out", "{tmp}/bands.json"], "no-root/sequences"),
    ("realscans", ["realscans", "--real", "{tmp}/no-real"], "real data root not found"),
    ("train", ["train", "base", "--config", "{tmp}/no-config.yaml"], "no-config.yaml does not exist"),
    (
        "eval",
        ["eval", "-d", "{tmp}", "--sc-tiers", "{tmp}/no-tiers.yaml", "--output", "{tmp}"],
        "SC-mIoU tier file not found",
    ),
    ("dwiou", ["dwiou", "--iou", "150", "0", "0", "--rate", "2"], "percent in [0, 100]"),
    ("profile", ["profile", "--repeats", "0"], "--repeats must be >= 1"),
    ("profile", ["profile", "--grid", "60x64x16"], "every axis must be divisible by 16"),
    ("describe", ["describe", "no-such-model"], "unknown model 'no-such-model'"),
    (
        "export",
        ["export", "triton", "--model", "{tmp}", "--out", "{tmp}/triton", "--max-batch-size", "0"],
        "--max-batch-size must be >= 1",
    ),
    ("export", ["export", "triton", "--step", "--out", "{tmp}/triton"], "--step needs --model"),
    (
        "export",
        ["export", "triton", "--pipeline", "--out", "{tmp}/triton", "--model", "no-such-refiner"],
        "unknown model 'no-such-refiner'",
    ),
    ("render", ["render", "--out", "{tmp}/render", "--base", "{tmp}/no-base.label"], "no-base.label"),
    (
        "refine",
        [
            "refine",
            "--dataset",
            "{tmp}/kitti",
            "--base-predictions",
            "{tmp}/kitti",
            "--output",
            "{tmp}/out",
            "--sequences",
            "08",
        ],
        "no frames (voxels/*.bin)",
    ),
    ("bench", ["bench", "--server", "http://127.0.0.1:9", "--requests", "0"], "--requests must be >= 1"),
    (
        "bench",
        ["bench", "--server", "http://127.0.0.1:9", "--reference", "http://127.0.0.1:9", "--concurrency", "2"],
        "one at a time",
    ),
    ("serve", ["serve", "--config", "{tmp}/no-settings.yaml"], "no-settings.yaml does not exist"),
    ("import", ["import", "official", "{tmp}/no-checkpoint.pt", "--out", "{tmp}/imported"], "no-checkpoint.pt"),
]


@pytest.mark.parametrize(
    "command,argv,fragment", USAGE_ERRORS, ids=[f"{c}-{i}" for i, (c, _, _) in enumerate(USAGE_ERRORS)]
)
def test_bad_input_exits_2_with_one_line(command, argv, fragment, tmp_path, capsys):
    (tmp_path / "kitti" / "sequences" / "08" / "voxels").mkdir(parents=True)  # a dataset without sweeps
    rc = main([a.replace("{tmp}", str(tmp_path)) for a in argv])
    lines = stderr_lines(capsys)
    assert rc == 2, lines
    assert len(lines) == 1 and lines[0].startswith(f"gssc {command}: "), lines
    assert fragment in lines[0], lines
    assert not any("Traceback" in ln for ln in lines)


def test_a_missing_input_listed_on_several_lines_still_starts_with_the_command(tmp_path, capsys):
    # every missing file is listed, one per line, under the one `gssc <command>:` line
    assert main(["eval", "-d", str(tmp_path / "no-dataset"), "--output", str(tmp_path)]) == 2
    lines = stderr_lines(capsys)
    assert lines[0].startswith("gssc eval: ") and "missing sequence voxel directories" in lines[0], lines
    assert lines[1:] == [f"  {tmp_path / 'no-dataset' / 'sequences' / '08' / 'voxels'}"], lines


@pytest.fixture
def tiny_refiner(tmp_path) -> Path:
    """A project checkpoint directory holding an s2d2-tiny refiner (random weights)."""
    from models.checkpoints import ModelCard, save_checkpoint
    from models.refiner import S2D2Denoiser
    from models.schedulers import DiffusionSchedule

    card = ModelCard(
        name="tiny",
        kind="refiner",
        architecture="s2d2",
        config={"preset": "s2d2-tiny"},
        grid=(32, 32, 16),
        schedule=DiffusionSchedule().to_dict(),
    )
    save_checkpoint(tmp_path / "tiny", S2D2Denoiser("s2d2-tiny"), card)
    return tmp_path / "tiny"


def test_a_model_of_the_wrong_kind_exits_2(tiny_refiner, tmp_path, capsys):
    from models.semkitti import write_bits

    assert main(["gate-base", "--weights", str(tiny_refiner)]) == 2
    lines = stderr_lines(capsys)
    assert lines == [f"gssc gate-base: {tiny_refiner} holds a refiner, not a base"], lines

    root = tmp_path / "kitti"
    (root / "sequences" / "00" / "voxels").mkdir(parents=True)
    write_bits(root / "sequences" / "00" / "voxels" / "000000.bin", np.zeros((256, 256, 32), bool))
    assert (
        main(
            [
                "dump-base",
                "--model",
                str(tiny_refiner),
                "--root",
                str(root),
                "--sequences",
                "00",
                "--out",
                str(tmp_path / "dump"),
            ]
        )
        == 2
    )
    lines = stderr_lines(capsys)
    assert lines == [f"gssc dump-base: {tiny_refiner} holds a 'refiner' model, not a base"], lines
    assert not (tmp_path / "dump").exists()


def test_argparse_errors_exit_2_too(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["synth", "--scenes", "many", "--seed", "1", "--out", str(tmp_path)])
    assert exc.value.code == 2
    assert "invalid int value: 'many'" in capsys.readouterr().err


def _pools_file(tmp_path: Path, sha256: str) -> Path:
    """A pools file naming one one-scene pool under ``tmp_path/pool`` whose frame files exist (their
    bytes are arbitrary: ``--verify`` only hashes them)."""
    from models.synthesis.pairs import GENERATOR_VERSION
    from models.synthesis.writer import FILE_KINDS, frame_for

    pool = tmp_path / "pool"
    frame = frame_for(pool, "valid", 0)
    for kind in FILE_KINDS:
        path = getattr(frame, kind)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(kind.encode())
    spec = {
        "generator": GENERATOR_VERSION,
        "pools": {"p": {"out": str(pool), "seed": 0, "scenes": 1, "split_name": "valid", "sha256": sha256}},
    }
    path = tmp_path / "pools.yaml"
    path.write_text(yaml.safe_dump(spec))
    return path


def test_a_check_that_finds_a_mismatch_exits_1(tmp_path, capsys):
    from models.synthesis.writer import pool_digest

    pools = _pools_file(tmp_path, "0" * 64)
    assert main(["synth-pools", "--pools", str(pools), "--verify"]) == 1
    assert "MISMATCH" in capsys.readouterr().out
    pools = _pools_file(tmp_path, pool_digest(tmp_path / "pool", "valid", 1))
    assert main(["synth-pools", "--pools", str(pools), "--verify"]) == 0
    assert "ok" in capsys.readouterr().out
    (tmp_path / "pool" / "sequences" / "08" / "voxels" / "000000.bin").unlink()  # a pool never generated in full
    assert main(["synth-pools", "--pools", str(pools), "--verify"]) == 2
    lines = stderr_lines(capsys)
    assert len(lines) == 1 and lines[0].startswith("gssc synth-pools: ") and "incomplete" in lines[0], lines


@pytest.mark.parametrize("failure,code", [("timeout", 1), ("http-503", 1), ("http-401", 2)])
def test_bench_a_failing_server_exits_1_a_refused_request_2(failure, code, monkeypatch, tmp_path, capsys):
    from clients.client import GSSCClient, GSSCError

    def wait_ready(self, timeout_s: float = 120.0, poll_s: float = 0.25) -> None:
        if failure == "timeout":
            raise TimeoutError(f"{self.url} not ready after {timeout_s:.0f} s")
        raise GSSCError(int(failure.split("-")[1]), "refused", self.url)

    monkeypatch.setattr(GSSCClient, "wait_ready", wait_ready)
    assert main(["bench", "--server", "http://127.0.0.1:9", "--requests", "1", "--out", str(tmp_path / "b")]) == code
    lines = stderr_lines(capsys)
    assert len(lines) == 1 and lines[0].startswith("gssc bench: "), lines
    assert ("not ready" if failure == "timeout" else f"HTTP {failure.split('-')[1]}") in lines[0], lines
    assert not (tmp_path / "b").exists()


def test_usage_error_is_the_one_exception_main_turns_into_exit_2(monkeypatch, capsys):
    import clients.commands.dwiou as dwiou

    def boom(args):
        raise UsageError("a message")

    monkeypatch.setattr(dwiou, "run", boom)
    # the parser stores `func` when it is built, so build it after patching
    assert main(["dwiou", "--iou", "1", "1", "1", "--rate", "1"]) == 2
    assert stderr_lines(capsys) == ["gssc dwiou: a message"]

    def other(args):
        raise RuntimeError("not a usage error")

    monkeypatch.setattr(dwiou, "run", other)
    with pytest.raises(RuntimeError, match="not a usage error"):
        main(["dwiou", "--iou", "1", "1", "1", "--rate", "1"])
