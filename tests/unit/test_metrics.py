"""The evaluator against hand-computed values and an independent brute-force loop (docs/method.md,
"Official scoring", "Metrics (DW-IoU)")."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from models import metrics as m
from models.semkitti import FormatError

# docs/method.md, "Label map", written as train id -> raw ids (the brute-force reference's own copy of the table).
TRAIN_TO_RAWS = {
    0: [0],
    1: [10, 252],
    2: [11],
    3: [15],
    4: [18, 258],
    5: [13, 16, 20, 256, 257, 259],
    6: [30, 254],
    7: [31, 253],
    8: [32, 255],
    9: [40, 60],
    10: [44],
    11: [48],
    12: [49],
    13: [50],
    14: [51],
    15: [70],
    16: [71],
    17: [72],
    18: [80],
    19: [81],
}
RAW_LOOKUP = {raw: train for train, raws in TRAIN_TO_RAWS.items() for raw in raws}
SCORED_RAW = sorted(RAW_LOOKUP)
IGNORED_RAW = [1, 52, 99, 7, 300, 358]  # outlier, other-structure, other-object, unknown ids


def brute_force(frames):
    """Per-voxel loop of the official procedure: returns (iou[20], miou, precision, recall, completion)."""
    conf = [[0] * 20 for _ in range(20)]
    for pred, target, invalid in frames:
        for p, t, inv in zip(pred.ravel().tolist(), target.ravel().tolist(), invalid.ravel().tolist()):
            if inv == 1 or t not in RAW_LOOKUP:
                continue
            conf[RAW_LOOKUP[p]][RAW_LOOKUP[t]] += 1
    iou = []
    for c in range(20):
        tp = conf[c][c]
        fp = sum(conf[c][j] for j in range(20)) - tp
        fn = sum(conf[i][c] for i in range(20)) - tp
        iou.append(tp / (tp + fp + fn) if tp + fp + fn else 0.0)
    hit = sum(conf[i][j] for i in range(1, 20) for j in range(1, 20))
    pred_occ = sum(conf[i][j] for i in range(1, 20) for j in range(20))
    gt_occ = sum(conf[i][j] for i in range(20) for j in range(1, 20))
    union = sum(map(sum, conf)) - conf[0][0]
    return iou, sum(iou[1:]) / 19, hit / pred_occ, hit / gt_occ, hit / union


def random_frame(rng, n=3000):
    target = rng.choice(SCORED_RAW + IGNORED_RAW, size=n).astype(np.uint16)
    pred = np.where(rng.random(n) < 0.5, target, rng.choice(SCORED_RAW, size=n)).astype(np.uint16)
    pred[np.isin(pred, IGNORED_RAW)] = 0  # predictions must be scored raw ids where they are scored
    invalid = (rng.random(n) < 0.2).astype(np.uint8)
    return pred, target, invalid


def test_matches_brute_force_over_several_frames():
    rng = np.random.default_rng(0)
    frames = [random_frame(rng) for _ in range(3)]
    conf = m.SSCConfusion()
    for f in frames:
        conf.add_raw(*f)
    s = conf.compute()
    iou, miou, precision, recall, completion = brute_force(frames)
    assert s.per_class_iou.tolist() == pytest.approx(iou, abs=1e-12)
    assert s.miou == pytest.approx(miou, abs=1e-12)
    assert s.precision == pytest.approx(precision, abs=1e-9)
    assert s.recall == pytest.approx(recall, abs=1e-9)
    assert s.completion_iou == pytest.approx(completion, abs=1e-12)
    assert s.vru_iou == pytest.approx(sum(iou[6:9]) / 3, abs=1e-12)
    assert s.frames == 3 and int(s.confusion.sum()) == sum(
        int(((inv != 1) & np.isin(t, SCORED_RAW)).sum()) for _, t, inv in frames
    )


def test_absent_classes_count_zero_in_miou():
    target = np.array([10, 10, 40, 40, 40, 0], dtype=np.uint16)
    conf = m.SSCConfusion()
    conf.add_raw(target.copy(), target)
    s = conf.compute()
    assert s.per_class_iou[1] == pytest.approx(1.0) and s.per_class_iou[9] == pytest.approx(1.0)
    assert s.miou == pytest.approx(2 / 19)  # 17 absent classes stay in the mean as 0
    assert s.completion_iou == pytest.approx(1.0)


def test_masking_by_target_only():
    #           invalid road | outlier 1 | other-struct 52 | other-obj 99 | unknown 7 | empty | car
    target = np.array([40, 1, 52, 99, 7, 0, 10], dtype=np.uint16)
    pred = np.array([10, 10, 10, 10, 10, 10, 10], dtype=np.uint16)
    invalid = np.array([1, 0, 0, 0, 0, 0, 0], dtype=np.uint8)
    conf = m.SSCConfusion()
    conf.add_raw(pred, target, invalid)
    # scored: (pred car, gt empty) and (pred car, gt car) only
    expected = np.zeros((20, 20), dtype=np.int64)
    expected[1, 0] = 1
    expected[1, 1] = 1
    np.testing.assert_array_equal(conf.matrix, expected)
    s = conf.compute()
    assert s.per_class_iou[1] == pytest.approx(0.5)
    assert s.precision == pytest.approx(0.5) and s.recall == pytest.approx(1.0)
    assert s.completion_iou == pytest.approx(0.5)


def test_prediction_ignore_ids_in_masked_voxels_are_allowed():
    # the official script maps a predicted 1 to 255 but only crashes if that voxel is scored
    target = np.array([40, 40], dtype=np.uint16)
    pred = np.array([40, 1], dtype=np.uint16)
    conf = m.SSCConfusion()
    conf.add_raw(pred, target, np.array([0, 1]))
    assert conf.matrix[9, 9] == 1 and conf.matrix.sum() == 1


def test_moving_classes_fold_into_static_ones():
    target = np.array([252, 255, 253, 254, 258, 259], dtype=np.uint16)
    pred = np.array([10, 32, 31, 30, 18, 20], dtype=np.uint16)
    conf = m.SSCConfusion()
    conf.add_raw(pred, target)
    for cls in (1, 8, 7, 6, 4, 5):  # car, motorcyclist, bicyclist, person, truck, other-vehicle
        assert conf.matrix[cls, cls] == 1
    assert conf.matrix.sum() == 6


def test_confusion_is_global_over_frames():
    conf = m.SSCConfusion()
    # frame A: 9 car voxels all right; frame B: 1 car voxel predicted as road
    conf.add_raw(np.full(9, 10, np.uint16), np.full(9, 10, np.uint16))
    conf.add_raw(np.array([40], np.uint16), np.array([10], np.uint16))
    s = conf.compute()
    assert s.per_class_iou[1] == pytest.approx(9 / 10)  # per-frame averaging would give (1 + 0) / 2
    assert s.per_class_iou[9] == pytest.approx(0.0)
    assert s.frames == 2


def test_merge_equals_single_accumulation():
    rng = np.random.default_rng(1)
    frames = [random_frame(rng, 500) for _ in range(4)]
    one, a, b = m.SSCConfusion(), m.SSCConfusion(), m.SSCConfusion()
    for i, f in enumerate(frames):
        one.add_raw(*f)
        (a if i % 2 else b).add_raw(*f)
    np.testing.assert_array_equal(a.merge(b).matrix, one.matrix)
    assert a.frames == 4
    with pytest.raises(ValueError, match="same number of classes"):
        a.merge(m.SSCConfusion(num_classes=3))


def test_train_id_predictions_are_rejected_clearly():
    target = np.array([40, 40, 10, 0], dtype=np.uint16)
    pred_train = np.array([9, 9, 1, 0], dtype=np.uint16)  # train ids written by mistake
    with pytest.raises(FormatError, match=r"frame 08/000000.*\[1, 9\].*TRAIN ids.*train_to_raw"):
        m.SSCConfusion().add_raw(pred_train, target, source="frame 08/000000")
    with pytest.raises(FormatError, match=r"0\.\.358"):
        m.SSCConfusion().add_raw(np.array([400], np.uint16), np.array([40], np.uint16))
    with pytest.raises(FormatError, match="shape"):
        m.SSCConfusion().add_raw(np.zeros(3, np.uint16), np.zeros(4, np.uint16))
    with pytest.raises(FormatError, match="integer"):
        m.SSCConfusion().add_raw(np.zeros(3, np.float32), np.zeros(3, np.uint16))


def test_add_train_agrees_with_add_raw_and_accepts_torch():
    rng = np.random.default_rng(2)
    pred_raw, target_raw, invalid = random_frame(rng, 2000)
    lut = np.full(65536, 255, np.uint8)
    for raw, train in RAW_LOOKUP.items():
        lut[raw] = train
    by_raw = m.SSCConfusion()
    by_raw.add_raw(pred_raw, target_raw, invalid)
    by_train = m.SSCConfusion()
    by_train.add_train(torch.from_numpy(lut[pred_raw]), lut[target_raw], mask=invalid != 1)
    np.testing.assert_array_equal(by_train.matrix, by_raw.matrix)
    with pytest.raises(FormatError, match="prediction train ids must lie in 0..19"):
        m.SSCConfusion().add_train(np.array([20], np.uint8), np.array([3], np.uint8))


def test_nothing_occupied_gives_nan_completion_and_none_in_json():
    conf = m.SSCConfusion()
    conf.add_raw(np.zeros(5, np.uint16), np.zeros(5, np.uint16))
    s = conf.compute()
    assert math.isnan(s.completion_iou) and s.to_dict()["completion_iou"] is None
    assert s.miou == 0.0 and s.precision == 0.0


def test_official_lines_and_scores_by_hand():
    # 3 car TP, 1 car predicted as empty, 1 empty predicted as road, 4 empty TN
    target = np.array([10, 10, 10, 10, 0, 0, 0, 0, 0], np.uint16)
    pred = np.array([10, 10, 10, 0, 40, 0, 0, 0, 0], np.uint16)
    conf = m.SSCConfusion()
    conf.add_raw(pred, target)
    s = conf.compute()
    lines = s.official_lines()
    # car IoU 3/4, road IoU 0, mIoU 0.75/19; precision 3/4, recall 3/4, completion 3/5
    assert lines[:4] == [
        "Validation set:",
        "IoU avg 0.039",
        "IoU class 1 [car] = 0.750",
        "IoU class 2 [bicycle] = 0.000",
    ]
    assert lines[-4:] == ["Precision =\t75.0", "Recall =\t75.0", "IoU Cmpltn =\t60.0", "mIoU SSC =\t3.95"]
    assert len(lines) == 2 + 19 + 4
    scores = s.official_scores()
    assert len(scores) == 21 and scores["iou_car"] == pytest.approx(0.75)
    assert scores["iou_completion"] == pytest.approx(0.6) and scores["iou_traffic-sign"] == 0.0
    d = s.to_dict()
    assert set(d) == {"miou", "completion_iou", "precision", "recall", "per_class", "vru_iou", "sc_miou", "frames"}
    assert d["per_class"]["car"] == pytest.approx(75.0) and len(d["per_class"]) == 19
    assert d["miou"] == pytest.approx(75 / 19) and d["frames"] == 1


# --- SC-mIoU --------------------------------------------------------------------------------------

NAMES = [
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


def test_default_tiers_cover_every_class_once():
    seen = sorted(c for t in m.DEFAULT_SC_TIERS for c in t.classes)
    assert seen == list(range(1, 20))
    assert all(t.weight > 0 for t in m.DEFAULT_SC_TIERS)


def test_sc_miou_by_hand():
    iou = np.zeros(20)
    iou[6] = 0.6  # person
    iou[9] = 0.9  # road
    uniform = m.parse_sc_tiers({"tiers": [{"name": "all", "weight": 1, "classes": NAMES}]})
    assert m.sc_miou(iou, uniform) == pytest.approx(1.5 / 19)
    two = m.parse_sc_tiers(
        {
            "tiers": [
                {"name": "vru", "weight": 3, "classes": ["person", "bicyclist", "motorcyclist"]},
                {
                    "name": "rest",
                    "weight": 1,
                    "classes": [n for n in NAMES if n not in ("person", "bicyclist", "motorcyclist")],
                },
            ]
        }
    )
    assert m.sc_miou(iou, two) == pytest.approx((3 * 0.6 + 0.9) / (3 * 3 + 16))
    assert m.sc_miou(iou[1:], two) == pytest.approx((3 * 0.6 + 0.9) / 25)  # the [19] form


def test_sc_tiers_validation(tmp_path):
    with pytest.raises(ValueError, match=r"classes \['traffic-sign'\] are in no tier"):
        m.parse_sc_tiers({"tiers": [{"name": "a", "weight": 1, "classes": NAMES[:-1]}]})
    with pytest.raises(ValueError, match="'car' is in tiers 'a' and 'b'"):
        m.parse_sc_tiers(
            {"tiers": [{"name": "a", "weight": 1, "classes": NAMES}, {"name": "b", "weight": 1, "classes": ["car"]}]}
        )
    with pytest.raises(ValueError, match="unknown class 'cars'"):
        m.parse_sc_tiers({"tiers": [{"name": "a", "weight": 1, "classes": ["cars"]}]})
    with pytest.raises(ValueError, match=">= 0"):
        m.parse_sc_tiers({"tiers": [{"name": "a", "weight": -1, "classes": NAMES}]})
    bad = tmp_path / "t.yaml"
    bad.write_text("tiers: [\n")
    with pytest.raises(ValueError, match="not valid YAML"):
        m.load_sc_tiers(bad)
    with pytest.raises(FileNotFoundError):
        m.load_sc_tiers(tmp_path / "missing.yaml")


# --- DW-IoU ---------------------------------------------------------------------------------------


def test_dw_iou_by_hand():
    assert m.dw_iou(0.5, 2.0, 1.0) == pytest.approx(0.75)  # 1 - 0.5^2
    assert m.dw_iou(0.2, 1.0) == pytest.approx(0.2)
    assert m.dw_iou(0.1, 10.0, 0.5) == pytest.approx(1 - 0.9**5)
    np.testing.assert_allclose(m.dw_iou([0.0, 1.0], 3.0), [0.0, 1.0])
    # DW-VRU-IoU is the mean of per-class DW-IoU, not DW of the mean
    assert m.dw_vru_iou([0.5, 0.0, 0.0], 2.0) == pytest.approx(0.25)
    assert m.dw_vru_iou([0.5, 0.0, 0.0], 2.0) != pytest.approx(m.dw_iou(0.5 / 3, 2.0))


def test_dw_iou_rejects_bad_input():
    with pytest.raises(ValueError, match="fraction"):
        m.dw_iou(22.0, 4.95)
    with pytest.raises(ValueError, match="rate_fps"):
        m.dw_iou(0.2, 0.0)
    with pytest.raises(ValueError, match="window_s"):
        m.dw_iou(0.2, 1.0, -1.0)
    with pytest.raises(ValueError, match="3 VRU IoUs"):
        m.dw_vru_iou([0.1, 0.2], 1.0)


def test_bool_labels_and_float_masks_are_rejected():
    with pytest.raises(FormatError, match="expected integer labels, got dtype bool"):
        m.SSCConfusion().add_raw(np.zeros(3, bool), np.zeros(3, np.uint16))
    with pytest.raises(FormatError, match="invalid.*got dtype float64"):
        m.SSCConfusion().add_raw(np.zeros(3, np.uint16), np.zeros(3, np.uint16), np.zeros(3))
