"""LMSCNet / LMSCNet-SS: official parameter counts, official key layout, importer, axis order."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from models.bases import BASES, CheckpointError, LMSCNet, get_base, import_official
from models.bases.reference import read_layout
from models.registry import ARCHITECTURES
from models.semkitti import read_bits


@pytest.fixture(scope="module")
def lmscnet_layout(real_data):
    layout, complete = read_layout(real_data.parents[1] / "reference" / "lmscnet_state_dict.txt")
    assert complete
    return layout


def _random_state(layout: dict, skip_prefixes=()) -> dict:
    g = torch.Generator().manual_seed(0)
    state = {}
    for key, shape in layout.items():
        if key.startswith(tuple(skip_prefixes)):
            continue
        if key.endswith("num_batches_tracked"):
            state[key] = torch.tensor(7)
        elif key.endswith("running_var"):
            state[key] = torch.rand(shape, generator=g) + 0.5
        else:
            state[key] = torch.randn(shape, generator=g)
    return state


SS_DROPPED = ("seg_head_1_8.", "seg_head_1_4.", "seg_head_1_2.")


def test_parameter_counts_are_the_published_ones():
    # docs/method.md, "Bases": 393,128 (LMSCNet) and 348,044 (LMSCNet-SS)
    assert get_base("lmscnet").parameter_count() == 393_128
    assert get_base("lmscnet-ss").parameter_count() == 348_044
    assert BASES.get("lmscnet").official_parameter_count == 393_128
    assert ARCHITECTURES.get("lmscnet-ss")({}).parameter_count() == 348_044


def test_state_dict_layout_equals_the_official_listing(lmscnet_layout):
    own = {k: tuple(v.shape) for k, v in get_base("lmscnet").state_dict().items()}
    assert own == lmscnet_layout
    ss = {k: tuple(v.shape) for k, v in get_base("lmscnet-ss").state_dict().items()}
    assert ss == {k: s for k, s in lmscnet_layout.items() if not k.startswith(SS_DROPPED)}
    assert len(ss) == 80  # the listing's own count for LMSCNet-SS


@pytest.mark.parametrize("name", ["lmscnet", "lmscnet-ss"])
def test_official_checkpoint_imports_strictly(tmp_path, lmscnet_layout, name):
    state = _random_state(lmscnet_layout, SS_DROPPED if name == "lmscnet-ss" else ())
    path = tmp_path / "LMSCNet.pth"
    torch.save(
        {
            "startEpoch": 80,
            "model": state,
            "optimizer": {"state": {}, "param_groups": []},
            "scheduler": {"last_epoch": 79},
            "config_dict": {"MODEL": {"TYPE": "LMSCNet"}},
        },
        path,
    )
    model = import_official(name, path)
    loaded = model.state_dict()
    assert set(loaded) == set(state)
    for key, value in state.items():
        assert torch.equal(loaded[key], value), key
    assert not model.training


def test_importer_rejects_wrong_containers(tmp_path, lmscnet_layout):
    state = _random_state(lmscnet_layout)
    plain = tmp_path / "plain.pth"
    torch.save(state, plain)  # a plain state dict: the official file wraps it under "model"
    with pytest.raises(CheckpointError, match="'model' entry"):
        import_official("lmscnet", plain)
    del state["conv1_1.bias"]
    missing = tmp_path / "missing.pth"
    torch.save({"model": state}, missing)
    with pytest.raises(CheckpointError, match="conv1_1.bias"):
        import_official("lmscnet", missing)


class _NotATensor:
    pass


def test_importer_never_unpickles_code(tmp_path):
    path = tmp_path / "evil.pth"
    torch.save({"model": {"w": _NotATensor()}}, path)
    with pytest.raises(CheckpointError, match="weights-only"):
        import_official("lmscnet", path)


def test_multiscale_outputs_at_a_small_grid():
    model = LMSCNet(grid=(64, 64, 16)).eval()
    occ = (torch.rand(2, 1, 64, 64, 16, generator=torch.Generator().manual_seed(1)) > 0.9).float()
    with torch.no_grad():
        scores = model.forward_multiscale(occ)
        full = model(occ)
    assert {k: tuple(v.shape) for k, v in scores.items()} == {
        "1_1": (2, 20, 64, 64, 16),
        "1_2": (2, 20, 32, 32, 8),
        "1_4": (2, 20, 16, 16, 4),
        "1_8": (2, 20, 8, 8, 2),
    }
    assert torch.equal(full, scores["1_1"])
    ss = LMSCNet(grid=(64, 64, 16), single_scale=True)
    assert list(ss.forward_multiscale(occ)) == ["1_1"]


def test_bad_grids_are_rejected_with_the_reason():
    model = LMSCNet(grid=(64, 64, 16))
    with pytest.raises(ValueError, match="divisible by 8"):
        model(torch.zeros(1, 1, 60, 64, 16))
    with pytest.raises(ValueError, match="Z = 16"):
        model(torch.zeros(1, 1, 64, 64, 24))
    with pytest.raises(ValueError, match=r"\[B,1,X,Y,Z\]"):
        model(torch.zeros(1, 64, 64, 16))
    with pytest.raises(ValueError, match="divisible by 8"):
        LMSCNet(grid=(64, 64, 12))


def _delta2d(conv, tap):
    """Conv2d weight [out, in, kx, ky] (official meaning: the 2D plane is (x, y)) = identity on channels at ``tap``."""
    conv.weight.zero_()
    conv.bias.zero_()
    for c in range(min(conv.weight.shape[0], conv.weight.shape[1])):
        conv.weight[c, c, tap[0], tap[1]] = 1.0


@torch.no_grad()
def test_one_occupied_voxel_responds_at_the_right_xyz():
    """Hand-set weights with the OFFICIAL meaning of each kernel axis; the response must land where
    that meaning says. The 2D conv tap (kx=0, ky=1) reads x-1, i.e. moves the voxel +1 in x; the 3D
    head tap (kz=0, kx=1, ky=1) of a Conv3d over the original's [B, C, z, x, y] moves it +1 in z.
    A module that took (x, y) or (z, y) for the 2D plane, or mis-permuted the heads, fails."""
    model = LMSCNet(grid=(32, 32, 16)).eval()
    for p in model.parameters():
        p.zero_()
    _delta2d(model.Encoder_block1[0], (0, 1))  # out[x] = in[x - 1]
    _delta2d(model.Encoder_block1[2], (1, 1))
    # conv1_1 input = cat(deconv1_2 [f/2], skip_1_1 [f], deconv_1_4__1_1 [f/4], deconv_1_8__1_1 [f/8])
    f = 16
    for c in range(f):
        model.conv1_1.weight[c, f // 2 + c, 1, 1] = 1.0
    head = model.seg_head_1_1
    head.conv0.weight[:, 0, 0, 1, 1] = 1.0  # kernel [kz, kx, ky]: out[z] = in[z - 1]
    head.conv_classes.weight[5, 0, 1, 1, 1] = 1.0
    occ = torch.zeros(1, 1, 32, 32, 16)
    x, y, z = 9, 20, 4
    occ[0, 0, x, y, z] = 1.0
    out = model(occ)[0]
    assert out.shape == (20, 32, 32, 16)
    nz = torch.nonzero(out).tolist()
    assert nz == [[5, x + 1, y, z + 1]]


@pytest.mark.slow
def test_runs_on_real_sweeps_at_full_resolution(mini_root):
    occ = np.stack([read_bits(mini_root / "sequences" / s / "voxels" / "000000.bin") for s in ("08",)])
    model = get_base("lmscnet").eval()
    with torch.no_grad():
        out = model(torch.from_numpy(occ).float()[:, None])
    assert out.shape == (1, 20, 256, 256, 32)
    assert torch.isfinite(out).all()


def test_channels_last_heads_compute_the_same_function_and_gradients():
    torch.manual_seed(0)
    model = LMSCNet(grid=(32, 32, 16)).train()
    x = (torch.rand(2, 1, 32, 32, 16) < 0.1).float()
    ref = model.forward_multiscale(x)
    loss_ref = sum(v.square().mean() for v in ref.values())
    loss_ref.backward()
    grads = {n: p.grad.clone() for n, p in model.named_parameters()}
    model.zero_grad()
    model.use_channels_last(True)
    got = model.forward_multiscale(x)
    assert all(m.channels_last for m in model.modules() if hasattr(m, "channels_last"))
    for k in ref:
        torch.testing.assert_close(got[k], ref[k], rtol=1e-3, atol=1e-4)
    sum(v.square().mean() for v in got.values()).backward()
    for n, p in model.named_parameters():
        torch.testing.assert_close(p.grad, grads[n], rtol=1e-2, atol=1e-5, msg=n)
