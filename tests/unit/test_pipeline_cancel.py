"""The pipeline's cancellation check: asked before every correction step of every view, it stops a
batch within one step (:class:`PipelineCancelled`, counting the forwards run and timing the last), between
TTA views too; a check that never fires changes nothing."""

from __future__ import annotations

import time

import numpy as np
import pytest

from models.pipeline import PipelineCancelled, PipelineRequest, RefinementPipeline
from support_refiner import small_scene

GRID = (16, 16, 16)


class CountingRefiner:
    """A stand-in refiner: counts its forwards, returns zero logits (a uniform x̂_0); a forward takes at
    least ``sleep_s``."""

    name = "counting"

    def __init__(self, sleep_s: float = 0.0):
        self.forwards = 0
        self.sleep_s = sleep_s

    def prepare(self, x_src, bev, lidar):
        return None

    def step(self, x_t, t, cond, first=False):
        import torch

        self.forwards += 1
        time.sleep(self.sleep_s)
        return torch.zeros_like(x_t)


def request(steps: int, tta: str = "none") -> PipelineRequest:
    occupancy, labels = small_scene(1, GRID)
    return PipelineRequest(occupancy=occupancy, base_labels=labels, steps=steps, tta=tta)


@pytest.mark.parametrize("stop_after", [0, 1, 3])
def test_a_cancelled_batch_stops_within_one_step(stop_after):
    refiner = CountingRefiner(sleep_s=0.05)
    with pytest.raises(PipelineCancelled) as stopped:
        RefinementPipeline(refiner).run_batch([request(steps=8)], cancelled=lambda: refiner.forwards >= stop_after)
    assert refiner.forwards == stop_after  # not one forward after the check said stop
    assert stopped.value.steps == stop_after
    last = stopped.value.last_step_s  # the last step's own seconds: at least its forward's sleep
    assert (last is None) if stop_after == 0 else (0.05 <= last < 0.05 * stop_after + 1.0), last


def test_the_check_is_asked_between_tta_views():
    refiner = CountingRefiner()
    steps = 2
    with pytest.raises(PipelineCancelled):
        # stop once the first view is done: the second view's first step never runs
        RefinementPipeline(refiner).run_batch([request(steps, "d4")], cancelled=lambda: refiner.forwards >= steps)
    assert refiner.forwards == steps


def test_a_check_that_never_fires_changes_nothing():
    plain = RefinementPipeline(CountingRefiner()).run_batch([request(steps=3, tta="d4")])[0]
    asked = []
    checked = RefinementPipeline(CountingRefiner()).run_batch(
        [request(steps=3, tta="d4")], cancelled=lambda: asked.append(1) and False
    )[0]
    np.testing.assert_array_equal(plain.labels, checked.labels)
    assert len(asked) == 3 * 8  # once before each step of each of the 8 views
