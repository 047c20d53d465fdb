"""The SGSC multinomial sampler (docs/method.md, "SGSC"): start from uniform 1/K, draw x_{t−1} ~ p_θ(x_{t−1} | x_t)
at every timestep with a seeded generator, argmax of the final draw. p_θ is the S2D2 posterior with
x_src = uniform and x_0 = softmax(logits)."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from models.schedulers.correction import correction_timesteps
from models.schedulers.schedule import DiffusionSchedule, posterior_log, s2d2_posterior_log


@dataclass
class MultinomialStepOutput:
    """``prev_sample``: a one-hot draw ``[B, K, ...]`` float32; ``pred_original_sample``: x̂_0;
    ``log_probs``: the posterior it was drawn from."""

    prev_sample: torch.Tensor
    pred_original_sample: torch.Tensor
    log_probs: torch.Tensor


def sample_categorical(log_probs: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
    """One draw per site from ``log_probs`` ``[B, K, ...]`` (Gumbel-max), one-hot float32 along dim 1."""
    u = torch.rand(log_probs.shape, generator=generator, device=log_probs.device, dtype=torch.float32)
    gumbel = -torch.log(-torch.log(u.clamp(1e-20, 1.0)) + 1e-20)
    index = torch.argmax(log_probs.float() + gumbel, dim=1)
    return torch.nn.functional.one_hot(index, log_probs.shape[1]).movedim(-1, 1).to(torch.float32)


class MultinomialScheduler:
    """``set_timesteps(n)``: n = T gives every index T−1..0 (the SGSC sampler); n < T strides through
    evenly spaced indices with the jump posterior (α = ᾱ_t / ᾱ_{t_next}). ``initial_sample(shape)``:
    uniform 1/K. ``step(model_logits, t, sample, generator=None, temperature=1.0)``."""

    def __init__(self, schedule: DiffusionSchedule | None = None):
        self.schedule = schedule or DiffusionSchedule()
        self.timesteps: list[int] = []

    def set_timesteps(self, num_steps: int | None = None) -> list[int]:
        n = self.schedule.num_timesteps if num_steps is None else num_steps
        self.timesteps = correction_timesteps(n, self.schedule.num_timesteps)
        return self.timesteps

    @staticmethod
    def initial_sample(shape, device="cpu") -> torch.Tensor:
        """Uniform ``[B, K, ...]`` float32 (the SGSC source)."""
        return torch.full(tuple(shape), 1.0 / shape[1], dtype=torch.float32, device=device)

    def step(
        self,
        model_logits: torch.Tensor,
        t,
        sample: torch.Tensor,
        generator: torch.Generator | None = None,
        temperature: float = 1.0,
    ) -> MultinomialStepOutput:
        if not self.timesteps:
            raise RuntimeError("call set_timesteps() before step()")
        t = int(t)
        if t not in self.timesteps:
            raise ValueError(f"timestep {t} is not in the schedule {self.timesteps}")
        if not temperature > 0:
            raise ValueError(f"temperature must be > 0, got {temperature}")
        if model_logits.shape != sample.shape:
            raise ValueError(f"logits {tuple(model_logits.shape)} and sample {tuple(sample.shape)} differ")
        x0_hat = torch.softmax(model_logits / temperature, dim=1)
        uniform = torch.full_like(sample, 1.0 / sample.shape[1])
        i = self.timesteps.index(t)
        t_next = self.timesteps[i + 1] if i + 1 < len(self.timesteps) else None
        contiguous = t_next is None or t_next == t - 1
        if contiguous:
            log_q = s2d2_posterior_log(sample, x0_hat, uniform, t, self.schedule)
        else:
            ab = self.schedule.alpha_bars
            alpha = float(ab[t] / ab[t_next])
            log_q = posterior_log(sample, x0_hat, uniform, alpha, float(ab[t_next]))
        draw = sample_categorical(log_q, generator)
        return MultinomialStepOutput(prev_sample=draw, pred_original_sample=x0_hat, log_probs=log_q)
