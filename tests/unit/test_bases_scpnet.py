"""SCPNet: official parameter count and key layout, the importer's selective permute, spconv 1.x's
shared-key geometry, and forward shapes from real and synthetic scans."""

from __future__ import annotations

import numpy as np
import pytest
import torch

pytest.importorskip("spconv.pytorch")

from models.bases import BASES, CheckpointError, SCPNet, get_base, import_official  # noqa: E402
from models.bases.reference import read_layout  # noqa: E402
from models.bases.sparse import SharedKeySubMConv3d, spconv_weight_keys  # noqa: E402
from models.semkitti import read_scan  # noqa: E402

# The spconv layers of the official listing: everything of the sparse U-Net except BatchNorm
# (the dense completion block a_conv*/ch_conv1/res_* and the point MLP are not spconv layers).
DENSE_PREFIXES = ("cylinder_3d_spconv_seg.a_conv", "cylinder_3d_spconv_seg.ch_conv1", "cylinder_3d_spconv_seg.res_")


@pytest.fixture(scope="module")
def official_layout(real_data):
    layout, complete = read_layout(real_data.parents[1] / "reference" / "scpnet_state_dict.txt")
    assert complete and len(layout) == 285  # the listing's own count
    return layout


@pytest.fixture(scope="module")
def official_model():
    return get_base("scpnet")


def _is_official_spconv_key(key: str, shape) -> bool:
    return (
        key.startswith("cylinder_3d_spconv_seg.")
        and key.endswith(".weight")
        and len(shape) == 5
        and not key.startswith(DENSE_PREFIXES)
    )


def test_parameter_count_is_the_published_one(official_model):
    assert official_model.parameter_count() == 58_435_778
    assert BASES.get("scpnet").official_parameter_count == 58_435_778


def test_state_dict_is_the_official_one_up_to_the_spconv_permute(official_layout, official_model):
    own = {k: tuple(v.shape) for k, v in official_model.state_dict().items()}
    assert set(own) == set(official_layout)
    sparse = {k for k, s in official_layout.items() if _is_official_spconv_key(k, s)}
    assert spconv_weight_keys(official_model) == sparse
    for key, shape in official_layout.items():
        expected = (shape[4], *shape[:4]) if key in sparse else shape  # [k0,k1,k2,Cin,Cout] -> [Cout,k0,k1,k2,Cin]
        assert own[key] == expected, key


@pytest.mark.slow
def test_importer_permutes_only_the_sparse_kernels(tmp_path, official_layout):
    g = torch.Generator().manual_seed(0)
    state = {}
    for key, shape in official_layout.items():
        if key.endswith("num_batches_tracked"):
            state[key] = torch.tensor(3)
        else:
            state[key] = torch.randn(shape, generator=g) * 0.01
    # one recognisable tap in a sparse kernel and one in a dense kernel
    state["cylinder_3d_spconv_seg.logits.weight"].zero_()
    state["cylinder_3d_spconv_seg.logits.weight"][0, 1, 2, 5, 7] = 1.0  # [k0,k1,k2,Cin,Cout]
    state["cylinder_3d_spconv_seg.a_conv4.0.weight"][3, 4, 0, 1, 6] = 9.0  # [Cout,Cin,k,k,k]
    path = tmp_path / "scpnet.pt"
    torch.save(state, path)
    model = import_official("scpnet", path)
    loaded = model.state_dict()
    assert set(loaded) == set(state)
    logits = loaded["cylinder_3d_spconv_seg.logits.weight"]
    assert torch.nonzero(logits).tolist() == [[7, 0, 1, 2, 5]]
    assert loaded["cylinder_3d_spconv_seg.a_conv4.0.weight"][3, 4, 0, 1, 6] == 9.0
    for key, value in state.items():
        if not _is_official_spconv_key(key, value.shape):
            assert torch.equal(loaded[key], value), key
    # a file whose sparse kernels are already in the 2.x layout is rejected, naming a key
    state["cylinder_3d_spconv_seg.logits.weight"] = logits
    torch.save(state, path)
    with pytest.raises(CheckpointError, match="logits.weight"):
        import_official("scpnet", path)


