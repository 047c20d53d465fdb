"""Execution paths of the denoiser: every path against eager float32, the exact reformulation's
identities against plain dense convolutions, the oneDNN bf16 stride-2 guard, and the default selection
(never a path that failed the fidelity gate)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from models.backends.base import StepBackend
from models.backends.fast_denoiser import FastS2D2Denoiser
from models.backends.kernels import (
    channel_stats_group_norm,
    conv3d_guarded,
    onednn_bf16_hazard,
    onehot_conv3,
    onehot_labels,
    onehot_table,
    softmax_labels,
)
from models.backends.paths import (
    EXECUTION_PATHS,
    build_backend,
    compute_dtype_of,
    is_exact,
    paths_for,
    select_default_path,
)
from models.backends.sparse_lidar import SparseLevel, sparse_lidar_levels
from models.backends.zprofile import ZProfile, zprofile_avg_pool2, zprofile_conv3
from models.fidelity import GateScene, denoiser_inputs, load_gate_results, run_gate, save_gate_results
from models.refiner import S2D2Denoiser
from support_weights import perturb_like_trained


def trained_like(config: str = "s2d2-small", seed: int = 0) -> S2D2Denoiser:
    """Random weights with the statistics training leaves behind (tests/support_weights.py)."""
    torch.manual_seed(seed)
    return perturb_like_trained(S2D2Denoiser(config).eval(), seed)


def scene(grid=(32, 32, 32), occupied=0.2, observed=0.02, seed=0):
    """A seeded synthetic scene: base labels (``occupied`` fraction non-empty, random classes, a road
    floor) and a sparse LiDAR occupancy (``observed`` fraction of the voxels)."""
    rng = np.random.default_rng(seed)
    base = np.where(rng.random(grid) < occupied, rng.integers(1, 20, grid), 0).astype(np.uint8)
    base[:, :, 1] = 9
    occupancy = rng.random(grid) < observed
    return base, occupancy


@pytest.fixture(scope="module")
def small_model():
    return trained_like("s2d2-small")


@pytest.fixture(scope="module")
def small_inputs():
    return denoiser_inputs(*scene())


@pytest.fixture(scope="module")
def reference_logits(small_model, small_inputs):
    with torch.inference_mode():
        return small_model(*small_inputs)


# ---------------------------------------------------------------------------------------------------
# the identities, each against a plain dense computation


def _dense_profile(layers: torch.Tensor, index) -> torch.Tensor:
    return torch.stack([layers[..., i] for i in index], dim=-1)


@pytest.mark.parametrize("index", [(0, 1, 1, 1, 1, 1, 1, 2), (0, 1, 1, 2), (0, 1), (0, 0, 1, 2, 2, 2, 2, 3)])
def test_zprofile_conv_equals_dense_conv(index):
    gen = torch.Generator().manual_seed(0)
    layers = torch.randn(2, 5, 9, 7, max(index) + 1, generator=gen)
    weight, bias = torch.randn(6, 5, 3, 3, 3, generator=gen), torch.randn(6, generator=gen)
    dense = _dense_profile(layers, index)
    out = zprofile_conv3(ZProfile(layers, tuple(index)), weight, bias)
    torch.testing.assert_close(out.dense(), F.conv3d(dense, weight, bias, padding=1), rtol=1e-5, atol=1e-5)
    assert out.values.shape[-1] <= 2 * len(set(index)) + 3  # few layers, not Z


@pytest.mark.parametrize("index", [(0, 1, 1, 1, 1, 1, 1, 2), (0, 0, 0, 1, 1, 1, 1, 1), (0, 1, 2, 3)])
def test_zprofile_pool_and_add_into_equal_dense_ops(index):
    gen = torch.Generator().manual_seed(1)
    p = ZProfile(torch.randn(1, 4, 8, 6, max(index) + 1, generator=gen), index)
    torch.testing.assert_close(zprofile_avg_pool2(p).dense(), F.avg_pool3d(p.dense(), 2), rtol=1e-6, atol=1e-6)
    h = torch.randn(1, 4, 8, 6, len(index), generator=gen)
    expected = h + p.dense()
    torch.testing.assert_close(p.add_into_(h.clone()), expected)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_onehot_conv_is_the_dense_conv_of_the_one_hot_grid(dtype):
    """(e): 27 table lookups = Conv3d(k3, zero padding) of the one-hot grid, faces and corners included,
    for two scenes at once and a grid thinner than the kernel."""
    gen = torch.Generator().manual_seed(3)
    for shape in [(2, 12, 10, 8), (1, 6, 5, 1)]:
        labels = torch.randint(0, 20, shape, generator=gen)
        weight, bias = torch.randn(8, 20, 3, 3, 3, generator=gen), torch.randn(8, generator=gen)
        one_hot = F.one_hot(labels, 20).permute(0, 4, 1, 2, 3).float()
        expected = F.conv3d(one_hot.double(), weight.double(), bias.double(), padding=1)
        out = onehot_conv3(labels, onehot_table(weight), bias, dtype)
        assert out.dtype == dtype and out.shape == expected.shape
        assert out.is_contiguous(memory_format=torch.channels_last_3d)
        atol = 1e-5 if dtype == torch.float32 else 0.05 * float(expected.abs().max())
        torch.testing.assert_close(out.double(), expected, rtol=0, atol=atol)


def test_onehot_labels_accepts_exactly_one_hot_grids_only():
    labels = torch.randint(0, 20, (2, 8, 8, 8), generator=torch.Generator().manual_seed(4))
    one_hot = F.one_hot(labels, 20).permute(0, 4, 1, 2, 3).float()
    got, exact = onehot_labels(one_hot)
    assert bool(exact) and torch.equal(got, labels)
    for change in ("soft", "two ones", "no class", "negative"):
        x = one_hot.clone()
        voxel = (1, slice(None), 3, 4, 5)
        if change == "soft":
            x[voxel] = 1.0 / 20
        elif change == "two ones":
            x[1, (int(labels[1, 3, 4, 5]) + 1) % 20, 3, 4, 5] = 1.0
        elif change == "no class":
            x[voxel] = 0.0
        else:
            x[1, (int(labels[1, 3, 4, 5]) + 1) % 20, 3, 4, 5] = -1.0
        assert not bool(onehot_labels(x)[1]), change


def test_sparse_correction_equals_dense_conv_of_the_sparse_field():
    gen = torch.Generator().manual_seed(3)
    shape = (2, 9, 8, 6)
    mask = torch.rand(shape, generator=gen) < 0.05
    mask[0, 0, 0, 0] = mask[1, -1, -1, -1] = True  # sites on the grid corners
    coords = torch.nonzero(mask)
    delta = torch.randn(coords.shape[0], 4, generator=gen)
    weight = torch.randn(5, 4, 3, 3, 3, generator=gen)
    field = torch.zeros(shape[0], *shape[1:], 4)
    field[tuple(coords.unbind(1))] = delta
    expected = F.conv3d(field.permute(0, 4, 1, 2, 3), weight, padding=1)
    targets, values = SparseLevel(delta, coords, shape).conv_contribution(weight)
    out = torch.zeros(shape[0], *shape[1:], 5)
    out.view(-1, 5).index_add_(0, targets, values)
    torch.testing.assert_close(out.permute(0, 4, 1, 2, 3), expected, rtol=1e-5, atol=1e-5)


def test_lidar_levels_are_bias_plus_sparse_part_of_the_encoder(small_model, small_inputs):
    lidar = small_inputs[4]
    with torch.inference_mode():
        dense = small_model.lidar_encoder(lidar)
        levels, biases = sparse_lidar_levels(small_model.lidar_encoder, lidar)
    for level, bias, expected in zip(levels, biases, dense):
        torch.testing.assert_close(level.dense(bias), expected, rtol=1e-5, atol=1e-5)
    assert levels[0].delta.shape[0] <= int(lidar.sum())  # only active sites carry a sparse part


# ---------------------------------------------------------------------------------------------------
# the reformulated network against the eager reference


def _later_state(x_src: torch.Tensor, seed: int = 4) -> torch.Tensor:
    """A soft state of a later correction step (not the one-hot base)."""
    return torch.softmax(torch.randn(x_src.shape, generator=torch.Generator().manual_seed(seed)), dim=1)


def test_fast_fp32_equals_eager_on_first_and_later_steps(small_model, small_inputs, reference_logits):
    fast = FastS2D2Denoiser(small_model, torch.float32)
    _, t, x_src, bev, lidar = small_inputs
    cond = fast.prepare(x_src, bev, lidar)
    out = fast.step(x_src, t, cond, first=True)
    scale = reference_logits.abs().max()
    torch.testing.assert_close(out, reference_logits, rtol=0, atol=1e-5 * float(scale))
    # a later correction step of the same request: soft state, t = 33, the same prepared conditioning
    x_t, t2 = _later_state(x_src), torch.tensor([33])
    out2 = fast.step(x_t, t2, cond, first=False)
    with torch.inference_mode():
        expected = small_model(x_t, t2, x_src, bev, lidar)
    torch.testing.assert_close(out2, expected, rtol=0, atol=1e-5 * float(expected.abs().max()))
    torch.testing.assert_close(fast(x_t, t2, x_src, bev, lidar), out2, rtol=0, atol=0)  # forward = prepare + step


@pytest.mark.parametrize("layout", [torch.contiguous_format, torch.channels_last_3d])
def test_softmax_labels_is_the_argmax_and_max_of_the_softmax(layout):
    """One pass over the logits gives what the pipeline computed from the probabilities: the first
    maximal class (ties included: integer logits tie almost everywhere) and the largest probability."""
    g = torch.Generator().manual_seed(3)
    for logits in (
        torch.randn(2, 20, 6, 5, 4, generator=g) * 4,
        torch.randint(0, 3, (2, 20, 6, 5, 4), generator=g).float(),
    ):
        logits = logits.to(memory_format=layout)
        probs = torch.softmax(logits, dim=1)
        labels, confidence = softmax_labels(logits)
        assert labels.dtype == torch.uint8 and confidence.dtype == torch.float32
        assert torch.equal(labels.to(torch.int64), probs.argmax(dim=1))
        torch.testing.assert_close(confidence, probs.amax(dim=1), rtol=1e-6, atol=0)
    logits[1, 4, 2, 3, 1] = float("nan")
    labels, _ = softmax_labels(logits)
    assert int(labels[1, 2, 3, 1]) == 20 and int((labels == 20).sum()) == 1  # K: the caller falls back


@pytest.mark.parametrize("first", [True, False])
def test_final_labels_is_the_argmax_and_max_of_the_last_steps_softmax(small_model, small_inputs, first, monkeypatch):
    fast = FastS2D2Denoiser(small_model, torch.float32)
    _, t, x_src, bev, lidar = small_inputs
    cond = fast.prepare(x_src, bev, lidar)
    x_t = x_src if first else _later_state(x_src)
    probs = torch.softmax(fast.step(x_t, t, cond, first=first), dim=1)
    labels, confidence = fast.final_labels(x_t, t, cond, first=first)
    assert labels.shape == probs.shape[:1] + probs.shape[2:]
    assert torch.equal(labels.to(torch.int64), probs.argmax(dim=1))
    torch.testing.assert_close(confidence, probs.amax(dim=1), rtol=1e-6, atol=0)
    # a head whose output holds NaN: the same answer as softmax then argmax (NaN counts as the maximum)
    # elsewhere too
    head = fast.head_logits

    def nan_head(h):
        out = head(h).clone()
        out[0, 3, 1, 2, 3] = float("nan")
        return out

    monkeypatch.setattr(fast, "head_logits", nan_head)
    labels, confidence = fast.final_labels(x_t, t, cond, first=first)
    # softmax spreads the NaN over the voxel's classes and argmax takes the first NaN: class 0
    assert int(labels[0, 1, 2, 3]) == 0 and bool(torch.isnan(confidence[0, 1, 2, 3]))
    mask = torch.ones_like(labels, dtype=torch.bool)
    mask[0, 1, 2, 3] = False
    assert torch.equal(labels[mask], probs.argmax(dim=1)[mask])


def test_two_requests_prepared_at_once_each_get_their_own_answer(small_model, small_inputs):
    """The step holds no state: two requests' conditionings held together and their steps interleaved
    give each request the reference's answer for it (what threads sharing a backend do)."""
    other = denoiser_inputs(*scene(seed=7))
    for name in ("eager", "fast"):
        backend = build_backend(name, small_model, "cpu")
        conds = [backend.prepare(*inputs[2:]) for inputs in (small_inputs, other)]
        for inputs, cond in zip((other, small_inputs), conds[::-1]):
            x_t = _later_state(inputs[2], seed=5)
            out = backend.step(x_t, torch.tensor([50]), cond, first=False)
            with torch.inference_mode():
                expected = small_model(x_t, torch.tensor([50]), *inputs[2:])
            torch.testing.assert_close(out, expected, rtol=0, atol=1e-5 * float(expected.abs().max()))


