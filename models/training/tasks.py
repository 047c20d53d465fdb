"""What each training task builds and how it turns a batch into a loss.

- ``base``: an SSC base (LMSCNet / LMSCNet-SS) on the input sweep, LMSCNet's multi-scale CE.
- ``refiner``: S²D² conditioned on a frozen base's prediction (one-hot x_src, the base-derived
  BEV, the sweep occupancy), the full objective of docs/method.md, "Training objective" on a hard draw from x_t.
- ``sgsc``: the same denoiser with a uniform source (multinomial diffusion, docs/method.md, "SGSC"), conditioned on
  the BEV of the base prediction (or of the ground truth when the pool has no base predictions) and
  the sweep occupancy through the LiDAR encoder; the same objective.

Every random choice of a sample (its timestep, its draw) comes from a generator seeded by
(seed, sample position), so the loss of a position does not depend on which process computes it.
"""

from __future__ import annotations

import logging

import torch
from torch import nn

from models.geometry import bev_topmost
from models.registry import ARCHITECTURES
from models.semkitti import NUM_CLASSES
from models.training.datasets import sample_seed
from models.training.losses import (
    DiffusionLossConfig,
    class_balanced_weights,
    diffusion_objective,
    draw_training_state,
    enet_class_weights,
    lmscnet_class_weights,
    lmscnet_loss,
    one_hot_grid,
)

log = logging.getLogger(__name__)


def build_model(architecture: str, config: dict) -> nn.Module:
    """Build ``architecture`` from the registry (importing the packages that register it)."""
    import models.bases  # noqa: F401  (registers the bases)
    import models.refiner  # noqa: F401  (registers "s2d2")

    if architecture == "sgsc" and "sgsc" not in ARCHITECTURES:
        # SGSC shares the denoiser architecture (same network, separate weights: docs/method.md, "SGSC")
        architecture = "s2d2"
    return ARCHITECTURES.get(architecture)(dict(config))


class BaseTask:
    """LMSCNet-family base training."""

    kind = "base"
    needs_base_predictions = False

    def __init__(self, loss_config: dict, schedule_config: dict | None = None):
        """``loss_config``: ``class_weights`` = ``lmscnet`` (default, 1 / ln(count)) or ``enet``
        (1 / ln(c + fraction), with ``enet_c``, default 1.1)."""
        cfg = dict(loss_config or {})
        kind = cfg.pop("class_weights", "lmscnet")
        enet_c = float(cfg.pop("enet_c", 1.1))
        if cfg:
            raise ValueError(f"unknown base loss options {sorted(cfg)}; known: class_weights, enet_c")
        if kind == "lmscnet":
            self.class_weights = lmscnet_class_weights()
        elif kind == "enet":
            self.class_weights = enet_class_weights(c=enet_c)
        else:
            raise ValueError(f"loss.class_weights must be 'lmscnet' or 'enet', got {kind!r}")
        self.schedule = None

    def loss(self, model: nn.Module, batch: dict, positions: list[int], seed: int) -> dict[str, torch.Tensor]:
        occupancy = torch.from_numpy(batch["occupancy"]).float().unsqueeze(1)
        labels = torch.from_numpy(batch["labels"]).long()
        # ``model`` is a MultiscaleForward (possibly inside DDP, which only hooks __call__)
        outputs = model(occupancy, multiscale=True)
        return lmscnet_loss(outputs, labels, self.class_weights)


class MultiscaleForward(nn.Module):
    """Wraps a base so ``module(occupancy, multiscale=True)`` calls ``forward_multiscale`` (all scales
    the base has) through ``__call__``, which is what DDP hooks; bases without it give ``{"1_1": ...}``."""

    def __init__(self, base: nn.Module):
        super().__init__()
        self.base = base

    def forward(self, occupancy, multiscale: bool = False):
        if not multiscale:
            return self.base(occupancy)
        if hasattr(self.base, "forward_multiscale"):
            return self.base.forward_multiscale(occupancy)
        return {"1_1": self.base(occupancy)}


