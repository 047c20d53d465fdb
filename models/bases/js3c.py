"""JS3C-Net (Yan et al., AAAI 2021), the SemanticKITTI model of its public code, on spconv 2.x.

Structure (names = the official state-dict prefixes, ``reference/js3c_state_dict.txt``; shipped
``args.txt``: m = 16, 7 levels, residual blocks, 1 rep, feeding "both", interaction on, fuse_k 5):

- ``seg_head``: a SparseConvNet U-Net over the raw scan at 5 cm (coordinates x 20), input feature =
  remission: ``sparseModel.1`` (SubM 1 -> 16), ``sparseModel.2`` (the U-Net, planes 16..112),
  ``sparseModel.3`` (BatchNorm + ReLU), then per point ``shape_embedding`` (Conv1d + BN + LeakyReLU)
  and ``linear`` (16 -> 19 logits of the point classes, applied to embedding + features).
- ``voxelpool``: each 0.2 m voxel takes the mean of the 35-dim (19 logits + 16 embedding) features of
  its first ``fuse_k`` points (missing slots repeat the first point, as upstream).
- ``complet_head``: SSCNet-style dense decoder at half resolution (35 -> 20 channels, 128x128x16),
  the point-voxel interaction (each half-resolution voxel gathers its k = 8 nearest occupied
  full-resolution voxels, weighted by a learned function of their relative position), a 1x1x1 conv
  to 160 channels and a 3D pixel shuffle (x2) to ``[20, 256, 256, 32]`` in (x, y, z) order.

SparseConvNet's layers run as spconv 2.x layers: ``SubmanifoldConvolution`` = ``SubMConv3d(3)``,
``Convolution(2, 2)`` = ``SparseConv3d(2, stride 2)``, ``Deconvolution(2, 2)`` = the inverse conv of
that level, ``NetworkInNetwork`` = a matrix product; SCN's BatchNorm uses eps = 1e-4. SCN kernels
are stored ``[filter_volume, groups, C_in, C_out]`` with the filter offset in C order, so the
importer reshapes them to ``[k0, k1, k2, C_in, C_out]`` and permutes to spconv 2.x's
``[C_out, k0, k1, k2, C_in]``.

Deviations from the upstream test script, all for deterministic inference: the segmentation
coordinates are not randomly rotated/scaled/shifted (upstream applies its training augmentation
even at test time), points whose +1-shifted completion voxel falls at z = 32 are dropped, and kNN
ties are broken by scipy's cKDTree instead of nanoflann.
"""

from __future__ import annotations

import math
import os

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from models.bases.interface import SSCBase, check_scan_inputs
from models.bases.sparse import (
    load_official_sparse,
    require_spconv,
    sparse_tensor,
    spconv1_to_spconv2,
    spconv_threads,
    to_dense,
    with_features,
)
from models.semkitti import GRID_MIN_M, GRID_SHAPE, NUM_CLASSES, VOXEL_SIZE_M

SEG_CLASSES = 19
SEG_SCALE = 20  # segmentation voxels per metre (5 cm)
SEG_FULL_SCALE = 4096


# ---------------------------------------------------------------------------------------------
# SparseConvNet building blocks (on spconv 2.x)


class SCNBatchNormReLU(nn.Module):
    """SparseConvNet ``BatchNormReLU``/``BatchNormLeakyReLU(0)``: eps 1e-4, no ``num_batches_tracked``."""

    def __init__(self, channels: int, eps: float = 1e-4):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(channels))
        self.bias = nn.Parameter(torch.zeros(channels))
        self.register_buffer("running_mean", torch.zeros(channels))
        self.register_buffer("running_var", torch.ones(channels))

    def forward(self, x):
        f = F.batch_norm(
            x.features, self.running_mean, self.running_var, self.weight, self.bias, self.training, 0.1, self.eps
        )
        return with_features(x, F.relu(f))


