"""The compute budget (``service.batching.ComputeBudget``): a request's price is the base plus, for each
TTA view, the refiner's measured conditioning and steps x its step time; the default limit (``max_request_cost``, seconds)
admits steps=4 with D4 and refuses steps=100 with D4 at the bundled refiner's CPU speed (the issue's
figure: about 35 s a D4 step, 8 views); its prices are the batcher's service-time estimate for a key
never measured, so a cold server's Retry-After comes from the warm-up's step time."""

from __future__ import annotations

import asyncio

import pytest

from service.batching import Batcher, ComputeBudget
from service.errors import UnprocessableInput
from service.inference import BatchKey
from service.settings import ServiceSettings

CPU_D4_STEP_S = 35.0  # one correction step over the 8 D4 views, bundled refiner, CPU (issue 27)
CPU_BASE_S = 1.0


def measured(step_s: float, base_s: float) -> ComputeBudget:
    budget = ComputeBudget(ServiceSettings().max_request_cost)
    budget.observe("s2d2", "lmscnet", {"refiner_steps": [step_s, step_s], "base": base_s})
    return budget


def test_the_default_admits_4_d4_steps_and_refuses_100_at_cpu_speed():
    budget = measured(CPU_D4_STEP_S / 8, CPU_BASE_S)
    budget.check("s2d2", "lmscnet", 4, 8, "d4")  # 4 x 35 s + 1 s = 141 s
    with pytest.raises(UnprocessableInput) as refused:
        budget.check("s2d2", "lmscnet", 100, 8, "d4")  # 3,501 s
    message = refused.value.message
    assert "GSSC_MAX_REQUEST_COST" in message and "limit of 300 s" in message and "3501.0 s" in message


def test_the_price_is_base_plus_steps_times_views_times_the_step_time():
    budget = measured(0.5, 2.0)
    assert budget.price("s2d2", "lmscnet", 3, 8) == pytest.approx(2.0 + 3 * 8 * 0.5)
    assert budget.price("s2d2", None, 3, 1) == pytest.approx(1.5)  # a client base: no base runs
    assert budget.price("s2d2", "lmscnet", 0, 8) == pytest.approx(2.0)
    assert budget.price("other", "lmscnet", 1, 1) is None  # not measured yet: admitted unpriced
    budget.observe("s2d2", "lmscnet", {"refiner_steps": [1.5], "base": 2.0})
    assert budget.step_s["s2d2"] == pytest.approx(0.7 * 0.5 + 0.3 * 1.5)  # a moving average


def test_a_views_conditioning_is_priced_once_whatever_its_step_count():
    """A warm-up of few steps must not price each step of a longer request with the conditioning its
    view prepared once: 2 views x 3 steps of 0.1 s, each view's conditioning 0.2 s."""
    budget = ComputeBudget(ServiceSettings().max_request_cost)
    timings = {"refiner_steps": [0.1] * 6, "refiner_conditioning": [0.2, 0.2], "base": 0.5}
    budget.observe("s2d2", "lmscnet", timings)
    assert budget.step_s["s2d2"] == pytest.approx(0.1) and budget.cond_s["s2d2"] == pytest.approx(0.2)
    assert budget.price("s2d2", "lmscnet", 3, 2) == pytest.approx(0.5 + 0.6 + 0.4)  # the run observed
    assert budget.price("s2d2", "lmscnet", 8, 8) == pytest.approx(0.5 + 8 * (0.2 + 8 * 0.1))  # not 8 x 8 x 0.3
    assert budget.price("s2d2", None, 1, 1) == pytest.approx(0.3)
    assert budget.price("s2d2", "lmscnet", 0, 8) == pytest.approx(0.5)  # no step: no view is prepared


def test_a_cold_batcher_estimates_an_unseen_key_from_the_budget():
    budget = measured(0.25, 0.5)

    def estimate(key: BatchKey) -> float | None:
        return budget.price(key.refiner, key.base, key.steps, 8 if key.tta == "d4" else 1)

    async def run() -> tuple[float, float]:
        batcher = Batcher(
            lambda key, payloads: payloads, max_batch_size=1, max_wait_s=0, queue_size=4, estimate=estimate
        )
        unseen = batcher.service_s(BatchKey("s2d2", "lmscnet", 8, "none"))
        batcher.observe(BatchKey("s2d2", "lmscnet", 8, "none"), 9.0)  # once measured, the measurement wins
        return unseen, batcher.service_s(BatchKey("s2d2", "lmscnet", 8, "none"))

    unseen, seen = asyncio.run(run())
    assert unseen == pytest.approx(0.5 + 8 * 0.25) and seen == 9.0


def test_refiners_of_one_network_on_one_path_are_measured_once():
    """``measure_costs`` runs the warm pipeline of the first refiner of each (architecture, config,
    execution path); a second refiner of that network takes its times, one of another config is run."""
    from types import SimpleNamespace

    from service.app import MEASURE_RUNS, measure_costs

    class Pipe:
        def __init__(self, step_s: float):
            self.step_s, self.calls = step_s, 0

        def __call__(self, occupancy, steps, base_labels=None):
            self.calls += 1
            return SimpleNamespace(timings={"refiner_steps": [self.step_s] * steps, "base": 0.25})

    def card(config: dict):
        return SimpleNamespace(card=SimpleNamespace(architecture="s2d2", config=config))

    pipes = {"a": Pipe(1.0), "b": Pipe(9.0), "c": Pipe(3.0)}
    models = {"a": card({"preset": "small"}), "b": card({"preset": "small"}), "c": card({"preset": "tiny"})}
    repository = SimpleNamespace(
        grid_shape=(8, 8, 4),
        default_base="lmscnet",
        models=models,
        refiner_names=lambda: ["a", "b", "c"],
        compiles=lambda refiner: False,
        execution_path_of=lambda refiner: "eager",
        pipeline=lambda refiner, base: pipes[refiner],
    )
    budget = ComputeBudget(ServiceSettings().max_request_cost)
    measure_costs(repository, budget)
    assert [pipes[n].calls for n in "abc"] == [MEASURE_RUNS, 0, MEASURE_RUNS]
    assert budget.step_s == {"a": 1.0, "b": 1.0, "c": 3.0}
    assert budget.base_s == {"lmscnet": 0.25}
    # another path is another network's cost
    for pipe in pipes.values():
        pipe.calls = 0
    repository.execution_path_of = lambda refiner: "fast" if refiner == "b" else "eager"
    measure_costs(repository, ComputeBudget(ServiceSettings().max_request_cost))
    assert [pipes[n].calls for n in "abc"] == [MEASURE_RUNS, MEASURE_RUNS, MEASURE_RUNS]
