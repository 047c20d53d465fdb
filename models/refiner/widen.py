"""Function-preserving widening of a trained S2D2 denoiser into a wider configuration (Net2WiderNet).

``widen_denoiser(narrow, wide_config) -> S2D2Denoiser`` returns a network of the wide configuration (e.g. the
full-size ``s2d2-full``, 34.7 M parameters) that computes the same logits as ``narrow`` (e.g. the bundled
``s2d2-tiny-ps3-demo``), up to float32 summation order. Every wide channel is a copy of a narrow channel;
a layer reading a widened space divides its weights by the number of copies, so every sum is unchanged.

Why it exists: no trained full-size refiner can be made on this CPU, yet the fidelity gate of the fast
execution paths (models/fidelity.py) and the profile need the full-size network's cost *and* trained,
confident logits (a random-init network's logits are nearly flat, so any reduced precision flips labels
that no trained network would flip). The widened network has exactly the full-size architecture, FLOPs and
memory traffic, and the trained network's function. It is a stand-in, and is labelled as one wherever it
is used: its reduced-precision errors follow the narrow network's (identical copies round identically),
so a gate passed by it says that the full-size cost runs at the trained demo refiner's fidelity, not what
an independently trained full-size refiner would do (rerun the gate with those weights when they exist).

GroupNorm is what makes the channel assignment non-trivial: a wide group must hold equal numbers of copies
of exactly the channels of one narrow group (so its mean and variance are the narrow group's), both for a
level's own channels and for the decoder's concatenation ``[up(h), skip]`` of two such spaces.
:func:`groupnorm_channel_map` builds an assignment meeting both, whenever the group sizes divide.
"""

from __future__ import annotations

import torch
from torch import nn

from models.refiner.config import RefinerConfig, resolve_config


class _Space:
    """How a wide channel axis maps onto a narrow one: ``index[c]`` is the narrow channel that wide channel
    ``c`` copies (-1: none, weight zero), ``copies`` how many wide channels copy each narrow one."""

    def __init__(self, index: torch.Tensor, copies: int):
        self.index, self.copies = index.long(), int(copies)

    def cat(self, other: "_Space", offset: int) -> "_Space":
        if self.copies != other.copies:
            raise ValueError("concatenated spaces must have the same number of copies")
        shifted = torch.where(other.index >= 0, other.index + offset, other.index)
        return _Space(torch.cat([self.index, shifted]), self.copies)


