"""The viewer page in headless Chromium against a real server: all panels render, and a screenshot
shows the SemanticKITTI palette (SPEC §3, RGB = the dataset's BGR reversed) at known pixels of a
known scene. Expected colours and pixel positions come from SPEC §3 and the orientation documented
in clients/render.py (row r <-> x = X-1-r//s, column c <-> y = Y-1-c//s), not from the page's code."""

from __future__ import annotations

import io
import shutil

import numpy as np
import pytest

from support_service import SMALL_GRID

pytestmark = pytest.mark.slow

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--no-first-run"]
SCALE = 8
# SPEC §3 colours (BGR in the dataset yaml) written here as RGB.
RGB = {"car": (100, 150, 245), "road": (255, 0, 255), "vegetation": (0, 175, 0), "person": (255, 30, 30),
       "building": (255, 200, 0), "empty": (0, 0, 0)}
PALETTE_RGB = {(0, 0, 0), (100, 150, 245), (100, 230, 245), (30, 60, 150), (80, 30, 180), (0, 0, 255),
               (255, 30, 30), (255, 40, 200), (150, 30, 90), (255, 0, 255), (255, 150, 255), (75, 0, 75),
               (175, 0, 75), (255, 200, 0), (255, 120, 50), (0, 175, 0), (135, 60, 0), (150, 240, 80),
               (255, 240, 150), (255, 0, 0)}


def known_scene(grid):
    """(packed sweep, base uint16 raw, ground truth uint16 raw) and the expected colour per panel
    at voxel columns (x, y)."""
    occ = np.zeros(grid, bool)
    base = np.zeros(grid, np.uint16)
    gt = np.zeros(grid, np.uint16)
    occ[5, 20, 3] = True
    base[5, 20, 0], base[5, 20, 3] = 40, 10          # road below a car: topmost is car
    occ[20, 8, 0:8] = True
    base[20, 8, 0:7], base[20, 8, 7] = 71, 70        # trunk below vegetation: topmost is vegetation
    gt[10, 10, 2], gt[10, 10, 5] = 30, 1             # person under an outlier (ignored by the evaluator)
    gt[25, 25, 0:4] = 50                             # building
    expected = {
        "sweep": {(5, 20): (102,) * 3, (20, 8): (153,) * 3, (0, 0): (0, 0, 0)},  # 64 + 191*z_top//15
        "base": {(5, 20): RGB["car"], (20, 8): RGB["vegetation"], (0, 0): RGB["empty"]},
        "ground_truth": {(10, 10): RGB["person"], (25, 25): RGB["building"], (5, 20): RGB["empty"]},
    }
    return np.packbits(occ.reshape(-1)).tobytes(), base.tobytes(), gt.tobytes(), expected


def _pixels(png: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))


@pytest.fixture(scope="module")
def small_service(start_service, tiny_repository_small_grid):
    return start_service(tiny_repository_small_grid, grid_shape=SMALL_GRID, warmup_runs=0)


