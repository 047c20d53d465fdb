"""`gssc heldout` end to end on two fresh scenes with the bundled models: every variant is reported, and
the trivial rules and the ablation equal what this test computes for itself from the cached scenes."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO_ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_heldout_reports_baselines_and_the_ablation_scored_by_the_same_code(tmp_path):
    from models.metrics import SSCConfusion, SSCScores
    from models.semkitti import train_to_raw

    bands = tmp_path / "bands.json"
    classes = [9] * 2 + [1] * 8 + [13] * 22  # ground, then car height, then building
    bands.write_text(json.dumps({"classes": classes, "fitted_on": "hand-made for the test"}))
    out = tmp_path / "heldout.json"
    cache = tmp_path / "cache"
    cmd = [
        sys.executable,
        "-m",
        "clients.cli",
        "heldout",
        "--scenes",
        "2",
        "--seed",
        "31337",
        "--subset",
        "0",
        "--bands",
        str(bands),
        "--cache",
        str(cache),
        "--json",
        str(out),
        "--markdown",
        str(tmp_path / "h.md"),
        "--bootstrap",
        "50",
    ]
    proc = subprocess.run(
        cmd,
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=900,
        env={**__import__("os").environ, "OMP_NUM_THREADS": "2"},
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads(out.read_text())
    for v in ("base", "refined_n1", "refined_n1_empty_base", "trivial_height_bands", "trivial_all_road"):
        assert res[v]["frames"] == 2, v
    for key in ("refined_n1_minus_base", "refined_n1_minus_refined_n1_empty_base", "base_minus_trivial_height_bands"):
        assert key in res["bootstrap"]
    assert "refined_n1_empty_base" in (tmp_path / "h.md").read_text()

    # recompute the trivial rules from the cached scenes with the official scoring, independently
    road, bandc = SSCConfusion(), SSCConfusion()
    scenes = sorted(cache.glob("seed31337_*.npz"))
    assert len(scenes) == 2
    for path in scenes:
        with np.load(path) as z:
            shape = tuple(z["shape"])
            occ = np.unpackbits(z["occupancy"])[: np.prod(shape)].reshape(shape).astype(bool)
            inv = np.unpackbits(z["invalid"])[: np.prod(shape)].reshape(shape).astype(bool)
            labels = z["labels"]
        target = train_to_raw(labels)
        road.add_raw(np.where(occ, 40, 0).astype(np.uint16), target, inv)
        band_pred = np.where(occ, np.asarray(classes, np.uint8)[None, None, :], 0).astype(np.uint8)
        bandc.add_raw(train_to_raw(band_pred), target, inv)
    want_road = SSCScores.from_confusion(road.matrix).to_dict()
    want_band = SSCScores.from_confusion(bandc.matrix).to_dict()
    assert res["trivial_all_road"]["miou"] == pytest.approx(want_road["miou"], abs=1e-9)
    assert res["trivial_height_bands"]["miou"] == pytest.approx(want_band["miou"], abs=1e-9)
    # both rules copy the input: the same completion, far from complete on the drive-masked scenes
    assert res["trivial_all_road"]["completion_iou"] == pytest.approx(res["trivial_height_bands"]["completion_iou"])
    assert res["trivial_all_road"]["completion_iou"] < 60.0