def test_fast_rejects_bad_input_like_the_reference(small_model, small_inputs):
    fast = FastS2D2Denoiser(small_model, torch.float32)
    x_t, t, x_src, bev, lidar = small_inputs
    with pytest.raises(ValueError, match="divisible"):
        fast(x_t[..., :24], t, x_src[..., :24], bev, lidar[..., :24])
    with pytest.raises(ValueError, match="compute_dtype"):
        FastS2D2Denoiser(small_model, torch.float16)


# ---------------------------------------------------------------------------------------------------
# every path vs eager fp32

CHEAP_CPU_PATHS = ["eager", "channels_last", "bf16_autocast", "bf16", "fast", "fast_bf16"]


@pytest.mark.parametrize("name", CHEAP_CPU_PATHS)
def test_path_matches_eager_fp32(name, small_model, small_inputs, reference_logits):
    backend = build_backend(name, small_model, "cpu")
    _, t, x_src, bev, lidar = (v.clone() for v in small_inputs)
    cond = backend.prepare(x_src, bev, lidar)
    x_later, t_later = _later_state(x_src), torch.tensor([33])
    with torch.inference_mode():
        reference_later = small_model(x_later, t_later, x_src, bev, lidar)
    # the first step (the pipeline's x_t = x_src, first=True), then a later one on the same conditioning
    for out, reference in (
        (backend.step(x_src, t, cond, first=True), reference_logits),
        (backend.step(x_later, t_later, cond, first=False), reference_later),
    ):
        assert out.dtype == torch.float32 and out.shape == reference.shape
        assert torch.isfinite(out).all()
        scale = float(reference.abs().max())
        err = float((out - reference).abs().max())
        agreement = float((out.argmax(1) == reference.argmax(1)).float().mean())
        if is_exact(name):
            assert err <= 1e-5 * scale, (name, err)
        else:  # bfloat16: 8-bit mantissa; random weights give small logit margins, so some labels flip
            assert err <= 0.05 * scale, (name, err)
            assert agreement >= 0.95, (name, agreement)


