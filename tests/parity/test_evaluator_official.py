"""Parity of `gssc eval` with the official `evaluate_completion.py` procedure.

The official script cannot be fetched here, so the reference below re-states its procedure step by
step from docs/method.md, "Official scoring" with none of our code: its 359-entry lookup table (max key
259 + 100, every id mapping to 0 except raw 0 becomes 255), a shift-based bit unpacking, the target-only mask, a
``np.add.at`` confusion matrix, iouEval's ``+1e-15`` union, the float32-eps precision/recall and its
``str(np.round(x * 100, 2))`` printing. Both run over full-size random frames written to disk.
"""

from __future__ import annotations

import os

import numpy as np
import pytest
import yaml

from clients.cli import main

# docs/method.md, "Label map" as the official yaml's learning_map (raw -> train).
LEARNING_MAP = {
    0: 0,
    1: 0,
    10: 1,
    11: 2,
    13: 5,
    15: 3,
    16: 5,
    18: 4,
    20: 5,
    30: 6,
    31: 7,
    32: 8,
    40: 9,
    44: 10,
    48: 11,
    49: 12,
    50: 13,
    51: 14,
    52: 0,
    60: 9,
    70: 15,
    71: 16,
    72: 17,
    80: 18,
    81: 19,
    99: 0,
    252: 1,
    253: 7,
    254: 6,
    255: 8,
    256: 5,
    257: 5,
    258: 4,
    259: 5,
}
# the names the official script prints: labels[learning_map_inv[i]]
NAMES = [
    "unlabeled",
    "car",
    "bicycle",
    "motorcycle",
    "truck",
    "other-vehicle",
    "person",
    "bicyclist",
    "motorcyclist",
    "road",
    "parking",
    "sidewalk",
    "other-ground",
    "building",
    "fence",
    "vegetation",
    "trunk",
    "terrain",
    "pole",
    "traffic-sign",
]
VOXELS = 256 * 256 * 32


def _reference(dataset: str, predictions: str, sequences: list[str]):
    lut = np.zeros(max(LEARNING_MAP) + 100, dtype=np.int32)
    lut[list(LEARNING_MAP)] = list(LEARNING_MAP.values())
    lut[lut == 0] = 255
    lut[0] = 0
    conf = np.zeros((20, 20), dtype=np.int64)
    for seq in sequences:
        gt_dir = os.path.join(dataset, "sequences", seq, "voxels")
        for name in sorted(f for f in os.listdir(gt_dir) if f.endswith(".label")):
            target = lut[np.fromfile(os.path.join(gt_dir, name), dtype=np.uint16)]
            packed = np.fromfile(os.path.join(gt_dir, name[:-6] + ".invalid"), dtype=np.uint8)
            invalid = ((packed[:, None] >> np.arange(7, -1, -1)) & 1).reshape(-1)
            pred = lut[np.fromfile(os.path.join(predictions, "sequences", seq, "predictions", name), dtype=np.uint16)]
            mask = np.ones_like(target, dtype=bool)
            mask[target == 255] = False
            mask[invalid == 1] = False
            np.add.at(conf, (pred[mask], target[mask]), 1)
    tp = np.diag(conf)
    fp = conf.sum(axis=1) - tp
    fn = conf.sum(axis=0) - tp
    iou = tp / (tp + fp + fn + 1e-15)
    miou = iou[1:].mean()
    eps = np.finfo(np.float32).eps
    precision = np.sum(conf[1:, 1:]) / (np.sum(conf[1:, :]) + eps)
    recall = np.sum(conf[1:, 1:]) / (np.sum(conf[:, 1:]) + eps)
    completion = np.sum(conf[1:, 1:]) / (np.sum(conf) - conf[0, 0])
    lines = ["Validation set:", "IoU avg {:.3f}".format(miou)]
    lines += ["IoU class {} [{}] = {:.3f}".format(i, NAMES[i], iou[i]) for i in range(1, 20)]
    lines += (
        "Precision =\t"
        + str(np.round(precision * 100, 2))
        + "\n"
        + "Recall =\t"
        + str(np.round(recall * 100, 2))
        + "\n"
        + "IoU Cmpltn =\t"
        + str(np.round(completion * 100, 2))
        + "\n"
        + "mIoU SSC =\t"
        + str(np.round(miou * 100, 2))
    ).split("\n")
    scores = {"iou_completion": float(completion), "iou_mean": float(miou)}
    scores.update({"iou_" + NAMES[i]: float(iou[i]) for i in range(1, 20)})
    return lines, scores


def _random_dataset(root, seed: int, frames: int, absent=(2, 3)):
    """Scenes with 95 % empty targets, ignored ids (1, 52, 99, unknown 7 and 300), moving classes,
    some classes absent everywhere, ~half of the predictions right."""
    rng = np.random.default_rng(seed)
    scored = [r for r, t in LEARNING_MAP.items() if t != 0 and t not in absent]
    vox = root / "data" / "sequences" / "08" / "voxels"
    pred_dir = root / "pred" / "sequences" / "08" / "predictions"
    vox.mkdir(parents=True)
    pred_dir.mkdir(parents=True)
    for k in range(frames):
        target = np.zeros(VOXELS, np.uint16)
        occ = rng.random(VOXELS) < 0.05
        target[occ] = rng.choice(scored + [1, 52, 99, 7, 300], size=int(occ.sum()))
        pred = np.where(rng.random(VOXELS) < 0.5, target, 0).astype(np.uint16)
        flip = rng.random(VOXELS) < 0.03
        pred[flip] = rng.choice(scored, size=int(flip.sum()))
        pred[np.isin(pred, [1, 52, 99, 7, 300])] = 40
        invalid = rng.random(VOXELS) < 0.3
        target.tofile(vox / f"{5 * k:06d}.label")
        np.packbits(invalid).tofile(vox / f"{5 * k:06d}.invalid")
        np.packbits(target > 0).tofile(vox / f"{5 * k:06d}.bin")
        pred.tofile(pred_dir / f"{5 * k:06d}.label")
    return root / "data", root / "pred"


@pytest.mark.parametrize("seed,frames", [(0, 3), (1, 1)])
def test_gssc_eval_matches_official_procedure(tmp_path, capsys, seed, frames):
    data, pred = _random_dataset(tmp_path, seed, frames)
    expected_lines, expected_scores = _reference(str(data), str(pred), ["08"])
    out = tmp_path / "out"
    assert (
        main(["eval", "--dataset", str(data), "--predictions", str(pred), "--output", str(out), "--no-progress"]) == 0
    )
    printed = capsys.readouterr().out.splitlines()
    assert printed[2:] == expected_lines
    ours = yaml.safe_load((out / "scores.txt").read_text())
    assert ours.keys() == expected_scores.keys()
    for key, value in expected_scores.items():
        assert ours[key] == pytest.approx(value, rel=1e-12, abs=1e-15), key
    assert ours["iou_bicycle"] == 0.0 and ours["iou_motorcycle"] == 0.0  # absent classes
