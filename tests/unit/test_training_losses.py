"""Loss terms of models.training.losses against hand computations from docs/method.md, "Training
objective" and "Bases", on tiny grids."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from models.schedulers import DiffusionSchedule
from models.training.losses import (
    DiffusionLossConfig,
    class_balanced_weights,
    diffusion_objective,
    downsample_labels,
    draw_training_state,
    lmscnet_class_weights,
    lmscnet_loss,
    lovasz_softmax_flat,
    one_hot_grid,
)

# The frequency table of docs/method.md, "Training objective" and the voxel counts of "Label map", typed
# in again here (not imported from the code).
SPEC_FREQ = [
    0.9501,
    0.0053,
    0.0001,
    0.0001,
    0.0001,
    0.0005,
    0.0005,
    0.0001,
    0.0001,
    0.0109,
    0.0010,
    0.0108,
    0.0001,
    0.0037,
    0.0002,
    0.0076,
    0.0010,
    0.0081,
    0.0004,
    0.0003,
]
SPEC_COUNTS = [
    5.41773033e9,
    1.57835390e7,
    1.25136e5,
    1.18809e5,
    6.46799e5,
    8.21951e5,
    2.62978e5,
    2.83696e5,
    2.0475e5,
    6.16887030e7,
    4.502961e6,
    4.4883650e7,
    2.269923e6,
    5.6840218e7,
    1.5719652e7,
    1.58442623e8,
    2.061623e6,
    3.6970522e7,
    1.151988e6,
    3.34146e5,
]


def test_class_balanced_weights_follow_the_spec_recipe():
    raw = [(1 - 0.999) / (1 - 0.999 ** (f * 2_000_000)) for f in SPEC_FREQ]
    mean = sum(raw[1:]) / 19
    expected = [min(w / mean, 20.0) for w in raw]
    expected[0] = 0.02
    got = class_balanced_weights().numpy()
    np.testing.assert_allclose(got, expected, rtol=1e-6)
    # rare classes (n_c = 200) outweigh frequent ones (n_c = 21,800)
    assert got[2] > got[9] and got[0] == pytest.approx(0.02)


def test_lmscnet_weights_are_inverse_log_counts():
    got = lmscnet_class_weights().numpy()
    np.testing.assert_allclose(got, [1 / math.log(c + 0.001) for c in SPEC_COUNTS], rtol=1e-6)
    assert got.argmin() == 0  # empty, the most frequent class, weighs least


def test_downsample_labels_matches_a_block_by_block_rule():
    rng = np.random.default_rng(0)
    labels = rng.choice([0, 0, 0, 0, 0, 255, 3, 9], size=(1, 4, 4, 4))
    labels[0, :2, :2, :2] = 0
    labels[0, 0, 0, 0] = 7  # one occupied voxel of eight: 7/8 empty < 0.95 -> class 7
    got = downsample_labels(torch.from_numpy(labels), 2).numpy()
    for bx in range(2):
        for by in range(2):
            for bz in range(2):
                block = labels[0, 2 * bx : 2 * bx + 2, 2 * by : 2 * by + 2, 2 * bz : 2 * bz + 2].ravel()
                n0, n255 = (block == 0).sum(), (block == 255).sum()
                if n0 + n255 > 0.95 * 8:
                    want = 0 if n0 > n255 else 255
                else:
                    occ = block[(block != 0) & (block != 255)]
                    counts = np.bincount(occ, minlength=20)
                    want = int(counts.argmax())
                assert got[0, bx, by, bz] == want
    assert got[0, 0, 0, 0] == 7


def test_lmscnet_loss_is_the_mean_of_weighted_ces():
    torch.manual_seed(0)
    labels = torch.randint(0, 20, (1, 8, 8, 8))
    labels[0, 0] = 255
    outputs = {"1_1": torch.randn(1, 20, 8, 8, 8), "1_2": torch.randn(1, 20, 4, 4, 4)}
    w = torch.tensor([1 / math.log(c + 0.001) for c in SPEC_COUNTS], dtype=torch.float32)

    def ce(logits, target):
        logp = torch.log_softmax(logits, 1).permute(0, 2, 3, 4, 1).reshape(-1, 20)
        t = target.reshape(-1)
        keep = t != 255
        return -(w[t[keep]] * logp[keep].gather(1, t[keep, None])[:, 0]).sum() / w[t[keep]].sum()

    want = 0.5 * (ce(outputs["1_1"], labels) + ce(outputs["1_2"], downsample_labels(labels, 2)))
    got = lmscnet_loss(outputs, labels)["loss"]
    assert float(got) == pytest.approx(float(want), rel=1e-5)


def _iou(pred, gt, c):
    inter = np.sum((pred == c) & (gt == c))
    union = np.sum((pred == c) | (gt == c))
    return inter / union


def test_lovasz_softmax_of_hard_predictions_is_one_minus_iou():
    rng = np.random.default_rng(1)
    gt = rng.choice([0, 1, 4, 9], size=200)
    pred = np.where(rng.random(200) < 0.7, gt, rng.choice([0, 1, 4, 9, 13], size=200))
    probs = torch.nn.functional.one_hot(torch.from_numpy(pred), 20).float()
    got = float(lovasz_softmax_flat(probs, torch.from_numpy(gt)))
    present = [c for c in range(1, 20) if (gt == c).any()]  # classes 1..19 in the ground truth
    want = float(np.mean([1 - _iou(pred, gt, c) for c in present]))
    assert got == pytest.approx(want, abs=1e-6)


def test_lovasz_two_voxel_soft_case_by_hand():
    # one class-1 voxel with p=0.8, one empty voxel with p1=0.3: errors 0.2 (fg) and 0.3 (bg).
    # sorted: 0.3 (bg) then 0.2 (fg); Jaccard after 1: 1 - (1-0)/(1+1) = 0.5, after 2: 1 - 0/2 = 1
    # loss = 0.3*0.5 + 0.2*(1-0.5) = 0.25
    probs = torch.zeros(2, 20)
    probs[0, 1], probs[0, 0] = 0.8, 0.2
    probs[1, 1], probs[1, 0] = 0.3, 0.7
    labels = torch.tensor([1, 0])
    assert float(lovasz_softmax_flat(probs, labels)) == pytest.approx(0.25, abs=1e-7)


def _posterior(x_t, x0, src, alpha, abar_prev):
    """q ∝ [α x_t + (1-α) x_src] ⊙ [ᾱ_prev x_0 + (1-ᾱ_prev) x_src], +1e-10 inside the logs
    (docs/method.md, "Discrete diffusion")."""
    a = np.log(alpha * x_t + (1 - alpha) * src + 1e-10)
    b = np.log(abar_prev * x0 + (1 - abar_prev) * src + 1e-10)
    s = a + b
    return s - np.log(np.exp(s).sum(axis=0, keepdims=True))


def test_diffusion_objective_kl_and_ce_terms_by_hand():
    torch.manual_seed(3)
    k, shape = 20, (2, 2, 1)
    labels = torch.tensor([[[[0], [1]], [[9], [255]]]])  # [1, 2, 2, 1]
    base = torch.tensor([[[[0], [9]], [[9], [0]]]])
    observed = torch.tensor([[[[False], [True]], [[False], [True]]]])
    x_src = one_hot_grid(base)
    x_t = one_hot_grid(torch.tensor([[[[0], [1]], [[9], [0]]]]))
    logits = torch.randn(1, k, *shape)
    t = torch.tensor([40])
    schedule = DiffusionSchedule()
    cfg = DiffusionLossConfig(lovasz_all_weight=0.0, lovasz_occupied_weight=0.0)
    out = diffusion_objective(logits, x_t, labels, x_src, t, observed, schedule, cfg)

    alpha = float(schedule.alphas[40])
    abar_prev = float(schedule.alpha_bars[39])
    probs = torch.softmax(logits, 1)[0].numpy().reshape(k, -1)
    lab = labels.numpy().reshape(-1)
    src = x_src[0].numpy().reshape(k, -1)
    xt = x_t[0].numpy().reshape(k, -1)
    cbw = class_balanced_weights().numpy()
    kl_sum, n_valid, ce_sum = 0.0, 0, 0.0
    for v in range(4):
        if lab[v] == 255:
            continue
        n_valid += 1
        x0 = np.eye(k)[lab[v]]
        log_q = _posterior(xt[:, v : v + 1], x0[:, None], src[:, v : v + 1], alpha, abar_prev)[:, 0]
        log_p = _posterior(xt[:, v : v + 1], probs[:, v : v + 1], src[:, v : v + 1], alpha, abar_prev)[:, 0]
        kl = float(np.sum(np.exp(log_q) * (log_q - log_p)))
        w = (1 - probs[lab[v], v]) ** 2 * cbw[lab[v]]
        w *= 10.0 if lab[v] > 0 else 1.0
        w *= 3.0 if observed.numpy().reshape(-1)[v] else 1.0
        kl_sum += kl * w
        ce_sum += -math.log(probs[lab[v], v])
    kl_term = kl_sum / n_valid
    ce = ce_sum / n_valid
    assert float(out["kl"]) == pytest.approx(kl_term, rel=1e-4)
    assert float(out["ce"]) == pytest.approx(ce, rel=1e-5)
    total = kl_term + 0.0005 * ce * ((1 - 40 / 100) + 1)
    assert float(out["loss"]) == pytest.approx(total, rel=1e-4)


def test_diffusion_objective_lovasz_terms_over_all_and_occupied_voxels():
    # near-one-hot logits make both Lovász terms 1 - IoU (over all voxels / over occupied voxels)
    labels = torch.tensor([[[[0], [1]], [[1], [9]]]])
    pred = torch.tensor([[[[1], [1]], [[9], [9]]]])
    logits = one_hot_grid(pred) * 60.0
    x = one_hot_grid(pred)
    cfg = DiffusionLossConfig(lovasz_all_weight=1.0, lovasz_occupied_weight=0.0, ce_weight=0.0)
    out = diffusion_objective(
        logits, x, labels, x, torch.tensor([99]), torch.zeros(1, 2, 2, 1, dtype=torch.bool), DiffusionSchedule(), cfg
    )
    p, g = pred.numpy().ravel(), labels.numpy().ravel()
    want_all = np.mean([1 - _iou(p, g, c) for c in (1, 9)])  # class 1: 1/3 ; class 9: 1/2
    occ = g > 0
    want_occ = np.mean([1 - _iou(p[occ], g[occ], c) for c in (1, 9)])  # class 1: 1/2 ; class 9: 1/2
    assert float(out["lovasz_all"]) == pytest.approx(want_all, abs=1e-6)
    assert float(out["lovasz_occupied"]) == pytest.approx(want_occ, abs=1e-6)
    assert want_all != pytest.approx(want_occ)


def test_training_state_draw_follows_alpha_bar():
    x0 = one_hot_grid(torch.full((1, 16, 16, 4), 3))
    src = one_hot_grid(torch.full((1, 16, 16, 4), 5))
    g = torch.Generator().manual_seed(0)
    assert torch.equal(draw_training_state(x0, src, torch.tensor([1.0]), g), x0)
    assert torch.equal(draw_training_state(x0, src, torch.tensor([0.0]), g), src)
    half = draw_training_state(x0, src, torch.tensor([0.25]), g)
    frac = float(half[0, 3].mean())
    assert 0.2 < frac < 0.3  # 1024 voxels drawn with P(x_0) = 0.25


def _task_timesteps(fraction: float, n: int = 64) -> list[int]:
    from models.training.tasks import make_task

    task = make_task("refiner", {"t_final_fraction": fraction}, {})
    labels = np.zeros((n, 4, 4, 2), dtype=np.uint8)
    batch = {"labels": labels, "occupancy": np.zeros_like(labels, dtype=bool), "base_labels": labels}
    _, t, *_ = task.inputs(batch, list(range(n)), seed=42)
    return t.tolist()


def test_timestep_draw_spec_default_is_uniform_and_final_fraction_pins_t99():
    uniform = _task_timesteps(0.0)
    assert all(0 <= t <= 99 for t in uniform) and len(set(uniform)) > 20
    assert _task_timesteps(1.0) == [99] * 64
    # half the samples at t = 99: the others keep their uniform draw (each position's own generator)
    mixed = _task_timesteps(0.5)
    pinned = [m == 99 and u != 99 for m, u in zip(mixed, uniform)]
    assert 16 <= sum(pinned) <= 48
    assert all(m == u for m, u in zip(mixed, uniform) if m != 99)
    with pytest.raises(ValueError, match="t_final_fraction"):
        DiffusionLossConfig(t_final_fraction=1.5)


def test_enet_weights_are_one_over_log_of_c_plus_the_fraction():
    from models.training.losses import enet_class_weights

    got = enet_class_weights(np.array([0.95, 0.01, 0.0]), c=1.1).numpy()
    want = [1.0 / math.log(2.05), 1.0 / math.log(1.11), 1.0 / math.log(1.1)]
    np.testing.assert_allclose(got, want, rtol=1e-6)
    assert got[1] / got[0] > 6.5  # an occupied class weighs several times empty
    with pytest.raises(ValueError):
        enet_class_weights(c=1.0)


def test_the_base_task_takes_the_class_weights_option_and_rejects_unknown_keys():
    from models.training.tasks import BaseTask

    assert torch.allclose(BaseTask({}).class_weights, lmscnet_class_weights())
    enet = BaseTask({"class_weights": "enet", "enet_c": 1.2}).class_weights
    assert abs(float(enet[0]) - 1.0 / math.log(1.2 + 0.9501)) < 1e-6
    with pytest.raises(ValueError, match="class_weights"):
        BaseTask({"class_weights": "uniform"})
    with pytest.raises(ValueError, match="unknown base loss options"):
        BaseTask({"focal": 2})
