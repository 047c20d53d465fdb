"""The refinement pipeline: N = 1 is softmax(f(one-hot x_src, t = 99)), the N-step loop follows the
schedule, batching equals single requests, base labels from the base or the client, clear errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from models.geometry import bev_topmost
from models.pipeline import PipelineRequest, RefinementPipeline
from models.refiner import S2D2Denoiser
from support_refiner import small_scene

GRID = (16, 16, 16)  # small: the CPU is shared; the pipeline is generic over grids


def scene(seed=0, grid=GRID):
    return small_scene(seed, grid)


class Recorder:
    """A stand-in refiner that records every prepare and step and returns fixed-seed logits."""

    name = "recorder"

    def __init__(self):
        self.calls = []
        self.prepared = []

    def prepare(self, x_src, bev, lidar):
        self.prepared.append(x_src.clone())
        return len(self.prepared) - 1

    def step(self, x_t, t, cond, first=False):
        self.calls.append({"t": t.tolist(), "batch": x_t.shape[0], "x_t": x_t.clone(), "cond": cond, "first": first})
        g = torch.Generator().manual_seed(int(t[0]))
        return torch.randn(x_t.shape, generator=g) * 2


class OccupancyBase(torch.nn.Module):
    """A stand-in SSCBase: class 9 where the sweep is occupied, else class 0."""

    needs_scan = False

    def forward(self, occupancy, scans=None):
        self.seen = occupancy.shape
        logits = torch.zeros(occupancy.shape[0], 20, *occupancy.shape[2:])
        logits[:, 9] = occupancy[:, 0] * 5
        logits[:, 0] = 1.0
        return logits


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    return S2D2Denoiser("s2d2-tiny").eval()


def test_single_step_is_softmax_of_the_network_at_t99(tiny):
    occupancy, labels = scene(1)
    out = RefinementPipeline(tiny)(occupancy=occupancy, base_labels=labels, steps=1, return_probs=True)
    base = torch.from_numpy(labels.astype(np.int64))[None]
    x_src = F.one_hot(base, 20).permute(0, 4, 1, 2, 3).float()
    bev = F.one_hot(bev_topmost(base), 20).permute(0, 3, 1, 2).float()
    lidar = torch.from_numpy(occupancy)[None, None].float()
    with torch.no_grad():
        expected = torch.softmax(tiny(x_src, torch.tensor([99]), x_src, bev, lidar), dim=1)[0].numpy()
    # the same computation; only oneDNN's float32 summation order may differ between two runs (~1e-7)
    np.testing.assert_allclose(out.probs, expected, atol=1e-6, rtol=0)
    assert (out.labels == expected.argmax(0)).mean() >= 0.9999
    np.testing.assert_allclose(out.confidence, expected.max(0), atol=1e-6)


def test_temperature_leaves_single_step_labels_unchanged(tiny):
    occupancy, labels = scene(2)
    pipe = RefinementPipeline(tiny)
    reference = pipe(occupancy=occupancy, base_labels=labels, steps=1).labels
    for tau in (0.3, 3.0):
        assert np.array_equal(pipe(occupancy=occupancy, base_labels=labels, steps=1, temperature=tau).labels, reference)


@pytest.mark.parametrize("steps, expected_t", [(1, [99]), (2, [99, 0]), (4, [99, 66, 33, 0])])
def test_the_loop_calls_the_refiner_once_per_scheduled_step(steps, expected_t):
    occupancy, labels = scene(3)
    recorder = Recorder()
    RefinementPipeline(recorder)(occupancy=occupancy, base_labels=labels, steps=steps)
    assert [c["t"][0] for c in recorder.calls] == expected_t
    first = recorder.calls[0]["x_t"]
    assert torch.equal(first.argmax(1)[0], torch.from_numpy(labels.astype(np.int64)))
    assert torch.equal(first.sum(1), torch.ones_like(first.sum(1)))
    # one conditioning per view, prepared from the one-hot base, used by every step; only the first says so
    assert len(recorder.prepared) == 1 and torch.equal(recorder.prepared[0], first)
    assert [c["cond"] for c in recorder.calls] == [0] * steps
    assert [c["first"] for c in recorder.calls] == [True] + [False] * (steps - 1)


def test_run_batch_is_one_forward_per_step_and_equals_single_requests(tiny):
    scenes = [scene(s) for s in (4, 5, 6)]
    recorder = Recorder()
    pipe = RefinementPipeline(recorder)
    outs = pipe.run_batch([PipelineRequest(o, l, steps=2) for o, l in scenes])
    assert [c["batch"] for c in recorder.calls] == [3, 3]
    assert all(o.timings["batch_size"] == 3 for o in outs)
    real = RefinementPipeline(tiny)
    batched = real.run_batch([PipelineRequest(o, l, steps=1, return_probs=True) for o, l in scenes[:2]])
    for (o, l), b in zip(scenes, batched):
        single = real(occupancy=o, base_labels=l, steps=1, return_probs=True)
        np.testing.assert_allclose(b.probs, single.probs, atol=1e-4)  # batched conv/GroupNorm rounding


def test_mixed_requests_are_grouped_and_kept_in_order(tiny):
    (o1, l1), (o2, l2) = scene(7), scene(8)
    pipe = RefinementPipeline(tiny)
    outs = pipe.run_batch(
        [PipelineRequest(o1, l1, steps=1), PipelineRequest(o2, l2, steps=0), PipelineRequest(o2, l2, steps=1)]
    )
    assert np.array_equal(outs[1].labels, l2) and outs[1].confidence is None
    assert np.array_equal(outs[0].labels, pipe(occupancy=o1, base_labels=l1, steps=1).labels)
    assert np.array_equal(outs[2].base_labels, l2)


def test_base_runs_when_the_client_gives_no_labels(tiny):
    occupancy, _ = scene(9)
    base = OccupancyBase()
    out = RefinementPipeline(tiny, base=base)(occupancy=occupancy, steps=1)
    assert base.seen == (1, 1, *GRID)
    assert np.array_equal(out.base_labels, np.where(occupancy, 9, 0).astype(np.uint8))


def test_outputs_types_and_timings(tiny):
    occupancy, labels = scene(10)
    out = RefinementPipeline(tiny)(occupancy=occupancy, base_labels=labels, steps=1, tta="d4")
    assert out.labels.dtype == np.uint8 and out.labels.shape == GRID
    assert out.base_labels.dtype == np.uint8 and np.array_equal(out.base_labels, labels)
    assert out.bev.dtype == np.uint8 and np.array_equal(out.bev, bev_topmost(out.labels))
    assert out.probs is None and out.confidence.dtype == np.float32
    assert {"base", "bev", "refiner", "tta", "total", "refiner_steps"} <= set(out.timings)
    assert len(out.timings["refiner_steps"]) == 8
    assert out.timings["total"] >= out.timings["refiner"] > 0
    conditioning = out.timings["refiner_conditioning"]  # once a view: 8 views of one step each
    assert len(conditioning) == 8 and min(conditioning) > 0
    # the views' conditioning and steps are parts of the refiner stage, none counted twice
    assert sum(conditioning) + sum(out.timings["refiner_steps"]) <= out.timings["refiner"]


def test_bad_requests_are_named():
    occupancy, labels = scene(11)
    pipe = RefinementPipeline(Recorder())
    with pytest.raises(ValueError, match="train ids 0..19"):
        pipe(occupancy=occupancy, base_labels=(labels.astype(np.int64) + 20))
    with pytest.raises(ValueError, match="differs from occupancy"):
        pipe(occupancy=occupancy, base_labels=labels[:8])
    with pytest.raises(ValueError, match="binary"):
        pipe(occupancy=occupancy.astype(np.float32) * 2, base_labels=labels)
    with pytest.raises(ValueError, match="steps"):
        pipe(occupancy=occupancy, base_labels=labels, steps=-1)
    with pytest.raises(ValueError, match="occupancy is required"):
        pipe(base_labels=labels, steps=1)
    with pytest.raises(ValueError, match="no base model"):
        pipe(occupancy=occupancy)
    with pytest.raises(ValueError, match="divisible by 16"):
        pipe(occupancy=occupancy[:, :, :8], base_labels=labels[:, :, :8])
    with pytest.raises(ValueError, match="tta"):
        pipe(occupancy=occupancy, base_labels=labels, tta="d8")
    with pytest.raises(ValueError, match="integer"):
        pipe(occupancy=occupancy, base_labels=labels.astype(np.float32))
