"""SCPNet (Xia et al., CVPR 2023): the completion network of its public code, on spconv 2.x.

Structure (names = the official state-dict prefixes, ``reference/scpnet_state_dict.txt``):

- ``cylinder_3d_generator``: a per-point MLP (BatchNorm1d(7) -> 64 -> 128 -> 256 -> 256 with
  BatchNorm + ReLU between), max-scattered per voxel, then ``fea_compression`` (256 -> 32, ReLU).
- ``cylinder_3d_spconv_seg``: the dense multi-path completion block (``a_conv1..7``, ``ch_conv1``,
  ``res_1..3``; bias-free Conv3d + ReLU, 2.57 M parameters) on the scattered grid; its non-zero
  voxels become the sites of an asymmetric sparse U-Net (Cylinder3D's ``ResContextBlock``, four
  ``ResBlock`` downs, four ``UpBlock`` ups, ``ReconBlock``, a 3x3x3 logits conv) whose dense output is
  ``[B, 20, 256, 256, 32]``, indexed (x, y, z) like the SemanticKITTI voxel grid (no permute).

spconv 1.x's shared indice keys are reproduced (:mod:`models.bases.sparse`): in every block the
first conv of a key fixes the kernel geometry of all later convs on that key, so e.g. a ResBlock's
``conv1_2`` (declared 1x3x3) acts as 3x1x3, the ReconBlock's three convs all act along x, and each
UpBlock's ``conv3`` (declared 3x3x3) acts as 1x3x3 through the first 9 of its 27 taps.

Point features, as the official ``voxel_dataset`` computes them: points outside
[0, 51.2] x [-25.6, 25.6] x [-2, 4.4] m are cut, x is shifted by -25.6 m, voxel indices use the
Cylinder3D intervals ``range / (grid - 1)`` (0.2008 m in x/y, 0.2065 m in z), and each point carries
(xyz - voxel centre, xyz, remission).
"""

from __future__ import annotations

import logging
import os

import torch
from torch import nn

from models.bases.interface import SSCBase, check_scan_inputs
from models.bases.sparse import (
    load_official_sparse,
    require_spconv,
    scatter_max,
    shared_subm,
    sparse_tensor,
    spconv1_to_spconv2,
    spconv_threads,
    subm,
    to_dense,
    with_features,
)
from models.semkitti import GRID_SHAPE, NUM_CLASSES

log = logging.getLogger(__name__)

OFFICIAL_PARAMETERS = 58_435_778
MIN_BOUND_M = (0.0, -25.6, -2.0)
MAX_BOUND_M = (51.2, 25.6, 4.4)

K133, K313, K333 = (1, 3, 3), (3, 1, 3), (3, 3, 3)


def _act_bn(x, act: nn.Module, bn: nn.Module):
    return with_features(x, bn(act(x.features)))


class ResContextBlock(nn.Module):
    """Cylinder3D's context block: a shortcut pair (``conv1`` kernel ``first``, ``conv1_2`` ``second``) and
    a residual pair (``conv2`` ``second``, ``conv3`` ``first``), each conv followed by LeakyReLU then
    BatchNorm, summed. All four run on key ``<key>bef``, first used by ``conv1``: 1x3x3 here."""

    first, second = K133, K313

    def __init__(self, c_in: int, c_out: int, key: str):
        super().__init__()
        k, first, second = key + "bef", self.first, self.second
        self.conv1 = shared_subm(c_in, c_out, first, owner_kernel=first, key=k)
        self.bn0, self.act1 = nn.BatchNorm1d(c_out), nn.LeakyReLU()
        self.conv1_2 = shared_subm(c_out, c_out, second, owner_kernel=first, key=k)
        self.bn0_2, self.act1_2 = nn.BatchNorm1d(c_out), nn.LeakyReLU()
        self.conv2 = shared_subm(c_in, c_out, second, owner_kernel=first, key=k)
        self.act2, self.bn1 = nn.LeakyReLU(), nn.BatchNorm1d(c_out)
        self.conv3 = shared_subm(c_out, c_out, first, owner_kernel=first, key=k)
        self.act3, self.bn2 = nn.LeakyReLU(), nn.BatchNorm1d(c_out)

    def forward(self, x):
        shortcut = _act_bn(self.conv1(x), self.act1, self.bn0)
        shortcut = _act_bn(self.conv1_2(shortcut), self.act1_2, self.bn0_2)
        res = _act_bn(self.conv2(x), self.act2, self.bn1)
        res = _act_bn(self.conv3(res), self.act3, self.bn2)
        return with_features(res, res.features + shortcut.features)


