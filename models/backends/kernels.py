"""The kernels of the exact reformulation (:mod:`models.backends.fast_denoiser`) and of the compiled
dense pieces (:mod:`models.backends.compiled_dense`): the oneDNN bfloat16 stride-2 guard, GroupNorm
that stays accurate on channels-last input or that inductor vectorises, the element-wise block tails
(eager, or compiled as two graphs), convolutions of one-hot grids as table lookups, and the last step's
labels and confidence in one pass. Tensors are ``[B, C, X, Y, Z]`` unless said otherwise.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from models.labels import first_max_labels

CHANNELS_LAST = torch.channels_last_3d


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
    mean, scale = compiled_once(group_norm_statistics)(x, groups, weight, eps)
    return compiled_once(_apply_silu)(x, mean, scale, bias)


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
    mean, inv = compiled_once(_addend_statistics)(h, layers, zindex, groups, eps)
    return compiled_once(_apply_addend_modulate_silu)(h, layers, zindex, mean, inv, scale, shift)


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


_COMPILED_FNS: dict[str, object] = {}


def compiled_once(fn):
    """``torch.compile(fn, dynamic=False)``, once per function; the recompile limit is raised so every
    block shape of the U-Net gets its own kernel instead of falling back to eager."""
    if fn.__name__ not in _COMPILED_FNS:
        import torch._dynamo

        torch._dynamo.config.cache_size_limit = max(torch._dynamo.config.cache_size_limit, 64)
        torch._dynamo.config.accumulated_cache_size_limit = max(torch._dynamo.config.accumulated_cache_size_limit, 512)
        _COMPILED_FNS[fn.__name__] = torch.compile(fn, dynamic=False)
    return _COMPILED_FNS[fn.__name__]