def test_shared_indice_keys_follow_the_first_layer_of_each_key():
    """spconv 1.x: the first conv run on a key fixes the geometry of every later conv on it."""
    seg = SCPNet(grid=(32, 32, 16), width=2).cylinder_3d_spconv_seg

    def acts_as(conv):
        return conv.pairs_kernel if isinstance(conv, SharedKeySubMConv3d) else tuple(conv.kernel_size)

    # ResContextBlock: conv1 (1x3x3) first on "prebef"
    assert [acts_as(getattr(seg.downCntx, n)) for n in ("conv1", "conv1_2", "conv2", "conv3")] == [(1, 3, 3)] * 4
    # ResBlock: conv1 (3x1x3) first on "downNbef"
    for block in (seg.resBlock2, seg.resBlock3, seg.resBlock4, seg.resBlock5):
        assert [acts_as(getattr(block, n)) for n in ("conv1", "conv1_2", "conv2", "conv3")] == [(3, 1, 3)] * 4
    # UpBlock: conv1 (1x3x3) first on "upN"; conv3 is declared 3x3x3
    for block in (seg.upBlock0, seg.upBlock1, seg.upBlock2, seg.upBlock3):
        assert tuple(block.conv3.kernel_size) == (3, 3, 3)
        assert [acts_as(getattr(block, n)) for n in ("conv1", "conv2", "conv3")] == [(1, 3, 3)] * 3
        assert tuple(block.trans_dilao.kernel_size) == (3, 3, 3)
    # ReconBlock: conv1 (3x1x1) first on "reconbef"
    assert [acts_as(getattr(seg.ReconNet, n)) for n in ("conv1", "conv1_2", "conv1_3")] == [(3, 1, 1)] * 3


def _keep_features_alive(model: SCPNet) -> None:
    """At width 2 a random init can zero both compressed channels (ReLU) for every voxel; a positive
    bias keeps the scanned voxels non-zero so the sparse path runs."""
    torch.nn.init.constant_(model.cylinder_3d_generator.fea_compression[0].bias, 0.5)


def _cylinder_voxel(points: np.ndarray, grid) -> np.ndarray:
    """The official voxel_dataset index: x shifted by -25.6, intervals = range / (grid - 1)."""
    lo = np.array([-25.6, -25.6, -2.0])
    hi = np.array([25.6, 25.6, 4.4])
    xyz = points[:, :3].astype(np.float64) - np.array([25.6, 0, 0])
    return np.floor((np.clip(xyz, lo, hi) - lo) / ((hi - lo) / (np.array(grid) - 1))).astype(int)


@torch.no_grad()
def test_forward_from_a_scan_stays_near_the_scanned_voxels():
    grid = (32, 32, 16)
    torch.manual_seed(0)
    model = SCPNet(grid=grid, width=2).eval()
    _keep_features_alive(model)
    g = torch.Generator().manual_seed(0)
    # points in a small box near the sensor, plus some outside the volume (behind it and too high)
    pts = torch.rand(300, 4, generator=g) * torch.tensor([6.0, 6.0, 2.0, 1.0]) + torch.tensor([2.0, -3.0, -1.5, 0.0])
    outside = torch.tensor([[-5.0, 0.0, 0.0, 0.5], [10.0, 0.0, 9.0, 0.5]])
    out = model(torch.zeros(1, 1, *grid), [torch.cat([pts, outside])])
    assert out.shape == (1, 20, *grid) and torch.isfinite(out).all()
    active = (out[0] != 0).any(0).numpy()
    assert active.any()
    occupied = np.zeros(grid, bool)
    vox = _cylinder_voxel(pts.numpy(), grid)
    occupied[vox[:, 0], vox[:, 1], vox[:, 2]] = True
    # the completion block's dense convs reach 1 + 3 + 3 = 7 voxels; nothing beyond can be a site
    from scipy.ndimage import binary_dilation

    reach = binary_dilation(occupied, structure=np.ones((3, 3, 3), bool), iterations=7)
    assert not (active & ~reach).any()