@pytest.mark.parametrize("layout", [torch.contiguous_format, torch.channels_last_3d])
def test_channel_stats_group_norm_equals_float64_group_norm(layout):
    # a mostly empty scene's activations: a large common offset against a small spread (the case where
    # torch's channels-last GroupNorm kernel loses accuracy), plus per-channel offsets within each group
    gen = torch.Generator().manual_seed(0)
    x = 40.0 + 0.05 * torch.randn(2, 16, 12, 10, 8, generator=gen) + torch.randn(1, 16, 1, 1, 1, generator=gen)
    weight, bias = torch.randn(16, generator=gen), torch.randn(16, generator=gen)
    ref = F.group_norm(x.double(), 4, weight.double(), bias.double(), 1e-5)
    x = x.contiguous(memory_format=layout)
    out = channel_stats_group_norm(x, 4, weight, bias, 1e-5)
    assert out.dtype == torch.float32 and out.is_contiguous(memory_format=layout)
    assert float((out.double() - ref).abs().max()) < 2e-4
    no_affine = channel_stats_group_norm(x, 4, None, None, 1e-5)
    assert float((no_affine.double() - F.group_norm(x.double(), 4, eps=1e-5)).abs().max()) < 2e-4


@pytest.mark.slow
def test_channel_stats_group_norm_stays_accurate_on_a_large_mostly_constant_grid():
    # above the size where the statistics are compiled: 2 M voxels of nearly one large value (an empty
    # scene's activation) with a few outliers; a running float32 sum loses ~1e-5 on such a mean
    gen = torch.Generator().manual_seed(1)
    x = 40.0 + 0.05 * torch.randn(1, 8, 128, 128, 128, generator=gen)
    x[0, :, 10:14, 20:30, 5:9] += 3.0
    x = x.contiguous(memory_format=torch.channels_last_3d)
    out = channel_stats_group_norm(x, 2, None, None, 1e-5)
    ref = F.group_norm(x.double().contiguous(), 2, eps=1e-5)
    eager = F.group_norm(x.contiguous(), 2, eps=1e-5)  # torch's contiguous float32 kernel: the bar
    err, eager_err = (float((v.double() - ref).abs().max()) for v in (out, eager))
    assert err <= eager_err, (err, eager_err)  # the contiguous kernel: 6.0e-5 (channels-last kernel: 954)


