"""The dense S2D2 forward restructured for whole-graph compilation (the ``compile_bf16`` path).

:class:`DenseCompileRunner` computes exactly :meth:`models.refiner.S2D2Denoiser.forward` (same function; only
the float summation order differs) with three changes that inductor cannot find by itself:

- **BEV along z** (as in :mod:`models.backends.fast_denoiser`): the one-hot BEV broadcast along z makes
  ``bev_embed`` z-constant except the two boundary layers, so it runs on a 3-layer stack, its avg-pooled
  levels stay :class:`~models.backends.fast_denoiser.ZProfile`\\ s, and every block's ``bev_proj`` runs on
  at most 5 layers; the gather back to Z layers fuses into the block's addition.
- **First step**: where ``x_t == x_src`` (the first correction step), ``voxel_embed(x_t) + ssc_embed(x_src)``
  is one conv with the summed kernels (decided outside the graph: ``first_step`` is a Python bool, one
  graph per value).
- **GroupNorm** through :func:`~models.backends.fast_denoiser.channel_stats_group_norm` (the module's
  GroupNorms are swapped by the path builder): per-channel sums that inductor vectorises.

The LiDAR encoder stays as it is (its sparse sizes change per scene; the builder keeps it out of the graph).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from models.backends.fast_denoiser import ZProfile, _axis_index, z_gather, zprofile_avg_pool2, zprofile_conv3
from models.refiner.unet import S2D2Denoiser, timestep_embedding


class DenseCompileRunner(nn.Module):
    """``forward(x_t, t, x_src, bev, lidar, first_step=False) -> logits`` of the wrapped ``net`` (an
    :class:`S2D2Denoiser`, any dtype / memory format; inputs already in them). ``first_step=True``
    asserts ``x_t == x_src`` (the caller checks)."""

    def __init__(self, net: S2D2Denoiser, reference: S2D2Denoiser | None = None):
        super().__init__()
        self.net = net
        src = reference if reference is not None else net  # sum the kernels in the reference's precision
        weight = net.voxel_embed.weight
        with torch.no_grad():
            w = (src.voxel_embed.weight.float() + src.ssc_embed.weight.float()).to(weight.dtype)
            b = (src.voxel_embed.bias.float() + src.ssc_embed.bias.float()).to(weight.dtype)
        fmt = torch.channels_last_3d if weight.is_contiguous(memory_format=torch.channels_last_3d) else torch.contiguous_format
        self.register_buffer("first_step_weight", w.contiguous(memory_format=fmt), persistent=False)
        self.register_buffer("first_step_bias", b, persistent=False)

    @property
    def config(self):
        return self.net.config

    @property
    def lidar_encoder(self) -> nn.Module:
        return self.net.lidar_encoder

    def _block(self, name: str, x, t_emb, bev: ZProfile, lidar_emb):
        block = getattr(self.net, name)
        h = block.conv1(F.silu(block.norm1(x)))
        proj = zprofile_conv3(bev, block.bev_proj.weight, block.bev_proj.bias)
        index = torch.tensor(proj.index, dtype=torch.long, device=x.device)
        h = h + z_gather(proj.values, index) + block.lidar_proj(lidar_emb)
        h = block.norm2(h)
        scale, shift = block.time_fc(t_emb).chunk(2, dim=-1)
        h = scale[:, :, None, None, None] * h + shift[:, :, None, None, None]
        h = block.conv2(F.silu(h))
        return h + block.skip(x)

    def forward(self, x_t: torch.Tensor, t: torch.Tensor, x_src: torch.Tensor, bev: torch.Tensor,
                lidar: torch.Tensor, first_step: bool = False) -> torch.Tensor:
        net = self.net
        cfg = net.config
        levels = cfg.num_levels
        dtype = net.voxel_embed.weight.dtype
        if bev.ndim == 3:
            bev = F.one_hot(bev.long(), cfg.num_classes).permute(0, 3, 1, 2).to(dtype)
        fmt = net.activation_memory_format
        nz = x_t.shape[-1]
        t_emb = net.time_mlp(timestep_embedding(t, cfg.base_channels, cfg.max_period).to(net.time_mlp[0].weight.dtype))

        # (BEV along z) bev_embed of the z-broadcast one-hot on min(Z, 3) layers, pooled as ZProfiles
        short = bev.to(dtype).unsqueeze(-1).expand(-1, -1, -1, -1, min(nz, 3)).contiguous(memory_format=fmt)
        bev_levels = [ZProfile(net.bev_embed(short), tuple(_axis_index(nz)))]
        for _ in range(levels):  # pooled in float32 like the reference (no bf16 avg_pool3d on CPU)
            pooled = zprofile_avg_pool2(bev_levels[-1].to(torch.float32))
            bev_levels.append(pooled.to(dtype))
        lidar_embs = net.lidar_encoder(lidar)

        if first_step:
            h = F.conv3d(x_t, self.first_step_weight, self.first_step_bias, padding=1)
        else:
            h = net.voxel_embed(x_t) + net.ssc_embed(x_src)
        skips = []
        for i in range(levels):
            h = self._block(f"enc{i}", h, t_emb, bev_levels[i], lidar_embs[i])
            skips.append(h)
            h = getattr(net, f"down{i}")(h)
        for j in range(cfg.num_mid_blocks):
            h = self._block(f"mid{j}", h, t_emb, bev_levels[levels], lidar_embs[levels])
        for i in reversed(range(levels)):
            h = getattr(net, f"up{i}")(h)
            h = torch.cat([h, skips[i]], dim=1)
            h = self._block(f"dec{i}", h, t_emb, bev_levels[i], lidar_embs[i])
        return net.out_conv(h)
