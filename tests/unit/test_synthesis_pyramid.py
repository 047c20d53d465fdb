"""Pyramid multinomial diffusion (docs/method.md, "PS3 synthetic data"): schedule, posterior, training reduces the loss,
seeded sampling."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from models.synthesis.pyramid import (
    SPEC_LEVELS,
    PyramidConfig,
    PyramidGenerator,
    cosine_alpha_bars,
    downsample_labels,
    pyramid_targets,
    train_pyramid,
)

TINY = PyramidConfig(levels=((4, 4, 2), (8, 8, 4), (16, 16, 8)), width=8, blocks=2)


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    # tiny tensors: thread start-up costs more than the work, and the CPU is shared
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def test_spec_levels_and_schedule():
    cfg = PyramidConfig()
    assert cfg.levels == ((32, 32, 4), (64, 64, 8), (256, 256, 32)) == SPEC_LEVELS
    assert cfg.timesteps == 100
    abar = cosine_alpha_bars(100)
    s = 0.008
    f = lambda t: math.cos((t / 100 + s) / (1 + s) * math.pi / 2) ** 2  # noqa: E731  (Nichol & Dhariwal)
    assert abar[0] == 1.0
    assert np.isclose(float(abar[50]), f(50) / f(0))
    assert (abar[1:] < abar[:-1]).all() and float(abar[100]) < 1e-6


def test_posterior_is_a_distribution_and_exact_at_t1():
    model = PyramidGenerator(TINY)
    x0 = torch.randint(0, 20, (2, 4, 4, 2))
    xt = torch.randint(0, 20, (2, 4, 4, 2))
    oh = lambda x: torch.nn.functional.one_hot(x, 20).permute(0, 4, 1, 2, 3).float()  # noqa: E731
    for t in (1, 37, 100):
        post = model.posterior(oh(xt), oh(x0), torch.full((2,), t))
        assert torch.allclose(post.sum(1), torch.ones(2, 4, 4, 2))
    # abar_0 = 1: at t = 1 the posterior puts all its mass on x_0
    post1 = model.posterior(oh(xt), oh(x0), torch.ones(2, dtype=torch.int64))
    assert torch.equal(post1.argmax(1), x0) and post1.max(1).values.min() > 0.999


def test_downsampling_keeps_a_thin_road_and_takes_the_block_mode():
    labels = np.zeros((16, 16, 8), np.uint8)
    labels[:, :, 0] = 9  # a one-voxel road under 4-voxel-tall blocks: 1/4 occupied
    labels[0:4, 0:4, 4:8] = 13
    labels[0:4, 0:4, 4] = 15
    small = downsample_labels(labels, (4, 4, 2))
    assert (small[:, :, 0] == 9).all()
    assert small[0, 0, 1] == 13 and small[1, 1, 1] == 0


@pytest.fixture(scope="module")
def tiny_targets():
    rng = np.random.default_rng(0)
    scenes = []
    for _ in range(4):  # blocky scenes: a road, a building row, a car
        s = np.zeros((16, 16, 8), np.uint8)
        s[:, 4:12, 0] = 9
        s[:, 12:, 0:2] = 11
        s[:, 14:, 2:8] = 13
        x = int(rng.integers(0, 12))
        s[x : x + 4, 6:9, 1:3] = 1
        scenes.append(s)
    return pyramid_targets(scenes, TINY.levels)


def test_a_few_training_steps_reduce_the_loss(tiny_targets):
    torch.manual_seed(0)
    model = PyramidGenerator(TINY)

    def fixed_loss():
        g = torch.Generator().manual_seed(123)  # same t and noise every time
        with torch.no_grad():
            return sum(
                float(model.loss(lv, tiny_targets[lv], tiny_targets[lv - 1] if lv else None, g)) for lv in range(3)
            )

    before = fixed_loss()
    train_pyramid(model, tiny_targets, steps=40, lr=3e-3, batch=4, seed=1)
    after = fixed_loss()
    assert after < 0.8 * before, (before, after)


def test_sampling_is_deterministic_per_seed(tiny_targets):
    torch.manual_seed(0)
    model = PyramidGenerator(TINY)
    a = model.sample(seed=5)
    b = model.sample(seed=5)
    c = model.sample(seed=6)
    assert [x.shape for x in a] == [(1, 4, 4, 2), (1, 8, 8, 4), (1, 16, 16, 8)]
    assert all(torch.equal(x, y) for x, y in zip(a, b))
    assert not all(torch.equal(x, y) for x, y in zip(a, c))
    assert all(int(x.max()) < 20 and int(x.min()) >= 0 for x in a)


def test_levels_must_nest():
    with pytest.raises(ValueError, match="multiple"):
        PyramidConfig(levels=((4, 4, 2), (6, 8, 4)))
