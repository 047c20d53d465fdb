"""Training losses.

- :func:`lmscnet_loss`: LMSCNet's objective (docs/method.md, "Bases"): the mean of the cross-entropies
  at scales 1:1, 1:2, 1:4, 1:8, class weights ``1 / ln(f + 0.001)`` over the training-set voxel counts
  of docs/method.md, "Label map", ignore index 255; coarse targets by :func:`downsample_labels`.
- :func:`diffusion_objective`: the full S²D² objective of docs/method.md, "Training objective" (also used
  for SGSC with a uniform source): the posterior KL weighted by focal, class-balanced, occupied and
  observed factors, two Lovász-softmax terms and the scaled auxiliary cross-entropy.

Every loss is computed per sample and then averaged over the batch, so a DDP run with equal local
batches averages to exactly the loss of one process holding the global batch.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch
import torch.nn.functional as F

from models.semkitti import CLASS_VOXEL_COUNTS, IGNORE_INDEX, NUM_CLASSES

# Class frequency table of the S²D² class-balanced weights (docs/method.md, "Training objective"), train ids 0..19.
S2D2_CLASS_FREQUENCIES = np.array(
    [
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
    ],
    dtype=np.float64,
)

SCALES = ("1_1", "1_2", "1_4", "1_8")


def lmscnet_class_weights(counts: np.ndarray = CLASS_VOXEL_COUNTS, epsilon: float = 0.001) -> torch.Tensor:
    """LMSCNet's cross-entropy weights ``1 / ln(count + epsilon)``, float32 ``[20]``."""
    counts = np.asarray(counts, dtype=np.float64)
    if np.any(counts + epsilon <= 1.0):
        raise ValueError("LMSCNet weights need voxel counts > 1 (1/ln(f) is negative below 1)")
    return torch.from_numpy(1.0 / np.log(counts + epsilon)).float()


def enet_class_weights(frequencies: np.ndarray = S2D2_CLASS_FREQUENCIES, c: float = 1.1) -> torch.Tensor:
    """ENet's class weights ``1 / ln(c + p_class)`` (Paszke et al., 2016) over class *fractions* p, float32
    ``[20]``. With the SemanticKITTI fractions and c = 1.1 an occupied class weighs 7-8x empty (LMSCNet's
    ``1 / ln(count)`` gives 1.3-1.9x, which a short run answers by predicting empty almost everywhere)."""
    f = np.asarray(frequencies, dtype=np.float64)
    if c <= 1.0 or np.any(f < 0):
        raise ValueError(f"ENet weights need c > 1 and non-negative fractions, got c={c}")
    return torch.from_numpy(1.0 / np.log(c + f)).float()


def class_balanced_weights(
    frequencies: np.ndarray = S2D2_CLASS_FREQUENCIES,
    *,
    beta: float = 0.999,
    total: float = 2_000_000.0,
    cap: float = 20.0,
    empty_weight: float = 0.02,
) -> torch.Tensor:
    """Effective-number weights of docs/method.md, "Training objective", float32 ``[20]``.

    n_c = frequency_c × total, w_c = (1 − β) / (1 − β^{n_c}), normalised by the mean over classes
    1..19, capped at ``cap``, and class 0 set to ``empty_weight``."""
    n = np.asarray(frequencies, dtype=np.float64) * total
    w = (1.0 - beta) / (1.0 - np.power(beta, n))
    w = w / w[1:].mean()
    w = np.minimum(w, cap)
    w[0] = empty_weight
    return torch.from_numpy(w).float()