@pytest.mark.parametrize("first_step", [True, False])
def test_dense_compile_pieces_are_the_same_function_in_float32(small_model, small_inputs, reference_logits, first_step):
    from models.backends.compiled_dense import DenseCompilePieces

    pieces = DenseCompilePieces(small_model, reference=small_model)
    _, t, x_src, bev, lidar = small_inputs
    with torch.inference_mode():
        cond = pieces.prepare(x_src, bev, lidar)
        if first_step:
            out = pieces.step(x_src, t, cond, first=True)
            expected = reference_logits
        else:  # a later step: another state and timestep
            state = F.one_hot(torch.roll(x_src.argmax(1), 3, dims=1), 20).permute(0, 4, 1, 2, 3).float()
            out = pieces.step(state, torch.tensor([33]), cond)
            expected = small_model(state, torch.tensor([33]), x_src, bev, lidar)
    assert float((out - expected).abs().max()) <= 1e-5 * float(expected.abs().max())


@pytest.mark.slow
def test_compile_bf16_matches_eager_fp32():
    """The compiled bfloat16 path on a first and a later step. (fast_compile is checked against eager
    float32 on the graphs a compiling repository warms up: tests/unit/test_compile_cache.py.)"""
    model = trained_like("s2d2-tiny")
    inputs = denoiser_inputs(*scene(grid=(32, 32, 16)))
    _, t, x_src, bev, lidar = inputs
    x_later, t_later = _later_state(x_src), torch.tensor([33])
    with torch.inference_mode():
        references = (model(*inputs), model(x_later, t_later, x_src, bev, lidar))
    backend = build_backend("compile_bf16", model, "cpu")
    assert not is_exact("compile_bf16")
    cond = backend.prepare(x_src, bev, lidar)
    outs = (backend.step(x_src, t, cond, first=True), backend.step(x_later, t_later, cond, first=False))
    for out, reference in zip(outs, references):
        assert out.dtype == torch.float32 and torch.isfinite(out).all()
        assert float((out - reference).abs().max()) <= 0.05 * float(reference.abs().max())
        assert float((out.argmax(1) == reference.argmax(1)).float().mean()) >= 0.95


