"""The pipeline's labels and confidence from the fused probabilities: ``labels_and_confidence`` (the
fast path: the maximum, then the first class equal to it) gives exactly ``torch.argmax`` (first maximal
class on ties) and ``torch.amax`` over the class axis, including ties, batches, float64 and NaN; and
the pipeline's outputs equal that plain reference computed from its own returned probabilities;
``one_hot_channels`` equals ``F.one_hot`` moved to the channel axis."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from models.backends.base import ForwardBackend
from models.geometry import bev_topmost
from models.labels import labels_and_confidence, one_hot_channels
from models.pipeline import PipelineRequest, RefinementPipeline
from support_refiner import small_scene

GRID = (16, 16, 16)


def reference(probs: torch.Tensor):
    """The plain computation the fast path replaces."""
    return probs.argmax(dim=1), probs.amax(dim=1)


def assert_same(probs: torch.Tensor):
    labels, confidence = labels_and_confidence(probs)
    ref_labels, ref_confidence = reference(probs)
    assert torch.equal(labels.to(torch.int64), ref_labels)
    assert confidence.dtype == probs.dtype
    assert torch.equal(confidence.nan_to_num(-1.0), ref_confidence.nan_to_num(-1.0))  # NaN where it is NaN
    return labels


@pytest.mark.parametrize("batch", [1, 3])
def test_softmax_probabilities_match_argmax_and_amax(batch):
    g = torch.Generator().manual_seed(batch)
    probs = torch.softmax(torch.randn(batch, 20, 8, 8, 8, generator=g) * 3, dim=1)
    labels = assert_same(probs)
    assert labels.dtype == torch.uint8 and labels.shape == (batch, 8, 8, 8)


def test_ties_give_the_first_maximal_class():
    g = torch.Generator().manual_seed(0)
    # four levels over 20 classes: most voxels have several classes tying at the maximum
    probs = torch.randint(0, 4, (2, 20, 6, 6, 6), generator=g).to(torch.float32) / 4
    ties = ((probs == probs.amax(dim=1, keepdim=True)).sum(dim=1) > 1).float().mean()
    assert ties > 0.5
    labels = assert_same(probs)
    # hand-made columns: all equal -> class 0; classes 3 and 7 tie at the top -> 3
    flat = torch.zeros(1, 20, 1, 1, 2)
    flat[0, 3, 0, 0, 1] = flat[0, 7, 0, 0, 1] = 0.5
    assert labels_and_confidence(flat)[0].flatten().tolist() == [0, 3]
    assert labels.max() < 20


def test_permuted_layouts_give_the_same_labels():
    g = torch.Generator().manual_seed(2)
    stored = torch.randint(0, 3, (2, 20, 5, 7, 6), generator=g).float()  # [B, K, Z, X, Y] in memory, ties
    probs = stored.permute(0, 1, 3, 4, 2)  # seen as [B, K, X, Y, Z], as a 2D-BEV base returns its logits
    labels = assert_same(probs)
    assert labels.shape == (2, 7, 6, 5) and labels.is_contiguous()


def test_float64_and_nan_and_many_classes_follow_the_reference():
    g = torch.Generator().manual_seed(1)
    assert_same(torch.softmax(torch.randn(1, 20, 4, 4, 4, generator=g, dtype=torch.float64), dim=1))
    with_nan = torch.softmax(torch.randn(1, 20, 4, 4, 4, generator=g), dim=1)
    with_nan[0, 5, 1, 2, 3] = float("nan")
    assert_same(with_nan)
    assert_same(torch.softmax(torch.randn(1, 300, 2, 2, 2, generator=g), dim=1))  # labels beyond uint8


class RandomLogits(ForwardBackend):
    """A stand-in refiner: fixed-seed logits of the input's shape."""

    name = "random-logits"

    def forward(self, x_t, t, x_src, bev, lidar):
        g = torch.Generator().manual_seed(int(t[0]))
        return torch.randn(x_t.shape, generator=g) * 2


