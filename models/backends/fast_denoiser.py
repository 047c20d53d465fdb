"""An exact reformulation of the S2D2 denoiser that does less arithmetic (same answers, fewer FLOPs).

:class:`FastS2D2Denoiser` wraps a :class:`models.refiner.S2D2Denoiser` and computes the same logits
(up to float rounding) with these identities, all of them exact in real arithmetic:

(a) **BEV along z.** The BEV conditioning is one-hot ``[B, K, X, Y]`` broadcast along z, so
    ``bev_embed`` (Conv3d k3, zero padding) is z-constant except the two boundary layers; the avg-pooled
    levels are again z-constant except near the boundary, and so is every block's ``bev_proj`` of them.
    Such a tensor is stored as a :class:`ZProfile`: a few distinct z-layers plus the index of the layer
    each real z equals. A k3 conv of a ZProfile evaluates one output layer per distinct
    ``(below, here, above)`` triple (5 at most), not Z layers.
(b) **LiDAR: bias field + sparse part.** ``lidar_feat_k = proj_k(scatter(x_k))`` equals the proj bias
    everywhere except at the active sites, so ``lidar_proj(lidar_feat_k) = lidar_proj(constant bias
    field)`` (depends only on whether a voxel lies on a grid face: computed on a 3x3x3 grid and
    expanded) ``+ conv(delta_k)`` with ``delta_k = W_proj x_k`` non-zero only at the active sites
    (~0.6 % of L0). The sparse conv is evaluated in scatter form: ``[N, C] @ [C, 27*C_out]`` and an
    index-add into the block's activations.
(c) **Time.** The time embedding and every block's ``(scale, shift)`` are computed once per step (a few
    small matrix products), with GroupNorm2's affine folded into the time modulation:
    ``w*(g*n + beta) + b = (w*g)*n + (w*beta + b)``.
(d) **Per-request conditioning once.** Everything that depends only on ``(x_src, bev, lidar)`` (the BEV
    ZProfiles and their projections, the LiDAR corrections, ``ssc_embed(x_src)``) is computed once per
    request by :meth:`FastS2D2Denoiser.prepare`; the caller holds it and passes it to each of the N
    correction steps. On the first step (the caller says so: ``x_t`` is the one-hot base ``x_src``),
    ``voxel_embed(x_t) + ssc_embed(x_src)`` is one conv with the summed kernels.
(e) **A conv of a one-hot grid is a table lookup.** ``conv3d(one_hot(labels), W, b)`` at a voxel is
    ``b + sum over the 27 taps of W[:, labels(voxel + tap), tap]``: 27 gathers of a C-vector instead of
    27 * K * C multiply-adds. With ``compile_tails`` (the compiled paths), :meth:`FastS2D2Denoiser.prepare`
    checks in one fused pass that ``x_src`` (and the z-broadcast BEV) is exactly one-hot and, if so,
    keeps its labels; the first step's embedding, ``ssc_embed(x_src)`` and ``bev_embed`` are then
    :func:`onehot_conv3` (compiled) instead of a 20-channel conv on a channels-last copy. A grid that
    is not exactly one-hot takes the convs.

These are pieces of the one U-Net walk :func:`models.refiner.unet.unet_step`; the walk itself is not
copied here.

The dense convs run in ``compute_dtype`` (float32 or bfloat16) and channels-last 3D. In bfloat16 a
stride-2 Conv3d whose output's last dimension is 1 runs in float32: oneDNN's AMX kernel returns garbage
there (docs/method.md, "bfloat16 on CPU"; see :func:`conv3d_guarded`).
"""

from __future__ import annotations

import copy
import logging
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from models.labels import first_max_labels
from models.refiner.lidar_encoder import (
    SparseLiDAREncoder,
    downsample_mask,
    gather_rows,
    lidar_active_mask,
    make_sites,
    sparse_conv,
)
from models.refiner.unet import S2D2Denoiser, check_step_inputs, timestep_embedding, unet_step

log = logging.getLogger(__name__)

CHANNELS_LAST = torch.channels_last_3d


# ---------------------------------------------------------------------------------------------------
# the oneDNN bf16 stride-2 guard


def onednn_bf16_hazard(dtype: torch.dtype, stride, out_last_dim: int) -> bool:
    """True where oneDNN's bf16 AMX Conv3d kernel is known to return garbage: bfloat16, a stride > 1
    and an output whose last spatial dimension is 1 (docs/method.md, "bfloat16 on CPU")."""
    strided = any(s > 1 for s in (stride if isinstance(stride, (tuple, list)) else (stride,)))
    return dtype == torch.bfloat16 and strided and out_last_dim == 1