class NetworkInNetwork(nn.Module):
    """SparseConvNet ``NetworkInNetwork`` without bias: features ``[N, C_in] @ weight [C_in, C_out]``."""

    def __init__(self, c_in: int, c_out: int):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(c_in, c_out))
        nn.init.normal_(self.weight, std=math.sqrt(2.0 / c_in))

    def forward(self, x):
        return with_features(x, x.features @ self.weight)


class Slot(nn.Module):
    """A parameter-free SCN table (Identity / AddTable / JoinTable) kept to preserve module indices."""

    def forward(self, x):
        return x


def _scn_subm(c_in: int, c_out: int, level: int):
    sp = require_spconv()
    return sp.SubMConv3d(c_in, c_out, 3, padding=1, bias=False, indice_key=f"scn_subm{level}")


class ResidualBlock(nn.Module):
    """SCN residual block: ``0`` = Identity or NetworkInNetwork shortcut, ``1`` = (BNReLU, SubM, BNReLU, SubM)."""

    def __init__(self, c_in: int, c_out: int, level: int):
        super().__init__()
        self.add_module("0", Slot() if c_in == c_out else NetworkInNetwork(c_in, c_out))
        self.add_module(
            "1",
            nn.Sequential(
                SCNBatchNormReLU(c_in),
                _scn_subm(c_in, c_out, level),
                SCNBatchNormReLU(c_out),
                _scn_subm(c_out, c_out, level),
            ),
        )

    def forward(self, x):
        shortcut = getattr(self, "0")(x)
        branch = x
        for layer in getattr(self, "1"):
            branch = layer(branch)
        return with_features(branch, branch.features + shortcut.features)


class VGGBlock(nn.Sequential):
    """SCN VGG-style block: (BNReLU, SubM)."""

    def __init__(self, c_in: int, c_out: int, level: int):
        super().__init__(SCNBatchNormReLU(c_in), _scn_subm(c_in, c_out, level))


class UNetLevel(nn.Module):
    """One level of ``scn.UNet``, indexed as SCN's Sequential: ``reps`` blocks (each residual block
    followed by its AddTable), then ``ConcatTable(Identity, [BNReLU, Convolution, next level,
    BNReLU, Deconvolution])``, JoinTable, and ``reps`` tail blocks (the first on 2x the planes)."""

    def __init__(self, planes: list[int], reps: int = 1, level: int = 0, residual: bool = True):
        super().__init__()
        sp = require_spconv()
        self.reps, self.has_down = reps, len(planes) > 1
        self._block_names: list[str] = []
        self._tail_names: list[str] = []
        block, step = (ResidualBlock, 2) if residual else (VGGBlock, 1)
        i = 0

        def add_block(c_in, names):
            nonlocal i
            self.add_module(str(i), block(c_in, planes[0], level))
            names.append(str(i))
            if residual:
                self.add_module(str(i + 1), Slot())  # AddTable
            i += step

        for _ in range(reps):
            add_block(planes[0], self._block_names)
        if self.has_down:
            down = nn.Sequential(
                SCNBatchNormReLU(planes[0]),
                sp.SparseConv3d(planes[0], planes[1], 2, stride=2, bias=False, indice_key=f"scn_down{level}"),
                UNetLevel(planes[1:], reps, level + 1, residual),
                SCNBatchNormReLU(planes[1]),
                sp.SparseInverseConv3d(planes[1], planes[0], 2, bias=False, indice_key=f"scn_down{level}"),
            )
            concat = nn.Module()
            concat.add_module("0", Slot())
            concat.add_module("1", down)
            self._concat_name = str(i)
            self.add_module(str(i), concat)
            self.add_module(str(i + 1), Slot())  # JoinTable
            i += 2
            for r in range(reps):
                add_block(planes[0] * (2 if r == 0 else 1), self._tail_names)

    def forward(self, x):
        for name in self._block_names:
            x = getattr(self, name)(x)
        if self.has_down:
            up = x
            for layer in getattr(getattr(self, self._concat_name), "1"):
                up = layer(up)
            x = with_features(x, torch.cat((x.features, up.features), 1))
            for name in self._tail_names:
                x = getattr(self, name)(x)
        return x


