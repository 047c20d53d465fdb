"""The viewer page in headless Chromium against a real server: all panels render, and a screenshot
shows the SemanticKITTI palette (docs/method.md, "Label map", RGB = the dataset's BGR reversed) at known pixels of a
known scene. Expected colours and pixel positions come from docs/method.md, "Label map" and the orientation documented
in clients/render.py (row r <-> x = X-1-r//s, column c <-> y = Y-1-c//s), not from the page's code.

The demo scenes: the held-out synthetic scene and the real sweep ``real/08/000000`` of the real sample (its
accumulated target, the unknown region hatched, the scores the official evaluator gives, computed here from
the files and /v1/complete's answer, the scale bar and the sensor); a screenshot of the real scene
(GSSC_VIEWER_REAL_SCREENSHOT, e.g. docs/img/viewer_real_scene.png). Without ground truth the panel says so."""

from __future__ import annotations

import base64
import io
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from support_service import OCTET_STREAM, SMALL_GRID

pytestmark = pytest.mark.slow

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--no-first-run",
]
SCALE = 8
# docs/method.md, "Label map": colours (BGR in the dataset yaml) written here as RGB.
RGB = {
    "car": (100, 150, 245),
    "road": (255, 0, 255),
    "vegetation": (0, 175, 0),
    "person": (255, 30, 30),
    "building": (255, 200, 0),
    "empty": (0, 0, 0),
}
# the page's documented hatch of the unknown region (service/static/viewer.html: HATCH), not palette colours
HATCH_DARK, HATCH_LIGHT = (96, 96, 96), (150, 150, 150)
HATCH_RGB = {HATCH_DARK, HATCH_LIGHT}
SENSOR_RGB = (220, 0, 0)
PALETTE_RGB = {
    (0, 0, 0),
    (100, 150, 245),
    (100, 230, 245),
    (30, 60, 150),
    (80, 30, 180),
    (0, 0, 255),
    (255, 30, 30),
    (255, 40, 200),
    (150, 30, 90),
    (255, 0, 255),
    (255, 150, 255),
    (75, 0, 75),
    (175, 0, 75),
    (255, 200, 0),
    (255, 120, 50),
    (0, 175, 0),
    (135, 60, 0),
    (150, 240, 80),
    (255, 240, 150),
    (255, 0, 0),
}


def known_scene(grid):
    """(packed sweep, base uint16 raw, ground truth uint16 raw) and the expected colour per panel
    at voxel columns (x, y)."""
    occ = np.zeros(grid, bool)
    base = np.zeros(grid, np.uint16)
    gt = np.zeros(grid, np.uint16)
    occ[5, 20, 3] = True
    base[5, 20, 0], base[5, 20, 3] = 40, 10  # road below a car: topmost is car
    occ[20, 8, 0:8] = True
    base[20, 8, 0:7], base[20, 8, 7] = 71, 70  # trunk below vegetation: topmost is vegetation
    gt[10, 10, 2], gt[10, 10, 5] = 30, 1  # person under an outlier (ignored by the evaluator)
    gt[25, 25, 0:4] = 50  # building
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
    return start_service(
        tiny_repository_small_grid, grid_shape=SMALL_GRID, warmup_runs=0, env={"GSSC_VIEWER_DEMO": "0"}
    )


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
    interior = shots["refined"][1 : X * SCALE - 1, 1 : Y * SCALE - 1]  # off the possible edge row/column
    refined_colours = {tuple(int(v) for v in px) for px in interior.reshape(-1, 3)}
    assert refined_colours <= PALETTE_RGB, refined_colours - PALETTE_RGB
    background = tuple(int(v) for v in view3d[0, 0])
    drawn = np.any(view3d != np.asarray(background), axis=-1).sum()
    assert renderer in ("webgl", "canvas2d") and drawn > 20, (renderer, drawn)


def _launch(p):
    return p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)


