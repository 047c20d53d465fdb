"""spconv 2.x helpers shared by the sparse bases (SCPNet, JS3C-Net, the SGSC BEV head).

Three things spconv 1.x did that a faithful port on spconv 2.x must reproduce:

1. **Weight layout.** spconv 1.x stores a conv kernel as ``[k0, k1, k2, C_in, C_out]``; spconv 2.x
   wants ``[C_out, k0, k1, k2, C_in]``: :func:`spconv1_to_spconv2` permutes ``(4, 0, 1, 2, 3)``.
   Only spconv layers are permuted; dense ``nn.Conv3d`` weights are already ``[C_out, C_in, k...]``.
2. **Shared indice keys.** spconv 1.x reused the indice pairs of the FIRST layer that ran with a
   given ``indice_key``, whatever the later layer's declared kernel. Its kernel (C++ ``indiceConv``)
   takes the kernel volume from the reused pairs and views the weight as ``[-1, C_in, C_out]``: tap
   ``i`` of the flattened declared kernel acts at offset ``i`` of the FIRST layer's kernel, and taps
   beyond that volume are never used (a declared 3x3x3 conv on 1x3x3 pairs uses only 9 of its 27
   taps). :class:`SharedKeySubMConv3d` holds the declared weight (so official checkpoints load with
   their own shapes) and convolves with that effective kernel. spconv 2.x refuses to share a key
   between different kernels, so these layers run on the first layer's key with the first layer's
   kernel size: the same pairs spconv 1.x would have used.
3. **Sparse tensor plumbing** (``.features`` assignment in 1.x): :func:`with_features`.

spconv 2.3.8's CPU (Native) kernels race when torch runs more than one intra-op thread (measured
here: errors up to 0.5 on a 64x64x32 subm/strided/inverse stack with 2 threads, exact with 1), so
every sparse section runs inside :func:`spconv_threads`, which pins CPU work to one thread.
"""

from __future__ import annotations

import contextlib
import logging
import math
from typing import Sequence

import torch
from torch import nn

try:
    import spconv.pytorch as spconv
except ImportError as exc:  # pragma: no cover - spconv is a declared dependency of the sparse bases
    spconv = None
    _SPCONV_ERROR = exc
else:
    _SPCONV_ERROR = None


@contextlib.contextmanager
def spconv_threads(device: torch.device | str):
    """Run spconv layers single-threaded on CPU (its Native kernels race otherwise); no-op on GPU."""
    if torch.device(device).type != "cpu":
        yield
        return
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def require_spconv():
    """The ``spconv.pytorch`` module, or an ImportError saying how to install it."""
    if spconv is None:
        raise ImportError(
            "the sparse bases (SCPNet, JS3C-Net, SGSC) need spconv 2.x: "
            "pip install 'spconv==2.3.8' 'cumm>=0.7.11,<0.8' (CPU) or spconv-cu1xx (CUDA)"
        ) from _SPCONV_ERROR
    return spconv


def spconv1_to_spconv2(weight: torch.Tensor) -> torch.Tensor:
    """spconv 1.x kernel ``[k0, k1, k2, C_in, C_out]`` -> spconv 2.x ``[C_out, k0, k1, k2, C_in]``."""
    if weight.dim() != 5:
        raise ValueError(f"a spconv 1.x 3D kernel is [k0,k1,k2,Cin,Cout], got shape {tuple(weight.shape)}")
    return weight.permute(4, 0, 1, 2, 3).contiguous()


def spconv2_to_spconv1(weight: torch.Tensor) -> torch.Tensor:
    """spconv 2.x kernel ``[C_out, k0, k1, k2, C_in]`` -> spconv 1.x ``[k0, k1, k2, C_in, C_out]``."""
    return weight.permute(1, 2, 3, 4, 0).contiguous()


def _triple(k) -> tuple[int, int, int]:
    return (k, k, k) if isinstance(k, int) else tuple(int(v) for v in k)


def _run_conv(conv, x, weight: torch.Tensor, bias: torch.Tensor | None):
    """Run spconv module ``conv``'s convolution with an explicit kernel; the bias is added afterwards
    because spconv's CPU kernels reject a fused bias ("cpu don't support act and bias")."""
    out = conv._conv_forward(
        conv.training, x, weight, None, name=conv.name, sparse_unique_name=conv._sparse_unique_name
    )
    return out if bias is None else out.replace_feature(out.features + bias)


if spconv is not None:

    class BiasedSubMConv3d(spconv.SubMConv3d):
        """``SubMConv3d`` whose bias also works on CPU (added after the convolution)."""

        def forward(self, input, add_input=None):
            if add_input is not None:
                raise ValueError("BiasedSubMConv3d does not take add_input")
            return _run_conv(self, input, self.weight, self.bias)


