"""SGSC: semantic scene completion from noise (docs/method.md, "SGSC") with the shared S2D2 denoiser architecture.

Multinomial diffusion (Hoogeboom et al.) over the 20 classes: the source is uniform 1/K, the state
starts as a one-hot draw from uniform, and for every timestep t = T-1 .. 0 (T = 100 network
evaluations) the next state is drawn from p_theta(x_{t-1} | x_t, c) with a seeded generator
(``models.schedulers.MultinomialScheduler``); the labels are the final draw.

**Conditioning, and how it deviates from the paper.** The paper conditions on c = {B, F}: B a
predicted BEV label map and F per-voxel features of a frozen LiDAR segmentation backbone passed
through the sparse encoder. No LiDAR segmentation backbone exists in this project, so here:

- F is replaced by the sweep's binary occupancy itself, through the denoiser's own sparse LiDAR
  encoder (the ``lidar`` input of :class:`models.refiner.S2D2Denoiser`);
- B comes from :class:`BEVHead`, a small learned 2D network over the sweep (z as channels, like
  LMSCNet) that predicts the topmost-class BEV map; its argmax, one-hot, is the ``bev`` input.

Both are documented in docs/bases.md. The denoiser and the BEV head are separate modules of one
``SGSC`` so a model card rebuilds both.
"""

from __future__ import annotations

import dataclasses
import logging

import torch
import torch.nn.functional as F
from torch import nn
from tqdm import tqdm

from models.bases.interface import SSCBase, check_occupancy
from models.refiner import RefinerConfig, S2D2Denoiser, resolve_config
from models.schedulers import DiffusionSchedule, MultinomialScheduler, sample_categorical
from models.semkitti import GRID_SHAPE, NUM_CLASSES

log = logging.getLogger(__name__)


class BEVHead(nn.Module):
    """The sweep -> BEV class map: ``[B, 1, X, Y, Z]`` float32 occupancy -> ``[B, K, X, Y]`` logits.

    z is folded into the channels; three 3x3 Conv2d + BatchNorm + ReLU layers (dilations 1, 2, 4)
    and a 1x1 classifier. X and Y are free; Z must equal ``depth``.
    """

    def __init__(self, depth: int = GRID_SHAPE[2], width: int = 64, num_classes: int = NUM_CLASSES):
        super().__init__()
        self.depth = depth
        layers: list[nn.Module] = []
        c = depth
        for d in (1, 2, 4):
            layers += [nn.Conv2d(c, width, 3, padding=d, dilation=d, bias=False), nn.BatchNorm2d(width), nn.ReLU()]
            c = width
        layers.append(nn.Conv2d(width, num_classes, 1))
        self.net = nn.Sequential(*layers)

    def forward(self, occupancy: torch.Tensor) -> torch.Tensor:
        if occupancy.shape[-1] != self.depth:
            raise ValueError(f"BEVHead was built for Z = {self.depth}, got occupancy {tuple(occupancy.shape)}")
        return self.net(occupancy[:, 0].permute(0, 3, 1, 2))


@dataclasses.dataclass
class SGSCOutput:
    """``labels`` ``[B, X, Y, Z]`` uint8 (the final draw), ``bev`` ``[B, X, Y]`` uint8 (the BEV
    condition used), ``num_evaluations`` (denoiser calls), ``timesteps`` (the indices visited)."""

    labels: torch.Tensor
    bev: torch.Tensor
    num_evaluations: int
    timesteps: list[int]


