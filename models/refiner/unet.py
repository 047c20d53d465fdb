"""The S2D2 denoiser: a dense 3D U-Net conditioned on the state, the base prediction, the BEV map, the
LiDAR sweep and the timestep (docs/method.md, "The S2D2 denoiser"; module names, order and data flow follow
reference/gssc_s2d2_state_dict.md exactly, so the official checkpoint loads with strict key matching).

The network's ``forward`` is one denoiser evaluation: no loop, no schedule. It is
``step(x_t, t, prepare(x_src, bev, lidar))``: :meth:`S2D2Denoiser.prepare` computes what a request's
correction steps share once, :meth:`S2D2Denoiser.step` runs the U-Net walk :func:`unet_step` on the
reference's pieces. Faster execution paths plug their own pieces into the same walk.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Protocol

import torch
import torch.nn.functional as F
from torch import nn

from models.refiner.config import RefinerConfig, resolve_config
from models.refiner.lidar_encoder import build_lidar_encoder


def timestep_embedding(t: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """Sinusoidal embedding of raw integer timesteps: ``[B]`` -> ``[B, dim]`` float32, cos then sin,
    ``freqs[i] = exp(-ln(max_period) * i / (dim/2))``; t is not rescaled."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32, device=t.device) / half)
    args = t.to(torch.float32)[:, None] * freqs[None]
    return torch.cat([torch.cos(args), torch.sin(args)], dim=-1)


def _avg_pool2(x: torch.Tensor) -> torch.Tensor:
    """2x average pooling; CPU avg_pool3d has no bfloat16 kernel, so pool in float32 and cast back."""
    if x.dtype == torch.bfloat16 and x.device.type == "cpu":
        return F.avg_pool3d(x.float(), 2).to(x.dtype)
    return F.avg_pool3d(x, 2)


def _group_norm(channels: int, num_groups: int) -> nn.GroupNorm:
    return nn.GroupNorm(min(num_groups, channels), channels)


def strided_conv3d(conv: nn.Conv3d, x: torch.Tensor) -> torch.Tensor:
    """``conv(x)`` for a stride-2 down-sampling Conv3d, in float32 where oneDNN's bfloat16 kernel is
    known to return garbage on CPU (bfloat16 input or CPU autocast, a stride > 1 and an output whose
    last spatial size is 1: docs/method.md, "bfloat16 on CPU"); the result keeps ``x``'s dtype."""
    z_out = (x.shape[-1] + 2 * conv.padding[-1] - conv.kernel_size[-1]) // conv.stride[-1] + 1
    if (
        z_out == 1
        and conv.stride[-1] > 1
        and x.device.type == "cpu"
        and (x.dtype == torch.bfloat16 or torch.is_autocast_enabled("cpu"))
    ):
        with torch.autocast("cpu", enabled=False):
            bias = None if conv.bias is None else conv.bias.float()
            out = F.conv3d(x.float(), conv.weight.float(), bias, conv.stride, conv.padding, conv.dilation, conv.groups)
        return out.to(x.dtype) if x.dtype == torch.bfloat16 else out
    return conv(x)


@dataclass
class StepConditioning:
    """What the reference pieces derive once per request (:meth:`S2D2Denoiser.prepare`): ``x_src``
    ``[B, K, X, Y, Z]``, ``bev_embs`` the BEV embedding at every level (``num_levels + 1``), and
    ``lidar_embs`` the LiDAR encoder's levels."""

    x_src: torch.Tensor
    bev_embs: list[torch.Tensor]
    lidar_embs: list[torch.Tensor]


class UNetPieces(Protocol):
    """The pieces :func:`unet_step` plugs into the one U-Net walk. The reference
    (:class:`S2D2Denoiser`), the exact reformulation (``models.backends.fast_denoiser``) and the
    whole-graph compiled variant (``models.backends.compiled_dense``) implement them; ``cond`` is what
    the implementation's own ``prepare`` returned, ``temb`` what its ``time`` returned."""

    config: RefinerConfig
    uses_first_step: bool  # whether ``embed`` computes the first step (``first=True``) differently

    def time(self, t: torch.Tensor) -> Any: ...
    def embed(self, x_t: torch.Tensor, cond: Any, first: bool) -> torch.Tensor: ...
    def block(self, name: str, level: int, h: torch.Tensor, temb: Any, cond: Any) -> torch.Tensor: ...
    def down(self, i: int, h: torch.Tensor) -> torch.Tensor: ...
    def up(self, i: int, h: torch.Tensor) -> torch.Tensor: ...
    def head(self, h: torch.Tensor) -> torch.Tensor: ...


