"""One error type for every load failure of every model kind (docs/bases.md, "One error type"): a truncated, random or
header-flipped file, a pickle refused by ``weights_only`` (its payload never runs), a missing, extra,
misshaped or wrongly typed key and an unreadable ``config.json`` are each one ``CheckpointError`` line
naming the file; the ``module.`` prefix rule is the same for the refiner and the bases; the CLI exits 2
with that line and no traceback."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from clients.cli import main as cli_main
from models.bases import LMSCNet
from models.checkpoints import (
    CheckpointError,
    ModelCard,
    load_checkpoint,
    save_checkpoint,
    sha256_file,
)
from models.refiner import RefinerConfig, S2D2Denoiser
from models.schedulers import DiffusionSchedule

REPO_ROOT = Path(__file__).resolve().parents[2]
# a small official configuration (the official loader reads base_channels from config.json)
OFFICIAL_CONFIG = {"num_classes": 20, "base_channels": 8, "no_bev": False, "ssc_multiscale": False}
KINDS = ("project", "official-run", "official-pt", "lmscnet")


def random_state(module: torch.nn.Module, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {
        k: (torch.randn(v.shape, generator=g) * 0.02 if v.is_floating_point() else v.clone())
        for k, v in module.state_dict().items()
    }


def parameter_names(module: torch.nn.Module) -> set[str]:
    return {n for n, _ in module.named_parameters()}


class Release:
    """One model kind written as it is read: ``write(state)`` puts ``state`` in the kind's container."""

    def __init__(self, kind: str, root: Path):
        self.kind, self.root = kind, root
        root.mkdir(parents=True, exist_ok=True)
        if kind == "lmscnet":
            self.module = LMSCNet(single_scale=False)
        elif kind == "project":
            self.module = S2D2Denoiser("s2d2-tiny")
        else:
            self.module = S2D2Denoiser(RefinerConfig(base_channels=8))
        self.state = random_state(self.module)
        self.weights = {
            "project": root / "model.safetensors",
            "official-run": root / "model_ema.safetensors",
            "official-pt": root / "checkpoint_v1.0.0.pt",
            "lmscnet": root / "LMSCNet.pth",
        }[kind]
        self.config = root / "config.json"
        self.write(self.state)

    def write(self, state: dict) -> None:
        if self.kind == "project":
            card = ModelCard(
                name="tiny",
                kind="refiner",
                architecture="s2d2",
                config={"preset": "s2d2-tiny"},
                grid=(32, 32, 16),
                schedule=DiffusionSchedule().to_dict(),
            )
            save_checkpoint(self.root, self.module, card)
            save_file(state, str(self.weights))
            self.rehash()
        elif self.kind == "official-run":
            save_file(state, str(self.weights))
            self.config.write_text(json.dumps(OFFICIAL_CONFIG))
        elif self.kind == "official-pt":
            params = parameter_names(self.module)
            torch.save(
                {"model_state_dict": state, "ema_shadow": {k: v for k, v in state.items() if k in params}}, self.weights
            )
            self.config.write_text(json.dumps(OFFICIAL_CONFIG))
        else:
            torch.save({"model": state, "epoch": 80}, self.weights)

    def rehash(self) -> None:
        """The project card's hashes of the files as they are now (so the reader itself is exercised)."""
        if self.kind == "project":
            data = json.loads(self.config.read_text())
            data["files"] = {name: sha256_file(self.root / name) for name in data["files"]}
            self.config.write_text(json.dumps(data))

    def load(self):
        return load_checkpoint(self.root)


def check_one_line(exc: CheckpointError, path: Path) -> str:
    message = str(exc)
    assert "\n" not in message, message
    assert str(path) in message, message
    return message


@pytest.fixture(params=KINDS)
def release(request, tmp_path):
    return Release(request.param, tmp_path / request.param)


def test_a_release_of_each_kind_loads(release):
    module, card = release.load()
    for k, v in module.state_dict().items():
        assert torch.equal(v, release.state[k]), k
    assert card.kind == ("base" if release.kind == "lmscnet" else "refiner")