def test_viewer_renders_all_panels_in_the_palette(small_service, tmp_path):
    playwright = pytest.importorskip("playwright.sync_api")
    if shutil.which(CHROMIUM) is None:
        pytest.fail(f"{CHROMIUM} is missing: `make browser` (apt-get install chromium) installs it")
    sweep, base, gt, expected = known_scene(SMALL_GRID)
    files = {}
    for name, data in (("sweep.bin", sweep), ("base.label", base), ("gt.label", gt)):
        files[name] = tmp_path / name
        files[name].write_bytes(data)
    X, Y, _ = SMALL_GRID
    with playwright.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 1400}, device_scale_factor=1)
            errors = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(f"{small_service.url}/viewer")
            page.wait_for_function("document.body.dataset.state !== 'idle'", timeout=30_000)
            assert page.evaluate("document.body.dataset.state") == "ready", page.inner_text("#status")
            page.fill("#scale", str(SCALE))
            page.set_input_files("#file-sweep", str(files["sweep.bin"]))
            page.set_input_files("#file-base", str(files["base.label"]))
            page.set_input_files("#file-gt", str(files["gt.label"]))
            page.click("#run")
            page.wait_for_function("['done', 'error'].includes(document.body.dataset.state)", timeout=60_000)
            assert page.evaluate("document.body.dataset.state") == "done", page.inner_text("#status")
            page.screenshot(path=str(tmp_path / "viewer.png"), full_page=True)
            shots = {}
            for panel in ("sweep", "base", "refined", "ground_truth"):
                canvas = page.locator(f"#panel-{panel}")
                assert canvas.get_attribute("data-drawn") == "1", f"panel {panel} was not drawn"
                shots[panel] = _pixels(canvas.screenshot())
                # the element box may start on a fractional CSS pixel: one extra row/column at most
                h, w = shots[panel].shape[:2]
                assert X * SCALE <= h <= X * SCALE + 1 and Y * SCALE <= w <= Y * SCALE + 1, (panel, h, w)
            voxels = page.locator("#voxels3d")
            assert int(voxels.get_attribute("data-points")) > 0
            view3d = _pixels(voxels.screenshot())
            renderer = voxels.get_attribute("data-renderer")
            assert not errors, errors
        finally:
            browser.close()
    for panel, points in expected.items():
        for (x, y), rgb in points.items():
            r, c = (X - 1 - x) * SCALE + SCALE // 2, (Y - 1 - y) * SCALE + SCALE // 2
            assert tuple(int(v) for v in shots[panel][r, c]) == rgb, (panel, (x, y), shots[panel][r, c], rgb)
    interior = shots["refined"][1:X * SCALE - 1, 1:Y * SCALE - 1]  # off the possible edge row/column
    refined_colours = {tuple(int(v) for v in px) for px in interior.reshape(-1, 3)}
    assert refined_colours <= PALETTE_RGB, refined_colours - PALETTE_RGB
    background = tuple(int(v) for v in view3d[0, 0])
    drawn = np.any(view3d != np.asarray(background), axis=-1).sum()
    assert renderer in ("webgl", "canvas2d") and drawn > 20, (renderer, drawn)


def test_viewer_offers_samples_from_a_dataset_root(monkeypatch, tmp_path, mini_root):
    """``GSSC_VIEWER_SAMPLES`` lists the sweeps of a SemanticKITTI root and serves their files
    (in-process: these routes need no model)."""
    from fastapi.testclient import TestClient

    from service.app import create_app
    from service.settings import ServiceSettings
    from support_refine import make_base_predictions, make_dataset

    keys = make_dataset(mini_root, tmp_path / "kitti", {"08": 2})
    make_base_predictions(tmp_path / "kitti", tmp_path / "base", keys[:1])
    (tmp_path / "kitti" / "sequences" / "08" / "voxels" / "000005.label").write_bytes(b"\0\0" * 2_097_152)
    monkeypatch.setenv("GSSC_VIEWER_SAMPLES", str(tmp_path / "kitti"))
    monkeypatch.setenv("GSSC_VIEWER_BASE_PREDICTIONS", str(tmp_path / "base"))
    http = TestClient(create_app(ServiceSettings()))
    listed = http.get("/viewer/samples").json()["samples"]
    assert listed == [{"key": "08/000000", "ground_truth": False, "base": True},
                      {"key": "08/000005", "ground_truth": True, "base": False}]
    sweep = http.get("/viewer/samples/08/000000/sweep")
    assert sweep.status_code == 200
    assert sweep.content == (mini_root / "sequences" / "08" / "voxels" / "000000.bin").read_bytes()
    assert http.get("/viewer/samples/08/000005/ground_truth").content == b"\0\0" * 2_097_152
    missing = http.get("/viewer/samples/08/000000/ground_truth")
    assert missing.status_code == 404 and "no ground_truth" in missing.json()["error"]
    assert http.get("/viewer/samples/08/000000/passwd").status_code == 404
    assert http.get("/viewer/samples/..%2F..%2Fetc/000000/sweep").status_code == 404
    palette = http.get("/viewer/palette").json()
    assert palette["colors_rgb"][1] == [100, 150, 245] and palette["raw_to_train"]["252"] == 1
    assert palette["raw_to_train"]["1"] == 255
