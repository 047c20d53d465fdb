"""The S2D2 diffusion schedule and posterior (docs/method.md, "Discrete diffusion"): the one place this math lives.

β_t linear from 1e-4 to 0.1 over T = 100 steps (indices 0..T-1), α_t = 1 − β_t, ᾱ_t = Π_{s≤t} α_s,
ᾱ_prev(t) = ᾱ_{t−1} with 1.0 before index 0. The trainer and both samplers call
:func:`s2d2_posterior_log`.
"""

from __future__ import annotations

import torch

LOG_EPS = 1e-10


class DiffusionSchedule:
    """``betas``, ``alphas``, ``alpha_bars``, ``alpha_bars_prev``: float64 tensors ``[T]``."""

    def __init__(self, num_timesteps: int = 100, beta_start: float = 1e-4, beta_end: float = 0.1):
        if int(num_timesteps) < 1:
            raise ValueError(f"num_timesteps must be >= 1, got {num_timesteps}")
        if not 0.0 <= beta_start <= beta_end < 1.0:
            raise ValueError(f"need 0 <= beta_start <= beta_end < 1, got {beta_start}, {beta_end}")
        self.num_timesteps = int(num_timesteps)
        self.beta_start, self.beta_end = float(beta_start), float(beta_end)
        self.betas = torch.linspace(self.beta_start, self.beta_end, self.num_timesteps, dtype=torch.float64)
        self.alphas = 1.0 - self.betas
        self.alpha_bars = torch.cumprod(self.alphas, dim=0)
        self.alpha_bars_prev = torch.cat([torch.ones(1, dtype=torch.float64), self.alpha_bars[:-1]])

    def to_dict(self) -> dict:
        return {
            "type": "linear",
            "num_timesteps": self.num_timesteps,
            "beta_start": self.beta_start,
            "beta_end": self.beta_end,
        }

    @classmethod
    def from_dict(cls, data: dict | None) -> "DiffusionSchedule":
        data = dict(data or {})
        kind = data.pop("type", "linear")
        if kind != "linear":
            raise ValueError(f"unknown schedule type {kind!r}; only 'linear' is defined")
        return cls(**data)

    def check_timestep(self, t) -> None:
        values = t.flatten().tolist() if isinstance(t, torch.Tensor) else [t]
        for v in values:
            if int(v) != v or not 0 <= int(v) < self.num_timesteps:
                raise ValueError(f"timestep {v} outside 0..{self.num_timesteps - 1}")

    def __repr__(self) -> str:
        return f"DiffusionSchedule(num_timesteps={self.num_timesteps}, beta_start={self.beta_start}, beta_end={self.beta_end})"


def _per_sample(values: torch.Tensor, t, like: torch.Tensor) -> torch.Tensor:
    """Schedule values at ``t`` (int or ``[B]``) shaped ``[B, 1, 1, ...]`` (or scalar) in ``like``'s dtype."""
    if isinstance(t, torch.Tensor) and t.ndim > 0:
        v = values.to(like.device)[t.long().to(like.device)]
        return v.view(-1, *([1] * (like.ndim - 1))).to(like.dtype)
    return values[int(t)].to(like.dtype).to(like.device)


def posterior_log(x_t: torch.Tensor, x_0: torch.Tensor, x_src: torch.Tensor, alpha, alpha_bar_prev) -> torch.Tensor:
    """log q ∝ log[α·x_t + (1−α)·x_src + ε] + log[ᾱ_prev·x_0 + (1−ᾱ_prev)·x_src + ε], normalised over
    dim 1 (classes). ``alpha``/``alpha_bar_prev``: scalars or tensors broadcastable to ``x_t``."""
    forward = torch.log(alpha * x_t + (1.0 - alpha) * x_src + LOG_EPS)
    marginal = torch.log(alpha_bar_prev * x_0 + (1.0 - alpha_bar_prev) * x_src + LOG_EPS)
    unnormalised = forward + marginal
    return unnormalised - torch.logsumexp(unnormalised, dim=1, keepdim=True)


def s2d2_posterior_log(
    x_t: torch.Tensor, x_0: torch.Tensor, x_src: torch.Tensor, t, schedule: DiffusionSchedule
) -> torch.Tensor:
    """q(x_{t−1} | x_t, x_0, x_src) in log space (docs/method.md, "Discrete diffusion").

    ``x_t``, ``x_0``, ``x_src``: ``[B, K, ...]`` float probabilities along dim 1 (one-hot or soft; the
    model's reverse passes softmax(logits) as ``x_0``; ``x_src`` = 1/K recovers multinomial diffusion).
    ``t``: int or ``[B]`` int64 timestep indices 0..T−1. Returns ``[B, K, ...]`` log-probabilities
    (logsumexp over dim 1 is 0)."""
    if x_t.shape != x_0.shape or x_t.shape != x_src.shape:
        raise ValueError(f"x_t {tuple(x_t.shape)}, x_0 {tuple(x_0.shape)} and x_src {tuple(x_src.shape)} must match")
    if x_t.ndim < 2:
        raise ValueError(f"need [B, K, ...] tensors, got shape {tuple(x_t.shape)}")
    schedule.check_timestep(t)
    if isinstance(t, torch.Tensor) and t.ndim > 0 and t.shape[0] != x_t.shape[0]:
        raise ValueError(f"t has {t.shape[0]} entries for a batch of {x_t.shape[0]}")
    alpha = _per_sample(schedule.alphas, t, x_t)
    alpha_bar_prev = _per_sample(schedule.alpha_bars_prev, t, x_t)
    return posterior_log(x_t, x_0, x_src, alpha, alpha_bar_prev)
