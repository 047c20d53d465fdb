"""The S2D2 denoiser: configuration, shapes, input checks, the timestep embedding, and the gather-based
sparse LiDAR encoder against a brute-force masked dense reference (docs/method.md, "The S2D2 denoiser")."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from models.refiner import REFINER_CONFIGS, RefinerConfig, S2D2Denoiser, SparseLiDAREncoder, timestep_embedding
from models.registry import ARCHITECTURES
from support_refiner import randomise_batchnorm

GRID = (32, 32, 16)


def one_hot_grid(labels: torch.Tensor, k: int = 20) -> torch.Tensor:
    return F.one_hot(labels, k).permute(0, 4, 1, 2, 3).float()


def inputs(batch=2, grid=GRID, seed=0, density=0.03):
    g = torch.Generator().manual_seed(seed)
    labels = torch.randint(0, 20, (batch, *grid), generator=g)
    x_src = one_hot_grid(labels)
    bev = F.one_hot(torch.randint(0, 20, (batch, grid[0], grid[1]), generator=g), 20).permute(0, 3, 1, 2).float()
    lidar = (torch.rand(batch, 1, *grid, generator=g) < density).float()
    return x_src, torch.tensor([99, 3][:batch]), x_src, bev, lidar


def test_registered_configs_and_architecture():
    assert {"s2d2-full", "s2d2-small", "s2d2-tiny"} <= set(REFINER_CONFIGS.names())
    assert REFINER_CONFIGS.get("s2d2-small").base_channels == 8
    assert "s2d2" in ARCHITECTURES
    model = ARCHITECTURES.get("s2d2")({"preset": "s2d2-tiny"})
    assert isinstance(model, S2D2Denoiser) and model.config == REFINER_CONFIGS.get("s2d2-tiny")
    cfg = REFINER_CONFIGS.get("s2d2-small")
    assert RefinerConfig.from_dict(cfg.to_dict()) == cfg


def test_config_rejects_inconsistent_values():
    with pytest.raises(ValueError, match="lidar_channels"):
        RefinerConfig(lidar_channels=(16, 32))
    with pytest.raises(ValueError, match="even"):
        RefinerConfig(base_channels=7)
    with pytest.raises(ValueError, match="unknown RefinerConfig keys"):
        RefinerConfig.from_dict({"width": 3})


def test_full_config_counts():
    model = S2D2Denoiser("s2d2-full")
    state = model.state_dict()
    assert sum(p.numel() for p in model.parameters()) == 34_714_724  # docs/method.md, "The S2D2 denoiser"
    assert len(state) == 278
    assert sum(1 for _ in model.parameters()) == 233
    assert sum(1 for _ in model.buffers()) == 45


@pytest.mark.parametrize("name", ["s2d2-tiny", "s2d2-small"])
def test_forward_shapes_and_dtype(name):
    model = S2D2Denoiser(name).eval()
    with torch.no_grad():
        logits = model(*inputs())
    assert logits.shape == (2, 20, *GRID) and logits.dtype == torch.float32
    assert torch.isfinite(logits).all()


def test_bev_labels_equal_one_hot_bev():
    model = S2D2Denoiser("s2d2-tiny").eval()
    x_t, t, x_src, bev, lidar = inputs()
    with torch.no_grad():
        a = model(x_t, t, x_src, bev, lidar)
        b = model(x_t, t, x_src, bev.argmax(1), lidar)
    torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_forward_rejects_bad_inputs():
    model = S2D2Denoiser("s2d2-tiny").eval()
    x_t, t, x_src, bev, lidar = inputs()
    with pytest.raises(ValueError, match="divisible by 16"):
        model(x_t[..., :8], t, x_src[..., :8], bev, lidar[..., :8])
    with pytest.raises(ValueError, match="20 class channels"):
        model(x_t[:, :19], t, x_src[:, :19], bev, lidar)
    with pytest.raises(ValueError, match="integer"):
        model(x_t, t.float(), x_src, bev, lidar)
    with pytest.raises(ValueError, match="bev"):
        model(x_t, t, x_src, bev[:, :, :16], lidar)
    with pytest.raises(ValueError, match="lidar"):
        model(x_t, t, x_src, bev, lidar[:1])


def test_timestep_embedding_is_cos_then_sin_of_raw_t():
    t = torch.tensor([0, 1, 99])
    emb = timestep_embedding(t, 32)
    assert emb.shape == (3, 32)
    for row, tv in enumerate([0, 1, 99]):
        for i in range(16):
            freq = math.exp(-math.log(10000.0) * i / 16)
            assert emb[row, i].item() == pytest.approx(math.cos(tv * freq), abs=1e-5)
            assert emb[row, 16 + i].item() == pytest.approx(math.sin(tv * freq), abs=1e-5)


def test_time_modulation_is_scale_not_one_plus_scale():
    # zero time_fc weights and bias -> w = b = 0 -> the block's residual branch is conv2(SiLU(0)) = conv2 bias
    model = S2D2Denoiser("s2d2-tiny").eval()
    block = model.enc0
    torch.nn.init.zeros_(block.time_fc.weight)
    torch.nn.init.zeros_(block.time_fc.bias)
    c = block.conv1.out_channels
    x = torch.randn(1, c, 4, 4, 4)
    t_emb = torch.randn(1, block.time_fc.in_features)
    zeros = torch.zeros(1, block.bev_proj.in_channels, 4, 4, 4)
    with torch.no_grad():
        out = block(x, t_emb, zeros, torch.zeros(1, block.lidar_proj.in_channels, 4, 4, 4))
        expected = x + F.conv3d(torch.zeros_like(x), block.conv2.weight, block.conv2.bias, padding=1)
    torch.testing.assert_close(out, expected)


# --- the sparse LiDAR encoder against a brute-force dense reference -----------------------------


def dense_reference_encoder(enc: SparseLiDAREncoder, lidar: torch.Tensor) -> list[torch.Tensor]:
    """Submanifold semantics on dense tensors: conv3d of masked features, keep only active sites, BN and
    ReLU at active sites only (inactive stay 0); stride-2 sparse conv: dense conv stride 2, active iff
    the 3x3x3 window holds an active input; scatter + 1x1x1 proj over the whole grid."""
    mask = (lidar.abs().sum(1, keepdim=True) > 1e-6).float()
    empty = mask.flatten(1).sum(1) == 0
    mask[empty, :, 0, 0, 0] = 1.0
    feats = lidar * (lidar.abs().sum(1, keepdim=True) > 1e-6).float()

    def conv(x, weight, stride=1):
        return F.conv3d(x, weight.permute(0, 4, 1, 2, 3), stride=stride, padding=1)

    def bn(x, m, module):
        y = F.batch_norm(x, module.running_mean, module.running_var, module.weight, module.bias, False, 0.0, module.eps)
        return y * m

    x = F.relu(bn(conv(feats, enc.stem.weight) * mask, mask, enc.stem_bn))
    outs = []
    for i in range(enc.num_levels):
        lvl = getattr(enc, f"level{i}")
        h = F.relu(bn(conv(x, lvl.conv1.weight) * mask, mask, lvl.bn1))
        h = bn(conv(h, lvl.conv2.weight) * mask, mask, lvl.bn2)
        x = F.relu(h + x) * mask
        outs.append(getattr(enc, f"proj{i}")(x))
        if i < enc.num_levels - 1:
            mask = (F.conv3d(mask, torch.ones(1, 1, 3, 3, 3), stride=2, padding=1) > 0).float()
            x = conv(x, getattr(enc, f"down{i}").weight, stride=2) * mask
            x = F.relu(bn(x, mask, getattr(enc, f"down{i}_bn")))
    return outs


@pytest.mark.parametrize("density", [0.002, 0.03, 0.3])
def test_gather_encoder_equals_masked_dense_reference(density):
    torch.manual_seed(0)
    enc = SparseLiDAREncoder(1, (4, 8, 8, 16, 16), 8).eval()
    randomise_batchnorm(enc)
    lidar = (torch.rand(3, 1, *GRID) < density).float()
    lidar[2] = 0.0  # an empty sweep gets the official dummy site at (0, 0, 0)
    with torch.no_grad():
        got = enc(lidar)
        ref = dense_reference_encoder(enc, lidar)
    assert [tuple(o.shape) for o in got] == [(3, 8, 32 // 2**i, 32 // 2**i, 16 // 2**i) for i in range(5)]
    for a, b in zip(got, ref):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


def test_inactive_voxels_carry_the_projection_bias():
    enc = SparseLiDAREncoder(1, (4, 8, 8, 16, 16), 8).eval()
    lidar = torch.zeros(1, 1, *GRID)
    lidar[0, 0, 10, 10, 5] = 1.0
    with torch.no_grad():
        level0 = enc(lidar)[0]
    far = level0[0, :, 20, 20, 12]
    torch.testing.assert_close(far, enc.proj0.bias, rtol=0, atol=0)


def test_gather_encoder_never_runs_a_dense_conv_over_the_grid(monkeypatch):
    enc = SparseLiDAREncoder(1, (4, 8, 8, 16, 16), 8).eval()

    def forbidden(*args, **kwargs):
        raise AssertionError("dense conv3d called inside the sparse encoder")

    monkeypatch.setattr(F, "conv3d", forbidden)
    monkeypatch.setattr(torch, "conv3d", forbidden)
    with torch.no_grad():
        outs = enc((torch.rand(1, 1, *GRID) < 0.02).float())
    assert len(outs) == 5


def test_denoiser_trains_end_to_end():
    model = S2D2Denoiser("s2d2-tiny").train()
    x_t, t, x_src, bev, lidar = inputs(batch=2, grid=(16, 16, 16), density=0.1)
    loss = model(x_t, t, x_src, bev, lidar).square().mean()
    loss.backward()
    assert model.lidar_encoder.stem.weight.grad is not None
    assert model.lidar_encoder.level0.conv1.weight.grad.abs().sum() > 0
    assert model.out_conv[2].weight.grad.abs().sum() > 0


# --- gssc describe -------------------------------------------------------------------------------


def test_describe_full_reports_the_official_counts(capsys):
    import json

    from clients.cli import main

    assert main(["describe", "s2d2-full", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["parameters"] == 34_714_724
    assert report["state_tensors"] == 278
    assert report["buffer_tensors"] == 45
    assert report["per_module"]["lidar_encoder"] == 2_807_024  # reference listing's per-module table
    assert report["per_module"]["dec3"] == 5_950_720
    flops = report["flops_at_grid"]
    assert flops["grid"] == [256, 256, 32] and flops["flops"] > 2e12


def test_describe_flops_scaling_equals_a_direct_count():
    from models.checkpoints import example_inputs
    from models.describe import refiner_flops
    from models.flops import count_macs

    model = S2D2Denoiser("s2d2-tiny").eval()
    scaled = refiner_flops(model, (32, 32, 32), 0.01)
    assert scaled["counted_at_grid"] == [16, 16, 16]
    inputs = example_inputs((32, 32, 32))
    direct = count_macs(model, lambda: model(*inputs))
    for name, macs in direct.items():
        if name != "lidar_encoder":
            assert scaled["dense_flops_per_module"][name] == 2 * macs, name
    # hand count of the first embedding conv: voxels x C_out x C_in x 27
    assert direct["voxel_embed"] == 32 * 32 * 32 * 4 * 20 * 27


def test_describe_registered_base_architecture(capsys):
    import json

    from clients.cli import main
    from models.checkpoints import ensure_architectures

    ensure_architectures()
    if "lmscnet" not in ARCHITECTURES:
        pytest.skip("the LMSCNet base is not registered in this checkout")
    assert main(["describe", "lmscnet", "--json", "--no-flops"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["parameters"] == 393_128  # docs/method.md, "Bases"


def test_describe_unknown_name_lists_known_ones(capsys):
    from clients.cli import main

    assert main(["describe", "no-such-model"]) == 2
    err = capsys.readouterr().err
    assert "no-such-model" in err and "s2d2-full" in err


def test_network_runs_contiguous_whatever_the_input_strides():
    """Callers pass one-hot grids as F.one_hot(...).permute(...) (classes innermost in memory). Torch's
    CPU GroupNorm loses precision on channels-last activations of large grids, so every GroupNorm must
    see a contiguous (NCDHW) tensor, and the logits must not depend on the input strides."""
    torch.manual_seed(0)
    model = S2D2Denoiser("s2d2-tiny").eval()
    layouts = []
    for module in model.modules():
        if isinstance(module, torch.nn.GroupNorm):
            module.register_forward_hook(lambda mod, inp, out: layouts.append(inp[0].is_contiguous()))
    g = torch.Generator().manual_seed(0)
    # 64x64x16: large enough that oneDNN picks the channels-last layout for a channels-last input
    labels = torch.randint(0, 20, (1, 64, 64, 16), generator=g)
    x = F.one_hot(labels, 20).permute(0, 4, 1, 2, 3).float()
    assert not x.is_contiguous()
    bev = F.one_hot(labels[..., 0], 20).permute(0, 3, 1, 2).float()
    lidar = (labels > 10).float()[:, None]
    with torch.no_grad():
        strided = model(x, torch.tensor([99]), x, bev, lidar)
        assert layouts and all(layouts)
        plain = model(x.contiguous(), torch.tensor([99]), x.contiguous(), bev.contiguous(), lidar)
    assert torch.equal(strided, plain)
