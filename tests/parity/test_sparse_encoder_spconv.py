"""The gather-based sparse LiDAR encoder vs spconv 2.x (CPU wheel) on random sparse inputs: identical
state_dicts load into both; outputs agree to 1e-5 in eval mode (1e-4 in train mode, batch statistics).
spconv 2.3.8's CPU kernels race with >1 torch thread; SpconvLiDAREncoder runs them single-threaded."""

from __future__ import annotations

import pytest
import torch

pytest.importorskip("spconv.pytorch", reason="spconv 2.x is the optional 'sparse' extra")

from models.refiner import RefinerConfig, S2D2Denoiser  # noqa: E402
from models.refiner.lidar_encoder import SparseLiDAREncoder, SpconvLiDAREncoder  # noqa: E402
from support_refiner import randomise_batchnorm as randomise  # noqa: E402

GRID = (32, 32, 16)


def sweep(batch: int, density: float, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    lidar = (torch.rand(batch, 1, *GRID, generator=g) < density).float()
    return lidar


@pytest.mark.parametrize("channels, out", [((16, 32, 64, 128, 128), 32), ((4, 8, 8, 16, 16), 8)])
@pytest.mark.parametrize("density, seed", [(0.002, 0), (0.02, 1), (0.2, 2)])
def test_dense_emulation_matches_spconv_eval(channels, out, density, seed):
    torch.manual_seed(seed)
    dense = SparseLiDAREncoder(1, channels, out)
    randomise(dense, seed)
    sparse = SpconvLiDAREncoder(1, channels, out)
    assert [(k, v.shape) for k, v in dense.state_dict().items()] == [
        (k, v.shape) for k, v in sparse.state_dict().items()
    ]
    sparse.load_state_dict(dense.state_dict(), strict=True)
    lidar = sweep(2, density, seed)
    with torch.no_grad():
        a, b = dense.eval()(lidar), sparse.eval()(lidar)
    for level, (x, y) in enumerate(zip(a, b)):
        assert x.shape == y.shape
        assert (x - y).abs().max().item() <= 1e-5, f"level {level}"


def test_dense_emulation_matches_spconv_train_mode_and_empty_sweep():
    torch.manual_seed(3)
    dense = SparseLiDAREncoder(1, (4, 8, 8, 16, 16), 8)
    sparse = SpconvLiDAREncoder(1, (4, 8, 8, 16, 16), 8)
    sparse.load_state_dict(dense.state_dict(), strict=True)
    lidar = sweep(3, 0.03, 3)
    lidar[1] = 0.0  # the official dummy site at (0, 0, 0)
    a, b = dense.train()(lidar), sparse.train()(lidar)  # BatchNorm on batch statistics of active sites
    # batch statistics over the few deep-level sites divide rounding noise by a small std: 1e-4 here
    for x, y in zip(a, b):
        assert (x - y).abs().max().item() <= 1e-4
    torch.testing.assert_close(dense.stem_bn.running_mean, sparse.stem_bn.running_mean)
    torch.testing.assert_close(dense.level4.bn2.running_var, sparse.level4.bn2.running_var)


def test_whole_denoiser_with_either_backend_agrees():
    tiny = RefinerConfig.from_dict(
        {
            **RefinerConfig(
                base_channels=4, time_emb_dim=16, num_groups=4, lidar_channels=(4, 4, 8, 8, 8), lidar_out_channels=4
            ).to_dict()
        }
    )
    dense = S2D2Denoiser(tiny).eval()
    sparse = S2D2Denoiser(tiny.replace(sparse_backend="spconv")).eval()
    sparse.load_state_dict(dense.state_dict(), strict=True)
    g = torch.Generator().manual_seed(0)
    labels = torch.randint(0, 20, (1, *GRID), generator=g)
    x = torch.nn.functional.one_hot(labels, 20).permute(0, 4, 1, 2, 3).float()
    bev = torch.nn.functional.one_hot(labels[..., -1], 20).permute(0, 3, 1, 2).float()
    lidar = sweep(1, 0.02, 4)
    t = torch.tensor([99])
    with torch.no_grad():
        assert (dense(x, t, x, bev, lidar) - sparse(x, t, x, bev, lidar)).abs().max().item() <= 1e-4
