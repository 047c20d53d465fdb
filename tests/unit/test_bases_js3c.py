"""JS3C-Net: parameter count derived from the architecture, official key layout, the SCN-kernel
importer, upstream's grouping quirks, pixel shuffle order, forward shapes from real and synthetic scans."""

from __future__ import annotations

import numpy as np
import pytest
import torch

pytest.importorskip("spconv.pytorch")

from models.bases import BASES, CheckpointError, JS3CNet, get_base, import_official  # noqa: E402
from models.bases.js3c import PixelShuffle3D, first_points_per_voxel, index_feat, scn_to_spconv2  # noqa: E402
from models.bases.reference import read_layout  # noqa: E402
from models.semkitti import read_scan  # noqa: E402


def _unet_parameters(m: int, levels: int, residual: bool) -> int:
    """scn.UNet(reps=1, nPlanes=[m, 2m, ..., levels*m]) counted from its definition: SCN BN has 2C
    parameters, SubM 27*Cin*Cout, Convolution/Deconvolution(2, 2) 8*Cin*Cout, NetworkInNetwork Cin*Cout."""
    planes = [m * (i + 1) for i in range(levels)]
    total = 0
    for i, p in enumerate(planes):
        if residual:
            total += 2 * p + 27 * p * p + 2 * p + 27 * p * p  # head block (identity shortcut)
        else:
            total += 2 * p + 27 * p * p
        if i + 1 < len(planes):
            q = planes[i + 1]
            total += 2 * p + 8 * p * q + 2 * q + 8 * q * p  # BN, down conv, BN, deconv
            if residual:  # tail block on 2p planes: NIN shortcut, BN(2p), SubM 2p->p, BN(p), SubM p->p
                total += 2 * p * p + 4 * p + 54 * p * p + 2 * p + 27 * p * p
            else:
                total += 4 * p + 54 * p * p
    return total


def _rest_parameters(m: int = 16) -> int:
    """Everything but the U-Net, from the listing's shapes (reference/js3c_state_dict.txt)."""
    seg = 27 * 1 * m + 2 * m + (19 * m + 19) + (m * m) + 2 * m  # sparseModel.1, .3, linear, shape_embedding
    d = 35 * 16 * 343 + 16 + 2 * 16  # b1_conv1 + BN
    d += 2 * (16 * 32 * 27 + 32 + 64)  # b1_conv2, b1_res
    d += 10 * (32 * 32 * 27 + 32 + 64)  # b1_conv3, b2_conv1/2, b2_res, b3_conv1/2, b4_conv1/2, b5_conv1/2
    d += 96 * 64 + 64 + 128 + 64 * 20 + 20  # pre_conv1 + BN, pre_conv2
    up = 20 * 160 + 160 + 320
    inter = 16 * 10 + 32 + 20 * 36 + 40
    pool = 16 * 10 + 16
    return seg + d + up + inter + pool + 2  # + seg_sigma, complet_sigma


def test_parameter_count_follows_from_the_shipped_configuration():
    shipped = _unet_parameters(16, 7, residual=True) + _rest_parameters()
    assert shipped == 4_843_953
    assert get_base("js3c").parameter_count() == shipped == BASES.get("js3c").official_parameter_count
    vgg = _unet_parameters(16, 7, residual=False) + _rest_parameters()
    assert JS3CNet(block_residual=False).parameter_count() == vgg == 3_199_121  # docs/method.md, "Bases"


@pytest.fixture(scope="module")
def listing(real_data):
    return read_layout(real_data.parents[1] / "reference" / "js3c_state_dict.txt")[0]


def _to_scn(weight: torch.Tensor) -> torch.Tensor:
    """spconv 2.x [Cout, k, k, k, Cin] -> SCN [k^3, 1, Cin, Cout] (the inverse of the importer)."""
    c_out, c_in = weight.shape[0], weight.shape[-1]
    return weight.permute(1, 2, 3, 4, 0).reshape(-1, 1, c_in, c_out)


def test_state_dict_matches_the_listing(listing):
    own = {k: tuple(v.shape) for k, v in get_base("js3c").state_dict().items()}
    for key, shape in listing.items():
        assert key in own, key
        if key.startswith("seg_head.sparseModel") and len(shape) == 4:
            assert tuple(_to_scn(torch.empty(own[key])).shape) == shape, key
        else:
            assert own[key] == shape, key
    seg = [k for k in own if k.startswith("seg_head.sparseModel")]
    assert len(seg) == 201  # the listing's count for the residual variant
    assert len([k for k in JS3CNet(block_residual=False).state_dict() if k.startswith("seg_head.sparseModel")]) == 130
    assert not any(k.endswith("num_batches_tracked") for k in seg)  # SCN BatchNorm has none


