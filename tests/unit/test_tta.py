"""D4 test-time augmentation (docs/method.md, "D4 test-time augmentation"): exact inverses, BEV
re-derived per view, and with a D4-equivariant stand-in network the fused result equals no-TTA."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from models.backends.base import ForwardBackend
from models.geometry import bev_topmost
from models.pipeline import RefinementPipeline
from models.tta import fuse_views, invert_probs, make_view, tta_elements
from support_refiner import small_scene

GRID = (16, 16, 16)  # small: the CPU is shared; the pipeline is generic over grids


class EquivariantStandIn(ForwardBackend):
    """Per-voxel terms, a symmetric 3x3x3 average (zero padded), and a z-dependent factor: commutes with
    every flip / rot90 of the x-y plane (z is never transformed)."""

    name = "equivariant-stand-in"

    def forward(self, x_t, t, x_src, bev, lidar):
        z = torch.linspace(1.0, 2.0, x_t.shape[-1])
        bev3 = bev.unsqueeze(-1).expand_as(x_t)
        smooth = F.avg_pool3d(x_t, 3, stride=1, padding=1, count_include_pad=True)
        logits = 2.0 * x_t + 1.5 * x_src + 0.7 * bev3 + 3.0 * smooth
        logits = logits * z
        logits[:, 0] = logits[:, 0] + 2.5 * lidar[:, 0] - 0.01 * t.float().view(-1, 1, 1, 1)
        return logits


class XRampStandIn(EquivariantStandIn):
    """Breaks the symmetry: a logit ramp along x for class 1."""

    def forward(self, x_t, t, x_src, bev, lidar):
        logits = super().forward(x_t, t, x_src, bev, lidar)
        ramp = torch.linspace(-4.0, 4.0, x_t.shape[2]).view(1, -1, 1, 1)
        logits[:, 1] = logits[:, 1] + ramp
        return logits


def scene(seed=0, grid=GRID):
    return small_scene(seed, grid)


@pytest.mark.parametrize("element", range(8))
def test_each_view_inverse_is_exact(element):
    g = torch.Generator().manual_seed(element)
    probs = torch.rand(2, 20, *GRID, generator=g)
    labels = torch.randint(0, 20, (2, *GRID), generator=g)
    view = make_view(element, labels, probs[:, :1])
    back = invert_probs(F.one_hot(view.base_labels, 20).permute(0, 4, 1, 2, 3), element)
    assert torch.equal(back.argmax(1), labels)
    assert torch.equal(invert_probs(make_view(element, labels, probs).lidar, element), probs)


def test_views_are_distinct_and_bev_is_re_derived():
    labels = torch.from_numpy(scene()[1].astype(np.int64))[None]
    lidar = torch.zeros(1, 1, *GRID)
    seen = set()
    for element in tta_elements("d4", GRID):
        view = make_view(element, labels, lidar)
        seen.add(view.base_labels.numpy().tobytes())
        assert torch.equal(view.bev, bev_topmost(view.base_labels))
        # z is untouched, so the view's BEV is also the transformed original BEV
        from models.geometry import d4_apply

        assert torch.equal(view.bev, d4_apply(bev_topmost(labels), element, "bev"))
    assert len(seen) == 8


def test_rotations_need_a_square_grid():
    with pytest.raises(ValueError, match="square"):
        tta_elements("d4", (32, 16, 16))
    assert tta_elements("none", (32, 16, 16)) == (0,)


@pytest.mark.parametrize("steps", [1, 2, 4])
def test_d4_fusion_with_an_equivariant_network_equals_no_tta(steps):
    occupancy, labels = scene(steps)
    pipe = RefinementPipeline(EquivariantStandIn())
    plain = pipe(occupancy=occupancy, base_labels=labels, steps=steps, tta="none", return_probs=True)
    fused = pipe(occupancy=occupancy, base_labels=labels, steps=steps, tta="d4", return_probs=True)
    np.testing.assert_allclose(fused.probs, plain.probs, atol=1e-6)
    assert np.array_equal(fused.labels, plain.labels)
    assert len(fused.timings["refiner_steps"]) == 8 * steps
    assert len(fused.timings["refiner_conditioning"]) == 8 and len(plain.timings["refiner_conditioning"]) == 1


def test_d4_fusion_differs_for_a_network_that_is_not_equivariant():
    occupancy, labels = scene(5)
    pipe = RefinementPipeline(XRampStandIn())
    plain = pipe(occupancy=occupancy, base_labels=labels, steps=1, tta="none", return_probs=True)
    fused = pipe(occupancy=occupancy, base_labels=labels, steps=1, tta="d4", return_probs=True)
    assert np.abs(fused.probs - plain.probs).max() > 1e-2


def test_fusion_is_the_average_of_inverted_views():
    labels = torch.randint(0, 20, (1, *GRID), generator=torch.Generator().manual_seed(3))
    lidar = torch.zeros(1, 1, *GRID)
    per_view = {}

    def run_view(view):
        p = torch.softmax(torch.randn(1, 20, *GRID, generator=torch.Generator().manual_seed(view.element)), 1)
        per_view[view.element] = p
        return p

    fused = fuse_views(run_view, labels, lidar, "d4")
    expected = sum(invert_probs(p, e) for e, p in per_view.items()) / 8
    torch.testing.assert_close(fused, expected)