@torch.no_grad()
def test_all_zero_features_give_all_zero_logits():
    model = SCPNet(grid=(32, 32, 16), width=2).eval()
    torch.nn.init.zeros_(model.cylinder_3d_generator.fea_compression[0].weight)
    torch.nn.init.zeros_(model.cylinder_3d_generator.fea_compression[0].bias)
    out = model(torch.zeros(1, 1, 32, 32, 16), [torch.tensor([[3.0, 0.0, 0.0, 0.5]])])
    assert out.shape == (1, 20, 32, 32, 16) and not out.any()


def test_scan_errors_are_clear():
    model = SCPNet(grid=(32, 32, 16), width=2).eval()
    with pytest.raises(ValueError, match="needs the raw LiDAR scans"):
        model(torch.zeros(1, 1, 32, 32, 16))
    with pytest.raises(ValueError, match="no point inside the volume"):
        model(torch.zeros(1, 1, 32, 32, 16), [torch.tensor([[-9.0, 0.0, 0.0, 0.0]])])
    with pytest.raises(ValueError, match=r"\[N, 4\]"):
        model(torch.zeros(1, 1, 32, 32, 16), [torch.zeros(5, 3)])
    with pytest.raises(ValueError, match="2 scans for a batch of 1"):
        model(torch.zeros(1, 1, 32, 32, 16), [torch.zeros(5, 4), torch.zeros(5, 4)])


@pytest.mark.slow
@torch.no_grad()
def test_runs_on_a_real_velodyne_scan_at_full_resolution(mini_root):
    """The real scan through the whole network at the official grid. Random weights at a reduced
    width (2 instead of 32, to keep the 2-core CI run near 30 s): this pins shapes, the scan preprocessing and the sparse plumbing, not
    accuracy; the official width runs the same code."""
    scan = torch.from_numpy(read_scan(mini_root / "sequences" / "08" / "velodyne" / "000000.bin"))
    torch.manual_seed(0)
    model = SCPNet(width=2).eval()
    _keep_features_alive(model)
    out = model(torch.zeros(1, 1, 256, 256, 32), [scan])
    assert out.shape == (1, 20, 256, 256, 32)
    assert torch.isfinite(out).all()
    active = (out[0] != 0).any(0)
    assert 10_000 < int(active.sum()) < 256 * 256 * 32


def test_point_features_follow_the_official_voxel_dataset():
    from models.bases.scpnet import scpnet_point_features

    pts = np.array(
        [
            [0.0, -25.0, -2.0, 0.1],
            [51.1, 25.5, 4.3, 0.2],
            [10.05, 0.33, 1.0, 0.3],
            [60.0, 0.0, 0.0, 0.4],
            [5.0, 0.0, -2.5, 0.5],
            [51.2, 0.0, 0.0, 0.6],
        ],
        dtype=np.float32,
    )
    feats, index = scpnet_point_features(torch.from_numpy(pts))
    # cut: outside [0, 51.2] x [-25.6, 25.6] x [-2, 4.4], compared (as upstream's numpy does) in float64,
    # so float32(51.2) = 51.2000008 is outside too
    kept = pts[:3]
    grid = np.array([256, 256, 32])
    lo, hi = np.array([-25.6, -25.6, -2.0]), np.array([25.6, 25.6, 4.4])
    shifted = kept[:, :3] - np.array([25.6, 0, 0], np.float32)
    interval = (hi - lo) / (grid - 1)
    expected_index = np.floor((np.clip(shifted, lo, hi) - lo) / interval).astype(int)
    assert index.tolist() == expected_index.tolist()
    assert expected_index[0].tolist() == [0, 2, 0] and expected_index[1].tolist() == [254, 254, 30]
    centres = (expected_index + 0.5) * interval + lo
    np.testing.assert_allclose(feats[:, :3].numpy(), shifted - centres, atol=1e-6)
    np.testing.assert_allclose(feats[:, 3:6].numpy(), shifted, atol=1e-6)
    np.testing.assert_allclose(feats[:, 6].numpy(), kept[:, 3])
