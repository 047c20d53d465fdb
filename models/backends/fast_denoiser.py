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

from models.backends.kernels import (
    CHANNELS_LAST,
    add_norm_modulate_silu,
    add_norm_modulate_silu_compiled,
    compiled_once,
    conv3d_guarded,
    float32_contiguous,
    norm_silu,
    norm_silu_compiled,
    onehot_conv3,
    onehot_labels,
    onehot_table,
    softmax_labels,
)
from models.backends.sparse_lidar import sparse_lidar_levels
from models.backends.zprofile import ZProfile, axis_index, zprofile_avg_pool2, zprofile_conv3
from models.refiner.unet import S2D2Denoiser, check_step_inputs, timestep_embedding, unet_step

log = logging.getLogger(__name__)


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
            emb = compiled_once(onehot_conv3)(bev_labels, *self._bev_lookup, torch.float32)
        else:
            emb = F.conv3d(
                bev3.contiguous(memory_format=CHANNELS_LAST), ref.bev_embed.weight, ref.bev_embed.bias, padding=1
            )
        bev_levels = [ZProfile(emb, tuple(axis_index(nz)))]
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
        labels, exact = compiled_once(onehot_labels)(x)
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
            embedded = compiled_once(onehot_conv3)(cond.labels, table, bias, dt)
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
            return compiled_once(float32_contiguous)(logits)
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
        labels, confidence = (compiled_once(softmax_labels) if self.compile_tails else softmax_labels)(logits)
        if k >= 256 or bool((labels == k).any()):
            probs = torch.softmax(logits.float(), dim=1)
            return probs.argmax(dim=1), probs.amax(dim=1)
        return labels, confidence

    @torch.no_grad()
    def forward(self, x_t, t, x_src, bev, lidar) -> torch.Tensor:
        """``S2D2Denoiser.forward`` semantics: the request prepared, then one step."""
        self.reference._check_inputs(x_t, t, x_src, bev, lidar)
        return unet_step(self, x_t, t, self.prepare(x_src, bev, lidar), False)