def corrupt(path: Path, how: str) -> None:
    data = bytearray(path.read_bytes())
    if how == "truncated":
        data = data[: len(data) // 2]
    elif how == "random":
        data = bytearray(np.random.default_rng(0).integers(0, 256, len(data), dtype=np.uint8).tobytes())
    elif how == "flipped-header":
        # safetensors: byte 8 opens the JSON header; a torch zip: byte 0 opens the local file header
        data[8 if path.suffix == ".safetensors" else 0] ^= 0xFF
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("how", ["truncated", "random", "flipped-header"])
def test_a_damaged_file_is_one_line_naming_it(release, how):
    corrupt(release.weights, how)
    release.rehash()
    with pytest.raises(CheckpointError) as info:
        release.load()
    check_one_line(info.value, release.weights)


class Payload:
    """A pickle whose loading would create ``marker`` (the malicious .pt of the issue)."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def write_malicious(path: Path, marker: Path) -> None:
    torch.save({"model": Payload(marker), "model_state_dict": Payload(marker)}, path)


def test_the_malicious_pickle_is_live(tmp_path):
    """The payload used below does run when unpickled without weights_only (so its absence there is
    the loader's doing)."""
    marker = tmp_path / "ran"
    write_malicious(tmp_path / "evil.pt", marker)
    torch.load(tmp_path / "evil.pt", weights_only=False)
    assert marker.exists()


def test_a_malicious_pickle_is_refused_and_never_runs(release, tmp_path):
    marker = tmp_path / "payload-ran"
    write_malicious(release.weights, marker)
    release.rehash()
    with pytest.raises(CheckpointError) as info:
        release.load()
    message = check_one_line(info.value, release.weights)
    assert not marker.exists()
    if release.weights.suffix != ".safetensors":
        assert "weights-only" in message and "system" in message


@pytest.mark.parametrize("change", ["missing", "extra", "shape", "dtype"])
def test_a_mismatched_state_dict_names_the_key(release, change):
    state = dict(release.state)
    key = sorted(k for k in parameter_names(release.module) if k.endswith("weight"))[0]
    if change == "missing":
        del state[key]
    elif change == "extra":
        state["unexpected.weight"] = torch.zeros(3)
        key = "unexpected.weight"
    elif change == "shape":
        state[key] = torch.zeros(*state[key].shape, 2)
    else:
        state[key] = state[key].double()
    release.write(state)
    with pytest.raises(CheckpointError) as info:
        release.load()
    message = check_one_line(info.value, release.weights) if release.kind != "lmscnet" else str(info.value)
    assert key in message
    assert {
        "missing": "missing keys",
        "extra": "unexpected keys",
        "shape": "shape mismatches",
        "dtype": "dtype mismatches",
    }[change] in message
    if release.kind == "lmscnet":
        assert "LMSCNet" in message and "\n" not in message


@pytest.mark.parametrize("kind", ["project", "official-run", "official-pt"])  # LMSCNet ships no config.json
@pytest.mark.parametrize("text", ["{not json", "[1, 2]", json.dumps({**OFFICIAL_CONFIG, "base_channels": "wide"})])
def test_an_unreadable_config_json_is_named(tmp_path, kind, text):
    release = Release(kind, tmp_path / kind)
    release.config.write_text(text)
    with pytest.raises(CheckpointError) as info:
        release.load()
    check_one_line(info.value, release.config)


@pytest.mark.parametrize("prefix", ["module.", "_orig_mod.", "module._orig_mod."])
def test_the_module_prefix_rule_is_the_same_for_every_model(release, prefix):
    release.write({prefix + k: v for k, v in release.state.items()})
    module, _ = release.load()
    for k, v in module.state_dict().items():
        assert torch.equal(v, release.state[k]), k


def test_colliding_keys_after_stripping_are_an_error(tmp_path):
    release = Release("lmscnet", tmp_path / "l")
    key = next(iter(release.state))
    release.write({**release.state, "module." + key: release.state[key]})
    with pytest.raises(CheckpointError, match="collide"):
        release.load()


def test_describe_exits_2_with_the_one_line(tmp_path, capsys):
    release = Release("official-run", tmp_path / "run")
    corrupt(release.weights, "truncated")
    assert cli_main(["describe", "--weights", str(release.root), "--no-flops"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("gssc describe: ") and str(release.weights) in err[0], err


def run_cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT), "OMP_NUM_THREADS": "1"}
    return subprocess.run(
        [sys.executable, "-m", "clients.cli", *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=300
    )


def test_every_command_exits_2_with_one_line_and_no_traceback(tmp_path, mini_root):
    from tests.support_refine import make_base_predictions, make_dataset

    marker = tmp_path / "payload-ran"
    evil = tmp_path / "evil"
    evil.mkdir()
    write_malicious(evil / "checkpoint.pt", marker)
    dataset, base = tmp_path / "kitti", tmp_path / "base"
    keys = make_dataset(mini_root, dataset, {"08": 1})
    make_base_predictions(dataset, base, keys)
    commands = {
        "describe": ["describe", "--weights", str(evil), "--no-flops"],
        "refine": [
            "refine",
            "--dataset",
            str(dataset),
            "--base-predictions",
            str(base),
            "--output",
            str(tmp_path / "out"),
            "--sequences",
            "08",
            "--model",
            str(evil),
            "--execution-path",
            "eager",
        ],
        "profile": ["profile", "--weights", str(evil), "--paths", "eager", "--no-peaks", "--repeats", "1"],
        "heldout": ["heldout", "--scenes", "1", "--seed", "7", "--base", str(evil), "--refiner", str(evil)],
    }
    for name, args in commands.items():
        result = run_cli(*args, cwd=tmp_path)
        assert result.returncode == 2, (name, result.stderr[-2000:])
        assert "Traceback" not in result.stderr, (name, result.stderr[-2000:])
        lines = [ln for ln in result.stderr.splitlines() if str(evil / "checkpoint.pt") in ln]
        assert len(lines) == 1, (name, result.stderr[-2000:])
        assert lines[0].startswith(f"gssc {name}: ") and "weights-only" in lines[0], (name, lines)
    assert not marker.exists()


def test_the_service_fails_start_up_with_the_same_line(tmp_path):
    from service.settings import ServiceSettings
    from support_service import SMALL_GRID, build_tiny_repository, load_failure

    repository = build_tiny_repository(tmp_path / "repo", SMALL_GRID)
    broken = Release("official-run", repository / "official-s2d2")
    corrupt(broken.weights, "flipped-header")
    with pytest.raises(CheckpointError) as info:
        load_checkpoint(broken.root)
    line = check_one_line(info.value, broken.weights)
    error = load_failure(ServiceSettings(model_repository=repository, grid_shape=SMALL_GRID, warmup_runs=0))
    assert error == f"the model repository failed to load: CheckpointError: {line}"


LFS_POINTER = (
    "version https://git-lfs.github.com/spec/v1\n"
    "oid sha256:4d7a214614ab2935c943f9e0ff69d22eadbb8f32b1258daaa5e2ca24d17e2393\n"
    "size 8388608\n"
)


@pytest.mark.parametrize("kind", KINDS)
def test_a_git_lfs_pointer_in_place_of_the_weights_is_named(tmp_path, capsys, kind):
    """A clone without git-lfs holds a small text pointer where the weights should be: `gssc describe`
    says so and what to run, instead of the container's "header too large" or a bare sha256 mismatch."""
    release = Release(kind, tmp_path / kind)
    release.weights.write_text(LFS_POINTER)
    assert cli_main(["describe", "--weights", str(release.root), "--no-flops"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(release.weights) in err[0], err
    assert "is a Git LFS pointer" in err[0] and "8388608 bytes" in err[0] and "git lfs pull" in err[0]


# the SemanticKITTI train-id classes, as semantic-kitti-api's config/semantic-kitti.yaml names them
# (learning_map_inv order; class 0 is "unlabeled" there, the empty space of the completion task here)
SEMANTIC_KITTI_CLASSES = [
    "car", "bicycle", "motorcycle", "truck", "other-vehicle", "person", "bicyclist", "motorcyclist", "road",
    "parking", "sidewalk", "other-ground", "building", "fence", "vegetation", "trunk", "terrain", "pole",
    "traffic-sign",
]  # fmt: skip


@pytest.mark.parametrize("kind", ["official-run", "official-pt", "lmscnet"])
def test_an_official_checkpoint_names_its_classes(tmp_path, capsys, kind):
    """Official releases carry no class names; their card names the 20 SemanticKITTI classes, as
    `gssc describe` shows and `gssc import official` keeps."""
    release = Release(kind, tmp_path / kind)
    assert cli_main(["describe", "--weights", str(release.root), "--json", "--no-flops"]) == 0
    names = json.loads(capsys.readouterr().out)["model_card"]["class_names"]
    assert len(names) == 20 and names[1:] == SEMANTIC_KITTI_CLASSES
    assert cli_main(["import", "official", str(release.root), "--out", str(tmp_path / "imported")]) == 0
    assert ModelCard.read(tmp_path / "imported").class_names == names