@pytest.mark.parametrize("steps, tta", [(1, "none"), (2, "none"), (1, "d4")])
def test_pipeline_outputs_equal_the_reference_from_its_probabilities(steps, tta):
    scenes = [small_scene(seed, GRID) for seed in (1, 2)]
    pipe = RefinementPipeline(RandomLogits())
    outs = pipe.run_batch([PipelineRequest(o, l, steps=steps, tta=tta, return_probs=True) for o, l in scenes])
    for out in outs:
        probs = torch.from_numpy(out.probs)[None]
        ref_labels, ref_confidence = reference(probs)
        assert out.labels.dtype == np.uint8 and np.array_equal(out.labels, ref_labels[0].numpy())
        assert out.confidence.dtype == np.float32 and np.array_equal(out.confidence, ref_confidence[0].numpy())
        assert np.array_equal(out.bev, bev_topmost(ref_labels[0].numpy()).astype(np.uint8))


@pytest.mark.parametrize("shape", [(2, 5, 4, 3), (1, 6, 6)])
def test_one_hot_channels_equals_torch_one_hot(shape):
    g = torch.Generator().manual_seed(len(shape))
    labels = torch.randint(0, 20, shape, generator=g)
    expected = torch.nn.functional.one_hot(labels, 20).movedim(-1, 1).to(torch.float32)
    for dtype in (torch.int64, torch.uint8):
        out = one_hot_channels(labels.to(dtype), 20)
        assert out.dtype == torch.float32 and torch.equal(out, expected) and out.stride() == expected.stride()
    with pytest.raises(ValueError, match="0..19"):
        one_hot_channels(labels + 1, 20)


class TiedLogitsBase(torch.nn.Module):
    """A stand-in SSCBase whose logits take four levels, so classes tie at the maximum almost everywhere."""

    needs_scan = False

    def forward(self, occupancy, scans=None):
        g = torch.Generator().manual_seed(7)
        self.logits = torch.randint(0, 4, (occupancy.shape[0], 20, *occupancy.shape[2:]), generator=g).float()
        return self.logits


def test_base_labels_are_the_first_maximal_class_of_the_base_logits():
    occupancy, _ = small_scene(3, GRID)
    base = TiedLogitsBase()
    out = RefinementPipeline(RandomLogits(), base=base)(occupancy=occupancy, steps=1)
    assert np.array_equal(out.base_labels, base.logits.argmax(dim=1)[0].numpy())


@pytest.mark.parametrize("steps", [1, 2])
def test_the_one_pass_last_step_gives_the_labels_of_the_probabilities(steps, monkeypatch):
    """A backend with ``final_labels`` (the fast paths) takes a one-view request's last step straight to
    labels and confidence; they are those of the probabilities the other route returns."""
    from models.backends.paths import build_backend
    from models.refiner import S2D2Denoiser

    torch.manual_seed(0)
    backend = build_backend("fast", S2D2Denoiser("s2d2-small").eval(), "cpu")
    pipe = RefinementPipeline(backend)
    scenes = [small_scene(seed, GRID) for seed in (4, 5)]
    with_probs = pipe.run_batch([PipelineRequest(o, l, steps=steps, return_probs=True) for o, l in scenes])
    calls = []
    real = backend.final_labels
    monkeypatch.setattr(backend, "final_labels", lambda *a, **k: calls.append(1) or real(*a, **k))
    outs = pipe.run_batch([PipelineRequest(o, l, steps=steps) for o, l in scenes])
    assert calls == [1]  # one call for the batch, on its last step
    for out, ref in zip(outs, with_probs):
        probs = torch.from_numpy(ref.probs)[None]
        assert out.probs is None and out.labels.dtype == np.uint8
        assert np.array_equal(out.labels, probs.argmax(dim=1)[0].numpy())
        assert out.confidence.dtype == np.float32
        np.testing.assert_allclose(out.confidence, probs.amax(dim=1)[0].numpy(), rtol=1e-6, atol=0)
        assert np.array_equal(out.bev, ref.bev) and np.array_equal(out.base_labels, ref.base_labels)
    # TTA and a temperature other than 1 take the probabilities: no one-pass call
    pipe.run_batch([PipelineRequest(*scenes[0], steps=steps, tta="d4")])
    pipe.run_batch([PipelineRequest(*scenes[0], steps=steps, temperature=0.5)])
    assert calls == [1]
