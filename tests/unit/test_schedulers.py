"""The S2D2 schedule, posterior and samplers against independent computations (docs/method.md,
"Discrete diffusion")."""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest
import torch

from models.schedulers import (
    CorrectionScheduler,
    DiffusionSchedule,
    MultinomialScheduler,
    s2d2_posterior_log,
)

T = 100


def independent_alpha_bars(num=T, beta_start=1e-4, beta_end=0.1) -> list[float]:
    """ᾱ by a plain Python product over the linear β table."""
    out, prod = [], 1.0
    for i in range(num):
        beta = beta_start + (beta_end - beta_start) * i / (num - 1)
        prod *= 1.0 - beta
        out.append(prod)
    return out


def independent_timesteps(n: int) -> list[int]:
    """floor of the exact rational linspace(99, 0, n); every index when n >= 100."""
    if n >= T:
        return list(range(T - 1, -1, -1))
    if n == 1:
        return [T - 1]
    return [math.floor(Fraction(T - 1) - Fraction(T - 1) * i / (n - 1)) for i in range(n)]


def onehot(index, k, shape=()):
    x = torch.zeros((1, k, *shape), dtype=torch.float64)
    x[0, index] = 1.0
    return x


@pytest.mark.parametrize("n, expected", [(1, [99]), (2, [99, 0]), (4, [99, 66, 33, 0])])
def test_timesteps_match_spec_examples(n, expected):
    scheduler = CorrectionScheduler(DiffusionSchedule())
    assert scheduler.set_timesteps(n) == expected


@pytest.mark.parametrize("n", [1, 2, 3, 4, 8, 10, 99, 100, 250])
def test_timesteps_match_exact_rational_linspace(n):
    scheduler = CorrectionScheduler(DiffusionSchedule())
    assert scheduler.set_timesteps(n) == independent_timesteps(n)
    if n >= 100:
        assert scheduler.timesteps == list(range(99, -1, -1))


def test_alpha_bar_values_from_an_independent_product():
    schedule = DiffusionSchedule()
    reference = independent_alpha_bars()
    assert schedule.alpha_bars.dtype == torch.float64 and schedule.alpha_bars.shape == (T,)
    np.testing.assert_allclose(schedule.alpha_bars.numpy(), reference, rtol=1e-12)
    assert reference[99] == pytest.approx(5.62e-3, abs=5e-6)
    # the values quoted in docs/method.md, "Discrete diffusion"
    assert schedule.alpha_bars[99].item() == pytest.approx(5.62e-3, abs=5e-6)
    assert schedule.alpha_bars[33].item() == pytest.approx(0.562, abs=5e-4)
    assert schedule.alpha_bars[50].item() == pytest.approx(0.269, abs=5e-4)
    assert schedule.alpha_bars[66].item() == pytest.approx(0.101, abs=5e-4)
    assert schedule.alpha_bars_prev[0].item() == 1.0
    assert torch.equal(schedule.alpha_bars_prev[1:], schedule.alpha_bars[:-1])


def _transition(alpha: float, source: np.ndarray) -> np.ndarray:
    """Row-stochastic one-step matrix Q[prev, next] = α·[prev == next] + (1 − α)·source[next]."""
    k = source.shape[0]
    return alpha * np.eye(k) + (1.0 - alpha) * np.tile(source, (k, 1))


def brute_force_posterior(t: int, x_t: int, x0_probs: np.ndarray, source: np.ndarray) -> np.ndarray:
    """Bayes over an explicit Markov chain: p(x_{t−1}=k | x_t, x_0) ∝ Q_t[k, x_t] · Σ_i π_i Q̄_{t−1}[i, k],
    with Q̄_{t−1} the matrix product of the steps 0..t−1 (identity at t = 0). The posterior of
    docs/method.md, "Discrete diffusion" adds 1e-10 to each factor before taking logs; the same is done
    here so near-zero factors compare exactly."""
    betas = [1e-4 + (0.1 - 1e-4) * i / (T - 1) for i in range(T)]
    k = source.shape[0]
    cumulative = np.eye(k)
    for s in range(t):
        cumulative = cumulative @ _transition(1.0 - betas[s], source)
    step = _transition(1.0 - betas[t], source)
    unnormalised = (step[:, x_t] + 1e-10) * (x0_probs @ cumulative + 1e-10)
    return unnormalised / unnormalised.sum()