class DiffusionTask:
    """S²D² refiner (``source="base"``) or SGSC (``source="uniform"``) training."""

    def __init__(self, loss_config: dict, schedule_config: dict, *, source: str):
        from models.schedulers import DiffusionSchedule

        self.kind = "refiner" if source == "base" else "sgsc"
        self.source = source
        self.needs_base_predictions = source == "base"
        self.config = DiffusionLossConfig.from_dict(loss_config)
        self.schedule = DiffusionSchedule.from_dict(schedule_config)
        self.class_weights = class_balanced_weights(
            beta=self.config.cb_beta,
            total=self.config.cb_total,
            cap=self.config.cb_cap,
            empty_weight=self.config.cb_empty_weight,
        )
        self._warned_gt_bev = False

    def inputs(self, batch: dict, positions: list[int], seed: int):
        """Build (x_t, t, x_src, bev, lidar, labels, observed) for a batch; see the module docstring."""
        labels = torch.from_numpy(batch["labels"]).long()
        occupancy = torch.from_numpy(batch["occupancy"])
        b = labels.shape[0]
        if self.source == "base":
            base = torch.from_numpy(batch["base_labels"]).long()
            x_src = one_hot_grid(base)
            bev_labels = bev_topmost(base)
        else:
            x_src = torch.full((b, NUM_CLASSES, *labels.shape[1:]), 1.0 / NUM_CLASSES)
            if "base_labels" in batch:
                bev_labels = bev_topmost(torch.from_numpy(batch["base_labels"]).long())
            else:
                if not self._warned_gt_bev:
                    log.warning("SGSC training without base predictions: the BEV is derived from the ground truth")
                    self._warned_gt_bev = True
                bev_labels = bev_topmost(torch.where(labels == 255, torch.zeros_like(labels), labels))
        bev = torch.nn.functional.one_hot(bev_labels, NUM_CLASSES).permute(0, 3, 1, 2).float()
        lidar = occupancy.float().unsqueeze(1)
        valid = labels != 255
        safe = torch.where(valid, labels, torch.zeros_like(labels))
        x0 = torch.where(valid.unsqueeze(1), one_hot_grid(safe), x_src)
        ts, states = [], []
        alpha_bars = torch.as_tensor(self.schedule.alpha_bars)
        for i, p in enumerate(positions):
            g = torch.Generator().manual_seed(sample_seed(seed, 13, int(p)))
            t = int(torch.randint(0, int(self.schedule.num_timesteps), (1,), generator=g))
            if self.config.t_final_fraction > 0.0 and float(torch.rand((), generator=g)) < self.config.t_final_fraction:
                t = int(self.schedule.num_timesteps) - 1
            ts.append(t)
            a = alpha_bars[t : t + 1].to(torch.float32)
            states.append(draw_training_state(x0[i : i + 1], x_src[i : i + 1], a, g))
        return (torch.cat(states), torch.tensor(ts, dtype=torch.int64), x_src, bev, lidar, labels, occupancy.bool())

    def loss(self, model: nn.Module, batch: dict, positions: list[int], seed: int) -> dict[str, torch.Tensor]:
        x_t, t, x_src, bev, lidar, labels, observed = self.inputs(batch, positions, seed)
        logits = model(x_t, t, x_src, bev, lidar)
        return diffusion_objective(
            logits, x_t, labels, x_src, t, observed, self.schedule, self.config, self.class_weights
        )


def make_task(kind: str, loss_config: dict, schedule_config: dict):
    if kind == "base":
        return BaseTask(loss_config)
    if kind == "refiner":
        return DiffusionTask(loss_config, schedule_config, source="base")
    if kind == "sgsc":
        return DiffusionTask(loss_config, schedule_config, source="uniform")
    raise ValueError(f"unknown training task {kind!r}; known: base, refiner, sgsc")
