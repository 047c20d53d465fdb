"""The viewer: ``GET /viewer`` serves a page (``service/static/viewer.html``, no external assets) that
shows a sweep, its base prediction, the refined prediction and, if given, the ground truth as BEV
images in the SemanticKITTI palette, plus an interactive 3D voxel view.

The page itself calls the public ``POST /v1/complete`` (so the viewer sees exactly what clients see);
this router only serves the page, the palette and the sweeps (and ground truth / base predictions
found beside them) to select. The samples come from ``GSSC_VIEWER_SAMPLES`` when it names a
SemanticKITTI root; without it, from the demo scenes (``service.demo_scenes``: scenes 0-2 of the
held-out synthetic seed 9999 and the real sweep ``real/08/000000`` of the real sample with its
accumulated target (``service.demo_real``), generated once in a background thread into a cache root on
the first ``/viewer/samples`` request; ``GSSC_VIEWER_DEMO=0`` turns them off, ``GSSC_VIEWER_DEMO_DIR``
names the cache root; offered only when the service's grid is the full 256 x 256 x 32):

- ``GET /viewer/palette``: class names, RGB colours per train id, raw id -> train id for every known raw
  id, and the grid's geometry (``voxel_size_m``, ``sensor_voxel``: the sensor's position in continuous
  voxel coordinates, looking along +x) for the page's scale bar and sensor marker;
- ``GET /viewer/samples``: ``{"source": "GSSC_VIEWER_SAMPLES" | "demo" | null, "demo": state,
  "samples": [{"key": "08/000000", "ground_truth": bool, "base": bool, "invalid": bool, "points": bool,
  "title": str?}]}``, ``demo`` one of ``disabled`` / ``generating`` / ``ready`` / ``error`` (while
  ``generating`` the samples are the demo scenes finished so far; the page polls); ``invalid``: the
  sample has a mask of voxels not scored (drawn "unknown"); ``points``: it has labelled points for
  point-level scores; never a filesystem path;
- ``GET /viewer/samples/{sequence}/{frame_id}/{sweep|ground_truth|base|invalid}``: the file's bytes
  (``/viewer/samples/real/08/000000/...`` for the real demo scene);
- ``POST /viewer/score?parts=base,refined,ground_truth[&sample=KEY]``: the scores the page shows
  (``service.viewer_scores``: voxel level with the official semantics, point level where the sample has
  labelled points).

With ``api_token`` set every route here needs it, like the API: the bearer header, or
``/viewer?token=<token>`` in a browser (the page then sends the header on its own requests; see
``service.routes.deps.require_page_token``). Nothing here names a filesystem path: samples are keys
relative to the configured root (``XX/NNNNNN``), errors name keys and environment variables.

``GSSC_VIEWER_BASE_PREDICTIONS`` optionally names a root of base predictions
(``sequences/XX/predictions/NNNNNN.label``) offered with the ``GSSC_VIEWER_SAMPLES`` samples (demo
scenes have none: the page asks ``/v1/complete`` for the served base's prediction).
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from fastapi import APIRouter, Depends, Request
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse

from models.semkitti import (
    CLASS_NAMES,
    COLORS_RGB,
    GRID_MIN_M,
    GRID_SHAPE,
    RAW_CLASSES,
    RAW_TO_TRAIN,
    VOXEL_SIZE_M,
    Frame,
)
from service import demo_real, demo_scenes
from service.errors import BadInput, NotFound, UnsupportedMediaType
from service.routes.deps import get_state, off_loop, read_body, require_page_token

STATIC_DIR = Path(__file__).resolve().parent / "static"
SAMPLES_ENV = "GSSC_VIEWER_SAMPLES"
BASE_ENV = "GSSC_VIEWER_BASE_PREDICTIONS"
MAX_SAMPLES = 200
_SEQ = re.compile(r"^\d{2}$")
_FRAME = re.compile(r"^\d{6}$")
SAMPLE_KINDS = ("sweep", "ground_truth", "base", "invalid")
SOURCE_SAMPLES, SOURCE_DEMO = SAMPLES_ENV, "demo"

# behind the token like the API (header, ?token= or the page cookie: see require_page_token)
router = APIRouter(tags=["viewer"], dependencies=[Depends(require_page_token)])


def _samples_root() -> Path | None:
    value = os.environ.get(SAMPLES_ENV)
    return Path(value) if value else None


def _base_root() -> Path | None:
    value = os.environ.get(BASE_ENV)
    return Path(value) if value else None


def _sample_path(frame: Frame, kind: str) -> Path:
    if kind == "sweep":
        return frame.occupancy_path
    if kind == "ground_truth":
        return frame.label_path
    if kind == "invalid":
        return frame.invalid_path
    base = _base_root()
    return frame.prediction_path(base) if base else Path("/nonexistent")


def _grid(request: Request) -> tuple[int, int, int]:
    state = getattr(request.app.state, "service", None)
    return tuple(state.settings.grid_shape) if state is not None else GRID_SHAPE


def _demo(request: Request) -> demo_scenes.DemoScenes | None:
    """The demo scenes when they are on and the service's grid is theirs, else None."""
    if not demo_scenes.demo_enabled() or _grid(request) != GRID_SHAPE:
        return None
    return demo_scenes.demo_scenes_for()