class SGSC(SSCBase):
    """Completion from noise. ``config``: ``denoiser`` (a RefinerConfig dict or preset name; ``{}``
    = the official headline architecture), ``bev_width`` (64), ``grid`` ((256, 256, 32)),
    ``schedule`` (DiffusionSchedule keyword arguments; defaults = the schedule of docs/method.md,
    "Discrete diffusion", T = 100).

    ``sample(occupancy [B,1,X,Y,Z], seed=0, num_steps=None) -> SGSCOutput``: ``num_steps=None``
    visits every timestep (T network evaluations); fewer steps use the scheduler's jump posterior.
    ``forward(occupancy, scans=None, *, seed=0, num_steps=None) -> [B,20,X,Y,Z]`` float32 one-hot of
    the sampled labels (deterministic for a fixed seed).
    """

    needs_scan = False

    def __init__(
        self,
        denoiser: RefinerConfig | dict | str | None = None,
        bev_width: int = 64,
        grid=GRID_SHAPE,
        schedule: dict | None = None,
    ):
        super().__init__()
        cfg = resolve_config(denoiser)
        grid = tuple(int(g) for g in grid)
        if any(g % cfg.grid_divisor for g in grid):
            raise ValueError(f"SGSC grid {grid} must be divisible by {cfg.grid_divisor} (the denoiser's levels)")
        self.grid = grid
        self.num_classes = cfg.num_classes
        self.schedule = DiffusionSchedule.from_dict(schedule)
        self.config = {
            "denoiser": cfg.to_dict(),
            "bev_width": int(bev_width),
            "grid": list(grid),
            "schedule": dict(schedule or {}),
        }
        self.denoiser = S2D2Denoiser(cfg)
        self.bev_head = BEVHead(grid[2], bev_width, cfg.num_classes)

    def uniform_source(self, like: torch.Tensor) -> torch.Tensor:
        """x_src = uniform 1/K, shaped like the state ``[B, K, X, Y, Z]``."""
        return torch.full_like(like, 1.0 / self.num_classes)

    def bev_condition(self, occupancy: torch.Tensor) -> torch.Tensor:
        """The BEV head's argmax, ``[B, X, Y]`` int64."""
        return self.bev_head(occupancy).argmax(1)

    @torch.no_grad()
    def sample(
        self, occupancy: torch.Tensor, seed: int = 0, num_steps: int | None = None, progress: bool = False
    ) -> SGSCOutput:
        check_occupancy(occupancy, who="SGSC")
        if tuple(occupancy.shape[2:]) != self.grid:
            raise ValueError(f"SGSC was built for grid {self.grid}, got {tuple(occupancy.shape[2:])}")
        device = occupancy.device
        generator = torch.Generator(device=device).manual_seed(int(seed))
        scheduler = MultinomialScheduler(self.schedule)
        timesteps = scheduler.set_timesteps(num_steps)
        bev = self.bev_condition(occupancy)
        bev_onehot = F.one_hot(bev, self.num_classes).permute(0, 3, 1, 2).float()
        b = occupancy.shape[0]
        shape = (b, self.num_classes, *occupancy.shape[2:])
        uniform = scheduler.initial_sample(shape, device=device)
        x = sample_categorical(torch.log(uniform), generator)  # x_T: a one-hot draw from uniform
        evaluations = 0
        for t in tqdm(timesteps, desc="SGSC sampling", disable=not progress, leave=False):
            logits = self.denoiser(
                x, torch.full((b,), t, dtype=torch.long, device=device), uniform, bev_onehot, occupancy
            )
            evaluations += 1
            x = scheduler.step(logits, t, x, generator=generator).prev_sample
        labels = x.argmax(1).to(torch.uint8)
        log.debug("SGSC: %d denoiser evaluations, seed %d", evaluations, seed)
        return SGSCOutput(labels=labels, bev=bev.to(torch.uint8), num_evaluations=evaluations, timesteps=timesteps)

    def forward(self, occupancy: torch.Tensor, scans=None, *, seed: int = 0, num_steps: int | None = None):
        labels = self.sample(occupancy, seed=seed, num_steps=num_steps).labels
        return F.one_hot(labels.long(), self.num_classes).permute(0, 4, 1, 2, 3).float()


def build_sgsc(config: dict) -> SGSC:
    """Architecture builder: ``{}`` is the headline denoiser with a 64-wide BEV head at 256x256x32."""
    return SGSC(**config)