def _uniform_map(narrow: int, wide: int) -> _Space:
    if wide % narrow:
        raise ValueError(f"cannot widen {narrow} channels to {wide}: not a multiple")
    factor = wide // narrow
    return _Space(torch.arange(wide) // factor, factor)


def groupnorm_channel_map(narrow: int, wide: int, narrow_groups: int, wide_groups: int) -> torch.Tensor:
    """``[wide]`` narrow channel index of each wide channel such that (1) every wide GroupNorm group holds
    the channels of one narrow group, each the same number of times, and (2) the same holds for the
    concatenation of two such spaces (the decoder's ``[up, skip]``, ``2 * channels`` in the same group
    counts). Wide group ``g`` copies narrow group ``2 * ((g // 2) // (G_w / G_n)) + g % 2``."""
    if narrow % narrow_groups or wide % wide_groups:
        raise ValueError("channels must be divisible by their group counts")
    s_n, s_w = narrow // narrow_groups, wide // wide_groups
    if wide_groups % narrow_groups or s_w % s_n:
        raise ValueError(
            f"GroupNorm {narrow_groups} x {s_n} cannot be widened to {wide_groups} x {s_w}: "
            "group counts and sizes must divide"
        )
    ratio = wide_groups // narrow_groups
    if ratio > 1 and narrow_groups % 2:
        raise ValueError("widening the group count needs an even narrow group count (decoder concatenation)")
    g = torch.arange(wide) // s_w
    r = torch.arange(wide) % s_w
    group = 2 * ((g // 2) // ratio) + g % 2 if ratio > 1 else g
    return group * s_n + r % s_n


def _sinusoid_map(narrow_dim: int, wide_dim: int) -> _Space:
    """The wide sinusoidal embedding contains the narrow one's frequencies: narrow frequency i is wide
    frequency ``i * (h_w / h_n)`` (cos first, then sin); the other wide entries are unused (weight 0)."""
    h_n, h_w = narrow_dim // 2, wide_dim // 2
    if h_w % h_n:
        raise ValueError(f"sinusoidal embedding {narrow_dim} is not a sub-embedding of {wide_dim}")
    step = h_w // h_n
    index = torch.full((wide_dim,), -1, dtype=torch.long)
    for half in range(2):
        for i in range(h_n):
            index[half * h_w + i * step] = half * h_n + i
    return _Space(index, 1)


def _check_compatible(n: RefinerConfig, w: RefinerConfig) -> None:
    same = ("num_classes", "channel_mult", "num_mid_blocks", "lidar_in_channels", "max_period")
    for name in same:
        if getattr(n, name) != getattr(w, name):
            raise ValueError(f"cannot widen: {name} differs ({getattr(n, name)} vs {getattr(w, name)})")
    if len(n.lidar_channels) != len(w.lidar_channels):
        raise ValueError("cannot widen: different numbers of LiDAR encoder levels")


def _spaces(n: RefinerConfig, w: RefinerConfig) -> dict[str, _Space]:
    spaces = {
        "K": _Space(torch.arange(n.num_classes), 1),
        "in": _Space(torch.arange(n.lidar_in_channels), 1),
        "T": _uniform_map(n.time_emb_dim, w.time_emb_dim),
        "S": _sinusoid_map(n.base_channels, w.base_channels),
        "LO": _uniform_map(n.lidar_out_channels, w.lidar_out_channels),
    }
    for i, (cn, cw) in enumerate(zip(n.lidar_channels, w.lidar_channels)):
        spaces[f"E{i}"] = _uniform_map(cn, cw)
    for i, (cn, cw) in enumerate(zip(n.level_channels, w.level_channels)):
        gn, gw = min(n.num_groups, cn), min(w.num_groups, cw)
        index = groupnorm_channel_map(cn, cw, gn, gw)
        level = _Space(index, cw // cn)
        if min(n.num_groups, 2 * cn) != gn or min(w.num_groups, 2 * cw) != gw:
            raise ValueError("cannot widen: the decoder concatenation changes the group count")
        spaces[f"L{i}"] = level
        spaces[f"C{i}"] = level.cat(level, cn)
    return spaces


def _layer_plan(cfg: RefinerConfig) -> list[tuple[str, str, str, str]]:
    """(module name, kind, in space, out space) of every parameterised module."""
    levels = cfg.num_levels
    plan = [("lidar_encoder.stem", "sparse", "in", "E0"), ("lidar_encoder.stem_bn", "norm", "E0", "E0")]
    for i in range(len(cfg.lidar_channels)):
        e = f"E{i}"
        plan += [
            (f"lidar_encoder.level{i}.conv1", "sparse", e, e),
            (f"lidar_encoder.level{i}.bn1", "norm", e, e),
            (f"lidar_encoder.level{i}.conv2", "sparse", e, e),
            (f"lidar_encoder.level{i}.bn2", "norm", e, e),
        ]
        if i < len(cfg.lidar_channels) - 1:
            plan += [
                (f"lidar_encoder.down{i}", "sparse", e, f"E{i + 1}"),
                (f"lidar_encoder.down{i}_bn", "norm", f"E{i + 1}", f"E{i + 1}"),
            ]
        plan.append((f"lidar_encoder.proj{i}", "conv", e, "LO"))
    plan += [
        ("voxel_embed", "conv", "K", "L0"),
        ("bev_embed", "conv", "K", "L0"),
        ("ssc_embed", "conv", "K", "L0"),
        ("time_mlp.0", "linear", "S", "T"),
        ("time_mlp.2", "linear", "T", "T"),
    ]

    def block(name, a, b):
        return [
            (f"{name}.norm1", "norm", a, a),
            (f"{name}.conv1", "conv", a, b),
            (f"{name}.bev_proj", "conv", "L0", b),
            (f"{name}.lidar_proj", "conv", "LO", b),
            (f"{name}.norm2", "norm", b, b),
            (f"{name}.time_fc", "film", "T", b),
            (f"{name}.conv2", "conv", b, b),
            (f"{name}.skip", "conv", a, b),
        ]

    last = f"L{levels - 1}"
    for i in range(levels):
        plan += block(f"enc{i}", f"L{i}", f"L{i}")
        plan.append((f"down{i}", "conv", f"L{i}", f"L{min(i + 1, levels - 1)}"))
    for j in range(cfg.num_mid_blocks):
        plan += block(f"mid{j}", last, last)
    for i in reversed(range(levels)):
        plan.append((f"up{i}", "convT", f"L{min(i + 1, levels - 1)}", f"L{i}"))
        plan += block(f"dec{i}", f"C{i}", f"L{i}")
    plan += [("out_conv.0", "norm", "L0", "L0"), ("out_conv.2", "conv", "L0", "K")]
    return plan


def _take(t: torch.Tensor, dim: int, space: _Space, divide: bool) -> torch.Tensor:
    idx = space.index.clamp(min=0)
    out = t.index_select(dim, idx)
    shape = [1] * out.ndim
    shape[dim] = -1
    keep = (space.index >= 0).to(out.dtype).view(shape)
    out = out * keep
    return out / space.copies if divide else out


@torch.no_grad()
def widen_denoiser(narrow: nn.Module, wide_config: RefinerConfig | dict | str = "s2d2-full") -> nn.Module:
    """A wide :class:`~models.refiner.unet.S2D2Denoiser` computing ``narrow``'s function (see the module
    docstring). ``narrow`` is left unchanged; the result is in eval mode, float32, on the CPU."""
    from models.refiner.unet import S2D2Denoiser

    n_cfg, w_cfg = narrow.config, resolve_config(wide_config)
    _check_compatible(n_cfg, w_cfg)
    spaces = _spaces(n_cfg, w_cfg)
    wide = S2D2Denoiser(w_cfg).eval()
    src = {k: v.detach().float().cpu() for k, v in narrow.state_dict().items()}
    dst = wide.state_dict()
    new: dict[str, torch.Tensor] = {}
    for name, kind, a, b in _layer_plan(w_cfg):
        sa, sb = spaces[a], spaces[b]
        if kind == "conv" and name.endswith(".skip") and f"{name}.weight" not in dst:
            continue  # identity skip in the wide network: the narrow one must be identity too
        if kind == "norm":
            for key in ("weight", "bias", "running_mean", "running_var"):
                if f"{name}.{key}" in dst:
                    new[f"{name}.{key}"] = _take(src[f"{name}.{key}"], 0, sb, divide=False)
            if f"{name}.num_batches_tracked" in dst:
                new[f"{name}.num_batches_tracked"] = src[f"{name}.num_batches_tracked"].clone()
            continue
        weight = src[f"{name}.weight"]
        out_dim, in_dim = {"conv": (0, 1), "linear": (0, 1), "film": (0, 1), "convT": (1, 0), "sparse": (0, 4)}[kind]
        if kind == "film":  # [scale | shift] of the block's channels
            sb = sb.cat(sb, len(spaces[b].index.unique()))
        weight = _take(_take(weight, out_dim, sb, divide=False), in_dim, sa, divide=True)
        new[f"{name}.weight"] = weight
        if f"{name}.bias" in dst:
            new[f"{name}.bias"] = _take(src[f"{name}.bias"], 0, sb, divide=False)
    for key in dst:
        if key not in new:
            raise RuntimeError(f"widening left {key} unset (the layer plan does not cover it)")
        if tuple(new[key].shape) != tuple(dst[key].shape):
            raise RuntimeError(
                f"widening produced {key} of shape {tuple(new[key].shape)}, expected {tuple(dst[key].shape)}"
            )
    for key in src:
        if key not in new and not key.endswith(".skip.weight") and not key.endswith(".skip.bias"):
            raise RuntimeError(f"the narrow network's {key} has no place in the wide one")
    wide.load_state_dict(new, strict=True)
    return wide