@pytest.mark.parametrize("t", [0, 1, 7, 50, 99])
def test_posterior_with_uniform_source_is_multinomial_diffusion_bayes(t):
    k = 4
    schedule = DiffusionSchedule()
    uniform = np.full(k, 1.0 / k)
    rng = np.random.default_rng(t)
    for x_t in range(k):
        for x0 in [np.eye(k)[2], rng.dirichlet(np.ones(k))]:
            log_q = s2d2_posterior_log(onehot(x_t, k), torch.tensor(x0)[None], torch.tensor(uniform)[None], t, schedule)
            got = log_q.exp()[0].numpy()
            np.testing.assert_allclose(got, brute_force_posterior(t, x_t, x0, uniform), atol=1e-8)


@pytest.mark.parametrize("t", [1, 33, 99])
def test_posterior_with_one_hot_source_hand_derived(t):
    # x_src = e_s, x_t = e_j, x_0 = e_i: the two factors are f1 = α_t·e_j + (1−α_t)·e_s and
    # f2 = ᾱ_{t−1}·e_i + (1−ᾱ_{t−1})·e_s; q ∝ (f1 + 1e-10)(f2 + 1e-10) (docs/method.md, "Discrete
    # diffusion"). With j = i ≠ s this is (up to the epsilon) q_j ∝ α_t·ᾱ_{t−1}, q_s ∝ (1−α_t)(1−ᾱ_{t−1});
    # with j, i, s distinct, q ≈ e_s.
    k, s = 5, 3
    schedule = DiffusionSchedule()
    alpha = 1.0 - (1e-4 + (0.1 - 1e-4) * t / (T - 1))
    alpha_bar_prev = independent_alpha_bars()[t - 1]
    for j, i in [(1, 1), (1, 4), (3, 0), (2, 3)]:
        f1, f2 = np.zeros(k), np.zeros(k)
        f1[j] += alpha
        f1[s] += 1 - alpha
        f2[i] += alpha_bar_prev
        f2[s] += 1 - alpha_bar_prev
        expected = (f1 + 1e-10) * (f2 + 1e-10)
        expected /= expected.sum()
        q = s2d2_posterior_log(onehot(j, k), onehot(i, k), onehot(s, k), t, schedule).exp()[0].numpy()
        np.testing.assert_allclose(q, expected, atol=1e-9)
    if t >= 33:  # far from t = 0 the epsilon is negligible and the closed forms above hold
        q = s2d2_posterior_log(onehot(1, k), onehot(4, k), onehot(s, k), t, schedule).exp()[0].numpy()
        np.testing.assert_allclose(q, np.eye(k)[s], atol=1e-6)
        q = s2d2_posterior_log(onehot(1, k), onehot(1, k), onehot(s, k), t, schedule).exp()[0].numpy()
        w_j, w_s = alpha * alpha_bar_prev, (1 - alpha) * (1 - alpha_bar_prev)
        assert q[1] == pytest.approx(w_j / (w_j + w_s), abs=1e-6)
        assert q[s] == pytest.approx(w_s / (w_j + w_s), abs=1e-6)


def test_posterior_is_normalised_and_batched_by_t():
    schedule = DiffusionSchedule()
    g = torch.Generator().manual_seed(0)
    x_t = torch.softmax(torch.randn(3, 6, 4, 4, generator=g), 1)
    x0 = torch.softmax(torch.randn(3, 6, 4, 4, generator=g), 1)
    src = torch.softmax(torch.randn(3, 6, 4, 4, generator=g), 1)
    t = torch.tensor([0, 50, 99])
    log_q = s2d2_posterior_log(x_t, x0, src, t, schedule)
    torch.testing.assert_close(log_q.exp().sum(1), torch.ones(3, 4, 4))
    for b in range(3):
        single = s2d2_posterior_log(x_t[b : b + 1], x0[b : b + 1], src[b : b + 1], int(t[b]), schedule)
        torch.testing.assert_close(log_q[b : b + 1], single)


def test_posterior_rejects_bad_inputs():
    schedule = DiffusionSchedule()
    x = torch.full((1, 4, 2), 0.25)
    with pytest.raises(ValueError, match="timestep"):
        s2d2_posterior_log(x, x, x, 100, schedule)
    with pytest.raises(ValueError, match="must match"):
        s2d2_posterior_log(x, x[:, :3], x, 5, schedule)