class SparseModel(nn.Module):
    """``seg_head.sparseModel``: 0 InputLayer, 1 SubM(in -> m), 2 UNet, 3 BatchNormReLU(m), 4 OutputLayer.

    ``forward(coords [N, 3] int64 (5 cm voxels, >= 0), features [N, C_in]) -> per-point [N, m]``.
    Points in one voxel share its features: the input layer averages them (SCN mode 4) and the
    output layer hands each point its voxel's result.
    """

    def __init__(self, in_dim: int = 1, m: int = 16, levels: int = 7, reps: int = 1, residual: bool = True):
        super().__init__()
        self.add_module("0", Slot())
        self.add_module("1", _scn_subm(in_dim, m, 0))
        self.add_module("2", UNetLevel([m * (i + 1) for i in range(levels)], reps, 0, residual))
        self.add_module("3", SCNBatchNormReLU(m))
        self.add_module("4", Slot())

    def forward(self, coords: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        sites, inverse = torch.unique(coords, return_inverse=True, dim=0)
        count = torch.zeros(len(sites), dtype=features.dtype, device=features.device).index_add_(
            0, inverse, torch.ones_like(inverse, dtype=features.dtype)
        )
        mean = torch.zeros(len(sites), features.shape[1], dtype=features.dtype, device=features.device)
        mean = mean.index_add_(0, inverse, features) / count[:, None]
        batch = torch.zeros(len(sites), 1, dtype=sites.dtype, device=sites.device)
        x = sparse_tensor(mean, torch.cat((batch, sites), 1), [SEG_FULL_SCALE] * 3, 1)
        with spconv_threads(features.device):
            for name in ("1", "2", "3"):
                x = getattr(self, name)(x)
        return x.features[inverse]


# ---------------------------------------------------------------------------------------------
# conv_base-style blocks (keys "conv"/"fc", "bn.bn", "activation")


class _BN(nn.Module):
    def __init__(self, channels: int):
        super().__init__()
        self.bn = nn.BatchNorm1d(channels)

    def forward(self, x):
        return self.bn(x)


class ConvBNAct1d(nn.Module):
    """``conv_base.Conv1d(bn=True, activation=LeakyReLU(0.2))``: bias-free Conv1d(k=1), BN, LeakyReLU."""

    def __init__(self, c_in: int, c_out: int):
        super().__init__()
        self.conv = nn.Conv1d(c_in, c_out, 1, bias=False)
        self.bn = _BN(c_out)
        self.activation = nn.LeakyReLU(0.2)

    def forward(self, x):
        return self.activation(self.bn(self.conv(x)))


class FCBNAct(nn.Module):
    """``conv_base.FC(bn=True, activation=LeakyReLU(0.2))``: bias-free Linear, BN, LeakyReLU."""

    def __init__(self, c_in: int, c_out: int):
        super().__init__()
        self.fc = nn.Linear(c_in, c_out, bias=False)
        self.bn = _BN(c_out)
        self.activation = nn.LeakyReLU(0.2)

    def forward(self, x):
        return self.activation(self.bn(self.fc(x)))


# ---------------------------------------------------------------------------------------------
# Heads


class SegmentationHead(nn.Module):
    """``seg_head``: ``forward(coords, remission) -> (logits [N, 19], embedding [N, m])``."""

    def __init__(self, m: int = 16, levels: int = 7, seg_classes: int = SEG_CLASSES, residual: bool = True):
        super().__init__()
        self.sparseModel = SparseModel(1, m, levels, 1, residual)
        self.linear = nn.Linear(m, seg_classes)
        self.shape_embedding = ConvBNAct1d(m, m)

    def forward(self, coords, features):
        x = self.sparseModel(coords, features)
        embedding = self.shape_embedding(x.T[None])[0].T
        return self.linear(embedding + x), embedding


def _cbr(c_in, c_out, k, stride=1, dilation=1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv3d(c_in, c_out, k, stride, padding=dilation * (k // 2), dilation=dilation),
        nn.BatchNorm3d(c_out),
        nn.ReLU(),
    )


class SSCNetDecoder(nn.Module):
    """``complet_head.Decoder``: ``[B, C_in, X, Y, Z]`` -> ``[B, classes, X/2, Y/2, Z/2]``."""

    def __init__(self, c_in: int, planes: int = 32, classes: int = NUM_CLASSES):
        super().__init__()
        p = planes
        self.b1_conv1 = _cbr(c_in, 16, 7, stride=2)
        self.b1_conv2, self.b1_conv3, self.b1_res = _cbr(16, p, 3), _cbr(p, p, 3), _cbr(16, p, 3)
        self.b2_conv1, self.b2_conv2, self.b2_res = _cbr(p, p, 3), _cbr(p, p, 3), _cbr(p, p, 3)
        self.b3_conv1, self.b3_conv2 = _cbr(p, p, 3), _cbr(p, p, 3)
        self.b4_conv1, self.b4_conv2 = _cbr(p, p, 3, dilation=2), _cbr(p, p, 3, dilation=2)
        self.b5_conv1, self.b5_conv2 = _cbr(p, p, 3, dilation=2), _cbr(p, p, 3, dilation=2)
        hidden = int(3 * p / 3 * 2)
        self.pre_conv1 = _cbr(3 * p, hidden, 1)
        self.pre_conv2 = nn.Sequential(nn.Conv3d(hidden, classes, 1))

    def forward(self, x):
        x = self.b1_conv1(x)
        res = self.b1_res(x)
        x = self.b1_conv3(self.b1_conv2(x)) + res
        x = self.b2_conv2(self.b2_conv1(x)) + self.b2_res(x)
        b3 = self.b3_conv1(x)
        b3 = b3 + self.b3_conv2(b3)
        b4 = self.b4_conv1(b3)
        b4 = b4 + self.b4_conv2(b4)
        b5 = self.b5_conv1(b4)
        b5 = b5 + self.b5_conv2(b5)
        return self.pre_conv2(self.pre_conv1(torch.cat((b3, b4, b5), 1)))


class PixelShuffle3D(nn.Module):
    """``[B, C*r^3, D, H, W]`` -> ``[B, C, rD, rH, rW]``; channel ``c*r^3 + a*r^2 + b*r + d`` feeds
    output voxel ``(r*x + a, r*y + b, r*z + d)`` (upstream's view/permute order)."""

    def __init__(self, upscale_factor: int = 2):
        super().__init__()
        self.upscale_factor = upscale_factor

    def forward(self, x):
        r = self.upscale_factor
        b, c, d, h, w = x.shape
        c //= r**3
        x = x.contiguous().view(b, c, r, r, r, d, h, w).permute(0, 1, 5, 2, 6, 3, 7, 4)
        return x.reshape(b, c, d * r, h * r, w * r)


def index_feat(features: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """Upstream ``VoxelPooling.index_feat``: gather ``features[index]`` ``[N, K, C]``, where every
    index equal to 0 (padding, or genuinely point 0) is replaced by the group's first index."""
    index = index.clone()
    first = index[:, :1].expand_as(index)
    zero = index == 0
    index[zero] = first[zero]
    return features[index]


def relation_position(group_xyz: torch.Tensor, center_xyz: torch.Tensor) -> torch.Tensor:
    """``[N, K, 3]`` neighbours, ``[N, 3]`` centres -> ``[N, K, 10]`` (offset, centre, neighbour, distance)."""
    center = center_xyz[:, None].expand_as(group_xyz)
    offset = group_xyz - center
    return torch.cat((offset, center, group_xyz, offset.norm(dim=-1, keepdim=True)), -1)


def _knn(support: np.ndarray, query: np.ndarray, k: int) -> np.ndarray:
    from scipy.spatial import cKDTree

    if len(support) == 0:
        raise ValueError("JS3C-Net: no occupied voxel to interact with")
    kk = min(k, len(support))
    _, idx = cKDTree(support).query(query, k=kk)
    idx = idx.reshape(len(query), kk)
    if kk < k:  # fewer support points than k: repeat the nearest
        idx = np.concatenate([idx, np.repeat(idx[:, :1], k - kk, 1)], 1)
    return idx


def _voxel_centres(coords: torch.Tensor, voxel_size: float) -> torch.Tensor:
    return (coords.float() + 0.5) * voxel_size + torch.tensor(GRID_MIN_M, device=coords.device)


class InteractionModule(nn.Module):
    """``complet_head.interaction_module`` (feat_relation off): ``forward(point_voxels sparse [X,Y,Z]
    with m-dim features, coarse dense [B, 20, X/2, Y/2, Z/2]) -> dense [B, 20, X/2, Y/2, Z/2]``."""

    def __init__(self, m: int = 16, classes: int = NUM_CLASSES, k: int = 8):
        super().__init__()
        self.k = k
        self.relation_w = ConvBNAct1d(10, m)
        self.fuse_mlps = FCBNAct(m + classes, classes)

    def forward(self, fine, coarse: torch.Tensor) -> torch.Tensor:
        fine_dense = to_dense(fine)
        site1 = fine_dense.abs().sum(1) != 0
        coord1, feat1 = torch.nonzero(site1), fine_dense.permute(0, 2, 3, 4, 1)[site1]
        site2 = coarse.abs().sum(1) != 0
        coord2, feat2 = torch.nonzero(site2), coarse.permute(0, 2, 3, 4, 1)[site2]
        xyz1 = _voxel_centres(coord1[:, 1:], VOXEL_SIZE_M)
        xyz2 = _voxel_centres(coord2[:, 1:], 2 * VOXEL_SIZE_M)
        ind = torch.zeros(len(coord2), self.k, dtype=torch.long)
        offset_s = 0
        for b in range(coarse.shape[0]):
            s, q = coord1[:, 0] == b, coord2[:, 0] == b
            idx = _knn(xyz1[s].cpu().double().numpy(), xyz2[q].cpu().double().numpy(), self.k)
            ind[q.cpu()] = torch.from_numpy(idx + offset_s)
            offset_s += int(s.sum())
        group = index_feat(torch.cat((xyz1, feat1), 1), ind.to(coarse.device))
        group_xyz, group_feat = group[..., :3], group[..., 3:]
        weight = self.relation_w(relation_position(group_xyz, xyz2).permute(0, 2, 1))  # [M, m, K]
        updated = (group_feat.permute(0, 2, 1) * weight).mean(2)
        fused = self.fuse_mlps(torch.cat((updated, feat2), 1))
        out = coarse.new_zeros(coarse.shape[0], coarse.shape[2], coarse.shape[3], coarse.shape[4], fused.shape[1])
        out[site2] = fused
        return out.permute(0, 4, 1, 2, 3).contiguous()


class CompletionHead(nn.Module):
    """``complet_head``: decoder, interaction, upsample. ``forward(voxels sparse [X,Y,Z] with
    19 + m features) -> [B, 20, X, Y, Z]`` logits."""

    def __init__(self, m: int = 16, seg_classes: int = SEG_CLASSES, classes: int = NUM_CLASSES, k: int = 8):
        super().__init__()
        self.seg_classes = seg_classes
        self.Decoder = SSCNetDecoder(seg_classes + m, 32, classes)
        self.upsample = nn.Sequential(
            nn.Conv3d(classes, classes * 8, 1), nn.BatchNorm3d(classes * 8), nn.ReLU(), PixelShuffle3D(2)
        )
        self.interaction_module = InteractionModule(m, classes, k)

    def forward(self, voxels) -> torch.Tensor:
        coarse = self.Decoder(to_dense(voxels))
        fine = with_features(voxels, voxels.features[:, self.seg_classes :])
        return self.upsample(self.interaction_module(fine, coarse))


class VoxelPooling(nn.Module):
    """``voxelpool`` with pooling_type "mean": the mean feature of each voxel's first ``fuse_k`` points.
    ``relation_w`` belongs to the "relation" pooling type; it is kept so the official checkpoint loads."""

    def __init__(self, m: int = 16, fuse_k: int = 5):
        super().__init__()
        self.fuse_k = fuse_k
        self.relation_w = nn.Conv1d(10, m, 1)

    def forward(self, point_map: torch.Tensor, point_features: torch.Tensor) -> torch.Tensor:
        return index_feat(point_features, point_map[:, : self.fuse_k]).mean(1)


def first_points_per_voxel(voxel_index: np.ndarray, point_ids: np.ndarray, max_points: int):
    """spconv 1.x ``VoxelGenerator`` grouping of points ``point_ids`` with voxel indices ``voxel_index``
    ``[P, 3]``: voxel coordinates ``[M, 3]`` (order of first appearance) and ``[M, max_points]`` ids of
    each voxel's first points in point order, zero-padded."""
    uniq, first, inverse = np.unique(voxel_index, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    by_appearance = np.argsort(first, kind="stable")
    rank = np.empty_like(by_appearance)
    rank[by_appearance] = np.arange(len(by_appearance))
    vid = rank[inverse]
    order = np.argsort(vid, kind="stable")  # points grouped by voxel, in point order within a voxel
    sorted_vid = vid[order]
    slot = np.arange(len(order)) - np.searchsorted(sorted_vid, np.arange(len(uniq)))[sorted_vid]
    keep = slot < max_points
    table = np.zeros((len(uniq), max_points), dtype=np.int64)
    table[sorted_vid[keep], slot[keep]] = point_ids[order[keep]]
    return uniq[by_appearance], table


def js3c_inputs(scan: np.ndarray, grid=GRID_SHAPE, z_shift: int = 1):
    """One scan ``[N, 4]`` -> (seg coords ``[P, 3]`` int64, remission ``[P, 1]`` float32, voxel coords
    ``[M, 3]`` (x, y, z), point map ``[M, 20]`` into the P kept points). Deterministic version of
    upstream's preprocessing (see the module docstring)."""
    xyz, remission = scan[:, :3].astype(np.float32), scan[:, 3:4].astype(np.float32)
    coords = (xyz - xyz.mean(0)) * SEG_SCALE
    coords = coords - coords.min(0)
    keep = (coords.min(1) >= 0) & (coords.max(1) < SEG_FULL_SCALE)
    seg_coords = coords[keep].astype(np.int64)  # torch .long() of non-negative values = floor
    xyz, remission = xyz[keep], remission[keep]
    idx = np.floor((xyz - np.array(GRID_MIN_M, np.float32)) / np.float32(VOXEL_SIZE_M)).astype(np.int64)
    inside = np.all((idx >= 0) & (idx < np.array(grid)), axis=1)
    voxel, table = first_points_per_voxel(idx[inside], np.nonzero(inside)[0], 20)
    voxel[:, 2] += z_shift  # upstream: coords[:, 3] += 1 (the v1.0 labels sit one voxel up)
    valid = voxel[:, 2] < grid[2]
    return seg_coords, remission, voxel[valid], table[valid]


class JS3CNet(SSCBase):
    """JS3C-Net from the raw scan: ``forward(occupancy [B,1,X,Y,Z], scans: list of [N,4]) -> [B,20,X,Y,Z]``
    float32 logits. ``occupancy`` only fixes batch and grid; the network sees the scans.
    ``z_shift`` (1, upstream's v1.0 alignment) lifts the completion voxels; 0 for v1.1-trained weights."""

    needs_scan = True

    def __init__(
        self,
        num_classes: int = NUM_CLASSES,
        grid=GRID_SHAPE,
        m: int = 16,
        levels: int = 7,
        fuse_k: int = 5,
        search_k: int = 8,
        block_residual: bool = True,
        z_shift: int = 1,
    ):
        super().__init__()
        grid = tuple(int(g) for g in grid)
        if len(grid) != 3 or any(g % 2 for g in grid):
            raise ValueError(f"JS3C-Net grid must have even sizes, got {grid}")
        self.config = {
            "num_classes": int(num_classes),
            "grid": list(grid),
            "m": int(m),
            "levels": int(levels),
            "fuse_k": int(fuse_k),
            "search_k": int(search_k),
            "block_residual": bool(block_residual),
            "z_shift": int(z_shift),
        }
        self.z_shift = int(z_shift)
        self.num_classes, self.grid = int(num_classes), grid
        self.seg_head = SegmentationHead(m, levels, SEG_CLASSES, block_residual)
        self.complet_head = CompletionHead(m, SEG_CLASSES, num_classes, search_k)
        self.voxelpool = VoxelPooling(m, fuse_k)
        self.seg_sigma = nn.Parameter(torch.ones(1))
        self.complet_sigma = nn.Parameter(torch.ones(1))

    def forward(self, occupancy: torch.Tensor, scans=None) -> torch.Tensor:
        scans = check_scan_inputs(occupancy, scans, self.grid, "JS3C-Net")
        device = next(self.parameters()).device
        voxel_feats, voxel_coords = [], []
        for b, scan in enumerate(scans):
            seg_coords, remission, voxels, table = js3c_inputs(scan.cpu().numpy(), self.grid, self.z_shift)
            if len(voxels) == 0:
                raise ValueError(f"JS3C-Net: scan {b} has no point inside the completion volume")
            logits, embedding = self.seg_head(
                torch.from_numpy(seg_coords).to(device), torch.from_numpy(remission).to(device)
            )
            feeding = torch.cat((logits, embedding), 1)
            feats = self.voxelpool(torch.from_numpy(table).to(device), feeding)
            nonzero = feats.abs().sum(1) != 0  # upstream re-extracts the non-zero voxels
            voxel_feats.append(feats[nonzero])
            coords = torch.from_numpy(voxels).to(device)[nonzero]
            voxel_coords.append(F.pad(coords, (1, 0), value=b))
        voxels = sparse_tensor(torch.cat(voxel_feats), torch.cat(voxel_coords), self.grid, len(scans))
        return self.complet_head(voxels)


def build_js3c(config: dict) -> JS3CNet:
    """Architecture builder: ``{}`` is the shipped args.txt configuration."""
    return JS3CNet(**config)


def scn_to_spconv2(weight: torch.Tensor) -> torch.Tensor:
    """SparseConvNet kernel ``[volume, groups=1, C_in, C_out]`` -> spconv 2.x ``[C_out, k, k, k, C_in]``."""
    volume, groups, c_in, c_out = weight.shape
    k = round(volume ** (1 / 3))
    if groups != 1 or k**3 != volume:
        raise ValueError(f"expected an SCN 3D kernel [k^3, 1, Cin, Cout], got {tuple(weight.shape)}")
    return spconv1_to_spconv2(weight.reshape(k, k, k, c_in, c_out))


def load_official_js3c(path: str | os.PathLike, config: dict | None = None) -> JS3CNet:
    """Load the official JS3C-Net checkpoint (a plain state dict, SCN kernel layout), strictly: the SCN
    kernels ``[k^3, 1, Cin, Cout]`` become ``[Cout, k, k, k, Cin]``, everything else is taken as is."""
    return load_official_sparse(path, JS3CNet(**(config or {})), convert=scn_to_spconv2, ndim=4, who="JS3C-Net")