def downsample_labels(labels: torch.Tensor, factor: int, empty_ratio: float = 0.95) -> torch.Tensor:
    """Coarse training target of LMSCNet's lower scales. ``[B, X, Y, Z]`` int64 -> ``[B, X/f, Y/f, Z/f]``.

    A block whose empty (0) plus ignored (255) voxels exceed ``empty_ratio`` of it becomes 0 (or 255
    when ignored voxels outnumber empty ones); otherwise it takes the most frequent class among 1..19."""
    if factor == 1:
        return labels
    b, x, y, z = labels.shape
    if x % factor or y % factor or z % factor:
        raise ValueError(f"grid {(x, y, z)} is not divisible by the downsampling factor {factor}")
    blocks = labels.reshape(b, x // factor, factor, y // factor, factor, z // factor, factor)
    blocks = blocks.permute(0, 1, 3, 5, 2, 4, 6).reshape(b, x // factor, y // factor, z // factor, -1)
    ignored = blocks == IGNORE_INDEX
    counts = F.one_hot(torch.where(ignored, torch.zeros_like(blocks), blocks), NUM_CLASSES)
    counts = counts.masked_fill(ignored.unsqueeze(-1), 0).sum(dim=-2)  # [b, x', y', z', 20]
    n_ignored = ignored.sum(dim=-1)
    n_empty = counts[..., 0]
    mode = counts[..., 1:].argmax(dim=-1) + 1
    mostly_empty = (n_empty + n_ignored) > empty_ratio * factor**3
    empty_label = torch.where(n_empty > n_ignored, torch.zeros_like(mode), torch.full_like(mode, IGNORE_INDEX))
    return torch.where(mostly_empty, empty_label, mode)


def lmscnet_loss(
    outputs: dict[str, torch.Tensor], labels: torch.Tensor, class_weights: torch.Tensor | None = None
) -> dict[str, torch.Tensor]:
    """Mean of the weighted cross-entropies over the scales present in ``outputs``.

    ``outputs``: scale name ("1_1", "1_2", "1_4", "1_8") -> logits ``[B, 20, X/s, Y/s, Z/s]`` float32;
    ``labels``: ``[B, X, Y, Z]`` int64 train ids, 255 = ignore. Returns ``{"loss", "ce_1_1", ...}``.
    Each sample's CE is its own weighted mean; the batch loss is the mean over samples."""
    if class_weights is None:
        class_weights = lmscnet_class_weights()
    class_weights = class_weights.to(labels.device)
    terms: dict[str, torch.Tensor] = {}
    for scale, logits in outputs.items():
        if scale not in SCALES:
            raise ValueError(f"unknown LMSCNet scale {scale!r}; known: {SCALES}")
        target = downsample_labels(labels, int(scale.split("_")[1]))
        if logits.shape[2:] != target.shape[1:]:
            raise ValueError(f"scale {scale}: logits {tuple(logits.shape)} do not match target {tuple(target.shape)}")
        per_sample = [_weighted_ce(logits[i : i + 1], target[i : i + 1], class_weights) for i in range(len(logits))]
        terms[f"ce_{scale}"] = torch.stack(per_sample).mean()
    if not terms:
        raise ValueError("lmscnet_loss got no outputs")
    terms["loss"] = torch.stack(list(terms.values())).mean()
    return terms


def _weighted_ce(logits: torch.Tensor, target: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    valid = target != IGNORE_INDEX
    if not bool(valid.any()):
        return logits.sum() * 0.0
    return F.cross_entropy(logits, target, weight=weight, ignore_index=IGNORE_INDEX)


# ---------------------------------------------------------------------------------------------
# Lovász-softmax (Berman et al., 2018)


def lovasz_grad(gt_sorted: torch.Tensor) -> torch.Tensor:
    """Gradient of the Lovász extension of the Jaccard loss w.r.t. sorted errors. ``[P]`` float."""
    gts = gt_sorted.sum()
    intersection = gts - gt_sorted.cumsum(0)
    union = gts + (1.0 - gt_sorted).cumsum(0)
    jaccard = 1.0 - intersection / union
    if gt_sorted.numel() > 1:
        jaccard = torch.cat([jaccard[:1], jaccard[1:] - jaccard[:-1]])
    return jaccard


def lovasz_softmax_flat(
    probs: torch.Tensor, labels: torch.Tensor, classes: tuple[int, ...] = tuple(range(1, NUM_CLASSES))
) -> torch.Tensor:
    """Lovász-softmax over voxels. ``probs`` ``[P, C]`` float (softmax), ``labels`` ``[P]`` int64 (no
    ignore values). Averaged over the ``classes`` present in ``labels``; 0 when none is present.
    For one-hot ``probs`` it equals the mean over those classes of 1 − IoU_c."""
    losses = []
    for c in classes:
        fg = (labels == c).to(probs.dtype)
        if not bool(fg.any()):
            continue
        errors = (fg - probs[:, c]).abs()
        errors_sorted, perm = torch.sort(errors, descending=True)
        losses.append(torch.dot(errors_sorted, lovasz_grad(fg[perm])))
    if not losses:
        return probs.sum() * 0.0
    return torch.stack(losses).mean()


# ---------------------------------------------------------------------------------------------
# The S²D² objective (docs/method.md, "Training objective")


@dataclasses.dataclass
class DiffusionLossConfig:
    """Weights of the S²D² objective; the defaults are those of docs/method.md, "Training objective"."""

    focal_gamma: float = 2.0
    cb_beta: float = 0.999
    cb_total: float = 2_000_000.0
    cb_cap: float = 20.0
    cb_empty_weight: float = 0.02
    occupied_weight: float = 10.0
    observed_weight: float = 3.0
    lovasz_all_weight: float = 0.3
    lovasz_occupied_weight: float = 0.3
    ce_weight: float = 0.0005
    # Not a loss weight but the timestep draw of the same objective: the probability of training at
    # t = T − 1 (the N = 1 correction step) instead of t ~ uniform(0..T−1). The paper's recipe: 0 (uniform).
    t_final_fraction: float = 0.0

    def __post_init__(self):
        if not 0.0 <= self.t_final_fraction <= 1.0:
            raise ValueError(f"t_final_fraction must lie in [0, 1], got {self.t_final_fraction}")

    @classmethod
    def from_dict(cls, d: dict | None) -> "DiffusionLossConfig":
        d = dict(d or {})
        unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ValueError(f"unknown loss keys {sorted(unknown)}")
        return cls(**d)


def one_hot_grid(labels: torch.Tensor, num_classes: int = NUM_CLASSES) -> torch.Tensor:
    """``[B, X, Y, Z]`` int64 train ids (0..C-1) -> ``[B, C, X, Y, Z]`` float32 one-hot."""
    return F.one_hot(labels, num_classes).permute(0, 4, 1, 2, 3).to(torch.float32)


def draw_training_state(
    x0: torch.Tensor, src: torch.Tensor, alpha_bar: torch.Tensor, generator: torch.Generator
) -> torch.Tensor:
    """The hard categorical draw (docs/method.md, "Discrete diffusion") from x_t = ᾱ_t·x_0 + (1 − ᾱ_t)·x_src.

    ``x0``, ``src`` ``[B, C, X, Y, Z]`` float32 probabilities (one-hot or uniform), ``alpha_bar``
    ``[B]`` float. Returns the one-hot draw ``[B, C, X, Y, Z]`` float32."""
    a = alpha_bar.to(x0.dtype).view(-1, 1, 1, 1, 1)
    mean = a * x0 + (1.0 - a) * src
    b, c = mean.shape[:2]
    flat = mean.permute(0, 2, 3, 4, 1).reshape(-1, c)
    idx = torch.multinomial(flat, 1, generator=generator).view(b, *mean.shape[2:])
    return one_hot_grid(idx, c)


def diffusion_objective(
    logits: torch.Tensor,
    x_t: torch.Tensor,
    labels: torch.Tensor,
    x_src: torch.Tensor,
    t: torch.Tensor,
    observed: torch.Tensor,
    schedule,
    config: DiffusionLossConfig | None = None,
    class_weights: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """The S²D² training loss (docs/method.md, "Training objective") for one batch.

    - ``logits`` ``[B, 20, X, Y, Z]`` float32: the network's x̂_0 logits,
    - ``x_t`` ``[B, 20, X, Y, Z]`` float32: the (one-hot) training state the network saw,
    - ``labels`` ``[B, X, Y, Z]`` int64: ground truth, 255 = ignore (weight 0 everywhere),
    - ``x_src`` ``[B, 20, X, Y, Z]`` float32: one-hot base argmax (S²D²) or uniform 1/K (SGSC),
    - ``t`` ``[B]`` int64 in 0..T-1, ``observed`` ``[B, X, Y, Z]`` bool: voxels the sweep observed,
    - ``schedule``: a :class:`models.schedulers.DiffusionSchedule`.

    Per voxel: KL(q(x_{t−1}|x_t, x_0, x_src) ‖ p_θ) with p_θ the same posterior with softmax(logits)
    for x_0 (both from :func:`models.schedulers.s2d2_posterior_log`), times the focal factor
    (1 − p_gt)^γ, the class-balanced weight of the true class, ×10 if occupied and ×3 if observed;
    mean over the valid voxels of each sample. Plus 0.3 × Lovász-softmax over all valid voxels,
    0.3 × Lovász over occupied voxels and 0.0005 × CE × ((1 − t/T) + 1). Returns a dict with
    ``loss`` and the unweighted terms ``kl``, ``lovasz_all``, ``lovasz_occupied``, ``ce``."""
    from models.schedulers import s2d2_posterior_log

    cfg = config or DiffusionLossConfig()
    if class_weights is None:
        class_weights = class_balanced_weights(
            beta=cfg.cb_beta, total=cfg.cb_total, cap=cfg.cb_cap, empty_weight=cfg.cb_empty_weight
        )
    class_weights = class_weights.to(logits.device)
    if logits.shape != x_t.shape or logits.shape != x_src.shape:
        raise ValueError(
            f"logits {tuple(logits.shape)}, x_t {tuple(x_t.shape)} and x_src "
            f"{tuple(x_src.shape)} must have the same shape"
        )
    if labels.shape != logits.shape[:1] + logits.shape[2:] or observed.shape != labels.shape:
        raise ValueError(
            f"labels {tuple(labels.shape)} / observed {tuple(observed.shape)} do not match logits {tuple(logits.shape)}"
        )
    num_steps = int(schedule.num_timesteps)
    terms = {"kl": [], "lovasz_all": [], "lovasz_occupied": [], "ce": []}
    totals = []
    for i in range(logits.shape[0]):
        lg, xt, src, ti = logits[i : i + 1], x_t[i : i + 1], x_src[i : i + 1], t[i : i + 1]
        lab = labels[i : i + 1]
        valid = lab != IGNORE_INDEX
        safe = torch.where(valid, lab, torch.zeros_like(lab))
        # the posterior needs some x_0 at ignored voxels; the source stands in (their weight is 0)
        x0 = torch.where(valid.unsqueeze(1), one_hot_grid(safe, lg.shape[1]), src)
        log_q = s2d2_posterior_log(xt, x0, src, ti, schedule)
        probs = torch.softmax(lg, dim=1)
        log_p = s2d2_posterior_log(xt, probs, src, ti, schedule)
        kl = (log_q.exp() * (log_q - log_p)).sum(dim=1)  # [1, X, Y, Z]
        p_gt = probs.gather(1, safe.unsqueeze(1)).squeeze(1)
        weight = (1.0 - p_gt).pow(cfg.focal_gamma) * class_weights[safe]
        occupied = valid & (lab > 0)
        weight = weight * torch.where(occupied, cfg.occupied_weight, 1.0)
        weight = weight * torch.where(observed[i : i + 1], cfg.observed_weight, 1.0)
        n_valid = valid.sum()
        if int(n_valid) == 0:
            zero = lg.sum() * 0.0
            for k in terms:
                terms[k].append(zero)
            totals.append(zero)
            continue
        kl_term = (kl * weight * valid).sum() / n_valid
        flat_p = probs.permute(0, 2, 3, 4, 1).reshape(-1, lg.shape[1])
        flat_l = lab.reshape(-1)
        flat_valid = valid.reshape(-1)
        lov_all = lovasz_softmax_flat(flat_p[flat_valid], flat_l[flat_valid])
        flat_occ = occupied.reshape(-1)
        lov_occ = lovasz_softmax_flat(flat_p[flat_occ], flat_l[flat_occ])
        ce = F.cross_entropy(lg, lab, ignore_index=IGNORE_INDEX)
        ce_scale = (1.0 - ti.to(torch.float32) / num_steps) + 1.0
        total = (
            kl_term
            + cfg.lovasz_all_weight * lov_all
            + cfg.lovasz_occupied_weight * lov_occ
            + cfg.ce_weight * ce * ce_scale[0]
        )
        for k, v in zip(terms, (kl_term, lov_all, lov_occ, ce)):
            terms[k].append(v)
        totals.append(total)
    out = {k: torch.stack(v).mean() for k, v in terms.items()}
    out["loss"] = torch.stack(totals).mean()
    return out
