"""The official GSSC-S2D2 headline checkpoint layout (../shared/reference/gssc_s2d2_state_dict.md):
our s2d2-full has exactly its 278 keys, in its order, with its shapes, and a file holding exactly those
keys (random values) loads strictly through the official importer."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file

from models.checkpoints import CheckpointError, import_official_refiner
from models.refiner import S2D2Denoiser
from support_official import random_tensors

REFERENCE = Path(__file__).resolve().parents[2].parent / "shared" / "reference" / "gssc_s2d2_state_dict.md"
LINE = re.compile(r"^([A-Za-z0-9_.]+) \[([0-9,]*)\]$")


@pytest.fixture(scope="module")
def official_listing() -> list[tuple[str, tuple[int, ...]]]:
    if not REFERENCE.is_file():
        raise RuntimeError(f"reference listing not found at {REFERENCE} (../shared beside the checkout)")
    entries = []
    for line in REFERENCE.read_text().splitlines():
        m = LINE.match(line.strip())
        if m:
            entries.append((m.group(1), tuple(int(v) for v in m.group(2).split(",") if v)))
    return entries


@pytest.fixture(scope="module")
def official_state(official_listing):
    return random_tensors(dict(official_listing), seed=0)


def test_listing_has_the_published_counts(official_listing):
    assert len(official_listing) == 278
    params = [(n, s) for n, s in official_listing if not re.search(r"running_(mean|var)|num_batches_tracked", n)]
    assert len(params) == 233
    assert sum(torch.Size(s).numel() for _, s in params) == 34_714_724


def test_our_state_dict_is_the_official_layout_in_order(official_listing):
    ours = [(k, tuple(v.shape)) for k, v in S2D2Denoiser("s2d2-full").state_dict().items()]
    assert ours == official_listing


def test_official_safetensors_loads_strictly(tmp_path, official_state):
    directory = tmp_path / "gssc_mf" / "gssc_31k_mf_step40000"
    directory.mkdir(parents=True)
    # safetensors stores keys sorted by name: the importer must match by name, not position
    save_file(dict(sorted(official_state.items())), str(directory / "model_ema.safetensors"))
    (directory / "config.json").write_text(
        json.dumps({"num_classes": 20, "base_channels": 32, "no_bev": False, "ssc_multiscale": False})
    )
    model = import_official_refiner(directory)
    loaded = model.state_dict()
    assert set(loaded) == set(official_state)
    for name, value in official_state.items():
        assert torch.equal(loaded[name], value), name


def test_official_v1_pt_takes_ema_parameters_over_the_model_state(tmp_path, official_state):
    shadow = {
        k: v + 1.0 for k, v in official_state.items() if not re.search(r"running_(mean|var)|num_batches_tracked", k)
    }
    assert len(shadow) == 233
    path = tmp_path / "checkpoint.pt"
    torch.save({"model_state_dict": official_state, "ema_shadow": shadow}, path)
    model = import_official_refiner(path, use_ema=True)
    loaded = model.state_dict()
    assert torch.equal(loaded["enc0.conv1.weight"], shadow["enc0.conv1.weight"])
    assert torch.equal(
        loaded["lidar_encoder.stem_bn.running_mean"], official_state["lidar_encoder.stem_bn.running_mean"]
    )
    plain = import_official_refiner(path, use_ema=False)
    assert torch.equal(plain.state_dict()["enc0.conv1.weight"], official_state["enc0.conv1.weight"])


def test_a_missing_or_reshaped_key_is_named(tmp_path, official_state):
    broken = dict(official_state)
    del broken["dec0.skip.bias"]
    broken["enc0.conv1.weight"] = torch.zeros(32, 32, 3, 3, 1)
    broken["extra.weight"] = torch.zeros(1)
    path = tmp_path / "model.safetensors"
    save_file(broken, str(path))
    with pytest.raises(CheckpointError) as info:
        import_official_refiner(path)
    message = str(info.value)
    assert "dec0.skip.bias" in message and "extra.weight" in message and "enc0.conv1.weight" in message


def test_unsupported_official_variants_are_refused(tmp_path, official_state):
    directory = tmp_path / "nobev"
    directory.mkdir()
    save_file(official_state, str(directory / "model_ema.safetensors"))
    (directory / "config.json").write_text(json.dumps({"no_bev": True}))
    with pytest.raises(CheckpointError, match="no_bev"):
        import_official_refiner(directory)