@pytest.mark.slow
def test_onnxruntime_path_matches_eager_fp32(small_model, reference_logits, tmp_path):
    inputs = denoiser_inputs(*scene())
    backend = build_backend("onnxruntime", small_model, "cpu", grid=(32, 32, 32), onnx_path=tmp_path / "step.onnx")
    out = backend(*inputs)
    assert float((out - reference_logits).abs().max()) <= 1e-4 * float(reference_logits.abs().max())


# ---------------------------------------------------------------------------------------------------
# the oneDNN bf16 stride-2 guard


def test_hazard_predicate_matches_the_known_bug():
    assert onednn_bf16_hazard(torch.bfloat16, (2, 2, 2), 1)
    assert not onednn_bf16_hazard(torch.bfloat16, (2, 2, 2), 2)
    assert not onednn_bf16_hazard(torch.float32, (2, 2, 2), 1)
    assert not onednn_bf16_hazard(torch.bfloat16, (1, 1, 1), 1)


@pytest.mark.parametrize("channels", [32, 64])
def test_guarded_bf16_stride2_conv_with_output_z1_matches_fp32(channels):
    gen = torch.Generator().manual_seed(5)
    x = torch.randn(1, channels, 8, 8, 2, generator=gen)
    w = torch.randn(channels, channels, 3, 3, 3, generator=gen) / (27 * channels) ** 0.5
    b = torch.randn(channels, generator=gen)
    expected = F.conv3d(x, w, b, 2, 1)
    xb = x.bfloat16().contiguous(memory_format=torch.channels_last_3d)
    out = conv3d_guarded(xb, w.bfloat16(), b.bfloat16(), 2, 1, w, b)
    assert out.dtype == torch.bfloat16 and out.shape[-1] == 1
    torch.testing.assert_close(out.float(), expected, rtol=0.02, atol=0.02)


