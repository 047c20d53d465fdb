"""The viewer's demo scenes (service/demo_scenes.py, /viewer/samples without GSSC_VIEWER_SAMPLES):
the cache root is named by the generator version, a finished root is reused without generating
again, concurrent first requests generate once, the marker comes only after every scene, and no
response carries a filesystem path. ``generate_pair`` is replaced by a cheap stub that returns a
small but valid pair (the real one takes seconds per scene; the browser test uses it).

The real scene (service/demo_real.py): listed after the synthetic ones when the real sample is there,
its known region served as ``.invalid``, absent (logged, never an error) without the sample or when
building it fails. ``load_real_scene`` is replaced by a stub (the real target takes ~15 s; the browser
test builds it from the sample). ``POST /viewer/score`` against IoUs worked out by hand."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import models.synthesis
import models.synthesis.pairs
from models.semkitti import GRID_SHAPE, read_bits
from models.synthesis.pairs import GENERATOR_VERSION, ScenePair
from service import demo_real, demo_scenes
from service.demo_scenes import DEMO_MARKER, DEMO_SEED, ERROR, GENERATING, READY, DemoScenes

KEYS = ["08/000000", "08/000001", "08/000002"]


def tiny_pair(seed: int, index: int) -> ScenePair:
    """A valid pair at the full grid: a road slab, a car column whose height says the index."""
    labels = np.zeros(GRID_SHAPE, np.uint8)
    labels[:, :, 0] = 9  # road
    labels[100, 120, 1 : 2 + index] = 1  # car
    occupancy = labels > 0
    points = np.array([[1.0, 2.0, -1.5, 0.0], [3.0, 0.5, -1.6, 0.0]], np.float32)
    return ScenePair(
        labels=labels,
        occupancy=occupancy,
        invalid=np.zeros(GRID_SHAPE, bool),
        occluded=np.zeros(GRID_SHAPE, bool),
        points=points,
        point_labels=np.array([9, 1], np.uint8),
        seed=seed,
        index=index,
    )


class Stub:
    """Counts calls; optionally waits for ``release`` or fails at ``fail_at``."""

    def __init__(self, delay_s: float = 0.0, release: threading.Event | None = None, fail_at: int | None = None):
        self.calls: list[tuple[int, int]] = []
        self.lock = threading.Lock()
        self.delay_s, self.release, self.fail_at = delay_s, release, fail_at

    def __call__(self, seed, index=0, **kwargs):
        with self.lock:
            self.calls.append((int(seed), int(index)))
        if self.release is not None:
            assert self.release.wait(30), "the test never released the generator"
        if self.delay_s:
            time.sleep(self.delay_s)
        if self.fail_at is not None and index == self.fail_at:
            raise RuntimeError(f"stub failure at scene {index}")
        return tiny_pair(seed, index)


@pytest.fixture(autouse=True)
def clean_env(monkeypatch, tmp_path):
    for name in ("GSSC_VIEWER_SAMPLES", "GSSC_VIEWER_BASE_PREDICTIONS", "GSSC_VIEWER_DEMO"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("GSSC_VIEWER_DEMO_DIR", str(tmp_path / "demo"))
    # no real sample unless a test makes one (tests of the synthetic scenes never build the real one)
    monkeypatch.setenv("GSSC_VIEWER_REAL_SAMPLE", str(tmp_path / "no_real_sample"))
    demo_scenes.reset_registry()
    yield
    demo_scenes.reset_registry()


@pytest.fixture
def stub(monkeypatch) -> Stub:
    s = Stub()
    monkeypatch.setattr(models.synthesis, "generate_pair", s)
    return s


def _wait_ready(scenes: DemoScenes) -> None:
    scenes.join(30)
    assert scenes.status() == READY, scenes.error


def test_the_cache_root_is_named_by_the_generator_version(monkeypatch, tmp_path):
    monkeypatch.delenv("GSSC_VIEWER_DEMO_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert demo_scenes.demo_root() == tmp_path / "xdg" / "gssc" / "viewer_demo" / GENERATOR_VERSION
    monkeypatch.setattr(models.synthesis.pairs, "GENERATOR_VERSION", "street-v9")
    assert demo_scenes.demo_root() == tmp_path / "xdg" / "gssc" / "viewer_demo" / "street-v9"
    monkeypatch.setattr(models.synthesis.pairs, "GENERATOR_VERSION", "../a/b")
    root = demo_scenes.demo_root()
    assert root.parent == tmp_path / "xdg" / "gssc" / "viewer_demo" and "/" not in root.name, root
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setattr(models.synthesis.pairs, "GENERATOR_VERSION", GENERATOR_VERSION)
    assert demo_scenes.demo_root() == Path.home() / ".cache" / "gssc" / "viewer_demo" / GENERATOR_VERSION
    monkeypatch.setenv("GSSC_VIEWER_DEMO_DIR", str(tmp_path / "mine"))
    assert demo_scenes.demo_root() == tmp_path / "mine"


def test_a_finished_root_is_reused_without_generating_again(stub, tmp_path):
    root = tmp_path / "demo"
    first = DemoScenes(root)
    assert first.start() == GENERATING
    _wait_ready(first)
    assert stub.calls == [(DEMO_SEED, 0), (DEMO_SEED, 1), (DEMO_SEED, 2)]
    assert [f.key for f in first.ready_frames()] == KEYS
    marker = json.loads((root / DEMO_MARKER).read_text())
    assert marker["generator"] == GENERATOR_VERSION and marker["seed"] == 9999 and marker["scenes"] == 3
    sweep = read_bits(root / "sequences" / "08" / "voxels" / "000002.bin")
    assert sweep[100, 120, 1:4].all() and not sweep[100, 120, 4]
    assert not list(root.rglob("*.tmp*")), "temporary files were left behind"

    # a later start (a new process: a new DemoScenes on the same root) reuses the root at once
    again = DemoScenes(root)
    assert again.start() == READY
    assert [f.key for f in again.ready_frames()] == KEYS
    assert len(stub.calls) == 3
    demo_scenes.reset_registry()
    assert demo_scenes.demo_scenes_for().start() == READY and len(stub.calls) == 3


def test_a_stale_or_incomplete_root_is_generated_again(stub, tmp_path):
    root = tmp_path / "demo"
    scenes = DemoScenes(root)
    scenes.start()
    _wait_ready(scenes)
    marker = json.loads((root / DEMO_MARKER).read_text())
    (root / DEMO_MARKER).write_text(json.dumps({**marker, "generator": "procedural-street-v1"}))
    stale = DemoScenes(root)
    assert stale.start() == GENERATING
    _wait_ready(stale)
    assert len(stub.calls) == 6
    assert json.loads((root / DEMO_MARKER).read_text())["generator"] == GENERATOR_VERSION

    (root / "sequences" / "08" / "voxels" / "000001.label").unlink()
    incomplete = DemoScenes(root)
    assert incomplete.start() == GENERATING
    _wait_ready(incomplete)
    assert len(stub.calls) == 9 and (root / "sequences" / "08" / "voxels" / "000001.label").is_file()

    # another generator version (the default root moves with it; a fixed root is regenerated)
    other = DemoScenes(root, version="street-v9")
    assert other.start() == GENERATING
    _wait_ready(other)
    assert len(stub.calls) == 12


def _generator_threads() -> int:
    return sum(t.name == "gssc-viewer-demo" and t.is_alive() for t in threading.enumerate())


def test_concurrent_first_calls_generate_once(monkeypatch, tmp_path):
    release = threading.Event()
    stub = Stub(release=release)
    monkeypatch.setattr(models.synthesis, "generate_pair", stub)
    barrier = threading.Barrier(8)
    seen, states = [], []

    def first_request():
        barrier.wait()
        scenes = demo_scenes.demo_scenes_for()
        seen.append(scenes)
        states.append(scenes.start())

    threads = [threading.Thread(target=first_request) for _ in range(8)]
    try:
        for t in threads:
            t.start()
        for t in threads:
            t.join(30)
        assert len({id(s) for s in seen}) == 1 and states == [GENERATING] * 8
        deadline = time.monotonic() + 30
        while not stub.calls and time.monotonic() < deadline:  # the thread reaches the generator
            time.sleep(0.01)
        time.sleep(0.1)
        assert _generator_threads() == 1 and stub.calls == [(DEMO_SEED, 0)]
    finally:
        release.set()
    _wait_ready(seen[0])
    stub.release = None
    assert sorted(stub.calls) == [(DEMO_SEED, 0), (DEMO_SEED, 1), (DEMO_SEED, 2)]

    # two managers of one root (as two server processes would hold) share the file lock: the second
    # waits for the first and then finds the root finished
    demo_scenes.reset_registry()
    root = tmp_path / "demo2"
    a, b = DemoScenes(root), DemoScenes(root)
    a.start()
    time.sleep(0.02)
    b.start()
    _wait_ready(a)
    _wait_ready(b)
    assert sorted(stub.calls) == sorted([(DEMO_SEED, i) for i in range(3)] * 2)


def test_the_marker_comes_only_after_every_scene(monkeypatch, tmp_path):
    stub = Stub(fail_at=2)
    monkeypatch.setattr(models.synthesis, "generate_pair", stub)
    root = tmp_path / "demo"
    scenes = DemoScenes(root)
    scenes.start()
    scenes.join(30)
    assert scenes.status() == ERROR and "stub failure" in scenes.error
    assert not (root / DEMO_MARKER).exists()
    assert [f.key for f in scenes.ready_frames()] == KEYS[:2]
    assert not DemoScenes(root).finished()


def _app_client(**settings):
    from fastapi.testclient import TestClient

    from service.app import create_app
    from service.settings import ServiceSettings

    return TestClient(create_app(ServiceSettings(**settings)), base_url="http://localhost")


def _strings(value):
    if isinstance(value, str):
        yield value
    elif isinstance(value, dict):
        for k, v in value.items():
            yield k
            yield from _strings(v)
    elif isinstance(value, list):
        for v in value:
            yield from _strings(v)


def _assert_no_path(response, tmp_path):
    assert str(tmp_path) not in response.text and str(Path.home()) not in response.text, response.text
    assert "root" not in response.json()
    for s in _strings(response.json()):
        assert not s.startswith(("/", "~")) and "\\" not in s, s


def test_samples_route_offers_the_demo_scenes_without_a_path(monkeypatch, tmp_path):
    release = threading.Event()
    stub = Stub(release=release)
    monkeypatch.setattr(models.synthesis, "generate_pair", stub)
    http = _app_client()
    try:
        first = http.get("/viewer/samples")
        assert first.status_code == 200
        assert first.json() == {"source": "demo", "demo": "generating", "samples": []}
        _assert_no_path(first, tmp_path)
        assert http.get("/viewer/samples/08/000000/sweep").status_code == 404  # not ready yet
    finally:
        release.set()
    deadline = time.monotonic() + 30
    while (answer := http.get("/viewer/samples").json())["demo"] != "ready":
        assert answer["demo"] == "generating" and time.monotonic() < deadline, answer
        time.sleep(0.05)
    listed = http.get("/viewer/samples")
    _assert_no_path(listed, tmp_path)
    body = listed.json()
    assert body["source"] == "demo" and [s["key"] for s in body["samples"]] == KEYS
    assert all(s["ground_truth"] and s["invalid"] and not s["base"] and not s["points"] for s in body["samples"])
    assert "seed 9999" in body["samples"][0]["title"]
    assert len(stub.calls) == 3

    root = tmp_path / "demo" / "sequences" / "08" / "voxels"
    sweep = http.get("/viewer/samples/08/000001/sweep")
    assert sweep.status_code == 200 and sweep.content == (root / "000001.bin").read_bytes()
    gt = http.get("/viewer/samples/08/000001/ground_truth")
    assert gt.status_code == 200 and gt.content == (root / "000001.label").read_bytes()
    assert http.get("/viewer/samples/08/000001/base").status_code == 404
    assert http.get("/viewer/samples/08/000003/sweep").status_code == 404  # not a demo scene
    invalid = http.get("/viewer/samples/08/000001/invalid")  # the mask of voxels not scored
    assert invalid.status_code == 200 and invalid.content == (root / "000001.invalid").read_bytes()
    assert http.get("/viewer/samples/08/000001/occluded").status_code == 404  # unknown kind
    assert http.get("/viewer/samples/real/08/000000/sweep").status_code == 404  # no real sample here
    assert http.get("/viewer/samples/8/000001/sweep").status_code == 404  # two-digit sequence
    assert http.get("/viewer/samples/08/1/sweep").status_code == 404  # six-digit frame
    assert http.get("/viewer/samples/..%2F..%2Fetc/000000/sweep").status_code == 404
    for response in (http.get("/viewer/samples/08/000003/sweep"), http.get("/viewer/samples/08/000001/base")):
        _assert_no_path(response, tmp_path)

    # after a restart (a fresh process: no DemoScenes yet) a link to a scene works at once, and the
    # listing reuses the finished root
    demo_scenes.reset_registry()
    restarted = _app_client()
    assert restarted.get("/viewer/samples/08/000002/sweep").content == (root / "000002.bin").read_bytes()
    assert restarted.get("/viewer/samples").json()["demo"] == "ready" and len(stub.calls) == 3


def test_samples_route_names_the_dataset_setting_not_its_path(monkeypatch, tmp_path, stub):
    root = tmp_path / "kitti"
    voxels = root / "sequences" / "08" / "voxels"
    voxels.mkdir(parents=True)
    (voxels / "000004.bin").write_bytes(b"\0" * (262_144))
    monkeypatch.setenv("GSSC_VIEWER_SAMPLES", str(root))
    listed = _app_client().get("/viewer/samples")
    _assert_no_path(listed, tmp_path)
    assert listed.json() == {
        "source": "GSSC_VIEWER_SAMPLES",
        "demo": "disabled",
        "samples": [{"key": "08/000004", "ground_truth": False, "base": False, "invalid": False, "points": False}],
    }
    assert stub.calls == [] and not (tmp_path / "demo").exists()


def test_demo_scenes_can_be_turned_off(monkeypatch, tmp_path, stub):
    monkeypatch.setenv("GSSC_VIEWER_DEMO", "0")
    http = _app_client()
    assert http.get("/viewer/samples").json() == {"source": None, "demo": "disabled", "samples": []}
    assert http.get("/viewer/samples/08/000000/sweep").status_code == 404
    monkeypatch.delenv("GSSC_VIEWER_DEMO")
    # a service on another grid cannot run the full-grid demo scenes: none are offered or generated
    small = _app_client(grid_shape=(32, 32, 16))
    assert small.get("/viewer/samples").json()["samples"] == []
    time.sleep(0.1)
    assert stub.calls == [] and not (tmp_path / "demo").exists()


# ---- the real scene ---------------------------------------------------------------------------------

REAL_KEY = "real/08/000000"
VOXEL_M = 0.2  # docs/method.md: 0.2 m voxels, the grid starting at (0, -25.6, -2.0) m (v1.1)


def voxel_centre(i: int, j: int, k: int) -> list[float]:
    return [(i + 0.5) * VOXEL_M, -25.6 + (j + 0.5) * VOXEL_M, -2.0 + (k + 0.5) * VOXEL_M]


def tiny_real_scene() -> demo_real.RealScene:
    """A road slab with a car, one voxel of no class, the near half known (the top layer never, as in a
    v1.1 real target); three labelled points: a car, a road and an unlabelled one."""
    labels = np.zeros(GRID_SHAPE, np.uint8)
    labels[:, :, 0] = 9
    labels[50, 60, 1:3] = 1
    labels[70, 80, 1] = 255
    known = np.zeros(GRID_SHAPE, bool)
    known[:128, :, :-1] = True
    points = np.array(
        [voxel_centre(50, 60, 1) + [0.0], voxel_centre(10, 10, 0) + [0.0], [5.0, 0.0, -1.0, 0.0]], np.float32
    )
    return demo_real.RealScene(
        sweep=labels == 1,
        labels=labels,
        known=known,
        occluded=~known,
        points=points,
        point_labels=np.array([10, 40, 0], np.uint32),  # raw car, road, unlabelled (docs/method.md label map)
        scans=("000000", "000001"),
    )


class RealStub:
    def __init__(self, fail: bool = False):
        self.calls: list[Path] = []
        self.fail = fail

    def __call__(self, sample_root):
        self.calls.append(Path(sample_root))
        if self.fail:
            raise RuntimeError("stub failure building the real scene")
        return tiny_real_scene()


def fake_real_sample(root: Path) -> Path:
    """The files ``sample_available`` looks for (the stub reads none of them)."""
    seq = root / "sequences" / "08"
    for path in (root / "velo_to_cam.tsv", seq / "poses.txt", seq / "velodyne" / "000000.bin"):
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(b"")
    (seq / "labels").mkdir()
    (seq / "labels" / "000000.label").write_bytes(b"")
    return root


@pytest.fixture
def real_stub(monkeypatch, tmp_path) -> RealStub:
    monkeypatch.setenv("GSSC_VIEWER_REAL_SAMPLE", str(fake_real_sample(tmp_path / "sample")))
    s = RealStub()
    monkeypatch.setattr(demo_real, "load_real_scene", s)
    return s


def _wait_listing(http, deadline_s: float = 30) -> dict:
    deadline = time.monotonic() + deadline_s
    while (answer := http.get("/viewer/samples").json())["demo"] != "ready":
        assert answer["demo"] == "generating" and time.monotonic() < deadline, answer
        time.sleep(0.05)
    return answer


def test_the_real_scene_is_listed_after_the_synthetic_ones_with_its_known_mask(stub, real_stub, tmp_path):
    http = _app_client()
    listed = _wait_listing(http)
    assert [s["key"] for s in listed["samples"]] == KEYS + [REAL_KEY]
    real = listed["samples"][-1]
    assert real["ground_truth"] and real["invalid"] and real["points"] and not real["base"]
    assert "real" in real["title"] and "08/000000" in real["title"]
    _assert_no_path(http.get("/viewer/samples"), tmp_path)
    assert len(real_stub.calls) == 1 and len(stub.calls) == 3

    scene = tiny_real_scene()
    # .invalid: the voxels outside the known region, packed MSB first like every SemanticKITTI mask
    invalid = http.get(f"/viewer/samples/{REAL_KEY}/invalid")
    assert invalid.status_code == 200
    assert invalid.content == np.packbits((~scene.known).reshape(-1)).tobytes()
    mask = np.unpackbits(np.frombuffer(invalid.content, np.uint8)).reshape(GRID_SHAPE).astype(bool)
    assert mask[:, :, -1].all() and not mask[:128, :, :-1].any() and mask[128:].all()
    # ground truth as raw ids (docs/method.md: road 40, car 10); no class written as outlier (1)
    truth = np.frombuffer(http.get(f"/viewer/samples/{REAL_KEY}/ground_truth").content, "<u2").reshape(GRID_SHAPE)
    assert truth[0, 0, 0] == 40 and truth[50, 60, 2] == 10 and truth[70, 80, 1] == 1 and truth[0, 0, 5] == 0
    sweep = http.get(f"/viewer/samples/{REAL_KEY}/sweep")
    assert sweep.content == np.packbits(scene.sweep.reshape(-1)).tobytes()
    assert http.get(f"/viewer/samples/{REAL_KEY}/base").status_code == 404
    for missing in ("real/08/000005/sweep", "real/00/000000/sweep", "real/08/000000/occluded"):
        answer = http.get(f"/viewer/samples/{missing}")
        assert answer.status_code == 404, missing
        _assert_no_path(answer, tmp_path)
    assert not list((tmp_path / "demo").rglob("*.tmp*"))

    # a restart reuses the finished root: nothing is built again, the real scene is listed at once
    demo_scenes.reset_registry()
    again = _app_client().get("/viewer/samples").json()
    assert again["demo"] == "ready" and again["samples"][-1]["key"] == REAL_KEY
    assert len(real_stub.calls) == 1 and len(stub.calls) == 3


def test_a_root_finished_before_the_real_scene_gains_it_without_generating_again(stub, monkeypatch, tmp_path, caplog):
    root = tmp_path / "demo"
    first = DemoScenes(root)
    with caplog.at_level("INFO", logger="gssc.viewer"):
        first.start()
        _wait_ready(first)
    assert first.real_frame() is None and "real sample" in first.real_error
    assert any("no real scene" in r.getMessage() for r in caplog.records)
    assert not (root / "real").exists()

    monkeypatch.setenv("GSSC_VIEWER_REAL_SAMPLE", str(fake_real_sample(tmp_path / "sample")))
    real = RealStub()
    monkeypatch.setattr(demo_real, "load_real_scene", real)
    later = DemoScenes(root)
    assert later.start() == GENERATING
    _wait_ready(later)
    assert later.real_frame() is not None and len(real.calls) == 1 and len(stub.calls) == 3
    assert DemoScenes(root).start() == READY and len(real.calls) == 1


def test_without_the_sample_the_real_scene_is_absent_never_an_error(stub, monkeypatch, tmp_path):
    http = _app_client()
    listed = _wait_listing(http)
    assert [s["key"] for s in listed["samples"]] == KEYS
    assert http.get(f"/viewer/samples/{REAL_KEY}/sweep").status_code == 404

    # a sample that is there but fails to build: logged, the synthetic scenes stay ready
    demo_scenes.reset_registry()
    monkeypatch.setenv("GSSC_VIEWER_REAL_SAMPLE", str(fake_real_sample(tmp_path / "sample")))
    failing = RealStub(fail=True)
    monkeypatch.setattr(demo_real, "load_real_scene", failing)
    scenes = DemoScenes(tmp_path / "demo2")
    scenes.start()
    _wait_ready(scenes)
    assert len(failing.calls) == 1 and "stub failure" in scenes.real_error
    assert scenes.real_frame() is None and [f.key for f in scenes.ready_frames()] == KEYS


def _score(http, parts: list[str], grids: list[np.ndarray], **params):
    body = b"".join(np.ascontiguousarray(g, np.uint8).tobytes() for g in grids)
    return http.post(
        "/viewer/score",
        params={"parts": ",".join(parts), **params},
        content=body,
        headers={"Content-Type": "application/octet-stream"},
    )


def test_scores_follow_the_official_formula_and_the_labelled_points(stub, real_stub):
    """Voxel level, worked out by hand: ground truth road at A, B, car at C, 255 at D (not scored);
    refined road at A, car at C, D, E. Road IoU 1/2 (B missed), car IoU 1/2 (E false), so mIoU over the
    19 classes = 1/19; completion: 2 hits of the 4 voxels occupied in either = 50 %, precision and
    recall 2/3. The all-empty base scores 0. Point level: refined gives both labelled points their class
    (the unlabelled point is ignored), the base none."""
    truth = np.zeros(GRID_SHAPE, np.uint8)
    refined = np.zeros(GRID_SHAPE, np.uint8)
    base = np.zeros(GRID_SHAPE, np.uint8)
    truth[1, 1, 0] = truth[1, 2, 0] = 9
    truth[3, 3, 1] = 1
    truth[4, 4, 1] = 255
    refined[1, 1, 0] = 9
    refined[3, 3, 1] = refined[4, 4, 1] = refined[5, 5, 1] = 1
    http = _app_client()
    answer = _score(http, ["base", "refined", "ground_truth"], [base, refined, truth])
    assert answer.status_code == 200, answer.text
    voxel = answer.json()["voxel"]
    assert voxel["scored_voxels"] == truth.size - 1
    got = voxel["layers"]["refined"]
    assert got["miou"] == pytest.approx(100 / 19, abs=1e-9) and got["completion_iou"] == pytest.approx(50.0)
    assert got["precision"] == pytest.approx(200 / 3, abs=1e-4) and got["recall"] == pytest.approx(200 / 3, abs=1e-4)
    assert voxel["layers"]["base"]["miou"] == 0.0 and voxel["layers"]["base"]["completion_iou"] == 0.0
    assert answer.json()["point"] is None  # no sample named: no points

    _wait_listing(http)
    scene_pred = np.zeros(GRID_SHAPE, np.uint8)
    scene_pred[:, :, 0] = 9
    scene_pred[50, 60, 1] = 1
    answer = _score(http, ["base", "refined"], [base, scene_pred], sample=REAL_KEY)
    assert answer.status_code == 200, answer.text
    assert answer.json()["voxel"] is None
    point = answer.json()["point"]
    assert point["points"] == 2
    assert point["layers"]["refined"] == {"miou": 100.0, "accuracy": 100.0}
    assert point["layers"]["base"] == {"miou": 0.0, "accuracy": 0.0}

    wrong = _score(http, ["refined", "ground_truth"], [refined])
    assert wrong.status_code == 400 and "2 uint8 grids" in wrong.json()["error"]
    assert _score(http, ["sweep"], [refined]).status_code == 400
    plain = http.post("/viewer/score", params={"parts": "refined"}, content=refined.tobytes())
    assert plain.status_code == 415 and "application/octet-stream" in plain.json()["error"]
    bad = refined.copy()
    bad[0, 0, 0] = 40  # a raw id where train ids belong, on a scored voxel
    assert _score(http, ["refined", "ground_truth"], [bad, truth]).status_code == 400