def test_correction_step_before_set_timesteps_raises():
    scheduler = CorrectionScheduler()
    x = torch.zeros(1, 3, 2)
    with pytest.raises(RuntimeError, match="set_timesteps"):
        scheduler.step(x, 99, x, x)
    scheduler.set_timesteps(4)
    with pytest.raises(ValueError, match="not in the schedule"):
        scheduler.step(x, 50, x, x)
    with pytest.raises(ValueError, match="positive integer"):
        scheduler.set_timesteps(0)


def test_correction_intermediate_step_moves_by_the_alpha_bar_gap():
    # x = one-hot(s) and a network certain of class c: x' = (1 − d)·e_s + d·e_c, d = ᾱ_0 − ᾱ_99
    k, s, c = 5, 1, 4
    alpha_bars = independent_alpha_bars()
    d = alpha_bars[0] - alpha_bars[99]
    scheduler = CorrectionScheduler(DiffusionSchedule())
    scheduler.set_timesteps(2)
    x_src = onehot(s, k).float()
    logits = torch.full((1, k), -60.0)
    logits[0, c] = 60.0
    out = scheduler.step(logits, 99, x_src, x_src)
    expected = torch.zeros(1, k)
    expected[0, s], expected[0, c] = 1 - d, d
    torch.testing.assert_close(out.prev_sample, expected, atol=1e-6, rtol=0)
    last = scheduler.step(logits, 0, out.prev_sample, x_src)
    torch.testing.assert_close(last.prev_sample, torch.softmax(logits, 1))


def test_temperature_cannot_change_the_single_step_argmax():
    scheduler = CorrectionScheduler()
    scheduler.set_timesteps(1)
    g = torch.Generator().manual_seed(1)
    logits = torch.randn(2, 20, 8, 8, 4, generator=g) * 3
    x = torch.zeros_like(logits)
    reference = scheduler.step(logits, 99, x, x).prev_sample.argmax(1)
    for tau in (0.25, 0.5, 2.0, 7.0):
        assert torch.equal(scheduler.step(logits, 99, x, x, temperature=tau).prev_sample.argmax(1), reference)


def test_multinomial_sampler_is_seeded_and_draws_from_the_posterior():
    schedule = DiffusionSchedule()
    scheduler = MultinomialScheduler(schedule)
    assert scheduler.set_timesteps() == list(range(99, -1, -1))
    k, n = 3, 20000
    sample = MultinomialScheduler.initial_sample((1, k, n))
    torch.testing.assert_close(sample.sum(1), torch.ones(1, n))
    logits = torch.tensor([2.0, 0.0, -1.0]).view(1, k, 1).expand(1, k, n).contiguous()
    a = scheduler.step(logits, 50, sample, torch.Generator().manual_seed(7))
    b = scheduler.step(logits, 50, sample, torch.Generator().manual_seed(7))
    assert torch.equal(a.prev_sample, b.prev_sample)
    assert torch.equal(a.prev_sample.sum(1), torch.ones(1, n))
    # empirical frequencies match the posterior it reports (4 standard errors)
    p = a.log_probs.exp()[0, :, 0].double()
    freq = a.prev_sample[0].double().mean(1)
    assert torch.all((freq - p).abs() < 4 * torch.sqrt(p * (1 - p) / n) + 1e-9)


def test_strided_multinomial_step_is_bayes_over_the_skipped_steps():
    # timesteps [99, 66, 33, 0]: from t = 66 to 33 the sampler uses the 33-step jump posterior
    k, t, t_next = 4, 66, 33
    betas = [1e-4 + (0.1 - 1e-4) * i / (T - 1) for i in range(T)]
    uniform = np.full(k, 1.0 / k)
    jump = np.eye(k)
    for s in range(t_next + 1, t + 1):
        jump = jump @ _transition(1.0 - betas[s], uniform)
    marginal = np.eye(k)
    for s in range(t_next + 1):
        marginal = marginal @ _transition(1.0 - betas[s], uniform)
    x0 = np.array([0.1, 0.6, 0.2, 0.1])
    scheduler = MultinomialScheduler(DiffusionSchedule())
    assert scheduler.set_timesteps(4) == [99, 66, 33, 0]
    for x_t in range(k):
        out = scheduler.step(
            torch.log(torch.tensor(x0, dtype=torch.float32)).view(1, k),
            t,
            onehot(x_t, k).float(),
            torch.Generator().manual_seed(0),
        )
        expected = (jump[:, x_t] + 1e-10) * (x0 @ marginal + 1e-10)
        np.testing.assert_allclose(out.log_probs.exp()[0].numpy(), expected / expected.sum(), atol=1e-6)
