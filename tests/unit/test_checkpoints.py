"""Model cards and checkpoints: round trip, sha256 verified before loading, EMA preferred, strict keys
with named errors, ONNX export of one step."""

from __future__ import annotations

import json

import pytest
import torch

from models.checkpoints import (
    CheckpointError,
    ModelCard,
    load_checkpoint,
    load_state_strict,
    save_checkpoint,
    sha256_file,
)
from models.refiner import S2D2Denoiser
from models.schedulers import DiffusionSchedule


def card(**overrides) -> ModelCard:
    fields = dict(
        name="tiny-test",
        kind="refiner",
        architecture="s2d2",
        config={"preset": "s2d2-tiny"},
        grid=(32, 32, 16),
        class_names=[f"c{i}" for i in range(20)],
        schedule=DiffusionSchedule().to_dict(),
        metrics={},
        notes="random weights for tests; never validated",
    )
    fields.update(overrides)
    return ModelCard(**fields)


@pytest.fixture()
def saved(tmp_path):
    torch.manual_seed(0)
    model = S2D2Denoiser("s2d2-tiny")
    ema = {k: (v + 0.5 if v.is_floating_point() else v.clone()) for k, v in model.state_dict().items()}
    save_checkpoint(tmp_path, model, card(), ema_state_dict=ema)
    return tmp_path, model, ema


def test_round_trip_prefers_ema_and_records_hashes(saved):
    directory, model, ema = saved
    written = json.loads((directory / "config.json").read_text())
    assert set(written["files"]) == {"model.safetensors", "model_ema.safetensors"}
    for name, digest in written["files"].items():
        assert digest == sha256_file(directory / name)
    assert written["parameter_count"] == sum(p.numel() for p in model.parameters())
    loaded, loaded_card = load_checkpoint(directory)
    assert loaded_card.name == "tiny-test" and loaded_card.grid == (32, 32, 16)
    assert not loaded.training
    for k, v in loaded.state_dict().items():
        assert torch.equal(v, ema[k]), k
    plain, _ = load_checkpoint(directory, use_ema=False)
    for k, v in plain.state_dict().items():
        assert torch.equal(v, model.state_dict()[k]), k
    assert DiffusionSchedule.from_dict(loaded_card.schedule).num_timesteps == 100


def test_a_changed_byte_is_caught_before_loading(saved):
    directory, _, _ = saved
    path = directory / "model_ema.safetensors"
    data = bytearray(path.read_bytes())
    data[-1] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="sha256 mismatch"):
        load_checkpoint(directory)


def test_missing_files_and_bad_cards_are_named(saved, tmp_path_factory):
    directory, _, _ = saved
    (directory / "model.safetensors").unlink()
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(directory)
    empty = tmp_path_factory.mktemp("empty")
    with pytest.raises(CheckpointError, match="no model card"):
        load_checkpoint(empty)
    with pytest.raises(CheckpointError, match="kind"):
        card(kind="detector")
    bad = tmp_path_factory.mktemp("bad")
    (bad / "config.json").write_text(json.dumps({**card().to_dict(), "colour": "red"}))
    with pytest.raises(CheckpointError, match="colour"):
        load_checkpoint(bad)


def test_unknown_architecture_is_named(tmp_path):
    model = S2D2Denoiser("s2d2-tiny")
    save_checkpoint(tmp_path, model, card(architecture="no-such-net"))
    with pytest.raises(KeyError, match="no-such-net"):
        load_checkpoint(tmp_path)


def test_strict_loading_names_missing_unexpected_and_reshaped_keys():
    model = S2D2Denoiser("s2d2-tiny")
    state = dict(model.state_dict())
    state.pop("out_conv.2.bias")
    state["bogus.weight"] = torch.zeros(1)
    state["enc0.conv1.weight"] = torch.zeros(1, 1, 1, 1, 1)
    with pytest.raises(CheckpointError) as info:
        load_state_strict(model, state, "test")
    text = str(info.value)
    assert "out_conv.2.bias" in text and "bogus.weight" in text and "enc0.conv1.weight" in text


def test_ema_state_with_other_keys_is_refused(tmp_path):
    model = S2D2Denoiser("s2d2-tiny")
    ema = dict(model.state_dict())
    ema.pop("out_conv.2.bias")
    with pytest.raises(CheckpointError, match="EMA state keys"):
        save_checkpoint(tmp_path, model, card(), ema_state_dict=ema)


def test_describe_with_weights_shows_the_verified_card(saved, capsys):
    from clients.cli import main

    directory, model, _ = saved
    assert main(["describe", "--weights", str(directory), "--json", "--grid", "32x32x16"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["model_card"]["files_verified"] is True
    assert report["model_card"]["name"] == "tiny-test"
    assert report["parameters"] == sum(p.numel() for p in model.parameters())
    assert report["flops_at_grid"]["grid"] == [32, 32, 16]