def unet_step(
    pieces: UNetPieces, x_t: torch.Tensor, t: torch.Tensor, cond: Any, first: bool = False, head=None
) -> torch.Tensor:
    """The denoiser's forward, written once: embed the state, ``num_levels`` encoder blocks each
    followed by a stride-2 down-sampling, the bottleneck blocks, and ``num_levels`` decoder blocks each
    after an up-sampling and the concatenated skip, then the output head. Block names (``enc{i}``,
    ``mid{j}``, ``dec{i}``) are the state_dict's; a block's ``level`` is its resolution (``num_levels``
    for the bottleneck). ``head``: another output head in place of ``pieces.head`` (a caller that wants
    the head's output in another form)."""
    cfg = pieces.config
    levels = cfg.num_levels
    temb = pieces.time(t)
    h = pieces.embed(x_t, cond, first)
    skips = []
    for i in range(levels):
        h = pieces.block(f"enc{i}", i, h, temb, cond)
        skips.append(h)
        h = pieces.down(i, h)
    for j in range(cfg.num_mid_blocks):
        h = pieces.block(f"mid{j}", levels, h, temb, cond)
    for i in reversed(range(levels)):
        h = pieces.up(i, h)
        h = torch.cat([h, skips[i]], dim=1)
        h = pieces.block(f"dec{i}", i, h, temb, cond)
    return (pieces.head if head is None else head)(h)


def check_step_inputs(x_t: torch.Tensor, t: torch.Tensor, shape: tuple[int, ...]) -> None:
    """``x_t`` must have the prepared request's shape ``shape`` and ``t`` be ``[B]`` integers."""
    if not isinstance(x_t, torch.Tensor) or tuple(x_t.shape) != tuple(shape):
        raise ValueError(
            f"x_t shape {tuple(getattr(x_t, 'shape', ()))} differs from the prepared x_src shape {tuple(shape)}"
        )
    if not isinstance(t, torch.Tensor) or t.ndim != 1 or t.shape[0] != shape[0]:
        raise ValueError(f"t must be a [B={shape[0]}] integer tensor, got {tuple(getattr(t, 'shape', ()))}")
    if t.is_floating_point():
        raise ValueError(f"t must hold integer timesteps, got {t.dtype}")


