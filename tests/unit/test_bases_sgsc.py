"""SGSC from noise: deterministic per seed, T denoiser evaluations, the conditioning it feeds."""

from __future__ import annotations

import pytest
import torch

from models.bases import SGSC, get_base
from models.registry import ARCHITECTURES
from models.semkitti import read_bits

# One U-Net level keeps the grid divisor at 2 so the T = 100 loop runs on an 8^3 grid in seconds.
TINY = {
    "base_channels": 4,
    "channel_mult": [1],
    "time_emb_dim": 8,
    "num_groups": 2,
    "lidar_channels": [2, 2],
    "lidar_out_channels": 2,
    "num_mid_blocks": 1,
}


@pytest.fixture(autouse=True)
def one_thread():
    """The 8^3 nets are latency-bound: a second intra-op thread only adds synchronisation (20x slower
    on a loaded 2-core machine)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    return SGSC(denoiser=TINY, bev_width=4, grid=(8, 8, 8)).eval()


@pytest.fixture(scope="module")
def occupancy():
    return (torch.rand(2, 1, 8, 8, 8, generator=torch.Generator().manual_seed(1)) > 0.8).float()


def _record_calls(model):
    calls = []
    handle = model.denoiser.register_forward_hook(lambda mod, args, out: calls.append([a.clone() for a in args]))
    return calls, handle


def test_uses_T_network_evaluations_over_every_timestep(tiny, occupancy):
    calls, handle = _record_calls(tiny)
    try:
        out = tiny.sample(occupancy, seed=0)
    finally:
        handle.remove()
    assert len(calls) == 100 == out.num_evaluations  # T = 100 network evaluations (docs/method.md, "SGSC")
    assert [int(c[1][0]) for c in calls] == list(range(99, -1, -1)) == out.timesteps
    assert out.labels.shape == (2, 8, 8, 8) and out.labels.dtype == torch.uint8
    x_t, _, x_src, bev, lidar = calls[0]
    assert torch.equal(x_t.sum(1), torch.ones(2, 8, 8, 8)) and set(x_t.unique().tolist()) == {0.0, 1.0}
    assert torch.allclose(x_src, torch.full_like(x_src, 1 / 20))  # uniform source
    assert torch.equal(lidar, occupancy)  # the sweep through the sparse encoder
    with torch.no_grad():
        expected_bev = tiny.bev_head(occupancy).argmax(1)
    assert torch.equal(bev.argmax(1), expected_bev) and torch.equal(bev.sum(1), torch.ones(2, 8, 8))


def test_sampling_is_deterministic_for_a_fixed_seed(tiny, occupancy):
    a = tiny.sample(occupancy, seed=7, num_steps=10).labels
    b = tiny.sample(occupancy, seed=7, num_steps=10).labels
    c = tiny.sample(occupancy, seed=8, num_steps=10).labels
    assert torch.equal(a, b)
    assert not torch.equal(a, c)
    scores = tiny(occupancy, seed=7, num_steps=10)
    assert scores.shape == (2, 20, 8, 8, 8) and torch.equal(scores.argmax(1).to(torch.uint8), a)


def test_fewer_steps_mean_fewer_evaluations(tiny, occupancy):
    calls, handle = _record_calls(tiny)
    try:
        tiny.sample(occupancy, seed=0, num_steps=4)
    finally:
        handle.remove()
    assert [int(c[1][0]) for c in calls] == [99, 66, 33, 0]  # N = 4 (docs/method.md, "Discrete diffusion")


def test_official_configuration_and_registry():
    model = ARCHITECTURES.get("sgsc")({})
    bev_head = 32 * 64 * 9 + 2 * 64 + 2 * (64 * 64 * 9 + 2 * 64) + 64 * 20 + 20
    assert model.parameter_count() == 34_714_724 + bev_head  # the headline denoiser + the BEV head
    with pytest.raises(ValueError, match="divisible by 16"):
        get_base("sgsc", {"grid": [24, 24, 32]})
    tiny = SGSC(denoiser=TINY, bev_width=4, grid=(8, 8, 8))
    with pytest.raises(ValueError, match="built for grid"):
        tiny.sample(torch.zeros(1, 1, 8, 8, 16))


@pytest.mark.slow
def test_runs_on_a_real_sweep_at_full_resolution(mini_root):
    """Random weights (shape and order only): one jump step of a one-level denoiser at 256x256x32."""
    occ = torch.from_numpy(read_bits(mini_root / "sequences" / "08" / "voxels" / "000000.bin")).float()[None, None]
    torch.manual_seed(0)
    model = get_base("sgsc", {"denoiser": TINY, "bev_width": 4}).eval()
    scores = model(occ, seed=0, num_steps=1)
    assert scores.shape == (1, 20, 256, 256, 32)
    assert torch.equal(scores.sum(1), torch.ones(1, 256, 256, 32))