def test_bf16_paths_are_finite_and_close_when_the_bottleneck_has_z1(small_model):
    # Z = 16 -> the last stride-2 conv outputs Z = 1: the hazard case, guarded on every bf16 path
    inputs = denoiser_inputs(*scene(grid=(32, 32, 16)))
    with torch.inference_mode():
        expected = small_model(*inputs)
    for name in ("bf16", "bf16_autocast", "fast_bf16"):
        out = build_backend(name, small_model, "cpu")(*[v.clone() for v in inputs])
        assert torch.isfinite(out).all(), name
        assert float((out - expected).abs().max()) <= 0.05 * float(expected.abs().max()), name


# ---------------------------------------------------------------------------------------------------
# default selection


def test_default_never_picks_a_path_that_failed_the_gate():
    cpu = [n for n in paths_for("cpu") if EXECUTION_PATHS.get(n).available()[0]]
    rng = np.random.default_rng(0)
    for _ in range(50):
        results = {n: {"passed": bool(rng.random() < 0.5)} for n in cpu if rng.random() < 0.8}
        chosen = select_default_path("cpu", gate_results=results, native_bf16_cpu=bool(rng.random() < 0.5))
        assert results.get(chosen, {"passed": True})["passed"], (chosen, results)
        assert chosen in results or is_exact(chosen), chosen  # ungated only if exact float32


def test_default_takes_the_fastest_passing_path():
    order = ["fast_bf16_compile", "fast_bf16", "fast", "eager"]
    gates = {"fast_bf16_compile": {"passed": False}, "fast_bf16": {"passed": True}}
    assert select_default_path("cpu", gate_results=gates, speed_order=order, native_bf16_cpu=True) == "fast_bf16"
    assert select_default_path("cpu", gate_results={}, speed_order=order, native_bf16_cpu=True) == "fast"  # never gated
    gates = {"fast_bf16": {"passed": False}, "fast": {"passed": False}}
    assert select_default_path("cpu", gate_results=gates, speed_order=order, native_bf16_cpu=True) == "eager"


def test_default_skips_bf16_paths_on_a_cpu_that_emulates_bf16():
    """Emulated bfloat16 (AVX2 only) is far slower than float32: a gate pass does not make it the default."""
    bf16 = [n for n in paths_for("cpu") if compute_dtype_of(n) == torch.bfloat16]
    gates = {n: {"passed": True} for n in paths_for("cpu")}
    chosen = select_default_path("cpu", gate_results=gates, native_bf16_cpu=False)
    assert chosen not in bf16 and is_exact(chosen), chosen
    assert select_default_path("cpu", gate_results=gates, native_bf16_cpu=True) in bf16
    order = ["fast_bf16", "fast", "eager"]
    assert select_default_path("cpu", gate_results=gates, speed_order=order, native_bf16_cpu=False) == "fast"


def test_native_bf16_detection_agrees_with_the_kernels_cpu_flags():
    """torch's capability checks against the flags Linux reports for the CPU (the independent source)."""
    from models.backends.paths import native_bf16

    cpuinfo = Path("/proc/cpuinfo")
    if not cpuinfo.is_file():
        pytest.skip("no /proc/cpuinfo")
    flags = set()
    for line in cpuinfo.read_text().splitlines():
        if line.startswith("flags"):
            flags |= set(line.split(":", 1)[1].split())
    expected = bool({"avx512_bf16", "amx_bf16"} & flags)
    ok, why = native_bf16()
    assert ok == expected, (why, sorted(f for f in flags if "bf16" in f or "amx" in f))
    assert why


def test_build_backend_rejects_unknown_and_wrong_device_paths(small_model):
    with pytest.raises(KeyError, match="known"):
        build_backend("warp_drive", small_model)
    with pytest.raises(ValueError, match="cuda"):
        build_backend("cuda_fp32", small_model, "cpu")