@router.get("/viewer", response_class=HTMLResponse, summary="The result viewer (BEV panels + 3D voxels)")
async def viewer_page() -> HTMLResponse:
    return HTMLResponse((STATIC_DIR / "viewer.html").read_text(encoding="utf-8"))


@router.get("/viewer/palette", summary="SemanticKITTI palette and label maps for the viewer")
async def palette() -> dict:
    return {
        "class_names": list(CLASS_NAMES),
        "colors_rgb": COLORS_RGB.tolist(),
        "raw_to_train": {str(raw): int(RAW_TO_TRAIN[raw]) for raw in sorted(RAW_CLASSES)},
        # the sensor sits at the metric origin: voxel coordinates -GRID_MIN_M / voxel size, i.e. (0, 128, 10)
        "voxel_size_m": float(VOXEL_SIZE_M),
        "sensor_voxel": [float(-m / VOXEL_SIZE_M) for m in GRID_MIN_M],
        "sensor_heading": "+x",
    }


def _dataset_samples(root: Path) -> list[dict]:
    out = []
    if not (root / "sequences").is_dir():
        return out
    for seq_dir in sorted(p for p in (root / "sequences").iterdir() if _SEQ.match(p.name)):
        for sweep in sorted((seq_dir / "voxels").glob("*.bin")):
            if not _FRAME.match(sweep.stem):
                continue
            frame = Frame(root, seq_dir.name, sweep.stem)
            out.append(
                {
                    "key": frame.key,
                    "ground_truth": frame.label_path.is_file(),
                    "base": _sample_path(frame, "base").is_file(),
                    "invalid": frame.invalid_path.is_file(),
                    "points": False,
                }
            )
            if len(out) >= MAX_SAMPLES:
                return out
    return out


# plain ``def`` handlers: FastAPI runs them in its thread pool, so their disk reads (and the first
# import of the scene generator) never hold up the event loop
@router.get("/viewer/samples", summary="Sweeps available to select (GSSC_VIEWER_SAMPLES, or the demo scenes)")
def samples(request: Request) -> dict:
    root = _samples_root()
    if root is not None:
        return {"source": SOURCE_SAMPLES, "demo": demo_scenes.DISABLED, "samples": _dataset_samples(root)}
    demo = _demo(request)
    if demo is None:
        return {"source": None, "demo": demo_scenes.DISABLED, "samples": []}
    state = demo.start()
    listed = [
        {
            "key": frame.key,
            "ground_truth": True,
            "base": False,
            "invalid": True,
            "points": False,
            "title": f"held-out synthetic scene {int(frame.frame_id)} of seed {demo.seed}",
        }
        for frame in demo.ready_frames()
    ]
    if demo.real_frame() is not None:
        listed.append(
            {
                "key": demo_real.REAL_KEY,
                "ground_truth": True,
                "base": False,
                "invalid": True,
                "points": True,
                "title": demo_real.TITLE,
            }
        )
    return {"source": SOURCE_DEMO, "demo": state, "samples": listed}


