"""`gssc render`: BEV PNGs whose pixels carry the SemanticKITTI palette (docs/method.md, "Label map";
RGB = BGR reversed) at the positions of the documented orientation (row r <-> x = X-1-r//s,
column c <-> y = Y-1-c//s)."""

from __future__ import annotations

import numpy as np
from PIL import Image

from clients.cli import main
from models.semkitti import GRID_SHAPE, write_bits, write_labels

SCALE = 2


def _pixel(path, x, y):
    img = np.asarray(Image.open(path).convert("RGB"))
    assert img.shape == (GRID_SHAPE[0] * SCALE, GRID_SHAPE[1] * SCALE, 3)
    r, c = (GRID_SHAPE[0] - 1 - x) * SCALE, (GRID_SHAPE[1] - 1 - y) * SCALE
    return tuple(int(v) for v in img[r, c])


def test_render_writes_palette_bevs_in_the_documented_orientation(tmp_path):
    occ = np.zeros(GRID_SHAPE, bool)
    occ[0, 0, 31] = occ[200, 10, 0] = True
    base = np.zeros(GRID_SHAPE, np.uint16)
    base[10, 250, 0], base[10, 250, 5] = 40, 30  # road under a person: person on top
    refined = np.zeros(GRID_SHAPE, np.uint16)
    refined[255, 0, 2] = 81  # traffic-sign at the far right corner
    gt = np.zeros(GRID_SHAPE, np.uint16)
    gt[128, 128, 3], gt[128, 128, 9] = 252, 52  # moving-car under other-structure (ignored)
    write_bits(tmp_path / "sweep.bin", occ)
    for name, arr in (("base", base), ("refined", refined), ("gt", gt)):
        write_labels(tmp_path / f"{name}.label", arr)
    assert (
        main(
            [
                "render",
                "--out",
                str(tmp_path / "out"),
                "--scale",
                str(SCALE),
                "--sweep",
                str(tmp_path / "sweep.bin"),
                "--base",
                str(tmp_path / "base.label"),
                "--refined",
                str(tmp_path / "refined.label"),
                "--ground-truth",
                str(tmp_path / "gt.label"),
            ]
        )
        == 0
    )
    out = tmp_path / "out"
    assert _pixel(out / "sweep.png", 0, 0) == (255, 255, 255)  # top voxel z = 31: 64 + 191
    assert _pixel(out / "sweep.png", 200, 10) == (64, 64, 64)  # z = 0
    assert _pixel(out / "sweep.png", 1, 1) == (0, 0, 0)
    assert _pixel(out / "base.png", 10, 250) == (255, 30, 30)  # person, BGR 30,30,255
    assert _pixel(out / "refined.png", 255, 0) == (255, 0, 0)  # traffic-sign, BGR 0,0,255
    assert _pixel(out / "ground_truth.png", 128, 128) == (100, 150, 245)  # car, BGR 245,150,100
    panels = np.asarray(Image.open(out / "panels.png"))
    assert panels.shape[1] == 4 * GRID_SHAPE[1] * SCALE + 3 * 4


def test_render_refuses_train_id_files(tmp_path, capsys):
    (tmp_path / "base.label").write_bytes(np.zeros(GRID_SHAPE, np.uint8).tobytes())  # uint8: half the size
    assert main(["render", "--out", str(tmp_path / "out"), "--base", str(tmp_path / "base.label")]) == 2
    assert "truncated" in capsys.readouterr().err