def test_a_torch_backend_runs_as_its_declaration_says(small_model, small_inputs, reference_logits):
    """The traits come from the declaration handed over, not from a path's name: an unregistered
    declaration asking for bfloat16 weights and channels-last activations gets exactly those, and its
    logits stay near the float32 reference; a declaration of another backend family is refused."""
    from models.backends.declarations import ExecutionPath
    from models.backends.torch_backend import TorchBackend

    declared = ExecutionPath("test_bf16_cl", "torch", compute_dtype=torch.bfloat16, channels_last=True)
    backend = TorchBackend(small_model, "cpu", declared)
    net = backend._pieces
    assert backend.name == "torch-test_bf16_cl" and net.voxel_embed.weight.dtype == torch.bfloat16
    assert net.voxel_embed.weight.is_contiguous(memory_format=torch.channels_last_3d)
    logits = backend(*[v.clone() for v in small_inputs])
    agreement = (logits.argmax(1) == reference_logits.argmax(1)).float().mean()
    assert logits.dtype == torch.float32 and agreement > 0.95
    with pytest.raises(ValueError, match="not a torch path"):
        TorchBackend(small_model, "cpu", EXECUTION_PATHS.get("fast"))


# ---------------------------------------------------------------------------------------------------
# the fidelity gate itself


@pytest.mark.slow
def test_gate_passes_an_exact_path_and_fails_a_perturbed_one(small_model, tmp_path):
    scenes = [GateScene(f"s{i}", *scene(seed=i)) for i in range(2)]
    target = scenes[0].base_labels.copy()
    scenes[0].target = target
    reference = build_backend("eager", small_model)
    fast = build_backend("fast", small_model)

    class Noisy(StepBackend):  # flips ~half the labels: must fail
        name = "noisy"
        prepare = reference.prepare

        def step(self, x_t, t, cond, first=False):
            out = reference.step(x_t, t, cond, first)
            return out + 10.0 * torch.randn(out.shape, generator=torch.Generator().manual_seed(0))

    results = run_gate({"fast": fast, "noisy": Noisy()}, reference, scenes)
    assert results["fast"].passed and results["fast"].agreement >= 0.999
    assert abs(results["fast"].miou_delta_pp) <= 0.05
    assert not results["noisy"].passed and results["noisy"].agreement < 0.9
    path = save_gate_results("unit-test-model", results, "random-init seed 0", scenes, (32, 32, 32), tmp_path)
    loaded = load_gate_results("unit-test-model", tmp_path)
    assert loaded["fast"]["passed"] and not loaded["noisy"]["passed"]
    assert load_gate_results("unit-test-model", tmp_path, weights="other weights") == {}
    assert load_gate_results("unit-test-model", tmp_path, weights_sha256="ab" * 32) == {}  # none on record
    save_gate_results(
        "unit-test-model", results, "a checkpoint", scenes, (32, 32, 32), tmp_path, weights_sha256="cd" * 32
    )
    assert load_gate_results("unit-test-model", tmp_path, weights_sha256="cd" * 32)["fast"]["passed"]
    assert load_gate_results("unit-test-model", tmp_path, weights_sha256="ab" * 32) == {}  # other weights
    assert path.is_file()
    # stored as if "noisy" were the fast_bf16 path: the selection must skip it for the exact one
    as_paths = {"fast_bf16": loaded["noisy"], "fast": loaded["fast"]}
    assert (
        select_default_path(
            "cpu", gate_results=as_paths, speed_order=["fast_bf16", "fast", "eager"], native_bf16_cpu=True
        )
        == "fast"
    )


# ---------------------------------------------------------------------------------------------------
# the profile command


