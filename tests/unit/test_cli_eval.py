"""`gssc eval` end to end on a tiny hand-made dataset, and `gssc dwiou` against Table VIII
(docs/method.md, "Metrics (DW-IoU)")."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from clients.cli import main
from models import semkitti as sk

REPO = Path(__file__).resolve().parents[2]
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


def _write_frame(root: Path, seq: str, fid: str, target, invalid, pred=None, pred_root: Path | None = None):
    vox = root / "sequences" / seq / "voxels"
    vox.mkdir(parents=True, exist_ok=True)
    sk.write_labels(vox / f"{fid}.label", target)
    sk.write_bits(vox / f"{fid}.invalid", invalid)
    sk.write_bits(vox / f"{fid}.bin", target > 0)
    if pred is not None:
        pdir = (pred_root or root) / "sequences" / seq / "predictions"
        pdir.mkdir(parents=True, exist_ok=True)
        sk.write_labels(pdir / f"{fid}.label", pred)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """Two frames of seq 08 with hand-made labels; the expected scores are counted by hand:

    frame 000000: road (raw 40) 100 voxels, all predicted right; a moving car (raw 252) of 8 voxels,
    4 predicted car and 4 predicted empty; 4 empty voxels predicted car; 5 outlier (raw 1) voxels
    predicted road (not scored: the target says ignore); the plane x = 255 is invalid and holds
    6 car predictions and 1 road target predicted empty (not scored).
    frame 000005: a person (raw 30) of 2 voxels, 1 predicted person, 1 predicted empty.

    -> car TP 4 FP 4 FN 4 (IoU 1/3), road 1, person 1/2, mIoU = (1/3 + 1 + 1/2) / 19;
    completion: hit 105, predicted occupied 109, occupied 110, union 114."""
    root = tmp_path_factory.mktemp("tiny")
    data, preds = root / "dataset", root / "preds"
    t = np.zeros(sk.GRID_SHAPE, np.uint16)
    p = np.zeros(sk.GRID_SHAPE, np.uint16)
    inv = np.zeros(sk.GRID_SHAPE, bool)
    t[0:10, 0:10, 0] = 40
    p[0:10, 0:10, 0] = 40
    t[20:22, 20:22, 1:3] = 252
    p[20:22, 20:22, 1] = 10
    p[40, 40, 0:4] = 10
    t[30, 30, 0:5] = 1
    p[30, 30, 0:5] = 40
    inv[255] = True
    p[255, 0:6, 0] = 10
    t[255, 10, 0] = 40
    _write_frame(data, "08", "000000", t, inv, p, preds)
    t = np.zeros(sk.GRID_SHAPE, np.uint16)
    p = np.zeros(sk.GRID_SHAPE, np.uint16)
    t[5, 5, 5:7] = 30
    p[5, 5, 5] = 30
    _write_frame(data, "08", "000005", t, np.zeros(sk.GRID_SHAPE, bool), p, preds)
    return data, preds


EXPECTED_IOU = {"car": 1 / 3, "person": 0.5, "road": 1.0}
EXPECTED_LINES = (
    ["", "  ========================== RESULTS ==========================  ", "Validation set:", "IoU avg 0.096"]
    + [f"IoU class {i} [{n}] = {EXPECTED_IOU.get(n, 0.0):.3f}" for i, n in enumerate(NAMES, start=1)]
    + ["Precision =\t96.33", "Recall =\t95.45", "IoU Cmpltn =\t92.11", "mIoU SSC =\t9.65"]
)


def test_eval_prints_official_lines_writes_scores_and_json(tiny, tmp_path):
    data, preds = tiny
    out = tmp_path / "out"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "clients.cli",
            "eval",
            "--dataset",
            str(data),
            "--predictions",
            str(preds),
            "--output",
            str(out),
            "--json",
            str(tmp_path / "r.json"),
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.splitlines() == EXPECTED_LINES
    assert "scoring" in proc.stderr and "2/2" in proc.stderr  # the tqdm bar
    scores = yaml.safe_load((out / "scores.txt").read_text())
    assert set(scores) == {"iou_completion", "iou_mean"} | {f"iou_{n}" for n in NAMES}
    assert scores["iou_completion"] == pytest.approx(105 / 114)
    assert scores["iou_mean"] == pytest.approx((1 / 3 + 1 + 0.5) / 19)
    assert scores["iou_car"] == pytest.approx(1 / 3) and scores["iou_pole"] == 0.0
    report = json.loads((tmp_path / "r.json").read_text())
    assert set(report) == {"miou", "completion_iou", "precision", "recall", "per_class", "vru_iou", "sc_miou", "frames"}
    assert report["frames"] == 2
    assert report["miou"] == pytest.approx(100 * (1 / 3 + 1 + 0.5) / 19)
    assert report["precision"] == pytest.approx(100 * 105 / 109)
    assert report["recall"] == pytest.approx(100 * 105 / 110)
    assert report["completion_iou"] == pytest.approx(100 * 105 / 114)
    assert report["per_class"] == pytest.approx({n: 100 * EXPECTED_IOU.get(n, 0.0) for n in NAMES})
    assert report["vru_iou"] == pytest.approx(100 * 0.5 / 3)
    # SC-mIoU with the shipped tiers: sum of weight x IoU over the config's classes, by hand
    tiers = yaml.safe_load((REPO / "models" / "configs" / "sc_tiers.yaml").read_text())["tiers"]
    weight = {c: t["weight"] for t in tiers for c in t["classes"]}
    expected_sc = sum(weight[n] * EXPECTED_IOU.get(n, 0.0) for n in NAMES) / sum(weight.values())
    assert report["sc_miou"] == pytest.approx(100 * expected_sc)


def test_eval_user_tiers_and_sequences(tiny, tmp_path, capsys):
    data, preds = tiny
    tiers = tmp_path / "tiers.yaml"
    tiers.write_text(yaml.safe_dump({"tiers": [{"name": "all", "weight": 2.5, "classes": NAMES}]}))
    rc = main(
        [
            "eval",
            "-d",
            str(data),
            "-p",
            str(preds),
            "--sequences",
            "8",
            "--output",
            str(tmp_path),
            "--json",
            str(tmp_path / "r.json"),
            "--sc-tiers",
            str(tiers),
            "--no-progress",
        ]
    )
    assert rc == 0
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["sc_miou"] == pytest.approx(report["miou"])  # uniform weights
    assert capsys.readouterr().out.splitlines() == EXPECTED_LINES


def _copy_dataset(src: Path, dst: Path, frames: int) -> Path:
    vox = dst / "sequences" / "08" / "voxels"
    vox.mkdir(parents=True)
    for f in sorted((src / "sequences" / "08" / "voxels").iterdir()):
        (vox / f.name).write_bytes(f.read_bytes())
    for k in range(2, frames):  # more frames: copies of frame 000005
        for ext in (".label", ".invalid", ".bin"):
            (vox / f"{5 * k:06d}{ext}").write_bytes((vox / f"000005{ext}").read_bytes())
    return dst


def test_missing_predictions_are_all_listed_before_scoring(tiny, tmp_path, capsys):
    data = _copy_dataset(tiny[0], tmp_path / "data", frames=4)
    preds = tmp_path / "preds" / "sequences" / "08" / "predictions"
    preds.mkdir(parents=True)
    (preds / "000005.label").write_bytes((tiny[1] / "sequences/08/predictions/000005.label").read_bytes())
    out = tmp_path / "out"
    rc = main(["eval", "-d", str(data), "-p", str(tmp_path / "preds"), "--output", str(out)])
    err = capsys.readouterr()
    assert rc == 2 and err.out == ""
    assert "3 missing prediction files" in err.err
    for fid in ("000000", "000010", "000015"):
        assert f"sequences/08/predictions/{fid}.label" in err.err
    assert "scoring" not in err.err  # failed before the progress bar started
    assert not (out / "scores.txt").exists()


def test_lmscnet_misspelled_folder_hint(tiny, tmp_path, capsys):
    wrong = tmp_path / "preds" / "sequences" / "08" / "predicitons"
    wrong.mkdir(parents=True)
    assert main(["eval", "-d", str(tiny[0]), "-p", str(tmp_path / "preds"), "--output", str(tmp_path)]) == 2
    assert "rename it to 'predictions/'" in capsys.readouterr().err


def test_wrong_size_and_train_id_predictions_fail_clearly(tiny, tmp_path, capsys):
    preds = tmp_path / "preds" / "sequences" / "08" / "predictions"
    preds.mkdir(parents=True)
    (preds / "000000.label").write_bytes(b"\0" * 100)
    (preds / "000005.label").write_bytes(b"\0" * 100)
    assert main(["eval", "-d", str(tiny[0]), "-p", str(tmp_path / "preds"), "--output", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "2 prediction files do not hold 4194304 bytes" in err and "000005.label: 100 bytes" in err
    train = np.zeros(sk.GRID_SHAPE, np.uint16)
    train[0:10, 0:10, 0] = 9  # road written as its train id
    for fid in ("000000", "000005"):
        sk.write_labels(preds / f"{fid}.label", train)
    assert (
        main(["eval", "-d", str(tiny[0]), "-p", str(tmp_path / "preds"), "--output", str(tmp_path), "--no-progress"])
        == 2
    )
    err = capsys.readouterr().err
    assert "000000.label" in err and "TRAIN ids" in err and "train_to_raw" in err
    assert not (tmp_path / "scores.txt").exists()


def test_ground_truth_ids_beyond_the_official_table_fail_naming_the_file_and_ids(tiny, tmp_path, capsys):
    """Raw ids >= 359 in a ground-truth .label crash evaluate_completion.py (its 359-entry lookup
    table); `gssc eval` refuses them naming the file and the ids instead of ignoring those voxels."""
    data = _copy_dataset(tiny[0], tmp_path / "data", frames=2)
    label = data / "sequences" / "08" / "voxels" / "000005.label"
    target = sk.read_labels(label).reshape(sk.GRID_SHAPE)
    target[7, 7, 0] = 359
    target[8, 8, 0:2] = 4000
    sk.write_labels(label, target)
    rc = main(["eval", "-d", str(data), "-p", str(tiny[1]), "--output", str(tmp_path / "out"), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2
    line = next(ln for ln in err.splitlines() if "ground-truth raw ids" in ln)
    assert str(label) in line and "found 359, 4000" in line and "0..358" in line
    assert not (tmp_path / "out" / "scores.txt").exists()
    target[7, 7, 0], target[8, 8, 0:2] = 358, 0  # the largest id the table holds is accepted
    sk.write_labels(label, target)
    assert main(["eval", "-d", str(data), "-p", str(tiny[1]), "--output", str(tmp_path / "out"), "--no-progress"]) == 0


def test_split_without_ground_truth_fails_clearly(tiny, tmp_path, capsys):
    assert main(["eval", "-d", str(tiny[0]), "--split", "test", "--output", str(tmp_path)]) == 2
    assert "11 missing sequence voxel directories" in capsys.readouterr().err
    assert main(["eval", "-d", str(tiny[0]), "--sequences", "09", "--output", str(tmp_path)]) == 2


# --- gssc dwiou -----------------------------------------------------------------------------------

# Table VIII (docs/method.md, "Metrics (DW-IoU)"): (person, bicyclist, motorcyclist IoU %), FPS,
# DW-VRU-IoU at 0.5 / 1 / 2 / 2.5 s
TABLE_VIII = [
    ((22.0, 18.0, 4.1), 4.95, (31.5, 50.7, 70.4, 75.7)),
    ((23.2, 23.3, 12.4), 3.23, (29.6, 49.9, 73.7, 80.6)),
    ((23.2, 23.3, 12.4), 1.58, (15.9, 29.0, 49.1, 56.8)),
    ((23.2, 23.3, 12.4), 0.78, (8.2, 15.7, 28.8, 34.5)),
    ((23.2, 23.3, 12.4), 0.09, (1.0, 2.0, 3.9, 4.9)),
]


@pytest.mark.parametrize("ious,fps,published", TABLE_VIII)
def test_dwiou_reproduces_table_viii(ious, fps, published, capsys):
    rc = main(["dwiou", "--iou", *map(str, ious), "--rate", str(fps), "--json"])
    assert rc == 0
    report = json.loads(capsys.readouterr().out)
    assert [row["window_s"] for row in report["windows"]] == [0.5, 1.0, 2.0, 2.5]
    for row, value in zip(report["windows"], published):
        assert abs(row["dw_vru_iou"] - value) <= 0.15, (fps, row["window_s"], row["dw_vru_iou"], value)


def test_dwiou_table_and_errors(capsys):
    assert main(["dwiou", "--iou", "50", "0", "0", "--rate", "2", "--windows", "1"]) == 0
    out = capsys.readouterr().out
    assert "DW-VRU-IoU" in out and out.splitlines()[-1].split() == ["1", "75.0", "0.0", "0.0", "25.0"]
    assert main(["dwiou", "--iou", "0.2", "150", "0", "--rate", "2"]) == 2
    assert "percent in [0, 100]" in capsys.readouterr().err
    assert main(["dwiou", "--iou", "20", "20", "20", "--rate", "0"]) == 2
    assert "rate_fps" in capsys.readouterr().err


def test_dataset_without_voxel_labels_fails_clearly(mini_root, tmp_path, capsys):
    # the real mini dataset ships .bin/.invalid/.occluded but no voxel .label files
    assert main(["eval", "-d", str(mini_root), "--output", str(tmp_path)]) == 2
    assert "no ground-truth voxel labels" in capsys.readouterr().err
