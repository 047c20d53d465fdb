"""Sparse-conv weight layouts: a single non-zero tap of an OFFICIAL-layout kernel must act where the
official library would apply it.

Expected positions come from the semantics of the original libraries, not from our code:
- spconv (1.x and 2.x) computes out[p] = sum_o W[o] . in[p + o - pad] at the output sites (for a
  strided conv, in[stride * p + o - pad]), i.e. a dense cross-correlation restricted to the sites, with
  the 1.x kernel stored [k0, k1, k2, C_in, C_out];
- spconv 1.x reused the pairs of the first layer of an indice key, so tap i of a later layer's flattened
  kernel acts at offset i of the first layer's kernel (docs/method.md, "Bases").
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

pytest.importorskip("spconv.pytorch")

from models.bases.sparse import (  # noqa: E402
    SharedKeySubMConv3d,
    shared_subm,
    sparse_tensor,
    spconv1_to_spconv2,
    subm,
    to_dense,
)

C_IN, C_OUT = 2, 3


@pytest.fixture(autouse=True)
def _one_torch_thread():
    # These tests call spconv layers directly, outside the bases' spconv_threads guard; spconv 2.3.8's
    # CPU kernels race with more than one torch thread (see models.bases.sparse), so pin one here too.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _block_input(shape=(7, 7, 7), q=(3, 3, 3), channel=1):
    """Every voxel of a small block is a site; one site carries a unit feature on ``channel``."""
    coords = torch.tensor(np.indices(shape).reshape(3, -1).T, dtype=torch.int32)
    coords = torch.cat([torch.zeros(len(coords), 1, dtype=torch.int32), coords], 1)
    feats = torch.zeros(len(coords), C_IN)
    feats[(coords[:, 1:] == torch.tensor(q, dtype=torch.int32)).all(1).nonzero()[0, 0], channel] = 1.0
    return sparse_tensor(feats, coords, shape, 1)


def _official_single_tap(kernel, tap, cin=1, cout=2, value=1.0):
    w = torch.zeros(*kernel, C_IN, C_OUT)  # spconv 1.x layout [k0, k1, k2, Cin, Cout]
    w[tap + (cin, cout)] = value
    return w


def _responses(out_tensor):
    dense = to_dense(out_tensor)[0]  # [C, X, Y, Z]
    return [tuple(v) for v in torch.nonzero(dense).tolist()]


@torch.no_grad()
@pytest.mark.parametrize("tap", [(0, 1, 2), (2, 0, 1), (1, 1, 1), (0, 0, 0)])
def test_subm_tap_lands_at_the_spconv_offset(tap):
    conv = subm(C_IN, C_OUT, 3, "k")
    conv.weight.copy_(spconv1_to_spconv2(_official_single_tap((3, 3, 3), tap)))
    q = (3, 3, 3)
    got = _responses(conv(_block_input(q=q)))
    p = tuple(qi - o + 1 for qi, o in zip(q, tap))  # p + o - pad = q
    assert got == [(2,) + p]  # output channel 2 only (input channel 1 only), at that one site


@torch.no_grad()
def test_subm_matches_a_dense_cross_correlation_of_the_official_kernel():
    g = torch.Generator().manual_seed(0)
    w1 = torch.randn(3, 1, 3, C_IN, C_OUT, generator=g)
    conv = subm(C_IN, C_OUT, (3, 1, 3), "k")
    conv.weight.copy_(spconv1_to_spconv2(w1))
    x = _block_input()
    x = x.replace_feature(torch.randn(x.features.shape, generator=g))
    dense_in = to_dense(x)
    expected = torch.nn.functional.conv3d(dense_in, w1.permute(4, 3, 0, 1, 2), padding=(1, 0, 1))
    torch.testing.assert_close(to_dense(conv(x)), expected, rtol=1e-5, atol=1e-5)


@torch.no_grad()
@pytest.mark.parametrize("a,c", [(0, 0), (2, 1), (1, 2)])
def test_shared_key_conv_acts_with_the_first_layers_geometry(a, c):
    """Declared 3x1x3 on the pairs of a 1x3x3 layer: tap (a, 0, c) is flat index 3a + c, which is
    offset (0, a, c) of the 1x3x3 kernel."""
    first = subm(C_IN, C_IN, (1, 3, 3), "shared")
    torch.nn.init.zeros_(first.weight)
    first.weight[:, 0, 1, 1, :] = torch.eye(C_IN)  # identity, so the second layer sees the input
    second = shared_subm(C_IN, C_OUT, (3, 1, 3), owner_kernel=(1, 3, 3), key="shared")
    assert isinstance(second, SharedKeySubMConv3d)
    second.weight.copy_(spconv1_to_spconv2(_official_single_tap((3, 1, 3), (a, 0, c))))
    q = (3, 3, 3)
    got = _responses(second(first(_block_input(q=q))))
    acts_at = (0, a, c)
    p = tuple(qi - o + pad for qi, o, pad in zip(q, acts_at, (0, 1, 1)))
    assert got == [(2,) + p]


@torch.no_grad()
def test_a_3x3x3_conv_on_1x3x3_pairs_uses_only_its_first_9_taps():
    first = subm(C_IN, C_IN, (1, 3, 3), "up")
    torch.nn.init.zeros_(first.weight)
    first.weight[:, 0, 1, 1, :] = torch.eye(C_IN)
    conv3 = shared_subm(C_IN, C_OUT, 3, owner_kernel=(1, 3, 3), key="up")
    q = (3, 3, 3)
    for tap in [(0, 2, 0), (1, 1, 1), (2, 0, 2)]:
        conv3.weight.copy_(spconv1_to_spconv2(_official_single_tap((3, 3, 3), tap)))
        got = _responses(conv3(first(_block_input(q=q))))
        if tap[0] == 0:  # flat index < 9: acts at (0, b, c) of the 1x3x3 pairs
            assert got == [(2, q[0], q[1] - tap[1] + 1, q[2] - tap[2] + 1)]
        else:  # taps 9..26 are never read by spconv 1.x
            assert got == []


@torch.no_grad()
def test_strided_sparse_conv_tap_lands_at_the_downsampled_offset():
    from models.bases.sparse import require_spconv

    sp = require_spconv()
    pool = sp.SparseConv3d(C_IN, C_OUT, 3, stride=2, padding=1, bias=False, indice_key="down")
    tap = (2, 0, 1)
    pool.weight.copy_(spconv1_to_spconv2(_official_single_tap((3, 3, 3), tap)))
    q = (3, 5, 4)
    out = pool(_block_input(shape=(8, 8, 8), q=q))
    got = _responses(out)
    # 2 p + o - 1 = q  ->  p = (q - o + 1) / 2 = ((3-2+1)/2, (5-0+1)/2, (4-1+1)/2) = (1, 3, 2)
    assert got == [(2, 1, 3, 2)]


# SparseConvNet (JS3C-Net) kernels are [filter_volume, groups, C_in, C_out]; SCN's RectangularRegion
# offset is C order (last axis fastest). Submanifold: out[p] = sum_f W[f] in[p + k(f) - 1];
# Convolution(size 2, stride 2): out[j] = sum_f W[f] in[2 j + k(f)]; Deconvolution: the transpose,
# back onto the sites the Convolution read.


@torch.no_grad()
@pytest.mark.parametrize("f", [0, 5, 13, 22])
def test_scn_submanifold_tap_lands_at_the_scn_offset(f):
    from models.bases.js3c import scn_to_spconv2

    w = torch.zeros(27, 1, C_IN, C_OUT)
    w[f, 0, 1, 2] = 1.0
    conv = subm(C_IN, C_OUT, 3, "scn")
    conv.weight.copy_(scn_to_spconv2(w))
    k = (f // 9, (f // 3) % 3, f % 3)
    q = (3, 3, 3)
    assert _responses(conv(_block_input(q=q))) == [(2,) + tuple(qi - ki + 1 for qi, ki in zip(q, k))]


@torch.no_grad()
def test_scn_size2_stride2_conv_and_deconv_taps():
    from models.bases.js3c import scn_to_spconv2
    from models.bases.sparse import require_spconv

    sp = require_spconv()
    f = 6  # k = (1, 1, 0)
    w = torch.zeros(8, 1, C_IN, C_OUT)
    w[f, 0, 1, 2] = 1.0
    down = sp.SparseConv3d(C_IN, C_OUT, 2, stride=2, bias=False, indice_key="scn_down")
    down.weight.copy_(scn_to_spconv2(w))
    q = (5, 3, 4)  # = 2 j + k with j = (2, 1, 2)
    x = _block_input(shape=(8, 8, 8), q=q)
    coarse = down(x)
    assert _responses(coarse) == [(2, 2, 1, 2)]
    wd = torch.zeros(8, 1, C_OUT, C_IN)
    wd[f, 0, 2, 1] = 1.0
    up = sp.SparseInverseConv3d(C_OUT, C_IN, 2, bias=False, indice_key="scn_down")
    up.weight.copy_(scn_to_spconv2(wd))
    back = up(coarse)
    assert back.features.shape[0] == x.features.shape[0]  # the sites the convolution read
    assert _responses(back) == [(1,) + q]  # out[2 j + k] = W[k] in[j]


@pytest.mark.slow
@torch.no_grad()
def test_sparse_unet_is_exact_with_two_cpu_threads():
    """spconv 2.3.8's CPU kernels race with > 1 torch thread; the bases pin their sparse sections to one
    thread, so a 2-thread run must equal a 1-thread run (the unguarded kernels differ by ~0.1-0.5)."""
    from models.bases.scpnet import CompletionSegmentor

    torch.manual_seed(0)
    seg = CompletionSegmentor(grid=(64, 64, 32), width=4).eval()
    g = torch.Generator().manual_seed(1)
    occ = torch.rand(64, 64, 32, generator=g) < 0.3
    coords = torch.nonzero(occ)
    coords = torch.cat([torch.zeros(len(coords), 1, dtype=torch.long), coords], 1)
    feats = torch.rand(len(coords), 4, generator=g)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        reference = seg(feats, coords, 1)
        torch.set_num_threads(2)
        for _ in range(2):
            torch.testing.assert_close(seg(feats, coords, 1), reference, rtol=1e-4, atol=1e-4)
    finally:
        torch.set_num_threads(threads)