def subm(c_in: int, c_out: int, kernel, key: str, bias: bool = False):
    """spconv 2.x ``SubMConv3d`` with 'same' padding (``k // 2`` per axis) on indice key ``key``."""
    sp = require_spconv()
    k = _triple(kernel)
    cls = BiasedSubMConv3d if bias else sp.SubMConv3d
    return cls(c_in, c_out, k, padding=tuple(v // 2 for v in k), bias=bias, indice_key=key)


class SharedKeySubMConv3d(nn.Module):
    """A spconv 1.x submanifold conv declared with ``kernel_size`` whose indice key was first used by a
    layer with kernel ``pairs_kernel`` (see the module docstring, point 2).

    State: ``weight`` ``[C_out, *kernel_size, C_in]`` (spconv 2.x layout of the declared kernel).
    ``forward(x: SparseConvTensor) -> SparseConvTensor`` on the sites of ``x`` (submanifold).
    """

    def __init__(self, c_in: int, c_out: int, kernel_size, *, pairs_kernel, indice_key: str):
        super().__init__()
        sp = require_spconv()
        self.kernel_size = _triple(kernel_size)
        self.pairs_kernel = _triple(pairs_kernel)
        if math.prod(self.kernel_size) < math.prod(self.pairs_kernel):
            raise ValueError(
                f"declared kernel {self.kernel_size} has fewer taps than the shared pairs "
                f"{self.pairs_kernel}: spconv 1.x would read past the weight"
            )
        self.weight = nn.Parameter(torch.empty(c_out, *self.kernel_size, c_in))
        nn.init.kaiming_uniform_(self.weight.view(c_out, -1), a=math.sqrt(5))
        conv = sp.SubMConv3d(
            c_in,
            c_out,
            self.pairs_kernel,
            padding=tuple(v // 2 for v in self.pairs_kernel),
            bias=False,
            indice_key=indice_key,
        )
        del conv.weight  # the declared weight above is the only state; the inner conv only runs
        self.__dict__["_conv"] = conv  # not a submodule: contributes no keys to the state dict

    def effective_weight(self) -> torch.Tensor:
        """``[C_out, *pairs_kernel, C_in]``: the first ``prod(pairs_kernel)`` taps of the flattened kernel."""
        c_out, c_in = self.weight.shape[0], self.weight.shape[-1]
        volume = math.prod(self.pairs_kernel)
        return self.weight.reshape(c_out, -1, c_in)[:, :volume].reshape(c_out, *self.pairs_kernel, c_in)

    def forward(self, x):
        self._conv.train(self.training)
        return _run_conv(self._conv, x, self.effective_weight(), None)

    def extra_repr(self) -> str:
        return (
            f"{self.weight.shape[-1]}, {self.weight.shape[0]}, kernel_size={self.kernel_size}, "
            f"acts_as={self.pairs_kernel}, indice_key={self._conv.indice_key!r}"
        )


def shared_subm(c_in: int, c_out: int, kernel, *, owner_kernel, key: str):
    """The conv spconv 1.x ran for a ``SubMConv3d(kernel, indice_key=key)`` whose key's first user had
    ``owner_kernel``: a plain ``SubMConv3d`` when the kernels agree, else :class:`SharedKeySubMConv3d`."""
    if _triple(kernel) == _triple(owner_kernel):
        return subm(c_in, c_out, kernel, key)
    return SharedKeySubMConv3d(c_in, c_out, kernel, pairs_kernel=owner_kernel, indice_key=key)


def is_spconv_layer(module: nn.Module) -> bool:
    """Whether ``module`` holds a spconv-layout kernel (a spconv conv or a :class:`SharedKeySubMConv3d`)."""
    if isinstance(module, SharedKeySubMConv3d):
        return True
    return spconv is not None and isinstance(module, spconv.conv.SparseConvolution)


def spconv_weight_keys(model: nn.Module) -> set[str]:
    """State-dict keys of every spconv kernel in ``model`` (the ones whose layout differs across versions)."""
    return {f"{name}.weight" if name else "weight" for name, m in model.named_modules() if is_spconv_layer(m)}


def convert_sparse_kernels(state: dict[str, torch.Tensor], model: nn.Module, convert, ndim: int) -> dict:
    """``state`` with ``convert`` applied to the ``ndim``-D kernels of ``model``'s spconv layers ONLY
    (dense Conv3d, Linear and BatchNorm tensors pass through unchanged)."""
    keys = spconv_weight_keys(model)
    return {k: convert(v) if k in keys and v.dim() == ndim else v for k, v in state.items()}


def load_official_sparse(path, model: nn.Module, *, convert, ndim: int, who: str):
    """Read a plain official state dict (``weights_only=True``), convert its sparse kernels, load strictly."""
    from models.bases.interface import strict_load, torch_load_state_dict

    state = torch_load_state_dict(path, entry=None, who=who)
    strict_load(model, convert_sparse_kernels(state, model, convert, ndim), who=who)
    logging.getLogger(__name__).info("loaded official %s checkpoint %s (%d tensors)", who, path, len(state))
    return model.eval()


def with_features(x, features: torch.Tensor):
    """``x`` with new features (spconv 1.x assigned ``x.features = ...``)."""
    return x.replace_feature(features)


def scatter_max(src: torch.Tensor, index: torch.Tensor, num_segments: int) -> torch.Tensor:
    """Per-segment maximum of ``src`` ``[N, C]`` over ``index`` ``[N]`` -> ``[num_segments, C]``
    (every segment must be non-empty: ``index`` comes from ``torch.unique(return_inverse=True)``)."""
    out = src.new_empty(num_segments, src.shape[1])
    return out.scatter_reduce_(0, index[:, None].expand_as(src), src, reduce="amax", include_self=False)


def to_dense(x) -> torch.Tensor:
    """A spconv tensor -> dense ``[B, C, *spatial_shape]`` (zeros off the sites)."""
    shape = [x.batch_size, *x.spatial_shape, x.features.shape[1]]
    out = x.features.new_zeros(shape)
    idx = x.indices.long()
    out[idx[:, 0], idx[:, 1], idx[:, 2], idx[:, 3]] = x.features
    return out.permute(0, 4, 1, 2, 3).contiguous()


def sparse_tensor(features: torch.Tensor, coords: torch.Tensor, spatial_shape: Sequence[int], batch_size: int):
    """A spconv tensor from features ``[N, C]`` and coordinates ``[N, 4]`` (batch, x, y, z)."""
    sp = require_spconv()
    return sp.SparseConvTensor(features, coords.int(), list(spatial_shape), int(batch_size))
