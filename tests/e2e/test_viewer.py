"""The viewer page in headless Chromium against a real server: all panels render, and a screenshot
shows the SemanticKITTI palette (docs/method.md, "Label map", RGB = the dataset's BGR reversed) at known pixels of a
known scene. Expected colours and pixel positions come from docs/method.md, "Label map" and the orientation documented
in clients/render.py (row r <-> x = X-1-r//s, column c <-> y = Y-1-c//s), not from the page's code."""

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


def _screenshot_path(tmp_path) -> Path:
    value = os.environ.get("GSSC_VIEWER_SCREENSHOT", "").strip()
    if not value:
        return tmp_path / "viewer_heldout.png"
    path = Path(value)
    return path if path.is_absolute() else Path(__file__).resolve().parents[2] / path


DEMO_SCALE = 2
DEMO_TIMEOUT_MS = 420_000  # three scenes at ~6-8 s each on one core, slower while other jobs run


def test_viewer_opens_on_the_heldout_demo_scene(start_service, tmp_path):
    """The bundled models with the demo scenes on (a fresh cache root): /viewer shows "preparing demo
    scenes…", polls, selects held-out scene 08/000000 of seed 9999 and completes it through
    POST /v1/complete; the sweep and ground-truth panels equal clients/render.py's images of the files
    the server generated, base and refined equal its images of what /v1/complete answers for that
    sweep, every panel holds non-background pixels, and a screenshot of the panels is saved
    (GSSC_VIEWER_SCREENSHOT, else tmp_path)."""
    playwright = pytest.importorskip("playwright.sync_api")
    if shutil.which(CHROMIUM) is None:
        pytest.fail(f"{CHROMIUM} is missing: `make browser` (apt-get install chromium) installs it")
    import httpx

    from clients.render import labels_bev_rgb, sweep_bev_rgb
    from models.semkitti import GRID_SHAPE, raw_to_train, read_bits, read_labels
    from models.synthesis.pairs import GENERATOR_VERSION

    demo_dir = tmp_path / "demo"
    service = start_service(None, warmup_runs=0, env={"GSSC_VIEWER_DEMO": "1", "GSSC_VIEWER_DEMO_DIR": str(demo_dir)})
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
            assert int(page.locator("#voxels3d").get_attribute("data-points")) > 0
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
    assert listed.json()["source"] == "demo" and str(tmp_path) not in listed.text
    assert [s["key"] for s in listed.json()["samples"]] == ["08/000000", "08/000001", "08/000002"]
    marker = json.loads((demo_dir / "viewer_demo.json").read_text())
    assert marker["generator"] == GENERATOR_VERSION and marker["seed"] == 9999 and marker["scenes"] == 3
    voxels = demo_dir / "sequences" / "08" / "voxels"
    occupancy = read_bits(voxels / "000000.bin")
    truth = raw_to_train(read_labels(voxels / "000000.label"))
    # what /v1/complete answers for that sweep (the page asked the same: input=occupancy, steps 1, no TTA)
    answer = httpx.post(
        f"{service.url}/v1/complete",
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
    n = occupancy.size
    refined = np.frombuffer(answer.content[:n], np.uint8).reshape(GRID_SHAPE)
    base = np.frombuffer(answer.content[n : 2 * n], np.uint8).reshape(GRID_SHAPE)
    assert answer.headers["X-GSSC-Outputs"].split(",")[0].startswith("labels:")

    expected = {
        "sweep": sweep_bev_rgb(occupancy, DEMO_SCALE),
        "ground_truth": labels_bev_rgb(truth, DEMO_SCALE),
        "base": labels_bev_rgb(base, DEMO_SCALE),
        "refined": labels_bev_rgb(refined, DEMO_SCALE),
    }
    for panel, image in shots.items():
        assert image.shape == (X * DEMO_SCALE, Y * DEMO_SCALE, 3), (panel, image.shape)
        drawn = np.any(image != 0, axis=-1).mean()
        assert drawn > 0.02, f"panel {panel}: only {drawn:.2%} of its pixels are not background"
        colours = {tuple(int(v) for v in px) for px in np.unique(image.reshape(-1, 3), axis=0)}
        if panel != "sweep":
            assert colours <= PALETTE_RGB, (panel, colours - PALETTE_RGB)
        agree = np.all(image == expected[panel], axis=-1).mean()
        assert agree == 1.0, f"panel {panel}: {agree:.4%} of its pixels match clients/render.py"
    assert shot.is_file() and shot.stat().st_size > 10_000
    screenshot = _pixels(shot.read_bytes())
    assert screenshot.shape[1] >= 4 * Y * DEMO_SCALE, screenshot.shape  # the four panels side by side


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
        {"key": "08/000000", "ground_truth": False, "base": True},
        {"key": "08/000005", "ground_truth": True, "base": False},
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
