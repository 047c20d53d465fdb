"""Function-preserving widening (models/refiner/widen.py): the wide network must compute the narrow
network's logits. The reference is the narrow network itself, run on the same inputs."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from models.refiner.config import RefinerConfig
from models.refiner.unet import S2D2Denoiser
from models.refiner.widen import groupnorm_channel_map, widen_denoiser

ZOO = Path(__file__).resolve().parents[2] / "models" / "legacy" / "s2d2-tiny-ps3-demo"


def _randomise(model: nn.Module, seed: int = 0) -> nn.Module:
    """Non-trivial norm parameters and BatchNorm statistics (defaults would hide mapping errors)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for mod in model.modules():
            if isinstance(mod, (nn.GroupNorm, nn.BatchNorm1d)):
                mod.weight.copy_(1 + 0.5 * torch.randn(mod.weight.shape, generator=g))
                mod.bias.copy_(0.3 * torch.randn(mod.bias.shape, generator=g))
            if isinstance(mod, nn.BatchNorm1d):
                mod.running_mean.copy_(0.2 * torch.randn(mod.running_mean.shape, generator=g))
                mod.running_var.copy_(0.5 + torch.rand(mod.running_var.shape, generator=g))
    return model.eval()


def _inputs(grid=(32, 32, 16), k=20, seed=1):
    g = torch.Generator().manual_seed(seed)
    labels = torch.randint(0, k, grid, generator=g)
    labels[torch.rand(grid, generator=g) < 0.7] = 0
    x = F.one_hot(labels, k).permute(3, 0, 1, 2).unsqueeze(0).float()
    bev = torch.randint(0, k, grid[:2], generator=g).unsqueeze(0)
    lidar = (torch.rand(grid, generator=g) < 0.05).float()[None, None]
    return x, torch.tensor([57]), x, bev, lidar


def test_widened_network_computes_the_narrow_function():
    torch.manual_seed(0)
    narrow = _randomise(S2D2Denoiser("s2d2-tiny"))
    wide = widen_denoiser(narrow, "s2d2-small")
    assert wide.config.base_channels == 8 and wide.config.num_groups == 8
    inputs = _inputs()
    with torch.inference_mode():
        a, b = narrow(*inputs), wide(*inputs)
    assert a.std() > 0.1  # a function worth comparing
    torch.testing.assert_close(b, a, atol=2e-5, rtol=1e-5)


def test_widening_the_bundled_refiner_to_full_size():
    from models.checkpoints import load_checkpoint

    narrow, card = load_checkpoint(ZOO)
    wide = widen_denoiser(narrow, "s2d2-full")
    assert sum(p.numel() for p in wide.parameters()) == 34_714_724  # the official headline count
    inputs = _inputs(grid=(16, 16, 16), seed=3)
    with torch.inference_mode():
        a, b = narrow(*inputs), wide(*inputs)
    torch.testing.assert_close(b, a, atol=1e-4, rtol=1e-5)
    assert torch.equal(a.argmax(1), b.argmax(1))


@pytest.mark.parametrize("narrow,wide,gn,gw", [(4, 32, 4, 8), (8, 64, 4, 8), (32, 256, 4, 8), (8, 16, 8, 8)])
def test_groupnorm_map_preserves_groupnorm_of_a_level_and_of_the_decoder_concatenation(narrow, wide, gn, gw):
    index = groupnorm_channel_map(narrow, wide, gn, gw)
    assert torch.bincount(index, minlength=narrow).tolist() == [wide // narrow] * narrow
    g = torch.Generator().manual_seed(0)
    for channels, groups_n, idx in ((narrow, gn, index), (2 * narrow, gn, torch.cat([index, index + narrow]))):
        x = torch.randn(2, channels, 3, 4, 5, generator=g) * 3 + torch.randn(1, channels, 1, 1, 1, generator=g) * 5
        ref = F.group_norm(x, groups_n)
        out = F.group_norm(x[:, idx], gw)
        torch.testing.assert_close(out, ref[:, idx], atol=1e-5, rtol=1e-5)


def test_incompatible_widenings_are_refused():
    narrow = S2D2Denoiser("s2d2-tiny")
    with pytest.raises(ValueError, match="channel_mult"):
        widen_denoiser(narrow, RefinerConfig(channel_mult=(1, 2, 4, 4)))
    with pytest.raises(ValueError, match="not a multiple"):
        widen_denoiser(
            narrow,
            RefinerConfig(
                base_channels=6, num_groups=2, time_emb_dim=20, lidar_channels=(4, 4, 8, 8, 8), lidar_out_channels=6
            ),
        )
    with pytest.raises(ValueError, match="group"):
        groupnorm_channel_map(4, 12, 4, 6)
