"""Labels from class scores and class scores from labels, on ``[B, K, ...]`` grids: the first class of
largest score (as ``argmax(dim=1)``, written to vectorise), labels with their confidence from fused
probabilities, and the one-hot channels of a label grid. The pipeline, the bases' execution paths and
the denoiser backends share them; this module imports nothing of ours.
"""

from __future__ import annotations

import numpy as np
import torch

NO_LABEL = 255  # first_max_labels of a voxel holding NaN (by default)


def first_max_labels(logits: torch.Tensor, top: torch.Tensor | None = None, missing: int = NO_LABEL) -> torch.Tensor:
    """``logits`` ``[B, K, ...]`` (any layout, K < 255) -> ``[B, ...]`` uint8: the first class of largest
    logit (``argmax(dim=1)``), as one reduction that vectorises across voxels (inside a compiled graph
    too); ``top`` = ``logits.amax(dim=1, keepdim=True)`` when the caller has it. A voxel holding NaN
    gets ``missing`` (the caller falls back to ``argmax``, where NaN counts as the maximum)."""
    k = logits.shape[1]
    top = logits.amax(dim=1, keepdim=True) if top is None else top
    index = torch.arange(k, dtype=torch.int32, device=logits.device).view(1, k, *([1] * (logits.ndim - 2)))
    return torch.where(logits == top, index, missing).amin(dim=1).to(torch.uint8)


def labels_and_confidence(probs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``probs`` ``[B, K, X, Y, Z]`` float -> (``labels`` ``[B, X, Y, Z]`` uint8 when K <= 256 (else int64),
    ``confidence`` ``[B, X, Y, Z]`` same float dtype), equal to ``probs.argmax(dim=1)`` (the first maximal
    class where several tie) and ``probs.amax(dim=1)``.

    ``argmax`` over the class axis of a full grid costs about 0.6 s on this CPU (its index-tracking
    reduction over a strided axis is not vectorised), ``amax`` about 20 ms; so the labels come from the
    maximum: for k = K-1 .. 0, label = k where ``probs[:, k] == confidence``, so the last write is the
    smallest tying k. A grid holding NaN falls back to ``argmax`` (NaN counts as the
    maximum there and compares unequal here)."""
    probs = probs.detach().cpu()
    spatial = list(range(2, probs.ndim))
    order = sorted(spatial, key=lambda d: -probs.stride(d))
    if order != spatial:  # walk the grid in its memory order (a base may return permuted logits), then put it back
        labels, confidence = labels_and_confidence(probs.permute(0, 1, *order))
        back = [0] + [1 + order.index(d) for d in spatial]
        return labels.permute(*back).contiguous(), confidence.permute(*back).contiguous()
    confidence = probs.amax(dim=1)
    num_classes = probs.shape[1]
    if num_classes > 256 or probs.dtype not in (torch.float32, torch.float64) or bool(torch.isnan(confidence).any()):
        return probs.argmax(dim=1), confidence
    values, top = probs.numpy(), confidence.numpy()
    labels = np.zeros(top.shape, dtype=np.uint8)
    hit = np.empty(top.shape, dtype=bool)
    for k in range(num_classes - 1, -1, -1):
        np.equal(values[:, k], top, out=hit)
        np.copyto(labels, k, where=hit)
    return torch.from_numpy(labels), confidence


def one_hot_channels(labels: torch.Tensor, num_classes: int, device=None) -> torch.Tensor:
    """``labels`` ``[B, *S]`` integer -> ``[B, K, *S]`` float32 one-hot on ``device``, equal to
    ``F.one_hot(labels, K).movedim(-1, 1).float()`` in values and in memory layout (classes innermost;
    the denoiser makes its inputs contiguous itself, see ``S2D2Denoiser.forward``), built by a scatter
    into zeros: no int64 one-hot temporary (~4x cheaper at 256x256x32)."""
    labels = labels.to(device=device, dtype=torch.int64)
    if labels.numel() and (int(labels.min()) < 0 or int(labels.max()) >= num_classes):
        raise ValueError(f"labels must lie in 0..{num_classes - 1}, found {int(labels.min())}..{int(labels.max())}")
    out = torch.zeros((*labels.shape, num_classes), dtype=torch.float32, device=labels.device)
    return out.scatter_(-1, labels.unsqueeze(-1), 1.0).movedim(-1, 1)