def _canvas_rgb(page, element_id: str) -> np.ndarray:
    """The canvas's own bitmap (toDataURL: exact, unlike an element screenshot on a fractional box)."""
    url = page.evaluate(f"document.getElementById({element_id!r}).toDataURL('image/png')")
    return _pixels(base64.b64decode(url.split(",", 1)[1]))


def _screenshot_path(tmp_path, env: str = "GSSC_VIEWER_SCREENSHOT", name: str = "viewer_heldout.png") -> Path:
    value = os.environ.get(env, "").strip()
    if not value:
        return tmp_path / name
    path = Path(value)
    return path if path.is_absolute() else Path(__file__).resolve().parents[2] / path


DEMO_SCALE = 2
DEMO_TIMEOUT_MS = 420_000  # three scenes at ~6-8 s each on one core, slower while other jobs run
REAL_KEY = "real/08/000000"
REAL_TIMEOUT_MS = 600_000  # the synthetic scenes, then the real target (~15 s alone on one core)


@pytest.fixture(scope="module")
def demo_service(start_service, tmp_path_factory):
    """The bundled models with the demo scenes on, in a fresh cache root shared by this module's demo tests."""
    demo_dir = tmp_path_factory.mktemp("viewer_demo") / "demo"
    service = start_service(None, warmup_runs=0, env={"GSSC_VIEWER_DEMO": "1", "GSSC_VIEWER_DEMO_DIR": str(demo_dir)})
    return service, demo_dir


def expected_truth_image(truth: np.ndarray, invalid: np.ndarray, scale: int) -> tuple[np.ndarray, np.ndarray]:
    """(the ground-truth panel the page documents, the pixels of unknown columns). A column is unknown when
    none of its scored voxels (not invalid) holds a class and some voxel is invalid; there pixel (r, c) is
    the dark grey where ((r + c) >> 2) & 1 == 0, else the colour of the column's topmost class in the whole
    target (clients/render.py), or the light grey where it has none. Elsewhere clients/render.py's image of
    the scored voxels."""
    from clients.render import labels_bev_rgb, to_image_orientation

    def pixels(columns: np.ndarray) -> np.ndarray:
        return np.repeat(np.repeat(to_image_orientation(columns), scale, axis=0), scale, axis=1)

    scored = np.where(invalid, 255, truth).astype(np.uint8)
    classes = (truth > 0) & (truth != 255)
    unknown = pixels(~(classes & ~invalid).any(axis=-1) & invalid.any(axis=-1))
    known_image, full_image = labels_bev_rgb(scored, scale), labels_bev_rgb(truth, scale)
    r, c = np.indices(unknown.shape)
    dark = (((r + c) >> 2) & 1) == 0
    hatch = np.where(pixels(classes.any(axis=-1))[..., None], full_image, np.array(HATCH_LIGHT, np.uint8))
    hatch = np.where(dark[..., None], np.array(HATCH_DARK, np.uint8), hatch)
    return np.where(unknown[..., None], hatch, known_image), unknown


def assert_truth_panel(image: np.ndarray, truth: np.ndarray, invalid: np.ndarray, scale: int) -> float:
    """The ground-truth panel is :func:`expected_truth_image`; returns the share of unknown pixels."""
    expected, unknown = expected_truth_image(truth, invalid, scale)
    agree = np.all(image == expected, axis=-1)
    assert agree[~unknown].all(), f"ground truth panel: {agree[~unknown].mean():.4%} of the known pixels match"
    assert agree[unknown].all(), f"ground truth panel: {agree[unknown].mean():.4%} of the unknown pixels match"
    return float(unknown.mean())


def official_scores(prediction: np.ndarray, truth_raw: np.ndarray, invalid: np.ndarray) -> dict:
    """The official evaluator on raw ids and the .invalid mask, as ``gssc eval`` reads the files."""
    from models.metrics import SSCConfusion
    from models.semkitti import train_to_raw

    confusion = SSCConfusion()
    confusion.add_raw(train_to_raw(prediction), truth_raw, invalid)
    return confusion.compute().to_dict()


