"""The S2D2 correction sampler (docs/method.md, "Discrete diffusion") as a diffusers-style scheduler:
``set_timesteps(N)`` then ``step(model_logits, t, sample, x_src)`` once per timestep. Deterministic: no
randomness anywhere."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from models.schedulers.schedule import DiffusionSchedule


@dataclass
class CorrectionStepOutput:
    """``prev_sample``: the next state ``[B, K, ...]`` float32 (probabilities along dim 1; x̂_0 at the
    last step); ``pred_original_sample``: x̂_0 = softmax(logits / τ), same shape."""

    prev_sample: torch.Tensor
    pred_original_sample: torch.Tensor


def correction_timesteps(num_steps: int, num_timesteps: int = 100) -> list[int]:
    """integer linspace(T−1, 0, N) (N=1 → [T−1]); N ≥ T → every index T−1..0."""
    n = int(num_steps)
    if n != num_steps or n < 1:
        raise ValueError(f"the number of steps must be a positive integer, got {num_steps!r}")
    if n >= num_timesteps:
        return list(range(num_timesteps - 1, -1, -1))
    return [int(v) for v in np.linspace(num_timesteps - 1, 0, n, dtype=int)]


class CorrectionScheduler:
    """x ← x + (ᾱ_{t_next} − ᾱ_t)·(x̂_0 − x_src), clamp at 0, renormalise over classes; last step x ← x̂_0."""

    def __init__(self, schedule: DiffusionSchedule | None = None):
        self.schedule = schedule or DiffusionSchedule()
        self.timesteps: list[int] = []

    def set_timesteps(self, num_steps: int) -> list[int]:
        self.timesteps = correction_timesteps(num_steps, self.schedule.num_timesteps)
        return self.timesteps

    def _next_timestep(self, t: int) -> int | None:
        if not self.timesteps:
            raise RuntimeError("call set_timesteps(N) before step()")
        if t not in self.timesteps:
            raise ValueError(f"timestep {t} is not in the schedule {self.timesteps}")
        i = self.timesteps.index(t)
        return self.timesteps[i + 1] if i + 1 < len(self.timesteps) else None

    def step(
        self, model_logits: torch.Tensor, t, sample: torch.Tensor, x_src: torch.Tensor, temperature: float = 1.0
    ) -> CorrectionStepOutput:
        """``model_logits``, ``sample``, ``x_src``: ``[B, K, ...]`` float; ``t``: int (shared by the batch)."""
        if isinstance(t, torch.Tensor):
            values = t.flatten().unique().tolist()
            if len(values) != 1:
                raise ValueError(f"the correction scheduler steps the whole batch at one timestep, got {values}")
            t = values[0]
        t = int(t)
        t_next = self._next_timestep(t)
        if not temperature > 0:
            raise ValueError(f"temperature must be > 0, got {temperature}")
        if model_logits.shape != sample.shape or sample.shape != x_src.shape:
            raise ValueError(
                f"logits {tuple(model_logits.shape)}, sample {tuple(sample.shape)} and x_src "
                f"{tuple(x_src.shape)} must have the same shape"
            )
        logits = model_logits if temperature == 1.0 else model_logits / temperature
        x0_hat = torch.softmax(logits, dim=1)
        if t_next is None:
            return CorrectionStepOutput(prev_sample=x0_hat, pred_original_sample=x0_hat)
        alpha_bars = self.schedule.alpha_bars
        coeff = float(alpha_bars[t_next] - alpha_bars[t])
        moved = (sample + coeff * (x0_hat - x_src)).clamp_min(0.0)
        moved = moved / moved.sum(dim=1, keepdim=True).clamp_min(1e-12)
        return CorrectionStepOutput(prev_sample=moved, pred_original_sample=x0_hat)