def _check_key(sequence: str, frame_id: str, kind: str) -> None:
    if not _SEQ.match(sequence) or not _FRAME.match(frame_id):
        raise NotFound(f"no sample {sequence}/{frame_id}: expected XX/NNNNNN")
    if kind not in SAMPLE_KINDS:
        raise NotFound(f"unknown sample file {kind!r}; known: {', '.join(SAMPLE_KINDS)}")


def _file_answer(key: str, kind: str, path: Path):
    if not path.is_file():
        return JSONResponse({"error": f"sample {key} has no {kind} file"}, status_code=404)
    return FileResponse(path, media_type="application/octet-stream")


def _real_demo_frame(request: Request) -> Frame | None:
    """The real demo scene's frame when the demo scenes are on and it is ready, else None."""
    if _samples_root() is not None:
        return None
    demo = _demo(request)
    if demo is None:
        return None
    demo.start()  # a finished root (a link from before a restart) is ready at once
    return demo.real_frame()


@router.get("/viewer/samples/real/{sequence}/{frame_id}/{kind}", summary="One file of the real demo scene")
def real_sample_file(request: Request, sequence: str, frame_id: str, kind: str):
    _check_key(sequence, frame_id, kind)
    key = f"{demo_real.REAL_DIR}/{sequence}/{frame_id}"
    frame = _real_demo_frame(request)
    if frame is None or key != demo_real.REAL_KEY:
        raise NotFound(f"no demo sample {key} (the real scene is {demo_real.REAL_KEY}, when the sample is there)")
    return _file_answer(key, kind, _sample_path(frame, kind) if kind != "base" else Path("/nonexistent"))


@router.get("/viewer/samples/{sequence}/{frame_id}/{kind}", summary="One sample file's bytes")
def sample_file(request: Request, sequence: str, frame_id: str, kind: str):
    _check_key(sequence, frame_id, kind)
    root = _samples_root()
    if root is not None:
        path = _sample_path(Frame(root, sequence, frame_id), kind)
    else:
        demo = _demo(request)
        if demo is None:
            raise NotFound(f"no samples: set {SAMPLES_ENV} to a SemanticKITTI root")
        demo.start()  # a finished root (a link from before a restart) is ready at once
        frames = {frame.key: frame for frame in demo.ready_frames()}
        frame = frames.get(f"{sequence}/{frame_id}")
        if frame is None:
            raise NotFound(f"no demo sample {sequence}/{frame_id} (ready: {', '.join(frames) or 'none yet'})")
        path = _sample_path(frame, kind) if kind != "base" else Path("/nonexistent")
    return _file_answer(f"{sequence}/{frame_id}", kind, path)


@router.post("/viewer/score", summary="Scores of the viewer's predictions (official voxel level; point level)")
async def score(request: Request, parts: str, sample: str | None = None) -> dict:
    """Body: one uint8 train-id grid per name of ``parts`` (``base``, ``refined``, ``ground_truth``), in
    that order; the ground truth with every voxel not to be scored set to 255. ``sample``: the key of the
    sample shown, for point-level scores where it has labelled points (the real demo scene)."""
    from service import viewer_scores

    media = (request.headers.get("content-type") or "").split(";")[0].strip().lower()
    if media != "application/octet-stream":  # never a type a page of another site may send unasked
        raise UnsupportedMediaType(f"send the grids as application/octet-stream, not {media or 'no Content-Type'}")
    body, _ = await read_body(request, get_state(request))
    grid = _grid(request)
    try:
        grids = viewer_scores.split_parts(body, [p.strip() for p in parts.split(",") if p.strip()], grid)
    except ValueError as exc:
        raise BadInput(str(exc)) from None
    truth = grids.pop("ground_truth", None)

    def compute() -> dict:  # in a worker thread: file checks, reads and scoring
        out = {"voxel": None, "point": None}
        if truth is not None:
            out["voxel"] = viewer_scores.voxel_scores(grids, truth)
        frame = _real_demo_frame(request) if sample == demo_real.REAL_KEY else None
        if frame is not None:
            points, semantic = demo_real.read_points(frame)
            out["point"] = viewer_scores.point_scores(grids, points, semantic)
        return out

    try:
        return await off_loop(compute)
    except ValueError as exc:  # models.semkitti.FormatError: ids outside the train ids
        raise BadInput(str(exc)) from None
