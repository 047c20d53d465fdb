"""The real-scan scoring (models.real_eval, `gssc realscans --split`) on a small sample built here: a street
of road and one wall, two scans, identity poses. Expected values come from counting the points by hand."""

from __future__ import annotations

import numpy as np
import pytest

from models import real_eval, realdata
from models.geometry import voxelize
from models.semkitti import RAW_TO_TRAIN, write_bits

ROAD, BUILDING = 40, 50


def _scan(rng, n_road=3000, n_wall=1000):
    road = np.stack([rng.uniform(4, 30, n_road), rng.uniform(-8, 8, n_road), np.full(n_road, -1.75)], 1)
    wall = np.stack([np.full(n_wall, 20.1), rng.uniform(-8, 8, n_wall), rng.uniform(-1.5, 2.0, n_wall)], 1)
    xyz = np.concatenate([road, wall]).astype(np.float32)
    points = np.concatenate([xyz, np.zeros((len(xyz), 1), np.float32)], 1)
    raw = np.concatenate([np.full(n_road, ROAD), np.full(n_wall, BUILDING)]).astype(np.uint32)
    # a few unlabelled points, on a kerb of their own: ignored at point level, empty in the target
    raw[:50] = 0
    xyz[:50, 1] = rng.uniform(10.5, 11.0, 50)
    points[:, :3] = xyz
    return points, raw


@pytest.fixture(scope="module")
def street(tmp_path_factory):
    root = tmp_path_factory.mktemp("sample")
    seq = root / "sequences" / "00"
    for d in ("velodyne", "labels", "voxels"):
        (seq / d).mkdir(parents=True)
    rng = np.random.default_rng(0)
    scans = {}
    for fid in ("000000", "000001"):
        points, raw = _scan(rng)
        points.tofile(seq / "velodyne" / f"{fid}.bin")
        raw.tofile(seq / "labels" / f"{fid}.label")
        scans[fid] = (points, raw)
    (seq / "poses.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n" * 2)
    (root / "velo_to_cam.tsv").write_text("00 " + " ".join("1 0 0 0 0 1 0 0 0 0 1 0".split()) + "\n")
    empty = np.zeros((256, 256, 32), bool)
    for kind in ("bin", "invalid", "occluded"):
        write_bits(seq / "voxels" / f"000000.{kind}", empty)
    return root, scans


def _oracle(points, raw):
    """The scan's own labels in its voxels (what a perfect base predicts on the surface)."""
    grid = np.zeros((256, 256, 32), np.uint8)
    train = RAW_TO_TRAIN[raw.astype(np.int64)]
    for cls in (9, 13):
        occ = voxelize(points[train == cls], version="v1.1")
        grid[occ] = cls
    return grid


def test_point_and_voxel_levels_on_a_hand_built_street(street):
    root, scans = street
    # each scan's oracle, keyed by its sweep: the predictor sees only the sweep
    by_sweep = {realdata.input_sweep(p, r).tobytes(): _oracle(p, r) for p, r in scans.values()}
    predictor = real_eval.Predictor(
        base=lambda occ: by_sweep[occ.tobytes()],
        pipeline=None,
        bands=None,
        variants=("base", "trivial_all_road"),
    )
    result = real_eval.evaluate_split(["00"], predictor, root=root, resamples=200, progress=False)
    pl = result["point_level"]
    assert pl["scans"] == ["00/000000", "00/000001"] and pl["sequences"] == 1
    assert pl["variants"]["base"]["miou"] == pytest.approx(100.0)
    # all road: every labelled point predicted road; by hand, road IoU = road points / all labelled points
    n_road = sum(int((r == ROAD).sum()) for _, r in scans.values())
    n_all = sum(int((r != 0).sum()) for _, r in scans.values())
    road = pl["variants"]["trivial_all_road"]
    assert road["per_class"]["road"] == pytest.approx(100.0 * n_road / n_all)
    assert road["per_class"]["building"] == pytest.approx(0.0)
    assert road["miou"] == pytest.approx(50.0 * n_road / n_all)
    assert road["accuracy"] == pytest.approx(100.0 * n_road / n_all)
    # intervals hold the estimate; the paired difference of a variant with itself is not asked for
    lo, hi = pl["bootstrap"]["intervals"]["trivial_all_road"]["miou"]
    assert lo <= road["miou"] <= hi
    # voxel level: frame 000000 only (the one with official files), its target from scans 0 and 1
    vl = result["voxel_level"]
    assert [f["key"] for f in vl["frames"]] == ["00/000000"] and vl["frames"][0]["scans"] == ["000000", "000001"]
    # the oracle of one scan against the target accumulated from two: the surface it saw is right, so
    # its precision is 100 % and the completion IoU is its recall
    base = vl["variants"]["base"]
    assert base["precision"] == pytest.approx(100.0, abs=1e-6)
    assert base["completion_iou"] == pytest.approx(base["recall"], abs=1e-6)
    assert 30.0 < base["recall"] < 100.0