def test_importer_converts_scn_kernels_and_loads_strictly(tmp_path, listing):
    model = get_base("js3c")
    g = torch.Generator().manual_seed(0)
    state = {}
    for key, value in model.state_dict().items():
        v = torch.randn(value.shape, generator=g) if value.is_floating_point() else torch.tensor(5)
        state[key] = _to_scn(v) if key.startswith("seg_head.sparseModel") and v.dim() == 5 else v
    for key, shape in listing.items():
        assert tuple(state[key].shape) == shape, key  # the file we write has the official shapes
    tap = torch.zeros(27, 1, 1, 16)
    tap[5, 0, 0, 3] = 1.0  # filter offset 5 = (0, 1, 2) in C order
    state["seg_head.sparseModel.1.weight"] = tap
    path = tmp_path / "js3c.pth"
    torch.save(state, path)
    loaded = import_official("js3c", path).state_dict()
    assert set(loaded) == set(state)
    assert torch.nonzero(loaded["seg_head.sparseModel.1.weight"]).tolist() == [[3, 0, 1, 2, 0]]
    for key in listing:
        if not key.startswith("seg_head.sparseModel"):
            assert torch.equal(loaded[key], state[key]), key
    del state["complet_head.upsample.0.bias"]
    torch.save(state, path)
    with pytest.raises(CheckpointError, match="upsample.0.bias"):
        import_official("js3c", path)


def test_scn_kernel_reshape_is_c_order():
    w = torch.arange(27 * 2 * 3, dtype=torch.float32).reshape(27, 1, 2, 3)
    out = scn_to_spconv2(w)
    for f in range(27):
        a, b, c = f // 9, (f // 3) % 3, f % 3
        assert torch.equal(out[:, a, b, c, :], w[f, 0].T)


def test_pixel_shuffle_order():
    x = torch.randn(1, 2 * 8, 3, 4, 5)
    y = PixelShuffle3D(2)(x)
    assert y.shape == (1, 2, 6, 8, 10)
    for c in range(2):
        for a in range(2):
            for b in range(2):
                for d in range(2):
                    assert torch.equal(y[0, c, a::2, b::2, d::2], x[0, c * 8 + a * 4 + b * 2 + d])


def test_voxel_grouping_keeps_the_first_points_in_point_order():
    rng = np.random.default_rng(0)
    vox = rng.integers(0, 3, size=(200, 3))
    ids = np.arange(200) + 1000
    coords, table = first_points_per_voxel(vox, ids, 5)
    seen = []
    for v in vox:
        if not any((v == s).all() for s in seen):
            seen.append(v)
    assert np.array_equal(coords, np.array(seen))  # voxels in order of first appearance
    for row, v in zip(table, coords):
        members = ids[(vox == v).all(1)][:5]
        assert np.array_equal(row[: len(members)], members) and (row[len(members) :] == 0).all()


def test_index_feat_replaces_zero_indices_by_the_first():
    feats = torch.arange(10, dtype=torch.float32)[:, None]
    got = index_feat(feats, torch.tensor([[4, 7, 0, 0, 0], [0, 3, 2, 0, 0]]))
    assert got[..., 0].tolist() == [[4, 7, 4, 4, 4], [0, 3, 2, 0, 0]]


@torch.no_grad()
def test_forward_on_a_small_grid():
    grid = (32, 32, 16)  # x 0..6.4 m, y -25.6..-19.2 m, z -2..1.2 m
    model = JS3CNet(grid=grid, m=4).eval()
    g = torch.Generator().manual_seed(0)
    pts = torch.rand(1500, 4, generator=g) * torch.tensor([6.4, 6.4, 3.0, 1.0]) + torch.tensor([0.0, -25.6, -2.0, 0.0])
    far = torch.rand(200, 4, generator=g) * 20 + 10  # outside the completion volume, still segmented
    out = model(torch.zeros(2, 1, *grid), [torch.cat([pts, far]), pts[:500]])
    assert out.shape == (2, 20, *grid) and torch.isfinite(out).all()
    with pytest.raises(ValueError, match="needs the raw LiDAR scans"):
        model(torch.zeros(1, 1, *grid))
    with pytest.raises(ValueError, match="no point inside the completion volume"):
        model(torch.zeros(1, 1, *grid), [far])


@pytest.mark.slow
@torch.no_grad()
def test_runs_on_a_real_velodyne_scan_at_full_resolution(mini_root):
    """The real scan through the whole network at the official grid; random weights, m = 4 instead
    of 16 to bound the 2-core CI time (the official m = 16 runs the same code in about 70 s)."""
    scan = torch.from_numpy(read_scan(mini_root / "sequences" / "08" / "velodyne" / "000000.bin"))
    out = JS3CNet(m=4).eval()(torch.zeros(1, 1, 256, 256, 32), [scan])
    assert out.shape == (1, 20, 256, 256, 32)
    assert torch.isfinite(out).all()