class ResBlock(ResContextBlock):
    """Cylinder3D's down block: the context block with the kernels swapped (``conv1`` 3x1x3 first on
    ``<key>bef``), then ``pool``, a strided sparse conv on key ``<key>`` (stride 2, or (2, 2, 1)
    without height pooling). Returns (pooled, pre-pool)."""

    first, second = K313, K133

    def __init__(self, c_in: int, c_out: int, key: str, height_pooling: bool):
        super().__init__(c_in, c_out, key)
        stride = 2 if height_pooling else (2, 2, 1)
        self.pool = require_spconv().SparseConv3d(c_out, c_out, 3, stride=stride, padding=1, bias=False, indice_key=key)

    def forward(self, x):
        res = super().forward(x)
        return self.pool(res), res


class UpBlock(nn.Module):
    """Cylinder3D's up block: ``trans_dilao`` (3x3x3, key ``<key>new_up``), the inverse conv of the
    matching pool (``up_key``), skip addition, then ``conv1`` (1x3x3, first on key ``<key>``),
    ``conv2`` (declared 3x1x3) and ``conv3`` (declared 3x3x3), both acting as 1x3x3."""

    def __init__(self, c_in: int, c_out: int, key: str, up_key: str):
        super().__init__()
        sp = require_spconv()
        self.trans_dilao = subm(c_in, c_out, K333, key + "new_up")
        self.trans_act, self.trans_bn = nn.LeakyReLU(), nn.BatchNorm1d(c_out)
        self.conv1 = shared_subm(c_out, c_out, K133, owner_kernel=K133, key=key)
        self.act1, self.bn1 = nn.LeakyReLU(), nn.BatchNorm1d(c_out)
        self.conv2 = shared_subm(c_out, c_out, K313, owner_kernel=K133, key=key)
        self.act2, self.bn2 = nn.LeakyReLU(), nn.BatchNorm1d(c_out)
        self.conv3 = shared_subm(c_out, c_out, K333, owner_kernel=K133, key=key)
        self.act3, self.bn3 = nn.LeakyReLU(), nn.BatchNorm1d(c_out)
        self.up_subm = sp.SparseInverseConv3d(c_out, c_out, 3, indice_key=up_key, bias=False)

    def forward(self, x, skip):
        up = _act_bn(self.trans_dilao(x), self.trans_act, self.trans_bn)
        up = self.up_subm(up)
        up = with_features(up, up.features + skip.features)
        up = _act_bn(self.conv1(up), self.act1, self.bn1)
        up = _act_bn(self.conv2(up), self.act2, self.bn2)
        return _act_bn(self.conv3(up), self.act3, self.bn3)


class ReconBlock(nn.Module):
    """Cylinder3D's reconstruction block: three convs on key ``<key>bef``, first used by ``conv1``
    (3x1x1), so ``conv1_2`` (1x3x1) and ``conv1_3`` (1x1x3) act along x too; BN then sigmoid, summed,
    times the input features."""

    def __init__(self, c_in: int, c_out: int, key: str):
        super().__init__()
        k, owner = key + "bef", (3, 1, 1)
        self.conv1 = shared_subm(c_in, c_out, (3, 1, 1), owner_kernel=owner, key=k)
        self.bn0, self.act1 = nn.BatchNorm1d(c_out), nn.Sigmoid()
        self.conv1_2 = shared_subm(c_in, c_out, (1, 3, 1), owner_kernel=owner, key=k)
        self.bn0_2, self.act1_2 = nn.BatchNorm1d(c_out), nn.Sigmoid()
        self.conv1_3 = shared_subm(c_in, c_out, (1, 1, 3), owner_kernel=owner, key=k)
        self.bn0_3, self.act1_3 = nn.BatchNorm1d(c_out), nn.Sigmoid()

    def forward(self, x):
        a = self.act1(self.bn0(self.conv1(x).features))
        b = self.act1_2(self.bn0_2(self.conv1_2(x).features))
        c = self.act1_3(self.bn0_3(self.conv1_3(x).features))
        return with_features(x, (a + b + c) * x.features)