def test_bootstrap_identical_units_give_a_point_interval():
    m = np.zeros((5, 20, 20), np.int64)
    m[:, 9, 9] = 10
    m[:, 13, 9] = 5
    m[:, 13, 13] = 10
    out = real_eval.bootstrap({"a": m, "b": m}, real_eval.point_scores, ("miou",), pairs=[("a", "b")], resamples=50)
    assert out["intervals"]["a"]["miou"][0] == pytest.approx(out["intervals"]["a"]["miou"][1])
    assert out["paired"]["a - b"]["miou"] == [0.0, 0.0]
    # one unit differing widens the interval
    m2 = m.copy()
    m2[0, 13, 9] = 50
    out = real_eval.bootstrap({"a": m2}, real_eval.point_scores, ("miou",), resamples=200)
    assert out["intervals"]["a"]["miou"][1] - out["intervals"]["a"]["miou"][0] > 1.0


def test_markdown_and_plot(street, tmp_path):
    root, scans = street
    predictor = real_eval.Predictor(
        base=lambda occ: np.where(occ, np.uint8(9), np.uint8(0)),
        pipeline=None,
        bands=None,
        variants=("base", "trivial_all_road"),
    )
    result = real_eval.evaluate_split(["00"], predictor, root=root, resamples=20, progress=False)
    md = real_eval.markdown(result)
    assert "2 scans, 1 sequence(s)" in md and "| base |" in md and "Voxel level" in md
    real_eval.plot_per_class(result, tmp_path / "per_class.png")
    assert (tmp_path / "per_class.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_realscans_split_refuses_unknown_variants(tmp_path):
    from clients.cli import main

    assert main(["realscans", "--split", "val", "--variants", "base,magic"]) == 2
    assert main(["realscans", "--split", "val", "--sample", str(tmp_path)]) == 2


def test_training_root_feeds_the_trainer(street, tmp_path):
    """`gssc real-targets` output: each scan's own sweep, its accumulated target where known and ignored
    elsewhere, read by the trainer's pool; a base trains on it (finite loss, resumable state)."""
    import math

    from models.training.config import TrainConfig
    from models.training.datasets import SourceSpec, SSCFrames
    from models.training.trainer import Trainer

    root, scans = street
    (seq,) = realdata.open_sequences(["00"], root)
    out = tmp_path / "real_train"
    assert realdata.write_training_root([seq], out, progress=False) == ["00/000000", "00/000001"]
    frames = SSCFrames(SourceSpec(root=str(out), sequences=["00"]))
    sample = frames.load(0)
    target = seq.build_target("000000", seq.scan_ids)
    assert np.array_equal(sample["occupancy"], realdata.input_sweep(*scans["000000"]))
    known = target.known & (target.labels != 255)
    assert np.array_equal(sample["labels"] == 255, ~known)
    assert np.array_equal(sample["labels"][known], target.labels[known])
    assert (sample["labels"] == 13).sum() > 0 and (sample["labels"] == 9).sum() > 0  # wall and road
    cfg = TrainConfig.from_dict(
        {
            "task": "base",
            "name": "test-real-base",
            "model": {"architecture": "lmscnet-ss", "config": {}},
            "data": {
                "sources": [{"root": str(out), "sequences": ["00"]}],
                "crop_xy": [32, 32],
                "crop_around_occupied": True,
            },
            "optim": {"steps": 2, "batch_size": 2, "micro_batch": 2, "lr": 1e-3},
            "output": {"dir": str(tmp_path / "run"), "log_every": 1, "checkpoint_every": 1},
        }
    )
    trainer = Trainer(cfg, show_progress=False)
    values = trainer.train_step()
    assert math.isfinite(values["loss"]) and values["loss"] > 0
    trainer.save_state()
    assert Trainer(cfg, show_progress=False).step == 1