def complete_for(url: str, occupancy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """What /v1/complete answers for a sweep (the page asks the same: input=occupancy, steps 1, no TTA):
    (refined, base) uint8 train ids."""
    import httpx

    answer = httpx.post(
        f"{url}/v1/complete",
        content=np.packbits(occupancy.reshape(-1)).tobytes(),
        params={
            "input": "occupancy",
            "dtype": "packed",
            "outputs": "labels,base_labels",
            "encoding": "train",
            "steps": 1,
            "tta": "none",
        },
        timeout=600,
        headers=OCTET_STREAM,
    )
    assert answer.status_code == 200, answer.text
    assert answer.headers["X-GSSC-Outputs"].split(",")[0].startswith("labels:")
    n = occupancy.size
    refined = np.frombuffer(answer.content[:n], np.uint8).reshape(occupancy.shape)
    base = np.frombuffer(answer.content[n : 2 * n], np.uint8).reshape(occupancy.shape)
    return refined, base


def shown_scores(page, names) -> dict[str, float]:
    page.wait_for_function("document.getElementById('scores').dataset.state === 'shown'", timeout=60_000)
    return {name: float(page.inner_text(f"#scores [data-score='{name}']")) for name in names}


def assert_strip(page, panel: str, scale: int) -> None:
    """Under the panel: the sensor at x = 0, y = 25.6 m (docs/method.md: the grid spans y in [-25.6, 25.6) m
    from x = 0), i.e. continuous voxel column y = 128, image column (256 - 128) s on the bottom edge; and
    a 10 m bar = 50 voxels = 50 s pixels."""
    strip = _canvas_rgb(page, f"strip-{panel}")
    column = 128 * scale
    assert page.locator(f"#strip-{panel}").get_attribute("data-sensor-column") == str(column)
    assert tuple(int(v) for v in strip[10, column]) == SENSOR_RGB, strip[10, column]
    assert page.locator(f"#strip-{panel}").get_attribute("data-scale-m") == "10"
    assert page.locator(f"#strip-{panel}").get_attribute("data-scale-px") == str(50 * scale)
    assert (strip[16, 4 : 4 + 50 * scale] == 0).all(), "the 10 m bar is not black over its 50 voxels"


def test_viewer_opens_on_the_heldout_demo_scene(demo_service, tmp_path):
    """The bundled models with the demo scenes on (a fresh cache root): /viewer shows "preparing demo
    scenes…", polls, selects held-out scene 08/000000 of seed 9999 and completes it through
    POST /v1/complete; the sweep and ground-truth panels equal clients/render.py's images of the files
    the server generated, base and refined equal its images of what /v1/complete answers for that
    sweep, every panel holds non-background pixels, the unknown region (the scene's .invalid) is hatched,
    the scores are the official evaluator's, and a screenshot of the panels is saved
    (GSSC_VIEWER_SCREENSHOT, else tmp_path)."""
    playwright = pytest.importorskip("playwright.sync_api")
    if shutil.which(CHROMIUM) is None:
        pytest.fail(f"{CHROMIUM} is missing: `make browser` (apt-get install chromium) installs it")
    import httpx

    from clients.render import labels_bev_rgb, sweep_bev_rgb
    from models.semkitti import GRID_SHAPE, raw_to_train, read_bits, read_labels
    from models.synthesis.pairs import GENERATOR_VERSION

    service, demo_dir = demo_service
    assert not demo_dir.exists(), "the demo scenes must be generated lazily, not before the viewer asks"
    shot = _screenshot_path(tmp_path)
    shot.parent.mkdir(parents=True, exist_ok=True)
    X, Y, _ = GRID_SHAPE
    with playwright.sync_playwright() as p:
        browser = _launch(p)
        try:
            page = browser.new_page(viewport={"width": 2240, "height": 1500}, device_scale_factor=1)
            errors = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(f"{service.url}/viewer")
            page.wait_for_function("document.body.dataset.state !== 'idle'", timeout=60_000)
            assert page.evaluate("document.body.dataset.state") == "ready", page.inner_text("#status")
            page.fill("#scale", str(DEMO_SCALE))
            assert page.evaluate("document.body.dataset.samples") == "generating"
            assert "preparing demo scenes" in page.inner_text("#samples-note")
            page.wait_for_selector("#sample option[value='08/000000']", state="attached", timeout=DEMO_TIMEOUT_MS)
            page.select_option("#sample", "08/000000")
            page.wait_for_function(
                "document.body.dataset.state === 'error' || (document.body.dataset.state === 'done'"
                " && document.body.dataset.shown === '08/000000')",
                timeout=DEMO_TIMEOUT_MS,
            )
            assert page.evaluate("document.body.dataset.state") == "done", page.inner_text("#status")
            assert page.evaluate("document.getElementById('sample').value") == "08/000000"
            page.wait_for_function("document.body.dataset.samples === 'ready'", timeout=DEMO_TIMEOUT_MS)
            assert "held-out synthetic scenes" in page.inner_text("#samples-note")
            shots = {}
            for panel in ("sweep", "base", "refined", "ground_truth"):
                assert page.locator(f"#panel-{panel}").get_attribute("data-drawn") == "1", (
                    f"panel {panel} was not drawn"
                )
                shots[panel] = _canvas_rgb(page, f"panel-{panel}")
                assert_strip(page, panel, DEMO_SCALE)
            assert int(page.locator("#voxels3d").get_attribute("data-points")) > 0
            scores = shown_scores(page, ("base-miou", "refined-miou", "base-completion"))
            assert "no ground truth" not in page.inner_text("#figure-ground_truth")
            box = page.locator(".panels").bounding_box()
            legend = page.locator("#legend").bounding_box()
            bottom = legend["y"] + legend["height"]
            page.screenshot(
                path=str(shot),
                full_page=True,
                clip={
                    "x": 0,
                    "y": box["y"] - 4,
                    "width": max(box["x"] + box["width"], legend["x"] + legend["width"]) + 8,
                    "height": bottom - box["y"] + 8,
                },
            )
            assert not errors, errors
        finally:
            browser.close()

    # what the server generated: held-out scene 0 of seed 9999 under this generator version
    listed = httpx.get(f"{service.url}/viewer/samples", timeout=30)
    assert listed.json()["source"] == "demo" and str(demo_dir) not in listed.text
    assert [s["key"] for s in listed.json()["samples"]][:3] == ["08/000000", "08/000001", "08/000002"]
    marker = json.loads((demo_dir / "viewer_demo.json").read_text())
    assert marker["generator"] == GENERATOR_VERSION and marker["seed"] == 9999 and marker["scenes"] == 3
    voxels = demo_dir / "sequences" / "08" / "voxels"
    occupancy = read_bits(voxels / "000000.bin")
    truth_raw = read_labels(voxels / "000000.label")
    truth = raw_to_train(truth_raw)
    invalid = read_bits(voxels / "000000.invalid").astype(bool)
    refined, base = complete_for(service.url, occupancy)

    expected = {
        "sweep": sweep_bev_rgb(occupancy, DEMO_SCALE),
        "base": labels_bev_rgb(base, DEMO_SCALE),
        "refined": labels_bev_rgb(refined, DEMO_SCALE),
    }
    for panel, image in shots.items():
        assert image.shape == (X * DEMO_SCALE, Y * DEMO_SCALE, 3), (panel, image.shape)
        drawn = np.any(image != 0, axis=-1).mean()
        assert drawn > 0.02, f"panel {panel}: only {drawn:.2%} of its pixels are not background"
        colours = {tuple(int(v) for v in px) for px in np.unique(image.reshape(-1, 3), axis=0)}
        if panel != "sweep":
            assert colours <= PALETTE_RGB | HATCH_RGB, (panel, colours - PALETTE_RGB - HATCH_RGB)
        if panel == "ground_truth":
            assert_truth_panel(image, truth, invalid, DEMO_SCALE)
            continue
        agree = np.all(image == expected[panel], axis=-1).mean()
        assert agree == 1.0, f"panel {panel}: {agree:.4%} of its pixels match clients/render.py"
    for name, prediction in (("base", base), ("refined", refined)):
        official = official_scores(prediction, truth_raw, invalid)
        assert scores[f"{name}-miou"] == round(official["miou"], 1), (name, scores, official["miou"])
    assert scores["base-completion"] == round(official_scores(base, truth_raw, invalid)["completion_iou"], 1)
    assert shot.is_file() and shot.stat().st_size > 10_000
    screenshot = _pixels(shot.read_bytes())
    assert screenshot.shape[1] >= 4 * Y * DEMO_SCALE, screenshot.shape  # the four panels side by side


def test_viewer_shows_the_real_scene_its_unknown_region_and_its_scores(demo_service, tmp_path):
    """The real demo scene ``real/08/000000`` (frame 08/000000 of the real sample, held-out sequence 08):
    the sweep panel is clients/render.py's image of the frame's own v1.1 sweep (models.realdata), base and
    refined of /v1/complete's answer, the ground truth of the accumulated target outside its unknown region
    (at least the official .invalid and the top layer), the unknown columns hatched and named in the
    legend; the scores shown are the official evaluator's on the known region and PointConfusion's at the
    scan's labelled points; the scale bar and the sensor are drawn; a screenshot is saved
    (GSSC_VIEWER_REAL_SCREENSHOT, else tmp_path). Then an uploaded sweep without ground truth: the panel
    says "no ground truth", no scores, and the note describes the upload, not the demo scenes."""
    playwright = pytest.importorskip("playwright.sync_api")
    if shutil.which(CHROMIUM) is None:
        pytest.fail(f"{CHROMIUM} is missing: `make browser` (apt-get install chromium) installs it")
    from clients.render import labels_bev_rgb, sweep_bev_rgb
    from models.point_eval import PointConfusion
    from models.realdata import SAMPLE_ROOT, open_sequences, v10_to_v11
    from models.semkitti import GRID_SHAPE, raw_to_train, read_bits, read_labels

    if not (SAMPLE_ROOT / "velo_to_cam.tsv").is_file():
        raise RuntimeError(f"the real sample is missing at {SAMPLE_ROOT} (../shared beside the checkout)")
    service, demo_dir = demo_service
    shot = _screenshot_path(tmp_path, "GSSC_VIEWER_REAL_SCREENSHOT", "viewer_real_scene.png")
    shot.parent.mkdir(parents=True, exist_ok=True)
    X, Y, _ = GRID_SHAPE
    with playwright.sync_playwright() as p:
        browser = _launch(p)
        try:
            page = browser.new_page(viewport={"width": 2300, "height": 1500}, device_scale_factor=1)
            errors = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(f"{service.url}/viewer")
            page.fill("#scale", str(DEMO_SCALE))
            # on a finished root the page opens on the first demo scene at once: wait until it is shown
            page.wait_for_function(
                "!['idle', 'running'].includes(document.body.dataset.state)", timeout=DEMO_TIMEOUT_MS
            )
            assert page.evaluate("document.body.dataset.state") in ("ready", "done"), page.inner_text("#status")
            page.wait_for_selector(f"#sample option[value='{REAL_KEY}']", state="attached", timeout=REAL_TIMEOUT_MS)
            page.wait_for_function("document.body.dataset.state !== 'running'", timeout=DEMO_TIMEOUT_MS)
            page.select_option("#sample", REAL_KEY)
            page.wait_for_function(
                "document.body.dataset.state === 'error' || (document.body.dataset.state === 'done'"
                f" && document.body.dataset.shown === '{REAL_KEY}')",
                timeout=DEMO_TIMEOUT_MS,
            )
            assert page.evaluate("document.body.dataset.state") == "done", page.inner_text("#status")
            shots = {
                panel: _canvas_rgb(page, f"panel-{panel}") for panel in ("sweep", "base", "refined", "ground_truth")
            }
            for panel in shots:
                assert_strip(page, panel, DEMO_SCALE)
            scores = shown_scores(
                page,
                [
                    f"{v}-{k}"
                    for v in ("base", "refined")
                    for k in ("miou", "completion", "point-miou", "point-accuracy")
                ],
            )
            assert "unknown" in page.inner_text("#legend-unknown")
            note = page.inner_text("#samples-note")
            assert "real" in note and "08/000000" in note and "unknown" in note, note
            assert "known region" in page.inner_text("#scores")
            page.wait_for_function("document.body.dataset.samples === 'ready'", timeout=REAL_TIMEOUT_MS)
            top = page.locator("#samples-note").bounding_box()
            box = page.locator(".panels").bounding_box()
            table = page.locator("#scores").bounding_box()
            page.screenshot(
                path=str(shot),
                full_page=True,
                clip={
                    "x": 0,
                    "y": top["y"] - 4,
                    "width": box["x"] + box["width"] + 8,
                    "height": table["y"] + table["height"] - top["y"] + 8,
                },
            )

            # an uploaded sweep without ground truth: says so, no scores, the note is about the upload
            sweep_file = tmp_path / "uploaded_sweep.bin"
            sweep_file.write_bytes((demo_dir / "real" / "sequences" / "08" / "voxels" / "000000.bin").read_bytes())
            page.set_input_files("#file-sweep", str(sweep_file))
            page.click("#run")
            page.wait_for_function(
                "['done', 'error'].includes(document.body.dataset.state) && document.body.dataset.shown === 'upload'",
                timeout=DEMO_TIMEOUT_MS,
            )
            assert page.evaluate("document.body.dataset.state") == "done", page.inner_text("#status")
            assert page.locator("#nogt").is_visible() and "no ground truth" in page.inner_text("#figure-ground_truth")
            assert not page.locator("#panel-ground_truth").is_visible()
            assert "no ground truth" in page.inner_text("#scores")
            upload_note = page.inner_text("#samples-note")
            assert "uploaded sweep uploaded_sweep.bin" in upload_note, upload_note
            assert "demo" not in upload_note and "held-out" not in upload_note and "real" not in upload_note
            assert not errors, errors
        finally:
            browser.close()

    # what the page should have shown, from the sample itself and /v1/complete
    (seq,) = open_sequences(["08"], SAMPLE_ROOT)
    occupancy = seq.input_sweep("000000")
    voxels = demo_dir / "real" / "sequences" / "08" / "voxels"
    assert np.array_equal(read_bits(voxels / "000000.bin"), occupancy)
    invalid = read_bits(voxels / "000000.invalid").astype(bool)
    official_invalid = v10_to_v11(read_bits(SAMPLE_ROOT / "sequences" / "08" / "voxels" / "000000.invalid"), fill=1)
    assert not (official_invalid.astype(bool) & ~invalid).any(), "a voxel of the official .invalid is scored"
    assert invalid[:, :, -1].all() and 0.05 < invalid.mean() < 0.95, invalid.mean()
    truth_raw = read_labels(voxels / "000000.label")
    truth = raw_to_train(truth_raw)
    refined, base = complete_for(service.url, occupancy)
    for panel, expected in (
        ("sweep", sweep_bev_rgb(occupancy, DEMO_SCALE)),
        ("base", labels_bev_rgb(base, DEMO_SCALE)),
        ("refined", labels_bev_rgb(refined, DEMO_SCALE)),
    ):
        assert shots[panel].shape == (X * DEMO_SCALE, Y * DEMO_SCALE, 3), (panel, shots[panel].shape)
        agree = np.all(shots[panel] == expected, axis=-1).mean()
        assert agree == 1.0, f"panel {panel}: {agree:.4%} of its pixels match clients/render.py"
    unknown_share = assert_truth_panel(shots["ground_truth"], truth, invalid, DEMO_SCALE)
    assert unknown_share > 0.05, f"only {unknown_share:.2%} of the ground-truth panel is unknown"
    points, semantic = seq.scan("000000")
    for name, prediction in (("base", base), ("refined", refined)):
        official = official_scores(prediction, truth_raw, invalid)
        assert scores[f"{name}-miou"] == round(official["miou"], 1), (name, scores, official)
        assert scores[f"{name}-completion"] == round(official["completion_iou"], 1), (name, scores, official)
        at_points = PointConfusion()
        at_points.add(prediction, points, semantic, "v1.1")
        expected = at_points.scores()
        assert scores[f"{name}-point-miou"] == round(expected["miou"], 1), (name, scores, expected["miou"])
        assert scores[f"{name}-point-accuracy"] == round(expected["accuracy"], 1), (name, scores)
    assert shot.is_file() and shot.stat().st_size > 10_000
    assert _pixels(shot.read_bytes()).shape[1] >= 4 * Y * DEMO_SCALE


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
    http = TestClient(create_app(ServiceSettings()), base_url="http://localhost")
    listed = http.get("/viewer/samples").json()["samples"]
    assert listed == [
        {"key": "08/000000", "ground_truth": False, "base": True, "invalid": False, "points": False},
        {"key": "08/000005", "ground_truth": True, "base": False, "invalid": False, "points": False},
    ]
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


VIEWER_TOKEN = "viewer-page-token"


@pytest.fixture(scope="module")
def token_service(start_service, tiny_repository_small_grid):
    return start_service(tiny_repository_small_grid, grid_shape=SMALL_GRID, warmup_runs=0, api_token=VIEWER_TOKEN)


def test_viewer_and_docs_with_a_token_in_the_browser(token_service, tmp_path):
    """With ``api_token`` set: ``/viewer`` without it is the 401 JSON error; ``/viewer?token=`` opens the
    page, which drops the token from the address bar and sends it on its own requests (the panels
    render); ``/docs?token=`` renders Swagger UI from the service's own assets, every request the
    page makes going to the service itself (no CDN)."""
    playwright = pytest.importorskip("playwright.sync_api")
    if shutil.which(CHROMIUM) is None:
        pytest.fail(f"{CHROMIUM} is missing: `make browser` (apt-get install chromium) installs it")
    sweep, _, _, _ = known_scene(SMALL_GRID)
    (tmp_path / "sweep.bin").write_bytes(sweep)
    url = token_service.url
    with playwright.sync_playwright() as p:
        browser = _launch(p)
        try:
            page = browser.new_page()
            answer = page.goto(f"{url}/viewer")
            assert answer.status == 401
            assert json.loads(page.inner_text("body"))["error"] == (
                "missing bearer token: send 'Authorization: Bearer <token>', or open /viewer?token=<token> in a browser"
            )
            page = browser.new_page()
            errors, requests = [], []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.on("request", lambda r: requests.append(r.url))
            assert page.goto(f"{url}/viewer?token={VIEWER_TOKEN}").status == 200
            page.wait_for_function("document.body.dataset.state !== 'idle'", timeout=30_000)
            assert page.evaluate("document.body.dataset.state") == "ready", page.inner_text("#status")
            assert page.url == f"{url}/viewer" and page.input_value("#token") == VIEWER_TOKEN
            page.set_input_files("#file-sweep", str(tmp_path / "sweep.bin"))
            page.click("#run")
            page.wait_for_function("['done', 'error'].includes(document.body.dataset.state)", timeout=60_000)
            assert page.evaluate("document.body.dataset.state") == "done", page.inner_text("#status")
            assert page.locator("#panel-refined").get_attribute("data-drawn") == "1"
            assert not errors, errors
            assert all(r.startswith(url + "/") for r in requests), requests

            docs = browser.new_page()
            requests.clear()
            docs.on("request", lambda r: requests.append(r.url))
            assert docs.goto(f"{url}/docs?token={VIEWER_TOKEN}").status == 200
            docs.wait_for_selector(".swagger-ui .info .title", timeout=60_000)
            assert "gssc-serve" in docs.inner_text(".swagger-ui .info .title")
            docs.wait_for_selector(".opblock-summary-path[data-path='/v1/complete']", timeout=30_000)
            assert f"{url}/openapi.json" in requests and f"{url}/docs/assets/swagger-ui-bundle.js" in requests
            assert all(r.startswith(url + "/") or r.startswith("data:") for r in requests), requests
        finally:
            browser.close()
