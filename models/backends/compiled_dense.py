"""The dense S2D2 pieces written for whole-graph compilation (the ``compile_bf16`` path).

:class:`DenseCompilePieces` plugs into the one U-Net walk (:func:`models.refiner.unet.unet_step`) and
computes exactly :meth:`models.refiner.S2D2Denoiser.forward` (same function; only the float summation
order differs) with three changes that inductor cannot find by itself:

- **BEV along z** (as in :mod:`models.backends.fast_denoiser`): the one-hot BEV broadcast along z makes
  ``bev_embed`` z-constant except the two boundary layers, so it runs on a 3-layer stack, its avg-pooled
  levels stay :class:`~models.backends.zprofile.ZProfile`\\ s, and every block's ``bev_proj`` runs on
  at most 5 layers; the gather back to Z layers fuses into the block's addition.
- **First step**: where ``x_t`` is ``x_src`` (the first correction step; the caller says so),
  ``voxel_embed(x_t) + ssc_embed(x_src)`` is one conv with the summed kernels (``first`` is a Python
  bool: one graph per value).
- **GroupNorm** through :func:`~models.backends.kernels.channel_stats_group_norm`: per-channel
  sums that inductor vectorises.

:meth:`DenseCompilePieces.prepare` (the BEV levels and the LiDAR encoder, whose sparse sizes change per
scene) runs eagerly once per request; :meth:`DenseCompilePieces.step` is what the path compiles.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from models.backends.kernels import channel_stats_group_norm
from models.backends.zprofile import ZProfile, axis_index, z_gather, zprofile_avg_pool2, zprofile_conv3
from models.refiner.unet import S2D2Denoiser, strided_conv3d, timestep_embedding, unet_step


@dataclass
class DenseConditioning:
    """One request's shared inputs: ``x_src`` in the network's dtype and layout, the BEV embedding's
    levels as ZProfiles (``num_levels + 1``), the LiDAR encoder's levels."""

    x_src: torch.Tensor
    bev_levels: list[ZProfile]
    lidar_embs: list[torch.Tensor]


def _norm(norm: nn.GroupNorm, x: torch.Tensor) -> torch.Tensor:
    return channel_stats_group_norm(x, norm.num_groups, norm.weight, norm.bias, norm.eps)


class DenseCompilePieces(nn.Module):
    """The pieces on the wrapped ``net`` (an :class:`S2D2Denoiser` in any dtype / memory format; it is
    not modified). ``reference``: the float32 network whose kernels the first-step embedding sums."""

    uses_first_step = True  # the first step's embedding is one conv with the summed kernels

    def __init__(self, net: S2D2Denoiser, reference: S2D2Denoiser | None = None):
        super().__init__()
        self.net = net
        src = reference if reference is not None else net  # sum the kernels in the reference's precision
        weight = net.voxel_embed.weight
        with torch.no_grad():
            w = (src.voxel_embed.weight.float() + src.ssc_embed.weight.float()).to(weight.dtype)
            b = (src.voxel_embed.bias.float() + src.ssc_embed.bias.float()).to(weight.dtype)
        fmt = (
            torch.channels_last_3d
            if weight.is_contiguous(memory_format=torch.channels_last_3d)
            else torch.contiguous_format
        )
        self.register_buffer("first_step_weight", w.contiguous(memory_format=fmt), persistent=False)
        self.register_buffer("first_step_bias", b, persistent=False)

    @property
    def config(self):
        return self.net.config

    @property
    def dtype(self) -> torch.dtype:
        return self.net.voxel_embed.weight.dtype

    def _format(self, x: torch.Tensor) -> torch.Tensor:
        return x.to(self.dtype).contiguous(memory_format=self.net.activation_memory_format)

    @torch.no_grad()
    def prepare(self, x_src: torch.Tensor, bev: torch.Tensor, lidar: torch.Tensor) -> DenseConditioning:
        """Inputs as :meth:`S2D2Denoiser.forward` takes them (float32, or already in the net's dtype)."""
        net, cfg = self.net, self.config
        if bev.ndim == 3:
            bev = F.one_hot(bev.long(), cfg.num_classes).permute(0, 3, 1, 2)
        nz = x_src.shape[-1]
        # bev_embed of the z-broadcast one-hot on min(Z, 3) layers, pooled as ZProfiles
        short = self._format(bev.unsqueeze(-1).expand(-1, -1, -1, -1, min(nz, 3)))
        bev_levels = [ZProfile(net.bev_embed(short), tuple(axis_index(nz)))]
        for _ in range(cfg.num_levels):  # pooled in float32 like the reference (no bf16 avg_pool3d on CPU)
            bev_levels.append(zprofile_avg_pool2(bev_levels[-1].to(torch.float32)).to(self.dtype))
        lidar_embs = list(net.lidar_encoder(self._format(lidar)))
        return DenseConditioning(self._format(x_src), bev_levels, lidar_embs)

    def time(self, t: torch.Tensor) -> torch.Tensor:
        net, cfg = self.net, self.config
        return net.time_mlp(timestep_embedding(t, cfg.base_channels, cfg.max_period).to(net.time_mlp[0].weight.dtype))

    def embed(self, x_t: torch.Tensor, cond: DenseConditioning, first: bool) -> torch.Tensor:
        if first:
            return F.conv3d(cond.x_src, self.first_step_weight, self.first_step_bias, padding=1)
        return self.net.voxel_embed(self._format(x_t)) + self.net.ssc_embed(cond.x_src)

    def block(
        self, name: str, level: int, x: torch.Tensor, temb: torch.Tensor, cond: DenseConditioning
    ) -> torch.Tensor:
        block = getattr(self.net, name)
        h = block.conv1(F.silu(_norm(block.norm1, x)))
        proj = zprofile_conv3(cond.bev_levels[level], block.bev_proj.weight, block.bev_proj.bias)
        index = torch.tensor(proj.index, dtype=torch.long, device=x.device)
        h = h + z_gather(proj.values, index) + block.lidar_proj(cond.lidar_embs[level])
        h = _norm(block.norm2, h)
        scale, shift = block.time_fc(temb).chunk(2, dim=-1)
        h = scale[:, :, None, None, None] * h + shift[:, :, None, None, None]
        h = block.conv2(F.silu(h))
        return h + block.skip(x)

    def down(self, i: int, h: torch.Tensor) -> torch.Tensor:
        return strided_conv3d(getattr(self.net, f"down{i}"), h)

    def up(self, i: int, h: torch.Tensor) -> torch.Tensor:
        return getattr(self.net, f"up{i}")(h)

    def head(self, h: torch.Tensor) -> torch.Tensor:
        norm, act, conv = self.net.out_conv
        return conv(act(_norm(norm, h)))

    def step(self, x_t: torch.Tensor, t: torch.Tensor, cond: DenseConditioning, first: bool = False) -> torch.Tensor:
        """Logits ``[B, K, X, Y, Z]`` in the net's dtype; ``first``: ``x_t`` is ``x_src``."""
        return unet_step(self, x_t, t, cond, first)