@pytest.mark.slow
def test_profile_command_writes_the_documented_json(tmp_path, capsys):
    import json
    from pathlib import Path

    from clients.cli import main

    zoo = Path(__file__).resolve().parents[2] / "models" / "legacy" / "s2d2-tiny-ps3-demo"
    out = tmp_path / "profile.json"
    # the bundled (s2d2-tiny) refiner widened to s2d2-small: a trained function at twice the width
    assert (
        main(
            [
                "profile",
                "--model",
                "s2d2-small",
                "--widen-from",
                str(zoo),
                "--grid",
                "32x32x16",
                "--paths",
                "fast",
                "--repeats",
                "1",
                "--no-peaks",
                "--json",
                str(out),
            ]
        )
        == 0
    )
    data = json.loads(out.read_text())
    assert data["default"] in EXECUTION_PATHS.names() and data["grid"] == [32, 32, 16]
    assert data["fastest_allowed"] in ("eager", "fast")  # both exact, both allowed
    assert "widened from s2d2-tiny-ps3-demo" in data["model"]
    rows = {row["name"]: row for row in data["paths"]}
    assert set(rows) == {"eager", "fast"}
    for row in rows.values():
        assert {
            "seconds",
            "speedup",
            "paired_speedup",
            "paired_ratios",
            "first_call_seconds",
            "peak_rss_mb",
            "gflops",
        } <= set(row) and row["seconds"] > 0
    assert {"first_call_s", "rounds_median_s", "drift", "flagged"} <= set(data["reference_drift"])
    assert rows["eager"]["speedup"] == 1.0 and rows["fast"]["agreement"] == 1.0
    assert "eager" in capsys.readouterr().out
    assert (
        main(
            ["profile", "--model", "s2d2-small", "--widen-from", str(zoo), "--weights", str(zoo), "--grid", "32x32x16"]
        )
        == 2
    )
    capsys.readouterr()
    # four stride-2 levels: 8 is not divisible by 2**4; a clear error, before any model is built
    assert main(["profile", "--model", "s2d2-tiny", "--grid", "64x64x8", "--paths", "eager"]) == 2
    assert "divisible by 16" in capsys.readouterr().err
    assert main(["profile", "--weights", str(zoo), "--grid", "40x40x16", "--paths", "eager"]) == 2
    assert "divisible by 16" in capsys.readouterr().err


def test_paired_ratios_and_the_drift_check_by_hand():
    from models.profiling import paired_ratios, reference_drift

    paired = paired_ratios([10.0, 12.0, 8.0], [5.0, 4.0, 4.0])
    assert paired["ratios"] == [2.0, 3.0, 2.0] and paired["median"] == 2.0
    assert (paired["min"], paired["max"]) == (2.0, 3.0)
    with pytest.raises(ValueError, match="same"):
        paired_ratios([1.0], [1.0, 2.0])
    steady = reference_drift(10.0, [10.5, 9.8, 11.0])
    assert not steady["flagged"] and steady["rounds_median_s"] == 10.5
    drifted = reference_drift(16.4, [28.0, 27.8, 19.2])  # a reference that slowed down after the first call
    assert drifted["flagged"] and drifted["drift"] == pytest.approx(27.8 / 16.4 - 1)


def test_profile_flags_a_reference_that_drifts_after_the_other_paths_are_built(monkeypatch):
    """A synthetic drifting reference: eager answers at its own speed on its first call, then 0.3 s slower
    on every timed round. The profile must report the drift and flag it; the paired ratios see it too."""
    import time as _time

    import models.backends.paths as paths
    from models.profiling import run_profile

    real_build = paths.build_backend

    def build(name, module, device="cpu", **options):
        backend = real_build(name, module, device, **options)
        if name != "eager":
            return backend

        class Drifting(StepBackend):
            calls = 0
            prepare = backend.prepare

            def step(self, *args, **kwargs):
                Drifting.calls += 1
                if Drifting.calls > 1:
                    _time.sleep(0.3)
                return backend.step(*args, **kwargs)

        return Drifting()

    monkeypatch.setattr(paths, "build_backend", build)
    result = run_profile("s2d2-tiny", (32, 32, 16), paths=["fast"], repeats=3, measure_peaks=False)
    drift = result["reference_drift"]
    assert drift["flagged"] and drift["drift"] > 0.2, drift
    rows = {r["name"]: r for r in result["paths"]}
    assert rows["eager"]["paired_speedup"] == 1.0 and len(rows["fast"]["paired_ratios"]) == 3
    assert rows["fast"]["paired_speedup_min"] <= rows["fast"]["paired_speedup"] <= rows["fast"]["paired_speedup_max"]