def conv3d_guarded(
    x: torch.Tensor,
    weight: torch.Tensor,
    bias: torch.Tensor | None,
    stride=1,
    padding=0,
    weight_fp32: torch.Tensor | None = None,
    bias_fp32: torch.Tensor | None = None,
) -> torch.Tensor:
    """``F.conv3d`` that runs in float32 (and casts back) where :func:`onednn_bf16_hazard` holds.

    ``x`` ``[B, C, X, Y, Z]``; returns ``[B, C_out, X', Y', Z']`` in ``x.dtype``."""
    s = stride if isinstance(stride, int) else stride[-1]
    p = padding if isinstance(padding, int) else padding[-1]
    out_last = (x.shape[-1] + 2 * p - weight.shape[-1]) // s + 1
    if onednn_bf16_hazard(x.dtype, stride, out_last):
        w32 = weight_fp32 if weight_fp32 is not None else weight.float()
        b32 = bias_fp32 if bias_fp32 is not None else (None if bias is None else bias.float())
        with torch.autocast("cpu", enabled=False):
            return F.conv3d(x.float(), w32, b32, stride, padding).to(x.dtype)
    return F.conv3d(x, weight, bias, stride, padding)


# ---------------------------------------------------------------------------------------------------
# z-structured tensors


def z_gather(values: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``values.index_select(-1, index)`` for ``[B, C, X, Y, L]`` tensors, channels-last out. Gathers
    along the channels-last order's second-innermost axis (whole ``C``-vectors at a time): on
    channels-last input twice as fast as ``index_select`` on the last dim, which also returns a
    contiguous (not channels-last) tensor."""
    return values.permute(0, 2, 3, 4, 1).index_select(3, index).permute(0, 4, 1, 2, 3)


def _axis_index(n: int) -> list[int]:
    """Which of (low face, interior, high face) each of n positions is: [0, 1, ..., 1, 2] (n >= 3)."""
    return list(range(n)) if n < 3 else [0] + [1] * (n - 2) + [2]


@dataclass
class ZProfile:
    """A ``[B, C, X, Y, Z]`` tensor whose z-layers take few distinct values.

    ``values`` ``[B, C, X, Y, L]`` (B and X, Y may be 1 for broadcasting) holds the L distinct layers;
    real layer ``z`` equals ``values[..., index[z]]``."""

    values: torch.Tensor
    index: tuple[int, ...]

    @property
    def depth(self) -> int:
        return len(self.index)

    def runs(self) -> list[tuple[int, int, int]]:
        """Maximal runs ``(z_start, z_stop, layer)`` of equal layers."""
        out, start = [], 0
        for z in range(1, self.depth + 1):
            if z == self.depth or self.index[z] != self.index[start]:
                out.append((start, z, self.index[start]))
                start = z
        return out

    def dense(self) -> torch.Tensor:
        """The full ``[B, C, X, Y, Z]`` tensor."""
        idx = torch.tensor(self.index, dtype=torch.long, device=self.values.device)
        return z_gather(self.values, idx)

    def add_into_(self, h: torch.Tensor) -> torch.Tensor:
        """``h += self`` in place, one broadcast add per run (no full-size temporary)."""
        for start, stop, layer in self.runs():
            h[..., start:stop] += self.values[..., layer : layer + 1]
        return h

    def to(self, dtype: torch.dtype) -> "ZProfile":
        return ZProfile(self.values.to(dtype), self.index)


def zprofile_conv3(
    p: ZProfile, weight: torch.Tensor, bias: torch.Tensor | None, constant: torch.Tensor | None = None
) -> ZProfile:
    """``Conv3d(k=3, stride 1, padding 1)`` of a ZProfile, exactly, in ``weight.dtype``. Every run of
    equal layers longer than 3 is shortened to 3 (first, one interior, last); a plain conv of that short
    stack meets the same ``(z-1, z, z+1)`` triples as the full tensor, so each real z maps to one output
    layer. ``constant`` ``[C_c]``: extra input channels holding that value everywhere (stacked after
    ``p``'s channels; ``weight`` has ``C + C_c`` input channels). ``p.values`` must be full in X, Y."""
    keep, out_index = [], []
    for start, stop, layer in p.runs():
        first = len(keep)
        length = stop - start
        keep.extend([layer] * min(length, 3))
        for j in range(length):
            out_index.append(first if j == 0 else first + min(length, 3) - 1 if j == length - 1 else first + 1)
    b, c, nx, ny, _ = p.values.shape
    extra = 0 if constant is None else constant.numel()
    short = torch.empty(
        (b, c + extra, nx, ny, len(keep)), dtype=weight.dtype, device=p.values.device, memory_format=CHANNELS_LAST
    )
    short[:, :c] = z_gather(p.values, torch.tensor(keep, dtype=torch.long, device=p.values.device))
    if constant is not None:
        short[:, c:] = constant.view(1, -1, 1, 1, 1)
    return ZProfile(F.conv3d(short, weight, bias, padding=1), tuple(out_index))


def zprofile_avg_pool2(p: ZProfile) -> ZProfile:
    """``F.avg_pool3d(·, 2)`` of a ZProfile, exactly: one pooled layer per distinct (z = 2j, z = 2j+1)
    pair of input layers, from one avg_pool3d over the stacked pairs."""
    pairs: dict[tuple[int, int], int] = {}
    out_index = [pairs.setdefault((p.index[2 * j], p.index[2 * j + 1]), len(pairs)) for j in range(p.depth // 2)]
    order = torch.tensor([k for pair in pairs for k in pair], dtype=torch.long, device=p.values.device)
    return ZProfile(F.avg_pool3d(z_gather(p.values, order), 2), tuple(out_index))


# ---------------------------------------------------------------------------------------------------
# the sparse LiDAR part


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


# ---------------------------------------------------------------------------------------------------
# the element-wise parts of a block (eager or, with compile_tails, fused by torch.compile)


def stable_group_norm(
    x: torch.Tensor, groups: int, weight: torch.Tensor | None, bias: torch.Tensor | None, eps: float
) -> torch.Tensor:
    """``F.group_norm`` that stays accurate on channels-last input (same layout out).

    torch's channels-last GroupNorm kernel accumulates its statistics in a way that loses accuracy
    when a group's mean is large against its spread (a mostly empty scene): measured 0.04 max logit
    error on s2d2-tiny at 64x64x16 against 3e-6 for the contiguous kernel (both vs float64), enough to
    flip 0.3 % of the labels. So channels-last input goes through the contiguous kernel. (Under
    ``compile_tails`` inductor generates its own Welford reduction instead.)"""
    if x.is_contiguous() or not x.is_contiguous(memory_format=CHANNELS_LAST):
        return F.group_norm(x, groups, weight, bias, eps)
    out = F.group_norm(x.contiguous(), groups, weight, bias, eps)
    return out.contiguous(memory_format=CHANNELS_LAST)


def channel_stats_group_norm(
    x: torch.Tensor, groups: int, weight: torch.Tensor | None, bias: torch.Tensor | None, eps: float
) -> torch.Tensor:
    """``F.group_norm`` computed from per-channel statistics, written for inductor (compiled paths).

    One pass over ``x`` ``[B, C, *spatial]`` in float32 takes two independent per-channel sums of shifted
    data, ``S1 = Σ(x - p)`` and ``S2 = Σ(x - p)²``, with ``p`` each channel's mean over a strided 1/256
    subsample (close to its mean, so ``S2 - S1²/n`` does not cancel); per channel
    ``mean = p + S1/n`` and ``M2 = S2 - S1²/n``, and the group mean and (biased) variance follow exactly
    (the parallel-variance combination). The output ``(x - mean_g) * (w * rsqrt(var_g + eps)) + b`` is
    element-wise and fuses with its neighbours; ``x.dtype`` and layout out.

    Why: a reduction over the spatial axes with the channels innermost (channels-last) vectorises
    across channels, which inductor does well, whereas its own GroupNorm reduces each group of C/G
    channels with a strided Welford loop (each L0 norm of the full-size refiner took 0.3-0.6 s, as long
    as all its convolutions). The two sums are independent on purpose: a second reduction that depends
    on the first (a two-pass variance) was fused by inductor into one slow loop nest (1.8 s per L0
    block); hiding it in a custom op that calls separately compiled reductions was fast on the main
    thread but ~40x slower on a worker thread (the service's), docs/performance.md."""
    mean, scale = group_norm_statistics(x, groups, weight, eps)
    return group_norm_apply(x, mean, scale, bias)


def group_norm_statistics(
    x: torch.Tensor, groups: int, weight: torch.Tensor | None, eps: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """The statistics of :func:`channel_stats_group_norm`: ``(mean, scale)`` ``[B, C]`` float32, each
    channel's group mean and ``weight * rsqrt(group variance + eps)`` (``weight`` None: 1)."""
    b, c = x.shape[:2]
    if c % groups:
        raise ValueError(f"{c} channels cannot be split into {groups} groups")
    dims = tuple(range(2, x.ndim))
    ones = (1,) * len(dims)
    n = 1
    for size in x.shape[2:]:
        n *= int(size)
    steps = (8, 8, 4)[-len(dims) :] if len(dims) <= 3 else (1,) * len(dims)
    sub = x[(slice(None), slice(None)) + tuple(slice(None, None, st) for st in steps)]
    pilot = sub.float().mean(dim=dims)  # [B, C]
    d = x.float() - pilot.view(b, c, *ones)
    s1 = d.sum(dim=dims)
    s2 = (d * d).sum(dim=dims)
    mean_c = pilot + s1 / n
    m2_c = (s2 - s1 * s1 / n).clamp_min(0)
    mean_cg = mean_c.view(b, groups, c // groups)
    mean_g = mean_cg.mean(-1, keepdim=True)
    m2_g = (m2_c.view(b, groups, c // groups) + n * (mean_cg - mean_g).square()).sum(-1, keepdim=True)
    shape = (b, groups, c // groups)
    inv = torch.rsqrt(m2_g / (n * (c // groups)) + eps).expand(shape).reshape(b, c)
    mean = mean_g.expand(shape).reshape(b, c)
    return mean, (inv if weight is None else inv * weight.float())


def group_norm_apply(
    x: torch.Tensor, mean: torch.Tensor, scale: torch.Tensor, bias: torch.Tensor | None
) -> torch.Tensor:
    """``(x - mean) * scale + bias`` per channel (``mean``, ``scale`` ``[B, C]``), in ``x.dtype``."""
    b, c = x.shape[:2]
    ones = (1,) * (x.ndim - 2)
    out = (x.float() - mean.view(b, c, *ones)) * scale.view(b, c, *ones)
    if bias is not None:
        out = out + bias.float().view(1, c, *ones)
    return out.to(x.dtype)


def norm_silu(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, groups: int, eps: float) -> torch.Tensor:
    """``SiLU(GroupNorm(x))`` (a block's norm1 + activation)."""
    return F.silu(stable_group_norm(x, groups, weight, bias, eps))


def add_norm_modulate_silu(
    h: torch.Tensor,
    layers: torch.Tensor,
    zindex: torch.Tensor | None,
    scale: torch.Tensor,
    shift: torch.Tensor,
    groups: int,
    eps: float,
) -> torch.Tensor:
    """``SiLU(GroupNorm_noaffine(h + addend) * scale + shift)``: the conditioning addend (a ZProfile's
    ``layers`` gathered along z by ``zindex``, or a full tensor when ``zindex`` is None), norm2 with its
    affine folded into the time ``scale``/``shift``, and the activation before conv2."""
    h = h + (layers if zindex is None else layers.index_select(-1, zindex))
    return F.silu(torch.addcmul(shift, stable_group_norm(h, groups, None, None, eps), scale))


# The compiled tails compute a GroupNorm as two graphs, its statistics and then the element-wise rest,
# where DenseCompilePieces keeps one: in one graph inductor fuses the reductions and the element-wise
# output into a loop nest that is slow for some channel counts. Measured on the EPYC (2 threads), SiLU of
# the GroupNorm of a channels-last float32 grid, one graph -> two: 99 -> 78 ms at 8 x 256x256x32,
# 717 -> 154 ms at 16 x 256x256x32 (the s2d2-small decoder's L0 input), 64 -> 48 ms at 32 x 128x128x16,
# and from a worker thread 544 -> 118 ms at 16 channels.
def norm_silu_compiled(
    x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, groups: int, eps: float
) -> torch.Tensor:
    """:func:`norm_silu` for ``compile_tails``: the GroupNorm of :func:`channel_stats_group_norm`, its
    statistics and the element-wise rest compiled as two graphs (the comment above)."""
    mean, scale = _compiled(group_norm_statistics)(x, groups, weight, eps)
    return _compiled(_apply_silu)(x, mean, scale, bias)


def add_norm_modulate_silu_compiled(
    h: torch.Tensor,
    layers: torch.Tensor,
    zindex: torch.Tensor | None,
    scale: torch.Tensor,
    shift: torch.Tensor,
    groups: int,
    eps: float,
) -> torch.Tensor:
    """:func:`add_norm_modulate_silu` for ``compile_tails`` (GroupNorm from per-channel statistics; the
    statistics of ``h + addend`` and the element-wise rest as two compiled graphs)."""
    mean, inv = _compiled(_addend_statistics)(h, layers, zindex, groups, eps)
    return _compiled(_apply_addend_modulate_silu)(h, layers, zindex, mean, inv, scale, shift)


def _apply_silu(x: torch.Tensor, mean: torch.Tensor, scale: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    return F.silu(group_norm_apply(x, mean, scale, bias))


def _with_addend(h: torch.Tensor, layers: torch.Tensor, zindex: torch.Tensor | None) -> torch.Tensor:
    return h + (layers if zindex is None else layers.index_select(-1, zindex))


def _addend_statistics(h, layers, zindex, groups: int, eps: float):
    return group_norm_statistics(_with_addend(h, layers, zindex), groups, None, eps)


def _apply_addend_modulate_silu(h, layers, zindex, mean, inv, scale, shift) -> torch.Tensor:
    normed = group_norm_apply(_with_addend(h, layers, zindex), mean, inv, None)
    return F.silu(torch.addcmul(shift, normed, scale))


def onehot_labels(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(labels, exact)`` of ``x`` ``[B, K, X, Y, Z]``: ``labels`` ``[B, X, Y, Z]`` int64, the class whose
    channel is 1, and ``exact`` a 0-d bool tensor, true iff every voxel of ``x`` is a one-hot vector
    (exactly one channel equal to 1, every other exactly 0). One fused pass when compiled."""
    ones = x == 1
    count = ones.sum(1)
    other = ((x != 0) & ~ones).any(1)
    classes = torch.arange(x.shape[1], device=x.device).view(1, -1, 1, 1, 1)
    labels = (ones * classes).sum(1)
    return labels, ((count == 1) & ~other).all()


def onehot_table(weight: torch.Tensor) -> torch.Tensor:
    """The lookup table of a k3 Conv3d ``weight`` ``[C, K, 3, 3, 3]`` for :func:`onehot_conv3`:
    ``[27, K + 1, C]`` float32, tap ``(dx, dy, dz)`` at row ``9 dx + 3 dy + dz``, class ``K`` a zero row
    (the conv's zero padding)."""
    c, k = weight.shape[:2]
    table = torch.zeros(27, k + 1, c, dtype=torch.float32, device=weight.device)
    table[:, :k] = weight.detach().float().permute(2, 3, 4, 1, 0).reshape(27, k, c)
    return table


def onehot_conv3(labels: torch.Tensor, table: torch.Tensor, bias: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """``conv3d(one_hot(labels), W, bias, padding=1)`` as 27 table lookups (module docstring, (e)):
    ``labels`` ``[B, X, Y, Z]`` int64, ``table`` :func:`onehot_table` of ``W`` -> ``[B, C, X, Y, Z]``
    channels-last in ``dtype`` (summed in float32)."""
    _, x, y, z = labels.shape
    padded = F.pad(labels, (1, 1, 1, 1, 1, 1), value=table.shape[1] - 1)
    acc = bias.float()
    for k in range(27):
        dx, dy, dz = k // 9, (k // 3) % 3, k % 3
        acc = acc + table[k][padded[:, dx : dx + x, dy : dy + y, dz : dz + z]]
    return acc.to(dtype).permute(0, 4, 1, 2, 3)


def float32_contiguous(x: torch.Tensor) -> torch.Tensor:
    """``x`` as a contiguous float32 tensor (the logits the backends return)."""
    return x.to(torch.float32, memory_format=torch.contiguous_format)


def softmax_labels(logits: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(labels, confidence)`` of ``softmax(logits, dim=1)`` in one pass over ``logits``
    ``[B, K, X, Y, Z]`` (any layout; K < 256): ``labels`` ``[B, X, Y, Z]`` uint8, the first class of
    largest logit, and ``confidence`` ``[B, X, Y, Z]`` float32, the largest probability
    ``1 / sum_k exp(l_k - max_k l_k)``. The same as ``probs.argmax(dim=1)`` and ``probs.amax(dim=1)`` of
    the probabilities, except where ``exp`` rounds two different logits to one probability (the
    probabilities then tie and their argmax takes the first; this takes the larger logit). A voxel
    holding NaN gets label K: the caller falls back (:meth:`FastS2D2Denoiser.final_labels`)."""
    x = logits.float()
    top = x.amax(dim=1, keepdim=True)
    total = torch.exp(x - top).sum(dim=1)
    return first_max_labels(x, top, missing=x.shape[1]), 1.0 / total


_COMPILED: dict[str, object] = {}


def _compiled(fn):
    """``torch.compile(fn, dynamic=False)``, once per function; the recompile limit is raised so every
    block shape of the U-Net gets its own kernel instead of falling back to eager."""
    if fn.__name__ not in _COMPILED:
        import torch._dynamo

        torch._dynamo.config.cache_size_limit = max(torch._dynamo.config.cache_size_limit, 64)
        torch._dynamo.config.accumulated_cache_size_limit = max(torch._dynamo.config.accumulated_cache_size_limit, 512)
        _COMPILED[fn.__name__] = torch.compile(fn, dynamic=False)
    return _COMPILED[fn.__name__]


# ---------------------------------------------------------------------------------------------------
# the reformulated network


@dataclass
class Conditioning:
    """Per-request conditioning (everything that does not depend on x_t or t), computed once by
    :meth:`FastS2D2Denoiser.prepare` and held by the caller for that request's steps.

    ``addends[name]``: the block's ``bev_proj(bev_emb) + lidar_proj(bias field)`` as a ZProfile in the
    compute dtype with ``sparse[name]`` (targets, values) its LiDAR correction, or, on small / densely
    active levels, the block's full ``bev_proj(bev_emb) + lidar_proj(lidar_feat)`` tensor; ``x_src``
    the request's one-hot base; ``labels`` its labels where ``x_src`` is exactly one-hot and the
    embeddings are lookups (``compile_tails``), else None; ``ssc`` = ``ssc_embed(x_src)``, computed on
    the first later step (the first step does not need it)."""

    x_src: torch.Tensor
    addends: dict[str, "ZProfile | torch.Tensor"]
    sparse: dict[str, tuple[torch.Tensor, torch.Tensor]]  # only for ZProfile addends
    zindex: dict[tuple, torch.Tensor] = field(default_factory=dict)  # ZProfile.index -> long tensor
    ssc: torch.Tensor | None = None
    labels: torch.Tensor | None = None


class FastS2D2Denoiser(nn.Module):
    """The pieces of the one U-Net walk (:func:`models.refiner.unet.unet_step`) computed with less
    arithmetic (module docstring): ``prepare(x_src, bev, lidar) -> Conditioning`` once per request,
    ``step(x_t, t, cond, first) -> logits`` per correction step, and ``forward(x_t, t, x_src, bev,
    lidar)`` with :class:`S2D2Denoiser`'s semantics (shapes and dtypes identical: float32 logits
    ``[B, K, X, Y, Z]``). It holds no per-request state: threads may share it.

    ``reference`` is not modified (its weights are copied). ``compute_dtype`` float32 or bfloat16 for
    the dense convs and activations; conditioning is prepared in float32 and cast."""

    uses_first_step = True  # the first step's embedding is one conv with the summed kernels

    def __init__(
        self, reference: S2D2Denoiser, compute_dtype: torch.dtype = torch.float32, compile_tails: bool = False
    ):
        super().__init__()
        self.compile_tails = compile_tails
        self._norm_silu = norm_silu_compiled if compile_tails else norm_silu  # each calls two compiled graphs
        self._tail = add_norm_modulate_silu_compiled if compile_tails else add_norm_modulate_silu
        if compute_dtype not in (torch.float32, torch.bfloat16):
            raise ValueError(f"compute_dtype must be float32 or bfloat16, got {compute_dtype}")
        self.config = reference.config
        self.compute_dtype = compute_dtype
        self.reference = reference  # float32 weights: conditioning, guarded convs, input checks
        net = copy.deepcopy(reference)
        del net.lidar_encoder  # stays in float32 on the reference
        self.net = net.to(dtype=compute_dtype, memory_format=CHANNELS_LAST).eval()
        with torch.no_grad():
            w = reference.voxel_embed.weight + reference.ssc_embed.weight
            b = reference.voxel_embed.bias + reference.ssc_embed.bias
        self.register_buffer("first_step_weight", w.to(compute_dtype).contiguous(memory_format=CHANNELS_LAST), False)
        self.register_buffer("first_step_bias", b.to(compute_dtype), False)
        if compile_tails:  # (e): the one-hot embeddings as lookups, summed in float32
            self._first_step_lookup = (onehot_table(w), b.detach().float())
            self._ssc_lookup = (onehot_table(reference.ssc_embed.weight), reference.ssc_embed.bias.detach().float())
            self._bev_lookup = (onehot_table(reference.bev_embed.weight), reference.bev_embed.bias.detach().float())
        # per block: [bev_proj | lidar_proj] kernels stacked along input channels, summed biases
        self._stacked_cond_weights = {}
        for name, _ in self._block_names():
            blk = getattr(reference, name)
            w = torch.cat([blk.bev_proj.weight, blk.lidar_proj.weight], dim=1).detach()
            self._stacked_cond_weights[name] = (
                w.to(compute_dtype).contiguous(memory_format=CHANNELS_LAST),
                (blk.bev_proj.bias + blk.lidar_proj.bias).detach().to(compute_dtype),
            )

    # -- names --------------------------------------------------------------------------------------
    def _block_names(self) -> list[tuple[str, int]]:
        """(block name, level) in forward order; level = num_levels for the bottleneck."""
        n = self.config.num_levels
        names = [(f"enc{i}", i) for i in range(n)] + [(f"mid{j}", n) for j in range(self.config.num_mid_blocks)]
        return names + [(f"dec{i}", i) for i in reversed(range(n))]

    @staticmethod
    def structured_level(grid: tuple[int, int, int], active_sites: int) -> bool:
        """Whether a level's conditioning is worth the structured form: a grid of at least 16^3 = 4096 voxels
        whose LiDAR part is active at under 10 % of them (else plain convs are as cheap)."""
        voxels = grid[0] * grid[1] * grid[2]
        return voxels >= 4096 and active_sites < 0.1 * voxels

    # -- (d) per-request conditioning ---------------------------------------------------------------
    @torch.no_grad()
    def prepare(self, x_src: torch.Tensor, bev: torch.Tensor, lidar: torch.Tensor) -> Conditioning:
        """Everything that depends only on the request: ``x_src`` ``[B, K, X, Y, Z]``, ``bev``
        ``[B, K, X, Y]`` one-hot (or ``[B, X, Y]`` labels), ``lidar`` ``[B, 1, X, Y, Z]``, all float32."""
        ref, cfg = self.reference, self.config
        if bev.ndim == 3:
            bev = F.one_hot(bev.long(), cfg.num_classes).permute(0, 3, 1, 2).to(torch.float32)
        nz = x_src.shape[-1]
        # (a) bev_embed of the z-broadcast one-hot, and its avg-pooled levels, as ZProfiles
        bev3 = bev.float().unsqueeze(-1).expand(-1, -1, -1, -1, min(nz, 3))
        bev_labels = self._lookup_labels(bev3)  # (e): a one-hot BEV's embedding as lookups
        if bev_labels is not None:
            emb = _compiled(onehot_conv3)(bev_labels, *self._bev_lookup, torch.float32)
        else:
            emb = F.conv3d(
                bev3.contiguous(memory_format=CHANNELS_LAST), ref.bev_embed.weight, ref.bev_embed.bias, padding=1
            )
        bev_levels = [ZProfile(emb, tuple(_axis_index(nz)))]
        for _ in range(cfg.num_levels):
            bev_levels.append(zprofile_avg_pool2(bev_levels[-1]))
        # (b) LiDAR = proj bias field + sparse part
        lidar_levels, lidar_bias = sparse_lidar_levels(ref.lidar_encoder, lidar)
        addends, sparse = {}, {}
        dt = self.compute_dtype
        for name, level in self._block_names():
            block = getattr(self.net, name)  # compute-dtype weights
            bev_k, lidar_k = bev_levels[level], lidar_levels[level]
            grid = tuple(bev_k.values.shape[2:4]) + (bev_k.depth,)
            if self.structured_level(grid, lidar_k.delta.shape[0]):
                # bev_proj(bev_emb) + lidar_proj(bias field) as ONE conv: the proj bias stacked as
                # constant input channels after the BEV channels
                weight, bias = self._stacked_cond_weights[name]
                addends[name] = zprofile_conv3(bev_k, weight, bias, constant=lidar_bias[level])
                sparse[name] = lidar_k.conv_contribution(block.lidar_proj.weight)
            else:  # a small or densely active level: plain convs, once per request
                bev_dense = bev_k.dense().to(dt).contiguous(memory_format=CHANNELS_LAST)
                lidar_dense = lidar_k.dense(lidar_bias[level]).to(dt).contiguous(memory_format=CHANNELS_LAST)
                addends[name] = block.bev_proj(bev_dense) + block.lidar_proj(lidar_dense)
        zindex = {
            a.index: torch.tensor(a.index, dtype=torch.long, device=x_src.device)
            for a in addends.values()
            if isinstance(a, ZProfile)
        }
        return Conditioning(
            x_src=x_src, addends=addends, sparse=sparse, zindex=zindex, labels=self._lookup_labels(x_src)
        )

    def _lookup_labels(self, x: torch.Tensor) -> torch.Tensor | None:
        """The labels of ``x`` when its embeddings are lookups ((e): ``compile_tails`` and ``x`` exactly
        one-hot), else None."""
        if not self.compile_tails:
            return None
        labels, exact = _compiled(onehot_labels)(x)
        return labels if bool(exact) else None

    # -- (c) time ------------------------------------------------------------------------------------
    @torch.no_grad()
    def time(self, t: torch.Tensor) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
        """Per block ``(scale, shift)`` ``[B, C_out, 1, 1, 1]`` in the compute dtype with GroupNorm2's
        affine folded in (a few small matrix products per step)."""
        ref = self.reference
        t_emb = ref.time_mlp(timestep_embedding(t, self.config.base_channels, self.config.max_period))
        mods = {}
        for name, _ in self._block_names():
            block = getattr(ref, name)
            w, b = block.time_fc(t_emb).chunk(2, dim=-1)
            scale = w * block.norm2.weight
            shift = w * block.norm2.bias + b
            mods[name] = tuple(v[:, :, None, None, None].to(self.compute_dtype) for v in (scale, shift))
        return mods

    # -- the pieces ----------------------------------------------------------------------------------
    def embed(self, x_t: torch.Tensor, cond: Conditioning, first: bool) -> torch.Tensor:
        """``voxel_embed(x_t) + ssc_embed(x_src)``; on the first step (``x_t`` is ``x_src``) one conv
        with the summed kernels."""
        dt = self.compute_dtype
        if cond.labels is not None and (first or cond.ssc is None):
            table, bias = self._first_step_lookup if first else self._ssc_lookup
            embedded = _compiled(onehot_conv3)(cond.labels, table, bias, dt)
            if first:
                return embedded
            cond.ssc = embedded
        if first:
            return F.conv3d(
                x_t.to(dt).contiguous(memory_format=CHANNELS_LAST),
                self.first_step_weight,
                self.first_step_bias,
                padding=1,
            )
        if cond.ssc is None:
            cond.ssc = self.net.ssc_embed(cond.x_src.to(dt).contiguous(memory_format=CHANNELS_LAST))
        return self.net.voxel_embed(x_t.to(dt).contiguous(memory_format=CHANNELS_LAST)) + cond.ssc

    def block(self, name: str, level: int, x: torch.Tensor, mods, cond: Conditioning) -> torch.Tensor:
        block = getattr(self.net, name)
        n1 = block.norm1
        h = block.conv1(self._norm_silu(x, n1.weight, n1.bias, n1.num_groups, n1.eps))
        h = h.contiguous(memory_format=CHANNELS_LAST)
        addend = cond.addends[name]
        if isinstance(addend, ZProfile):
            targets, values = cond.sparse[name]
            if targets.numel():
                h.permute(0, 2, 3, 4, 1).view(-1, h.shape[1]).index_add_(0, targets, values)
            layers, zindex = addend.values, cond.zindex[addend.index]
        else:
            layers, zindex = addend, None
        scale, shift = mods[name]
        h = self._tail(h, layers, zindex, scale, shift, block.norm2.num_groups, block.norm2.eps)
        out = block.conv2(h)
        return out.add_(block.skip(x))  # in place: no new full-size buffer (page faults) per block

    def down(self, i: int, x: torch.Tensor) -> torch.Tensor:
        conv = getattr(self.net, f"down{i}")
        ref = getattr(self.reference, f"down{i}")
        return conv3d_guarded(x, conv.weight, conv.bias, conv.stride, conv.padding, ref.weight, ref.bias)

    def up(self, i: int, x: torch.Tensor) -> torch.Tensor:
        return getattr(self.net, f"up{i}")(x)

    def head_logits(self, h: torch.Tensor) -> torch.Tensor:
        """The output head as it computes: logits in the compute dtype, channels-last."""
        norm, _, conv = self.net.out_conv
        return conv(self._norm_silu(h, norm.weight, norm.bias, norm.num_groups, norm.eps))  # act is SiLU

    def head(self, h: torch.Tensor) -> torch.Tensor:
        logits = self.head_logits(h)
        if self.compile_tails:  # inductor's tiled transpose: about half the time of the eager copy
            return _compiled(float32_contiguous)(logits)
        return logits.to(torch.float32, memory_format=torch.contiguous_format)  # one copy

    # -- the denoiser --------------------------------------------------------------------------------
    @torch.no_grad()
    def step(self, x_t: torch.Tensor, t: torch.Tensor, cond: Conditioning, first: bool = False) -> torch.Tensor:
        """One denoiser evaluation with prepared conditioning: ``x_t`` ``[B, K, X, Y, Z]`` float32,
        ``t`` ``[B]`` int64 -> logits ``[B, K, X, Y, Z]`` float32. ``first``: ``x_t`` is ``cond.x_src``
        (the caller knows; the first correction step)."""
        check_step_inputs(x_t, t, tuple(cond.x_src.shape))
        return unet_step(self, x_t, t, cond, first)

    @torch.no_grad()
    def final_labels(
        self, x_t: torch.Tensor, t: torch.Tensor, cond: Conditioning, first: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The last correction step taken to its answer: ``(labels, confidence)`` ``[B, X, Y, Z]`` (uint8,
        float32) of ``softmax(step(x_t, t, cond, first))`` (the sampler's last step at temperature 1:
        x <- x̂_0), without the logits' contiguous copy, the softmax and the argmax as separate passes over
        the K x X x Y x Z grid: one pass over the head's channels-last output (:func:`softmax_labels`,
        compiled with ``compile_tails``). A grid holding NaN takes ``softmax`` and ``argmax`` as the
        pipeline would (NaN counts as the maximum)."""
        check_step_inputs(x_t, t, tuple(cond.x_src.shape))
        logits = unet_step(self, x_t, t, cond, first, head=self.head_logits)
        k = logits.shape[1]
        labels, confidence = (_compiled(softmax_labels) if self.compile_tails else softmax_labels)(logits)
        if k >= 256 or bool((labels == k).any()):
            probs = torch.softmax(logits.float(), dim=1)
            return probs.argmax(dim=1), probs.amax(dim=1)
        return labels, confidence

    @torch.no_grad()
    def forward(self, x_t, t, x_src, bev, lidar) -> torch.Tensor:
        """``S2D2Denoiser.forward`` semantics: the request prepared, then one step."""
        self.reference._check_inputs(x_t, t, x_src, bev, lidar)
        return unet_step(self, x_t, t, self.prepare(x_src, bev, lidar), False)
