"""torch eager vs onnxruntime for one exported denoiser step on a small grid: max |Δ logits| ≤ 1e-4 and
argmax identical on ≥ 99.99 % of voxels; one export serves any number of active LiDAR sites and any
batch size."""

from __future__ import annotations

import numpy as np
import pytest
import torch

pytest.importorskip("onnxruntime")

from models.backends import OnnxBackend, TorchBackend  # noqa: E402
from models.checkpoints import example_inputs, export_onnx  # noqa: E402
from models.refiner import S2D2Denoiser  # noqa: E402

GRID = (32, 32, 16)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    torch.manual_seed(0)
    model = S2D2Denoiser("s2d2-small").eval()
    g = torch.Generator().manual_seed(1)
    for m in model.modules():  # non-trivial BatchNorm statistics in the LiDAR encoder
        if isinstance(m, torch.nn.BatchNorm1d):
            m.running_mean.copy_(torch.rand(m.num_features, generator=g) - 0.5)
            m.running_var.copy_(torch.rand(m.num_features, generator=g) + 0.5)
    path = export_onnx(model, tmp_path_factory.mktemp("onnx") / "step.onnx", GRID)
    return model, OnnxBackend(path)


@pytest.mark.parametrize(
    "batch, density, seed, t", [(1, 0.02, 1, 99), (1, 0.0005, 2, 0), (2, 0.1, 3, 66), (1, 0.0, 4, 33)]
)
def test_onnxruntime_matches_torch(exported, batch, density, seed, t):
    model, onnx_backend = exported
    x_t, _, x_src, bev, lidar = example_inputs(GRID, 20, batch, density, seed)
    if seed == 3:  # a soft intermediate state
        x_t = torch.softmax(torch.randn(x_t.shape, generator=torch.Generator().manual_seed(seed)), 1)
    ts = torch.full((batch,), t, dtype=torch.int64)
    ref = TorchBackend(model)(x_t, ts, x_src, bev, lidar)
    got = onnx_backend(x_t, ts, x_src, bev, lidar)
    assert got.shape == ref.shape and got.dtype == torch.float32
    assert (got - ref).abs().max().item() <= 1e-4
    agreement = (got.argmax(1) == ref.argmax(1)).float().mean().item()
    assert agreement >= 0.9999


def test_onnx_backend_refuses_another_grid(exported):
    _, onnx_backend = exported
    x_t, t, x_src, bev, lidar = example_inputs((16, 16, 16), 20, 1)
    with pytest.raises(ValueError, match="exported at grid"):
        onnx_backend(x_t, t, x_src, bev, lidar)


def test_export_refuses_the_spconv_encoder(tmp_path):
    pytest.importorskip("spconv.pytorch")
    model = S2D2Denoiser({"preset": "s2d2-tiny", "sparse_backend": "spconv"})
    with pytest.raises(ValueError, match="dense"):
        export_onnx(model, tmp_path / "x.onnx", GRID)


def test_exported_group_norm_is_accurate_over_large_groups(tmp_path):
    import warnings

    import onnxruntime as ort

    from models.checkpoints import ExportGroupNorm

    norm = torch.nn.GroupNorm(4, 8).eval()
    torch.nn.init.uniform_(norm.weight, 0.5, 1.5)
    x = torch.randn(1, 8, 128, 128, 32, generator=torch.Generator().manual_seed(0)) * 0.5 + 3.0
    with torch.no_grad():
        torch.testing.assert_close(ExportGroupNorm(norm)(x), norm(x), atol=1e-5, rtol=0)
    path = tmp_path / "gn.onnx"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(ExportGroupNorm(norm), (x,), str(path), dynamo=False, opset_version=17)
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    got = session.run(None, {session.get_inputs()[0].name: x.numpy()})[0]
    h = x.double().reshape(1, 4, -1)
    exact = (h - h.mean(-1, keepdim=True)) / torch.sqrt(h.var(-1, unbiased=False, keepdim=True) + 1e-5)
    w, b = norm.weight.detach().double().view(1, 8, 1, 1, 1), norm.bias.detach().double().view(1, 8, 1, 1, 1)
    exact = exact.reshape(x.shape) * w + b
    assert np.abs(got - exact.numpy()).max() <= 1e-5
