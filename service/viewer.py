"""The viewer: ``GET /viewer`` serves a page (``service/static/viewer.html``, no external assets) that
shows a sweep, its base prediction, the refined prediction and, if given, the ground truth as BEV
images in the SemanticKITTI palette, plus an interactive 3D voxel view.

The page itself calls the public ``POST /v1/complete`` (so the viewer sees exactly what clients see);
this router only serves the page, the palette and, when ``GSSC_VIEWER_SAMPLES`` names a
SemanticKITTI root, the sweeps (and ground truth / base predictions found beside them) to select:

- ``GET /viewer/palette``: class names, RGB colours per train id, raw id -> train id for every known raw id;
- ``GET /viewer/samples``: ``{"samples": [{"key": "08/000000", "ground_truth": bool, "base": bool}]}``;
- ``GET /viewer/samples/{sequence}/{frame_id}/{sweep|ground_truth|base}``: the file's bytes.

``GSSC_VIEWER_BASE_PREDICTIONS`` optionally names a root of base predictions
(``sequences/XX/predictions/NNNNNN.label``) offered with the samples.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse

from models.semkitti import CLASS_NAMES, COLORS_RGB, RAW_CLASSES, RAW_TO_TRAIN, Frame
from service.errors import NotFound

STATIC_DIR = Path(__file__).resolve().parent / "static"
SAMPLES_ENV = "GSSC_VIEWER_SAMPLES"
BASE_ENV = "GSSC_VIEWER_BASE_PREDICTIONS"
MAX_SAMPLES = 200
_SEQ = re.compile(r"^\d{2}$")
_FRAME = re.compile(r"^\d{6}$")
SAMPLE_KINDS = ("sweep", "ground_truth", "base")

router = APIRouter(tags=["viewer"])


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
    base = _base_root()
    return frame.prediction_path(base) if base else Path("/nonexistent")


@router.get("/viewer", response_class=HTMLResponse, summary="The result viewer (BEV panels + 3D voxels)")
async def viewer_page() -> HTMLResponse:
    return HTMLResponse((STATIC_DIR / "viewer.html").read_text(encoding="utf-8"))


@router.get("/viewer/palette", summary="SemanticKITTI palette and label maps for the viewer")
async def palette() -> dict:
    return {
        "class_names": list(CLASS_NAMES),
        "colors_rgb": COLORS_RGB.tolist(),
        "raw_to_train": {str(raw): int(RAW_TO_TRAIN[raw]) for raw in sorted(RAW_CLASSES)},
    }


@router.get("/viewer/samples", summary="Sweeps available to select (GSSC_VIEWER_SAMPLES)")
async def samples() -> dict:
    root = _samples_root()
    if root is None or not (root / "sequences").is_dir():
        return {"root": None, "samples": []}
    out = []
    for seq_dir in sorted(p for p in (root / "sequences").iterdir() if _SEQ.match(p.name)):
        for sweep in sorted((seq_dir / "voxels").glob("*.bin")):
            if not _FRAME.match(sweep.stem):
                continue
            frame = Frame(root, seq_dir.name, sweep.stem)
            out.append({"key": frame.key, "ground_truth": frame.label_path.is_file(),
                        "base": _sample_path(frame, "base").is_file()})
            if len(out) >= MAX_SAMPLES:
                return {"root": str(root), "samples": out}
    return {"root": str(root), "samples": out}


@router.get("/viewer/samples/{sequence}/{frame_id}/{kind}", summary="One sample file's bytes")
async def sample_file(sequence: str, frame_id: str, kind: str):
    root = _samples_root()
    if root is None:
        raise NotFound(f"no samples: set {SAMPLES_ENV} to a SemanticKITTI root")
    if not _SEQ.match(sequence) or not _FRAME.match(frame_id):
        raise NotFound(f"no sample {sequence}/{frame_id}: expected XX/NNNNNN")
    if kind not in SAMPLE_KINDS:
        raise NotFound(f"unknown sample file {kind!r}; known: {', '.join(SAMPLE_KINDS)}")
    path = _sample_path(Frame(root, sequence, frame_id), kind)
    if not path.is_file():
        return JSONResponse({"error": f"sample {sequence}/{frame_id} has no {kind} file"}, status_code=404)
    return FileResponse(path, media_type="application/octet-stream")
