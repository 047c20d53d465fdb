"""The sparse LiDAR encoder of the S2D2 denoiser (docs/method.md, "The S2D2 denoiser";
reference/gssc_s2d2_state_dict.md).

Submanifold sparse convolutions over the occupied voxels of one sweep, BatchNorm1d and ReLU on the
active-site features only, stride-2 regular sparse convolutions between levels (the active set dilates
exactly as in spconv), each level scattered back to a dense grid and projected to ``out_channels`` by a
1x1x1 conv with bias (so inactive voxels carry the projection bias).

Two implementations with identical parameter names, shapes (spconv 2.x KRSC ``[out, k0, k1, k2, in]``,
no bias) and registration order:

- :class:`SparseLiDAREncoder` (default): an exact, gather-based emulation in plain torch. Features live
  only at active sites (``[N, C]``); a convolution gathers the 27 neighbours of every output site
  through an index grid and does one im2col matmul. Never a dense convolution over the whole grid, no
  compiled dependency, exportable to ONNX with a dynamic number of active sites.
- :class:`SpconvLiDAREncoder`: the same network on spconv 2.x (optional extra ``gssc-serve[sparse]``).

Kernel tap ``(k0, k1, k2)`` of an output site ``p`` (input stride ``s``) reads input site
``s*p + (k0, k1, k2) - 1``: cross-correlation, the same as ``nn.Conv3d`` with the weight permuted
``(0, 4, 1, 2, 3)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

# Official: a voxel is active where |lidar| summed over channels exceeds this.
ACTIVE_THRESHOLD = 1e-6


class SparseConvWeight(nn.Module):
    """A bias-free 3x3x3 sparse-conv kernel in spconv 2.x KRSC layout ``[out, 3, 3, 3, in]`` float32.

    ``stride=1`` is a submanifold conv (output sites = input sites), ``stride=2`` a regular sparse conv
    with padding 1. Applied by :class:`SparseLiDAREncoder` through :func:`sparse_conv`."""

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1):
        super().__init__()
        self.in_channels, self.out_channels, self.stride = in_channels, out_channels, stride
        self.weight = nn.Parameter(torch.empty(out_channels, 3, 3, 3, in_channels))
        fan_in = 27 * in_channels
        nn.init.uniform_(self.weight, -1.0 / math.sqrt(fan_in), 1.0 / math.sqrt(fan_in))

    def extra_repr(self) -> str:
        return f"{self.in_channels}, {self.out_channels}, kernel_size=3, stride={self.stride}, layout=KRSC"


@dataclass
class SparseSites:
    """The active sites of one level: ``coords`` ``[N, 4]`` int64 (b, x, y, z) in torch.nonzero order,
    ``shape`` (B, X, Y, Z), ``index_grid`` ``[B*(X+2)*(Y+2)*(Z+2)]`` int64 holding row+1 of each active
    site in a zero-padded grid (0 = inactive or padding)."""

    coords: torch.Tensor
    shape: tuple[int, int, int, int]
    index_grid: torch.Tensor


def _padded_flat(b, x, y, z, shape) -> torch.Tensor:
    _, nx, ny, nz = shape
    return ((b * (nx + 2) + x) * (ny + 2) + y) * (nz + 2) + z


def make_sites(mask: torch.Tensor) -> SparseSites:
    """Active sites of a ``[B, X, Y, Z]`` bool mask."""
    shape = tuple(mask.shape)  # not int(): keeps the batch size symbolic under ONNX tracing
    coords = torch.nonzero(mask)
    b, x, y, z = coords.unbind(1)
    flat = _padded_flat(b, x + 1, y + 1, z + 1, shape)
    size = shape[0] * (shape[1] + 2) * (shape[2] + 2) * (shape[3] + 2)
    index_grid = torch.zeros(size, dtype=torch.int64, device=mask.device)
    index_grid[flat] = torch.arange(1, coords.shape[0] + 1, dtype=torch.int64, device=mask.device)
    return SparseSites(coords, shape, index_grid)


def gather_rows(sites: SparseSites, out_coords: torch.Tensor, stride: int) -> torch.Tensor:
    """``[M, 27]`` int64 rows (+1; 0 = inactive) of the input sites under each output site's 3x3x3
    window. Output site ``o`` with padding 1 reads input ``stride*o + k - 1``, i.e. padded ``stride*o + k``."""
    _, _, ny, nz = sites.shape
    b, x, y, z = out_coords.unbind(1)
    corner = _padded_flat(b, x * stride, y * stride, z * stride, sites.shape)
    device = out_coords.device
    k = torch.arange(3, device=device, dtype=torch.int64)
    offsets = (k.view(3, 1, 1) * ((ny + 2) * (nz + 2)) + k.view(1, 3, 1) * (nz + 2) + k.view(1, 1, 3)).reshape(27)
    return sites.index_grid[corner.unsqueeze(1) + offsets.unsqueeze(0)]


def sparse_conv(features: torch.Tensor, rows: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """im2col sparse convolution: ``features`` ``[N, Cin]`` (input sites), ``rows`` ``[M, 27]`` from
    :func:`gather_rows`, ``weight`` ``[Cout, 3, 3, 3, Cin]`` -> ``[M, Cout]``."""
    padded = torch.cat([features.new_zeros(1, features.shape[1]), features], dim=0)
    columns = padded[rows].reshape(rows.shape[0], -1)  # [M, 27*Cin], tap-major then channel
    return columns @ weight.reshape(weight.shape[0], -1).t()


def downsample_mask(mask: torch.Tensor) -> torch.Tensor:
    """Active set of a stride-2, padding-1, k3 regular sparse conv: an output site is active iff its
    3x3x3 receptive field holds an active input. ``[B, X, Y, Z]`` bool -> ``[B, X', Y', Z']`` bool
    with X' = (X - 1)//2 + 1."""
    return F.max_pool3d(mask.unsqueeze(1).to(torch.float32), kernel_size=3, stride=2, padding=1)[:, 0] > 0


def lidar_active_mask(lidar: torch.Tensor) -> torch.Tensor:
    """Official active set: ``|lidar|`` summed over channels > 1e-6, plus one dummy site at (0, 0, 0)
    for every batch element with no active voxel. ``[B, C, X, Y, Z]`` -> (mask, occupied) ``[B, X, Y, Z]`` bool."""
    occupied = lidar.abs().sum(dim=1) > ACTIVE_THRESHOLD
    empty = ~occupied.flatten(1).any(dim=1)
    mask = occupied.clone()
    mask[:, 0, 0, 0] = mask[:, 0, 0, 0] | empty
    return mask, occupied


class _SparseResBlockLayout(nn.Module):
    """``out = ReLU(BN1(conv1(x))); out = BN2(conv2(out)); return ReLU(out + x)`` (identity shortcut)."""

    def __init__(self, conv1: nn.Module, conv2: nn.Module, channels: int):
        super().__init__()
        self.conv1 = conv1
        self.bn1 = nn.BatchNorm1d(channels)
        self.conv2 = conv2
        self.bn2 = nn.BatchNorm1d(channels)


def _check_lidar(lidar: torch.Tensor, in_channels: int, levels: int) -> None:
    if not isinstance(lidar, torch.Tensor) or lidar.ndim != 5:
        raise ValueError(
            f"lidar must be a [B, {in_channels}, X, Y, Z] tensor, got shape {tuple(getattr(lidar, 'shape', ()))}"
        )
    if lidar.shape[1] != in_channels:
        raise ValueError(f"lidar has {lidar.shape[1]} channels, the encoder expects {in_channels}")
    if not lidar.is_floating_point():
        raise ValueError(f"lidar must be floating point, got {lidar.dtype}")


class _EncoderLayout(nn.Module):
    """Module names and registration order of the official ``SparseLiDAREncoder`` (278-key layout):
    stem, stem_bn, level0, down0, down0_bn, level1, ..., level{L-1}, proj0..proj{L-1}."""

    def __init__(self, subm, down, in_channels: int = 1, channels=(16, 32, 64, 128, 128), out_channels: int = 32):
        super().__init__()
        self.in_channels, self.channels, self.out_channels = in_channels, tuple(channels), out_channels
        levels = len(self.channels)
        self.stem = subm(in_channels, self.channels[0], "stem")
        self.stem_bn = nn.BatchNorm1d(self.channels[0])
        for i, c in enumerate(self.channels):
            setattr(self, f"level{i}", _SparseResBlockLayout(subm(c, c, f"l{i}"), subm(c, c, f"l{i}"), c))
            if i < levels - 1:
                setattr(self, f"down{i}", down(c, self.channels[i + 1], f"d{i}"))
                setattr(self, f"down{i}_bn", nn.BatchNorm1d(self.channels[i + 1]))
        for i, c in enumerate(self.channels):
            setattr(self, f"proj{i}", nn.Conv3d(c, out_channels, kernel_size=1))

    @property
    def num_levels(self) -> int:
        return len(self.channels)


class SparseLiDAREncoder(_EncoderLayout):
    """Exact dense-free emulation of the submanifold sparse LiDAR encoder.

    ``forward(lidar [B, Cin, X, Y, Z] float32) -> list`` of ``num_levels`` tensors
    ``[B, out_channels, X/2^i, Y/2^i, Z/2^i]`` float32 (level 0 first)."""

    def __init__(self, in_channels: int = 1, channels=(16, 32, 64, 128, 128), out_channels: int = 32):
        super().__init__(
            lambda cin, cout, key: SparseConvWeight(cin, cout, 1),
            lambda cin, cout, key: SparseConvWeight(cin, cout, 2),
            in_channels,
            channels,
            out_channels,
        )

    def _scatter_project(self, features: torch.Tensor, sites: SparseSites, proj: nn.Conv3d) -> torch.Tensor:
        # proj(scatter(x)) computed at the active sites only; inactive voxels are exactly the bias.
        # Built channels-first directly (a channels-last grid + permute costs a slow strided copy).
        b, nx, ny, nz = sites.shape
        cout = proj.out_channels
        voxels = nx * ny * nz
        values = F.linear(features, proj.weight.reshape(cout, -1), proj.bias)  # [N, Cout]
        dense = (
            proj.bias.to(features.dtype).view(1, cout, 1).repeat(b, 1, voxels).reshape(-1)
        )  # a fresh copy (expand could alias at b=cout=1)
        cb, cx, cy, cz = sites.coords.unbind(1)
        site = (cx * ny + cy) * nz + cz
        channel = torch.arange(cout, device=features.device, dtype=torch.int64)
        flat = ((cb * cout).unsqueeze(1) + channel.unsqueeze(0)) * voxels + site.unsqueeze(1)  # [N, Cout]
        dense.index_copy_(0, flat.reshape(-1), values.reshape(-1))  # in place on the tensor itself (exports)
        return dense.view(b, cout, nx, ny, nz)

    def forward(self, lidar: torch.Tensor) -> list[torch.Tensor]:
        _check_lidar(lidar, self.in_channels, self.num_levels)
        mask, occupied = lidar_active_mask(lidar)
        sites = make_sites(mask)
        cb, cx, cy, cz = sites.coords.unbind(1)
        features = lidar.permute(0, 2, 3, 4, 1)[cb, cx, cy, cz]  # [N, Cin]
        features = features * occupied[cb, cx, cy, cz].unsqueeze(1).to(features.dtype)  # dummy site -> 0
        rows = gather_rows(sites, sites.coords, 1)
        x = F.relu(self.stem_bn(sparse_conv(features, rows, self.stem.weight)))
        outputs = []
        for i in range(self.num_levels):
            level = getattr(self, f"level{i}")
            if i > 0:
                rows = gather_rows(sites, sites.coords, 1)  # one rulebook per level, as indice_key
            h = F.relu(level.bn1(sparse_conv(x, rows, level.conv1.weight)))
            h = level.bn2(sparse_conv(h, rows, level.conv2.weight))
            x = F.relu(h + x)
            outputs.append(self._scatter_project(x, sites, getattr(self, f"proj{i}")))
            if i < self.num_levels - 1:
                mask = downsample_mask(mask)
                out_sites = make_sites(mask)
                down_rows = gather_rows(sites, out_sites.coords, 2)
                x = F.relu(getattr(self, f"down{i}_bn")(sparse_conv(x, down_rows, getattr(self, f"down{i}").weight)))
                sites = out_sites
        return outputs


def spconv_available() -> bool:
    try:
        import spconv.pytorch  # noqa: F401
    except Exception:  # ImportError, or a broken compiled extension
        return False
    return True


class SpconvLiDAREncoder(_EncoderLayout):
    """The same encoder on spconv 2.x (``pip install 'gssc-serve[sparse]'``); identical state_dict.

    ``forward(lidar [B, Cin, X, Y, Z] float32) -> list`` of ``[B, out_channels, X/2^i, ...]`` float32."""

    def __init__(self, in_channels: int = 1, channels=(16, 32, 64, 128, 128), out_channels: int = 32):
        try:
            import spconv.pytorch as spconv
        except Exception as exc:
            raise ImportError(
                "the spconv LiDAR encoder needs spconv 2.x: pip install 'gssc-serve[sparse]' "
                "(or use sparse_backend='dense', the exact emulation)"
            ) from exc
        algo = spconv.ConvAlgo.Native
        super().__init__(
            lambda cin, cout, key: spconv.SubMConv3d(cin, cout, 3, padding=1, bias=False, indice_key=key, algo=algo),
            lambda cin, cout, key: spconv.SparseConv3d(cin, cout, 3, stride=2, padding=1, bias=False, algo=algo),
            in_channels,
            channels,
            out_channels,
        )
        self._spconv = spconv

    def forward(self, lidar: torch.Tensor) -> list[torch.Tensor]:
        if lidar.device.type != "cpu":
            return self._forward(lidar)
        # spconv 2.3.8's CPU Native kernels race when torch runs more than one intra-op thread (measured:
        # ~0.5 errors on a few % of the sites with 2 threads, exact with 1), so run them single-threaded.
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            return self._forward(lidar)
        finally:
            torch.set_num_threads(threads)

    def _forward(self, lidar: torch.Tensor) -> list[torch.Tensor]:
        spconv = self._spconv
        _check_lidar(lidar, self.in_channels, self.num_levels)
        mask, occupied = lidar_active_mask(lidar)
        coords = torch.nonzero(mask)
        cb, cx, cy, cz = coords.unbind(1)
        features = lidar.permute(0, 2, 3, 4, 1)[cb, cx, cy, cz]
        features = features * occupied[cb, cx, cy, cz].unsqueeze(1).to(features.dtype)
        # torch.nonzero may return a column-major [N, 4] tensor; spconv reads raw memory, so the indices
        # must be made contiguous (otherwise the rulebook silently drops neighbours)
        indices = coords.to(torch.int32).contiguous()
        x = spconv.SparseConvTensor(features.contiguous(), indices, list(lidar.shape[2:]), lidar.shape[0])
        x = self.stem(x)
        x = x.replace_feature(F.relu(self.stem_bn(x.features)))
        outputs = []
        for i in range(self.num_levels):
            level = getattr(self, f"level{i}")
            h = level.conv1(x)
            h = h.replace_feature(F.relu(level.bn1(h.features)))
            h = level.conv2(h)
            h = h.replace_feature(level.bn2(h.features))
            x = h.replace_feature(F.relu(h.features + x.features))
            outputs.append(getattr(self, f"proj{i}")(x.dense()))
            if i < self.num_levels - 1:
                x = getattr(self, f"down{i}")(x)
                x = x.replace_feature(F.relu(getattr(self, f"down{i}_bn")(x.features)))
        return outputs


def build_lidar_encoder(backend: str, in_channels: int, channels, out_channels: int) -> nn.Module:
    if backend == "dense":
        return SparseLiDAREncoder(in_channels, channels, out_channels)
    if backend == "spconv":
        return SpconvLiDAREncoder(in_channels, channels, out_channels)
    raise ValueError(f"unknown sparse backend {backend!r}; choose 'dense' or 'spconv'")
