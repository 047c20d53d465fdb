"""Diffusion schedule, the S2D2 posterior, the correction scheduler and the SGSC multinomial sampler:
plain config-backed classes (no nn.Module), the only place the schedule math lives."""

from models.schedulers.correction import CorrectionScheduler, CorrectionStepOutput, correction_timesteps
from models.schedulers.multinomial import MultinomialScheduler, MultinomialStepOutput, sample_categorical
from models.schedulers.schedule import DiffusionSchedule, posterior_log, s2d2_posterior_log

__all__ = [
    "DiffusionSchedule",
    "s2d2_posterior_log",
    "posterior_log",
    "CorrectionScheduler",
    "CorrectionStepOutput",
    "correction_timesteps",
    "MultinomialScheduler",
    "MultinomialStepOutput",
    "sample_categorical",
]