def _dense(c_in: int, c_out: int, k: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv3d(c_in, c_out, k, 1, padding=k // 2, bias=False), nn.ReLU())


class CompletionSegmentor(nn.Module):
    """``cylinder_3d_spconv_seg``: the dense completion block, then the asymmetric sparse U-Net.

    ``forward(features [N, C], coords [N, 4] int (batch, x, y, z), batch_size) -> [B, classes, X, Y, Z]``.
    """

    def __init__(self, grid=GRID_SHAPE, width: int = 32, num_classes: int = NUM_CLASSES):
        super().__init__()
        self.grid = tuple(grid)
        w = width
        self.a_conv1, self.a_conv2 = _dense(w, w, 3), _dense(w, w, 3)
        self.a_conv3, self.a_conv4 = _dense(w, w, 5), _dense(w, w, 7)
        self.a_conv5, self.a_conv6, self.a_conv7 = _dense(3 * w, w, 3), _dense(3 * w, w, 5), _dense(3 * w, w, 7)
        self.ch_conv1 = _dense(7 * w, w, 1)
        self.res_1, self.res_2, self.res_3 = _dense(w, w, 3), _dense(w, w, 5), _dense(w, w, 7)

        self.downCntx = ResContextBlock(w, w, "pre")
        self.resBlock2 = ResBlock(w, 2 * w, "down2", height_pooling=True)
        self.resBlock3 = ResBlock(2 * w, 4 * w, "down3", height_pooling=True)
        self.resBlock4 = ResBlock(4 * w, 8 * w, "down4", height_pooling=False)
        self.resBlock5 = ResBlock(8 * w, 16 * w, "down5", height_pooling=False)
        self.upBlock0 = UpBlock(16 * w, 16 * w, "up0", "down5")
        self.upBlock1 = UpBlock(16 * w, 8 * w, "up1", "down4")
        self.upBlock2 = UpBlock(8 * w, 4 * w, "up2", "down3")
        self.upBlock3 = UpBlock(4 * w, 2 * w, "up3", "down2")
        self.ReconNet = ReconBlock(2 * w, 2 * w, "recon")
        self.logits = subm(4 * w, num_classes, K333, "logit", bias=True)

    def complete(self, dense: torch.Tensor) -> torch.Tensor:
        """The multi-path completion block on ``[B, C, X, Y, Z]`` (dense in, dense out)."""
        x1 = self.a_conv1(dense)
        x2, x3, x4 = self.a_conv2(x1), self.a_conv3(x1), self.a_conv4(x1)
        t = torch.cat((x2, x3, x4), 1)
        x5, x6, x7 = self.a_conv5(t), self.a_conv6(t), self.a_conv7(t)
        y0 = self.ch_conv1(torch.cat((x1, x2, x3, x4, x5, x6, x7), 1))
        return dense + y0 + self.res_1(dense) + self.res_2(dense) + self.res_3(dense)

    def forward(self, features: torch.Tensor, coords: torch.Tensor, batch_size: int) -> torch.Tensor:
        dense = to_dense(sparse_tensor(features, coords, self.grid, batch_size))
        dense = self.complete(dense)
        # dense -> sparse: every voxel with a non-zero feature becomes a site
        site = dense.abs().sum(1) != 0
        coords = torch.nonzero(site).int()
        feats = dense.permute(0, 2, 3, 4, 1)[site]
        if len(coords) == 0:  # every feature is exactly zero: nothing for the sparse U-Net to run on
            log.warning("SCPNet: the completion block left no non-zero voxel; returning all-zero logits")
            return dense.new_zeros(batch_size, self.logits.weight.shape[0], *self.grid)
        with spconv_threads(dense.device):
            return to_dense(self.segment(sparse_tensor(feats, coords, self.grid, batch_size)))

    def segment(self, x):
        """The asymmetric sparse U-Net on the completed sites: SparseConvTensor -> logits SparseConvTensor."""
        x = self.downCntx(x)
        down1c, down1b = self.resBlock2(x)
        down2c, down2b = self.resBlock3(down1c)
        down3c, down3b = self.resBlock4(down2c)
        down4c, down4b = self.resBlock5(down3c)
        up4e = self.upBlock0(down4c, down4b)
        up3e = self.upBlock1(up4e, down3b)
        up2e = self.upBlock2(up3e, down2b)
        up1e = self.upBlock3(up2e, down1b)
        up0e = self.ReconNet(up1e)
        up0e = with_features(up0e, torch.cat((up0e.features, up1e.features), 1))
        return self.logits(up0e)


class PointFeatureNet(nn.Module):
    """``cylinder_3d_generator``: point MLP, per-voxel max, compression.

    ``forward(point_features [N, 7], voxel_index [N, 4] (batch, x, y, z)) -> (coords [M, 4] int64,
    voxel_features [M, C])`` with one row per occupied voxel, sorted by coordinate.
    """

    def __init__(self, in_dim: int = 7, out_dim: int = 256, compressed_dim: int = 32):
        super().__init__()
        self.PPmodel = nn.Sequential(
            nn.BatchNorm1d(in_dim),
            nn.Linear(in_dim, 64),
            nn.BatchNorm1d(64),
            nn.ReLU(),
            nn.Linear(64, 128),
            nn.BatchNorm1d(128),
            nn.ReLU(),
            nn.Linear(128, 256),
            nn.BatchNorm1d(256),
            nn.ReLU(),
            nn.Linear(256, out_dim),
        )
        self.fea_compression = nn.Sequential(nn.Linear(out_dim, compressed_dim), nn.ReLU())

    def forward(self, point_features: torch.Tensor, voxel_index: torch.Tensor):
        coords, inverse = torch.unique(voxel_index, return_inverse=True, dim=0)
        pooled = scatter_max(self.PPmodel(point_features), inverse, coords.shape[0])
        return coords.long(), self.fea_compression(pooled)


def scpnet_point_features(scan: torch.Tensor, grid=GRID_SHAPE) -> tuple[torch.Tensor, torch.Tensor]:
    """One scan ``[N, 4]`` float32 -> (features ``[M, 7]`` float32, voxel index ``[M, 3]`` int64), the
    official ``voxel_dataset`` preprocessing (see the module docstring). Points outside the volume are cut."""
    # the dtypes follow upstream's numpy: float32 points, float64 bounds and intervals
    xyz, sig = scan[:, :3].float(), scan[:, 3:4].float()
    lo = torch.tensor(MIN_BOUND_M, dtype=torch.float64)
    hi = torch.tensor(MAX_BOUND_M, dtype=torch.float64)
    keep = ((xyz.double() >= lo) & (xyz.double() <= hi)).all(1)
    xyz, sig = xyz[keep].clone(), sig[keep]
    x_bias = (MAX_BOUND_M[0] - MIN_BOUND_M[0]) / 2
    xyz[:, 0] -= x_bias  # in float32, as upstream's in-place shift
    shift = torch.tensor([x_bias, 0.0, 0.0], dtype=torch.float64)
    lo, hi = lo - shift, hi - shift
    xyz64 = xyz.double()
    intervals = (hi - lo) / (torch.tensor(grid, dtype=torch.float64) - 1)
    index = torch.floor((torch.minimum(torch.maximum(xyz64, lo), hi) - lo) / intervals).long()
    centres = (index.float().double() + 0.5) * intervals + lo
    features = torch.cat((xyz64 - centres, xyz64, sig.double()), 1).float()
    return features, index


class SCPNet(SSCBase):
    """SCPNet from the raw scan: ``forward(occupancy [B,1,X,Y,Z], scans: list of [N,4]) -> [B,20,X,Y,Z]``
    float32 logits (zero outside the network's sparse sites). ``occupancy`` only fixes the batch and
    grid; the network sees the scans. ``width`` (32 official) scales every channel count.
    """

    needs_scan = True

    def __init__(self, num_classes: int = NUM_CLASSES, grid=GRID_SHAPE, width: int = 32):
        super().__init__()
        grid = tuple(int(g) for g in grid)
        if len(grid) != 3 or grid[0] % 16 or grid[1] % 16 or grid[2] % 4:
            raise ValueError(f"SCPNet grid must have X, Y divisible by 16 and Z by 4, got {grid}")
        self.config = {"num_classes": int(num_classes), "grid": list(grid), "width": int(width)}
        self.num_classes, self.grid = int(num_classes), grid
        self.cylinder_3d_generator = PointFeatureNet(7, 256, width)
        self.cylinder_3d_spconv_seg = CompletionSegmentor(grid, width, num_classes)

    def forward(self, occupancy: torch.Tensor, scans=None) -> torch.Tensor:
        scans = check_scan_inputs(occupancy, scans, self.grid, "SCPNet")
        device = next(self.parameters()).device
        feats, index = [], []
        for b, scan in enumerate(scans):
            f, i = scpnet_point_features(scan.cpu(), self.grid)
            if f.shape[0] == 0:
                raise ValueError(f"SCPNet: scan {b} has no point inside the volume {MIN_BOUND_M}..{MAX_BOUND_M} m")
            feats.append(f)
            index.append(torch.nn.functional.pad(i, (1, 0), value=b))
        coords, voxel_features = self.cylinder_3d_generator(torch.cat(feats).to(device), torch.cat(index).to(device))
        return self.cylinder_3d_spconv_seg(voxel_features, coords, len(scans))


def build_scpnet(config: dict) -> SCPNet:
    """Architecture builder: ``{}`` is the official SCPNet (58,435,778 parameters)."""
    return SCPNet(**config)


def load_official_scpnet(path: str | os.PathLike, config: dict | None = None) -> SCPNet:
    """Load the official SCPNet checkpoint (a plain state dict, spconv 1.x layout), strictly:
    only the sparse-conv kernels are permuted ``[k0,k1,k2,Cin,Cout] -> [Cout,k0,k1,k2,Cin]``."""
    return load_official_sparse(path, SCPNet(**(config or {})), convert=spconv1_to_spconv2, ndim=5, who="SCPNet")