class ResidualBlock3D(nn.Module):
    """GroupNorm -> SiLU -> conv1 -> +bev_proj(bev) -> +lidar_proj(lidar) -> GroupNorm -> w*h + b (time)
    -> SiLU -> conv2 -> + skip(x). ``x`` ``[B, C_in, ...]`` -> ``[B, C_out, ...]``; ``bev_emb`` and
    ``lidar_emb`` are at the block's resolution, ``t_emb`` ``[B, time_emb_dim]``."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        time_emb_dim: int,
        bev_channels: int,
        lidar_channels: int,
        num_groups: int,
    ):
        super().__init__()
        self.norm1 = _group_norm(in_channels, num_groups)
        self.conv1 = nn.Conv3d(in_channels, out_channels, 3, padding=1)
        self.bev_proj = nn.Conv3d(bev_channels, out_channels, 3, padding=1)
        self.lidar_proj = nn.Conv3d(lidar_channels, out_channels, 3, padding=1)
        self.norm2 = _group_norm(out_channels, num_groups)
        self.time_fc = nn.Linear(time_emb_dim, 2 * out_channels)
        self.conv2 = nn.Conv3d(out_channels, out_channels, 3, padding=1)
        self.skip = nn.Identity() if in_channels == out_channels else nn.Conv3d(in_channels, out_channels, 1)

    def forward(self, x, t_emb, bev_emb, lidar_emb):
        h = self.conv1(F.silu(self.norm1(x)))
        h = h + self.bev_proj(bev_emb)
        h = h + self.lidar_proj(lidar_emb)
        h = self.norm2(h)
        scale, shift = self.time_fc(t_emb).chunk(2, dim=-1)
        h = scale[:, :, None, None, None] * h + shift[:, :, None, None, None]
        h = self.conv2(F.silu(h))
        return h + self.skip(x)


class S2D2Denoiser(nn.Module):
    """``forward(x_t, t, x_src, bev, lidar) -> logits``.

    - ``x_t`` ``[B, K, X, Y, Z]`` float32: the state (one-hot or probabilities),
    - ``t`` ``[B]`` int64 raw timesteps (0..99),
    - ``x_src`` ``[B, K, X, Y, Z]`` float32 one-hot of the base argmax,
    - ``bev`` ``[B, K, X, Y]`` float32 one-hot BEV (or ``[B, X, Y]`` int64 labels, one-hot here),
    - ``lidar`` ``[B, 1, X, Y, Z]`` float32 binary sweep occupancy;
    returns ``[B, K, X, Y, Z]`` float32 logits of x̂_0. X, Y, Z must be divisible by ``2**levels`` (16).
    """

    # the reference computes every step the same way (one compiled graph serves them all)
    uses_first_step = False

    def __init__(self, config: RefinerConfig | dict | str | None = None):
        super().__init__()
        cfg = resolve_config(config)
        self.config = cfg
        self.activation_memory_format = torch.contiguous_format  # see forward()
        k, c0, temb = cfg.num_classes, cfg.base_channels, cfg.time_emb_dim
        ch = cfg.level_channels
        levels = cfg.num_levels
        block = lambda cin, cout: ResidualBlock3D(cin, cout, temb, c0, cfg.lidar_out_channels, cfg.num_groups)  # noqa: E731

        # registration order = official state_dict order
        self.lidar_encoder = build_lidar_encoder(
            cfg.sparse_backend, cfg.lidar_in_channels, cfg.lidar_channels, cfg.lidar_out_channels
        )
        self.voxel_embed = nn.Conv3d(k, c0, 3, padding=1)
        self.bev_embed = nn.Conv3d(k, c0, 3, padding=1)
        self.ssc_embed = nn.Conv3d(k, c0, 3, padding=1)
        self.time_mlp = nn.Sequential(nn.Linear(c0, temb), nn.SiLU(), nn.Linear(temb, temb))
        for i in range(levels):
            setattr(self, f"enc{i}", block(ch[i], ch[i]))
            setattr(self, f"down{i}", nn.Conv3d(ch[i], ch[min(i + 1, levels - 1)], 3, stride=2, padding=1))
        for j in range(cfg.num_mid_blocks):
            setattr(self, f"mid{j}", block(ch[-1], ch[-1]))
        for i in reversed(range(levels)):
            setattr(self, f"up{i}", nn.ConvTranspose3d(ch[min(i + 1, levels - 1)], ch[i], 4, stride=2, padding=1))
            setattr(self, f"dec{i}", block(2 * ch[i], ch[i]))
        self.out_conv = nn.Sequential(_group_norm(c0, cfg.num_groups), nn.SiLU(), nn.Conv3d(c0, k, 3, padding=1))

    # -- input checks ---------------------------------------------------------------------------
    def _check_inputs(self, x_t, t, x_src, bev, lidar):
        k = self.config.num_classes
        for name, value in (("x_t", x_t), ("x_src", x_src), ("lidar", lidar)):
            if not isinstance(value, torch.Tensor) or value.ndim != 5:
                raise ValueError(
                    f"{name} must be a [B, C, X, Y, Z] tensor, got shape {tuple(getattr(value, 'shape', ()))}"
                )
        b, _, nx, ny, nz = x_t.shape
        if x_t.shape[1] != k or x_src.shape[1] != k:
            raise ValueError(f"x_t and x_src need {k} class channels, got {x_t.shape[1]} and {x_src.shape[1]}")
        if tuple(x_src.shape) != tuple(x_t.shape):
            raise ValueError(f"x_src shape {tuple(x_src.shape)} differs from x_t shape {tuple(x_t.shape)}")
        if lidar.shape[0] != b or tuple(lidar.shape[2:]) != (nx, ny, nz):
            raise ValueError(f"lidar shape {tuple(lidar.shape)} does not match the grid {(b, nx, ny, nz)}")
        d = self.config.grid_divisor
        if nx % d or ny % d or nz % d:
            raise ValueError(f"grid {(nx, ny, nz)} must be divisible by {d} on every axis")
        if not isinstance(t, torch.Tensor) or t.ndim != 1 or t.shape[0] != b:
            raise ValueError(f"t must be a [B={b}] integer tensor, got {tuple(getattr(t, 'shape', ()))}")
        if t.is_floating_point():
            raise ValueError(f"t must hold integer timesteps, got {t.dtype}")
        if bev.ndim == 3:
            if bev.is_floating_point():
                raise ValueError("a 3-dim bev must be integer labels [B, X, Y]")
            if tuple(bev.shape) != (b, nx, ny):
                raise ValueError(f"bev labels shape {tuple(bev.shape)} does not match {(b, nx, ny)}")
        elif bev.ndim == 4:
            if tuple(bev.shape) != (b, k, nx, ny):
                raise ValueError(f"bev shape {tuple(bev.shape)} must be {(b, k, nx, ny)}")
        else:
            raise ValueError(f"bev must be [B, {k}, X, Y] one-hot or [B, X, Y] labels, got {tuple(bev.shape)}")

    # -- the reference pieces of the one forward (:func:`unet_step`) -------------------------------
    def prepare(self, x_src: torch.Tensor, bev: torch.Tensor, lidar: torch.Tensor) -> StepConditioning:
        """Everything one request's steps share: the BEV embedding and its pooled levels, the LiDAR
        encoder's levels, ``x_src`` (in the activation layout). Inputs as :meth:`forward` takes them."""
        cfg = self.config
        if bev.ndim == 3:
            bev = F.one_hot(bev.long(), cfg.num_classes).permute(0, 3, 1, 2).to(x_src.dtype)
        # Callers build the one-hot grids as F.one_hot(...).permute(...), i.e. classes innermost in memory;
        # a conv on such strides hands channels-last activations to every later layer, and torch's CPU
        # GroupNorm in that layout loses precision on large grids (logit errors ~1 at 256x256x32 against
        # ~4e-6 contiguous). So the network runs in ``activation_memory_format``: contiguous (NCDHW)
        # unless an execution path asks for channels-last on purpose (models.backends.torch_backend).
        fmt = self.activation_memory_format
        x_src, lidar = (v.contiguous(memory_format=fmt) for v in (x_src, lidar))
        nz = x_src.shape[-1]
        bev_3d = bev.contiguous().unsqueeze(-1).expand(-1, -1, -1, -1, nz).contiguous(memory_format=fmt)
        bev_embs = [self.bev_embed(bev_3d)]
        for _ in range(cfg.num_levels):
            bev_embs.append(_avg_pool2(bev_embs[-1]))
        return StepConditioning(x_src=x_src, bev_embs=bev_embs, lidar_embs=list(self.lidar_encoder(lidar)))

    def time(self, t: torch.Tensor) -> torch.Tensor:
        """The timestep embedding ``[B, time_emb_dim]`` every block modulates with."""
        cfg = self.config
        return self.time_mlp(timestep_embedding(t, cfg.base_channels, cfg.max_period).to(self.time_mlp[0].weight.dtype))

    def embed(self, x_t: torch.Tensor, cond: StepConditioning, first: bool) -> torch.Tensor:
        """``voxel_embed(x_t) + ssc_embed(x_src)`` (the reference computes it the same way on every step)."""
        return self.voxel_embed(x_t.contiguous(memory_format=self.activation_memory_format)) + self.ssc_embed(
            cond.x_src
        )

    def block(self, name: str, level: int, h: torch.Tensor, temb: torch.Tensor, cond: StepConditioning) -> torch.Tensor:
        return getattr(self, name)(h, temb, cond.bev_embs[level], cond.lidar_embs[level])

    def down(self, i: int, h: torch.Tensor) -> torch.Tensor:
        return strided_conv3d(getattr(self, f"down{i}"), h)

    def up(self, i: int, h: torch.Tensor) -> torch.Tensor:
        return getattr(self, f"up{i}")(h)

    def head(self, h: torch.Tensor) -> torch.Tensor:
        return self.out_conv(h)

    # -- the denoiser ------------------------------------------------------------------------------
    def step(self, x_t: torch.Tensor, t: torch.Tensor, cond: StepConditioning, first: bool = False) -> torch.Tensor:
        """One denoiser evaluation on prepared conditioning (:meth:`prepare`): ``x_t`` ``[B, K, X, Y, Z]``
        and ``t`` ``[B]`` as :meth:`forward` takes them. ``first``: ``x_t`` is the one-hot ``x_src``
        (the first correction step), which some execution paths exploit; the reference ignores it."""
        if not torch.jit.is_tracing() and not torch.onnx.is_in_onnx_export():
            check_step_inputs(x_t, t, tuple(cond.x_src.shape))
        return unet_step(self, x_t, t, cond, first)

    def forward(
        self, x_t: torch.Tensor, t: torch.Tensor, x_src: torch.Tensor, bev: torch.Tensor, lidar: torch.Tensor
    ) -> torch.Tensor:
        if not torch.jit.is_tracing() and not torch.onnx.is_in_onnx_export():
            self._check_inputs(x_t, t, x_src, bev, lidar)
        return unet_step(self, x_t, t, self.prepare(x_src, bev, lidar), False)


def build_s2d2(config: dict | None = None) -> S2D2Denoiser:
    """ARCHITECTURES builder: ``{}`` is the official headline config; ``{"preset": "s2d2-small", ...}``
    or any RefinerConfig fields."""
    return S2D2Denoiser(resolve_config(config or {}))
