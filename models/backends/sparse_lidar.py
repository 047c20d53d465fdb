"""The LiDAR conditioning as a bias field plus a sparse part (the reformulation's identity (b),
:mod:`models.backends.fast_denoiser`): the encoder's levels on their active sites only, and each
block's ``lidar_proj`` of them in scatter form.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from models.refiner.lidar_encoder import (
    SparseLiDAREncoder,
    downsample_mask,
    gather_rows,
    lidar_active_mask,
    make_sites,
    sparse_conv,
)


@dataclass
class SparseLevel:
    """The non-bias part of one LiDAR level: ``delta`` ``[N, C_lidar]`` (``W_proj x`` at the sites where
    it is non-zero), ``coords`` ``[N, 4]`` int64 (b, x, y, z), ``shape`` (B, X, Y, Z)."""

    delta: torch.Tensor
    coords: torch.Tensor
    shape: tuple[int, int, int, int]
    _plan: tuple[torch.Tensor, torch.Tensor] | None = field(default=None, repr=False)

    def scatter_plan(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(rows, targets): every (site, tap) pair whose output voxel lies in the grid, as its row of the
        ``[N*27, C_out]`` per-tap product and the flat channels-last index ``((b*X + x)*Y + y)*Z + z`` of
        that output voxel. A k3 conv reads input ``o + k - 1`` at output ``o``, so site ``s`` feeds
        output ``s - (k - 1)``."""
        if self._plan is None:
            _, nx, ny, nz = self.shape
            k = torch.arange(3, device=self.coords.device)
            off = torch.stack(torch.meshgrid(k, k, k, indexing="ij"), dim=-1).reshape(27, 3) - 1
            xyz = self.coords[:, None, 1:] - off[None]  # [N, 27, 3]
            inside = ((xyz >= 0) & (xyz < torch.tensor([nx, ny, nz], device=xyz.device))).all(-1).reshape(-1)
            flat = (((self.coords[:, :1] * nx + xyz[..., 0]) * ny + xyz[..., 1]) * nz + xyz[..., 2]).reshape(-1)
            rows = torch.nonzero(inside).squeeze(1)
            self._plan = (rows, flat.index_select(0, rows))
        return self._plan

    def dense(self, bias: torch.Tensor) -> torch.Tensor:
        """The level's full feature grid ``[B, C_lidar, X, Y, Z]`` float32: ``bias`` everywhere plus
        ``delta`` at the sites (what the encoder's dense projection produces)."""
        b, nx, ny, nz = self.shape
        grid = bias.view(1, 1, 1, 1, -1).repeat(b, nx, ny, nz, 1)
        cb, cx, cy, cz = self.coords.unbind(1)
        grid[cb, cx, cy, cz] += self.delta
        return grid.permute(0, 4, 1, 2, 3)

    def conv_contribution(self, weight: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``conv(delta)`` of a bias-free Conv3d ``weight`` ``[C_out, C_lidar, 3, 3, 3]`` in scatter form:
        (targets ``[M]`` int64, values ``[M, C_out]`` in ``weight.dtype``) to index-add into ``h`` viewed
        ``[B*X*Y*Z, C_out]`` (channels-last); one ``[N, C] @ [C, 27*C_out]`` product."""
        rows, targets = self.scatter_plan()
        cout, cin = weight.shape[:2]
        per_tap = self.delta.to(weight.dtype) @ weight.permute(1, 2, 3, 4, 0).reshape(cin, 27 * cout)
        return targets, per_tap.view(-1, cout).index_select(0, rows)


def sparse_lidar_levels(encoder: nn.Module, lidar: torch.Tensor) -> tuple[list[SparseLevel], list[torch.Tensor]]:
    """The LiDAR encoder's levels split into ``proj bias`` + sparse part.

    Returns (levels, biases): ``levels[k]`` a :class:`SparseLevel`, ``biases[k]`` the ``[C_lidar]`` proj
    bias. For :class:`SparseLiDAREncoder` the active-site features are taken before the projection
    (no dense scatter at all); for any other encoder (spconv) the dense outputs minus the bias."""
    levels, biases = [], []
    projs = [getattr(encoder, f"proj{i}") for i in range(encoder.num_levels)]
    if isinstance(encoder, SparseLiDAREncoder):
        for (features, coords, shape), proj in zip(_sparse_features(encoder, lidar), projs):
            delta = features @ proj.weight.reshape(proj.out_channels, -1).t()
            keep = (delta != 0).any(dim=1)
            levels.append(SparseLevel(delta[keep], coords[keep], shape))
            biases.append(proj.bias.detach())
    else:
        for dense, proj in zip(encoder(lidar), projs):
            delta = dense - proj.bias.view(1, -1, 1, 1, 1)
            coords = torch.nonzero((delta != 0).any(dim=1))
            cb, cx, cy, cz = coords.unbind(1)
            b, _, nx, ny, nz = dense.shape
            levels.append(SparseLevel(delta.permute(0, 2, 3, 4, 1)[cb, cx, cy, cz], coords, (b, nx, ny, nz)))
            biases.append(proj.bias.detach())
    return levels, biases


def _sparse_features(encoder: SparseLiDAREncoder, lidar: torch.Tensor):
    """Active-site features ``[N, C_i]`` of each level of the gather-based encoder, before its 1x1x1
    projection: list of (features, coords ``[N, 4]``, shape (B, X, Y, Z)). The same layer sequence as
    ``SparseLiDAREncoder.forward``, stopping short of the dense scatter."""
    mask, occupied = lidar_active_mask(lidar)
    sites = make_sites(mask)
    cb, cx, cy, cz = sites.coords.unbind(1)
    features = lidar.permute(0, 2, 3, 4, 1)[cb, cx, cy, cz] * occupied[cb, cx, cy, cz].unsqueeze(1).to(lidar.dtype)
    x = F.relu(encoder.stem_bn(sparse_conv(features, gather_rows(sites, sites.coords, 1), encoder.stem.weight)))
    out = []
    for i in range(encoder.num_levels):
        level = getattr(encoder, f"level{i}")
        rows = gather_rows(sites, sites.coords, 1)
        h = F.relu(level.bn1(sparse_conv(x, rows, level.conv1.weight)))
        x = F.relu(level.bn2(sparse_conv(h, rows, level.conv2.weight)) + x)
        out.append((x, sites.coords, sites.shape))
        if i < encoder.num_levels - 1:
            mask = downsample_mask(mask)
            new_sites = make_sites(mask)
            down = sparse_conv(x, gather_rows(sites, new_sites.coords, 2), getattr(encoder, f"down{i}").weight)
            x = F.relu(getattr(encoder, f"down{i}_bn")(down))
            sites = new_sites
    return out
