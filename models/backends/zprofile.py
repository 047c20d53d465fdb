"""Z-structured tensors (the reformulation's identity (a), :mod:`models.backends.fast_denoiser`): a tensor
that is constant along z except near the two boundary layers, stored as a :class:`ZProfile` (a few
distinct z-layers plus the index of the layer each real z equals), and the k3 convolution and the
2x average pooling of one, computed on its distinct layers only.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from models.backends.kernels import CHANNELS_LAST


def z_gather(values: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``values.index_select(-1, index)`` for ``[B, C, X, Y, L]`` tensors, channels-last out. Gathers
    along the channels-last order's second-innermost axis (whole ``C``-vectors at a time): on
    channels-last input twice as fast as ``index_select`` on the last dim, which also returns a
    contiguous (not channels-last) tensor."""
    return values.permute(0, 2, 3, 4, 1).index_select(3, index).permute(0, 4, 1, 2, 3)


def axis_index(n: int) -> list[int]:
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
