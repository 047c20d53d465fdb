"""The PS³ scene generator of docs/method.md, "PS3 synthetic data": pyramid multinomial diffusion over three levels
32x32x4 -> 64x64x8 -> 256x256x32, each level conditioned on the upsampled scene of the level below,
cosine noise schedule, T = 100.

Multinomial diffusion (Hoogeboom et al. 2021): q(x_t | x_0) = Cat(abar_t x_0 + (1 - abar_t) / K) with
abar_t = f(t) / f(0), f(t) = cos^2(((t / T) + s) / (1 + s) * pi / 2). The network predicts x_0 from
(x_t, t, condition); p(x_{t-1} | x_t) is the true posterior with the predicted x_0 plugged in. The
loss is the KL between the true and the predicted posterior (t >= 2) and the x_0 cross-entropy at
t = 1, with t drawn uniformly. Sampling runs all T steps per level with a seeded torch generator.

Here it is small: a few dilated residual 3D convolutions per level, trainable on this CPU at reduced
level shapes (``PyramidConfig(levels=...)``); the default shapes are the paper's.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

SPEC_LEVELS: tuple[tuple[int, int, int], ...] = ((32, 32, 4), (64, 64, 8), (256, 256, 32))


@dataclasses.dataclass
class PyramidConfig:
    levels: tuple[tuple[int, int, int], ...] = SPEC_LEVELS
    num_classes: int = 20
    timesteps: int = 100
    cosine_s: float = 0.008
    width: int = 32
    blocks: int = 4

    def __post_init__(self):
        if len(self.levels) < 1:
            raise ValueError("a pyramid needs at least one level")
        for lo, hi in zip(self.levels, self.levels[1:]):
            if any(h % l for l, h in zip(lo, hi)):
                raise ValueError(f"level {hi} is not an integer multiple of level {lo}")


def cosine_alpha_bars(timesteps: int, s: float = 0.008) -> torch.Tensor:
    """float64 [T + 1]: abar_0 = 1 ... abar_T (cosine schedule)."""
    t = torch.arange(timesteps + 1, dtype=torch.float64)
    f = torch.cos(((t / timesteps) + s) / (1 + s) * math.pi / 2) ** 2
    abar = f / f[0]
    return abar.clamp(min=1e-12)


def downsample_labels(labels: np.ndarray, shape: tuple[int, int, int], min_occupied: float = 0.125) -> np.ndarray:
    """uint8 train ids [X, Y, Z] -> uint8 [*shape]: each block takes its most frequent non-empty class
    when at least ``min_occupied`` of it is occupied, else empty (a one-voxel-thick road in an
    8-voxel-tall block still counts)."""
    labels = np.asarray(labels)
    f = [s // d for s, d in zip(labels.shape, shape)]
    if any(s % d for s, d in zip(labels.shape, shape)):
        raise ValueError(f"{labels.shape} is not a multiple of {shape}")
    blocks = labels.reshape(shape[0], f[0], shape[1], f[1], shape[2], f[2]).transpose(0, 2, 4, 1, 3, 5)
    blocks = blocks.reshape(*shape, -1)
    onehot = (blocks[..., None] == np.arange(1, 20)).sum(axis=-2)  # [*shape, 19] counts of classes 1..19
    occupied = onehot.sum(-1) / blocks.shape[-1]
    mode = onehot.argmax(-1) + 1
    return np.where(occupied >= min_occupied, mode, 0).astype(np.uint8)


def upsample_labels(labels: torch.Tensor, shape: tuple[int, int, int]) -> torch.Tensor:
    """long [B, x, y, z] -> long [B, *shape] by nearest-neighbour repetition."""
    f = [s // d for s, d in zip(shape, labels.shape[1:])]
    return labels.repeat_interleave(f[0], 1).repeat_interleave(f[1], 2).repeat_interleave(f[2], 3)


class _Block(nn.Module):
    def __init__(self, width: int, dilation: int):
        super().__init__()
        self.conv1 = nn.Conv3d(width, width, 3, padding=dilation, dilation=dilation)
        self.conv2 = nn.Conv3d(width, width, 3, padding=1)
        self.norm = nn.GroupNorm(min(8, width), width)

    def forward(self, h: torch.Tensor, temb: torch.Tensor) -> torch.Tensor:
        r = F.gelu(self.norm(self.conv1(h) + temb))
        return h + self.conv2(r)


class LevelDenoiser(nn.Module):
    """x_0 predictor of one level: (x_t one-hot [B, K, X, Y, Z], t [B], condition one-hot or zeros
    [B, K, X, Y, Z]) -> logits [B, K, X, Y, Z]."""

    def __init__(self, num_classes: int, width: int, blocks: int, timesteps: int):
        super().__init__()
        self.inp = nn.Conv3d(2 * num_classes, width, 3, padding=1)
        self.time = nn.Embedding(timesteps + 1, width)
        self.blocks = nn.ModuleList(_Block(width, d) for d in [1, 2, 4, 1, 2, 1][:blocks])
        self.out = nn.Conv3d(width, num_classes, 1)

    def forward(self, x_t: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        h = self.inp(torch.cat([x_t, cond], dim=1))
        temb = self.time(t)[:, :, None, None, None]
        for blk in self.blocks:
            h = blk(h, temb)
        return self.out(F.gelu(h))


class PyramidGenerator(nn.Module):
    """Three (or ``len(config.levels)``) level denoisers sharing one schedule."""

    def __init__(self, config: PyramidConfig = PyramidConfig()):
        super().__init__()
        self.config = config
        self.levels = nn.ModuleList(
            LevelDenoiser(config.num_classes, config.width, config.blocks, config.timesteps) for _ in config.levels
        )
        abar = cosine_alpha_bars(config.timesteps, config.cosine_s)
        self.register_buffer("alpha_bars", abar.float(), persistent=False)
        self.register_buffer("alphas", (abar[1:] / abar[:-1]).float(), persistent=False)  # [T]: alpha_t, t = 1..T

    # -- the forward process and the posterior ----------------------------------------------
    def q_xt_given_x0(self, x0_onehot: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        k = self.config.num_classes
        ab = self.alpha_bars[t].view(-1, 1, 1, 1, 1)
        return ab * x0_onehot + (1 - ab) / k

    def posterior(self, x_t_onehot: torch.Tensor, x0_probs: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """q(x_{t-1} | x_t, x_0) for t >= 1 (probabilities along dim 1)."""
        k = self.config.num_classes
        a = self.alphas[t - 1].view(-1, 1, 1, 1, 1)
        ab_prev = self.alpha_bars[t - 1].view(-1, 1, 1, 1, 1)
        p = (a * x_t_onehot + (1 - a) / k) * (ab_prev * x0_probs + (1 - ab_prev) / k)
        return p / p.sum(dim=1, keepdim=True)

    def _cond(self, level: int, cond: torch.Tensor | None, shape) -> torch.Tensor:
        k = self.config.num_classes
        if level == 0 or cond is None:
            return torch.zeros((shape[0], k, *shape[1:]), dtype=torch.float32)
        up = upsample_labels(cond, tuple(shape[1:]))
        return F.one_hot(up, k).permute(0, 4, 1, 2, 3).float()

    # -- training -----------------------------------------------------------------------------
    def loss(self, level: int, x0: torch.Tensor, cond: torch.Tensor | None, generator: torch.Generator) -> torch.Tensor:
        """Training loss of ``level`` on a batch: x0 long [B, X, Y, Z] (train ids), cond long
        [B, x, y, z] (the lower level's scene) or None for level 0."""
        k = self.config.num_classes
        b = x0.shape[0]
        t = torch.randint(1, self.config.timesteps + 1, (b,), generator=generator)
        x0_oh = F.one_hot(x0, k).permute(0, 4, 1, 2, 3).float()
        probs_t = self.q_xt_given_x0(x0_oh, t)
        u = torch.rand(probs_t.shape, generator=generator).clamp_(1e-10, 1.0)
        x_t = torch.argmax(torch.log(probs_t) - torch.log(-torch.log(u)), dim=1)  # Gumbel-max sample
        x_t_oh = F.one_hot(x_t, k).permute(0, 4, 1, 2, 3).float()
        logits = self.levels[level](x_t_oh, t, self._cond(level, cond, x0.shape))
        x0_hat = torch.softmax(logits, dim=1)
        true_post = self.posterior(x_t_oh, x0_oh, t)
        pred_post = self.posterior(x_t_oh, x0_hat, t)
        kl = (true_post * (torch.log(true_post + 1e-10) - torch.log(pred_post + 1e-10))).sum(1).mean(dim=(1, 2, 3))
        nll = F.cross_entropy(logits, x0, reduction="none").mean(dim=(1, 2, 3))
        return torch.where(t == 1, nll, kl).mean()

    # -- sampling -------------------------------------------------------------------------------
    @torch.no_grad()
    def sample(self, seed: int, batch: int = 1) -> list[torch.Tensor]:
        """Sample every level, coarse to fine -> [long [B, *level shape] for each level]."""
        g = torch.Generator().manual_seed(int(seed))
        k = self.config.num_classes
        out, cond = [], None
        for level, shape in enumerate(self.config.levels):
            x = torch.randint(0, k, (batch, *shape), generator=g)
            c = self._cond(level, cond, (batch, *shape))
            for t_int in range(self.config.timesteps, 0, -1):
                t = torch.full((batch,), t_int, dtype=torch.int64)
                x_oh = F.one_hot(x, k).permute(0, 4, 1, 2, 3).float()
                x0_hat = torch.softmax(self.levels[level](x_oh, t, c), dim=1)
                probs = x0_hat if t_int == 1 else self.posterior(x_oh, x0_hat, t)
                u = torch.rand(probs.shape, generator=g).clamp_(1e-10, 1.0)
                x = torch.argmax(torch.log(probs + 1e-10) - torch.log(-torch.log(u)), dim=1)
            out.append(x)
            cond = x
        return out


def pyramid_targets(scenes: list[np.ndarray], levels: tuple[tuple[int, int, int], ...]) -> list[torch.Tensor]:
    """Full-resolution scenes -> per-level long tensors [N, *level]; the top level must be the scene
    shape or a divisor of it (each level is downsampled from the full scene)."""
    per_level = []
    for shape in levels:
        arr = np.stack([downsample_labels(s, shape) if s.shape != shape else s for s in scenes])
        per_level.append(torch.from_numpy(arr.astype(np.int64)))
    return per_level


def train_pyramid(
    model: PyramidGenerator,
    targets: list[torch.Tensor],
    steps: int,
    lr: float = 2e-3,
    batch: int = 2,
    seed: int = 0,
) -> list[float]:
    """Train every level for ``steps`` Adam steps (teacher forcing: each level is conditioned on the
    ground-truth lower level). -> the summed per-step losses."""
    g = torch.Generator().manual_seed(seed)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    n = targets[0].shape[0]
    history = []
    for _ in range(steps):
        idx = torch.randint(0, n, (min(batch, n),), generator=g)
        total = torch.zeros(())
        for level in range(len(targets)):
            cond = targets[level - 1][idx] if level > 0 else None
            total = total + model.loss(level, targets[level][idx], cond, g)
        opt.zero_grad()
        total.backward()
        opt.step()
        history.append(float(total.detach()))
    return history
