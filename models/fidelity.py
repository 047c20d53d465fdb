"""The fidelity gate of the denoiser's fast execution paths.

A fast path is allowed as a default only if, on held-out scenes, its N = 1 labels agree with the
float32 eager reference's on >= 99.9 % of the voxels and the mIoU it reaches differs from the
reference's by at most 0.05 percentage points (where the scenes carry a target). Results are stored
as JSON (``{"model", "weights", "weights_sha256", "scenes", "thresholds", "paths": {name: {"passed",
"agreement", "miou_delta_pp", ...}}}``) beside the weights they measured, ``<model dir>/gate.json``,
so any model repository carries its own; gates of weights without a directory (a configuration's
random initialisation) go to ``models/configs/fidelity/<model>.json``. :func:`load_gate_results` reads
them back for :func:`models.backends.paths.select_default_path`; a record counts only for the weights
whose sha256 it names.

N = 1 labels are ``argmax f(one-hot x_src, t = 99, x_src, BEV, LiDAR)`` (the last step's ``softmax``
keeps the argmax: docs/method.md, "Discrete diffusion"), so the gate calls each backend directly with those inputs.
"""

from __future__ import annotations

import datetime as _dt
import json
import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from models.geometry import bev_topmost
from models.metrics import SSCConfusion

log = logging.getLogger(__name__)

RESULTS_DIR = Path(__file__).resolve().parent / "configs" / "fidelity"
GATE_FILE = "gate.json"  # beside the weights: <model dir>/gate.json
MIN_AGREEMENT = 0.999
MAX_MIOU_DELTA_PP = 0.05
FIRST_STEP_T = 99  # N = 1: timesteps = [99] (docs/method.md, "Discrete diffusion")


@dataclass
class GateScene:
    """One held-out scene: ``base_labels`` uint8 ``[X, Y, Z]`` (the base prediction, train ids),
    ``occupancy`` bool ``[X, Y, Z]`` (the LiDAR sweep), ``target`` uint8 ``[X, Y, Z]`` train ids with
    255 = not scored, or None; ``source`` says where each part came from."""

    name: str
    base_labels: np.ndarray
    occupancy: np.ndarray
    target: np.ndarray | None = None
    source: str = ""


@dataclass
class PathResult:
    """Gate figures of one path: voxel ``agreement`` with the reference (fraction), ``miou_pp`` /
    ``reference_miou_pp`` (percent, on the scored voxels) and their difference, ``max_abs_logit_diff``,
    ``passed``, and ``error`` when the path could not run."""

    passed: bool
    agreement: float | None = None
    disagreeing_voxels: int | None = None
    voxels: int | None = None
    miou_pp: float | None = None
    reference_miou_pp: float | None = None
    miou_delta_pp: float | None = None
    max_abs_logit_diff: float | None = None
    seconds: float | None = None
    error: str | None = None
    per_scene_agreement: dict = field(default_factory=dict)


def denoiser_inputs(base_labels: np.ndarray, occupancy: np.ndarray, num_classes: int = 20):
    """The N = 1 inputs of one scene as batch-1 torch tensors: ``(x_t, t, x_src, bev, lidar)`` with
    ``x_t = x_src`` the one-hot ``[1, K, X, Y, Z]`` float32 of the base labels, ``t = [99]``, ``bev``
    the one-hot ``[1, K, X, Y]`` topmost-class map of the base labels, ``lidar`` ``[1, 1, X, Y, Z]``."""
    labels = torch.from_numpy(np.ascontiguousarray(base_labels, dtype=np.uint8)).long()
    if labels.ndim != 3 or tuple(occupancy.shape) != tuple(labels.shape):
        raise ValueError(
            f"base labels {tuple(labels.shape)} and occupancy {tuple(occupancy.shape)} must be the same 3-D grid"
        )
    if int(labels.max()) >= num_classes:
        raise ValueError(f"base labels hold class {int(labels.max())} >= {num_classes}")
    x_src = F.one_hot(labels, num_classes).permute(3, 0, 1, 2).unsqueeze(0).float()
    bev = F.one_hot(torch.as_tensor(bev_topmost(labels)).long(), num_classes).permute(2, 0, 1).unsqueeze(0).float()
    lidar = torch.from_numpy(np.ascontiguousarray(occupancy, dtype=bool)).float()[None, None]
    return x_src, torch.tensor([FIRST_STEP_T]), x_src, bev, lidar


def real_scene(root, sequence: str, frame: str) -> tuple[np.ndarray, np.ndarray]:
    """(labels uint8 ``[256, 256, 32]``, occupancy bool) of one real SemanticKITTI frame under ``root``:
    the occupancy is ``voxels/<frame>.bin`` (the v1.0 input grid), the labels the frame's labelled
    points voxelised with the same v1.0 convention (train ids; a voxel shared by several classes takes
    the highest train id; voxels without a labelled point are 0). Raises FileNotFoundError if a file is
    missing."""
    from models.geometry import voxelize
    from models.semkitti import Frame, raw_to_train, read_bits, read_point_labels, read_scan

    f = Frame(Path(root), sequence, frame)
    occupancy = read_bits(f.occupancy_path)
    points = read_scan(f.scan_path)
    semantic, _ = read_point_labels(f.point_label_path, num_points=points.shape[0])
    train = raw_to_train(semantic)
    labels = np.zeros(occupancy.shape, dtype=np.uint8)
    for cls in range(1, 20):
        labels[voxelize(points, train, version="v1.0", keep_label=lambda lab, c=cls: lab == c)] = cls
    return labels, occupancy


def heldout_scenes(root=None, sequence: str = "08", grid: tuple[int, int, int] = (256, 256, 32)) -> list[GateScene]:
    """The held-out (validation sequence 08) real frames that have point labels, as gate scenes:
    occupancy = the frame's sweep, base labels = its voxelised point labels (a stand-in for a base's
    prediction), target = the same labels on the labelled voxels (255 elsewhere), so the mIoU is over
    the voxels the sweep observed. Other grids than 256x256x32 are nearest-subsampled."""
    from models.semkitti import GRID_SHAPE

    root = (
        Path(root)
        if root
        else Path(__file__).resolve().parents[2] / "shared" / "data" / "real" / "semantickitti_mini_v1.0"
    )
    scenes = []
    for label_file in sorted((root / "sequences" / sequence / "labels").glob("*.label")):
        frame = label_file.stem
        try:
            labels, occupancy = real_scene(root, sequence, frame)
        except FileNotFoundError:
            continue
        if tuple(grid) != tuple(GRID_SHAPE):
            idx = np.ix_(*[np.linspace(0, full - 1, n).round().astype(int) for n, full in zip(grid, GRID_SHAPE)])
            labels, occupancy = labels[idx], occupancy[idx]
        target = np.where(labels > 0, labels, 255).astype(np.uint8)
        scenes.append(
            GateScene(
                f"{sequence}/{frame}",
                labels,
                occupancy,
                target,
                source=f"real sweep {sequence}/{frame} (occupancy), its voxelised point labels "
                f"as base labels and as target on the labelled voxels",
            )
        )
    if not scenes:
        raise FileNotFoundError(f"no held-out frames with point labels under {root}/sequences/{sequence}")
    return scenes


def _miou_pp(pred: np.ndarray, target: np.ndarray) -> float:
    conf = SSCConfusion()
    conf.add_train(pred.astype(np.uint8), target.astype(np.uint8))
    return 100.0 * float(conf.compute().miou)


def _first_step(backend, scene: "GateScene", num_classes: int) -> torch.Tensor:
    """The N = 1 step of ``scene`` as the pipeline runs it: a fresh request prepared, then its first step."""
    _, t, x_src, bev, lidar = denoiser_inputs(scene.base_labels, scene.occupancy, num_classes)
    return backend.first_step(x_src, t, bev, lidar).float()


def run_gate(
    backends: dict,
    reference,
    scenes: list[GateScene],
    num_classes: int = 20,
    min_agreement: float = MIN_AGREEMENT,
    max_miou_delta_pp: float = MAX_MIOU_DELTA_PP,
) -> dict[str, PathResult]:
    """Gate every backend (``{path name: backend}``) against ``reference`` (the float32 eager backend)
    on ``scenes``. Agreement is pooled over all voxels of all scenes; mIoU over the scenes with a target
    (one confusion matrix each for the path and the reference). A path passes iff agreement >=
    ``min_agreement`` and, where targets exist, ``|miou - reference_miou| <= max_miou_delta_pp``."""
    if not scenes:
        raise ValueError("the fidelity gate needs at least one held-out scene")
    ref_labels, ref_logits = [], []
    for scene in scenes:
        with torch.inference_mode():
            logits = _first_step(reference, scene, num_classes)
        ref_logits.append(logits)
        ref_labels.append(logits.argmax(1)[0].numpy().astype(np.uint8))
    scored = [i for i, s in enumerate(scenes) if s.target is not None]
    ref_miou = (
        _miou_pp(np.stack([ref_labels[i] for i in scored]), np.stack([scenes[i].target for i in scored]))
        if scored
        else None
    )

    results = {}
    for name, backend in backends.items():
        try:
            labels, agree, total, max_diff, per_scene, seconds = [], 0, 0, 0.0, {}, 0.0
            for scene, r_lab, r_log in zip(scenes, ref_labels, ref_logits):
                start = time.perf_counter()
                with torch.inference_mode():
                    logits = _first_step(backend, scene, num_classes)
                seconds += time.perf_counter() - start
                lab = logits.argmax(1)[0].numpy().astype(np.uint8)
                same = int((lab == r_lab).sum())
                agree, total = agree + same, total + lab.size
                per_scene[scene.name] = same / lab.size
                max_diff = max(max_diff, float((logits - r_log).abs().max()))
                labels.append(lab)
            agreement = agree / total
            miou = (
                _miou_pp(np.stack([labels[i] for i in scored]), np.stack([scenes[i].target for i in scored]))
                if scored
                else None
            )
            delta = None if miou is None else miou - ref_miou
            passed = agreement >= min_agreement and (delta is None or abs(delta) <= max_miou_delta_pp)
            results[name] = PathResult(
                passed,
                agreement,
                total - agree,
                total,
                miou,
                ref_miou,
                delta,
                max_diff,
                seconds,
                per_scene_agreement=per_scene,
            )
        except Exception as exc:  # a path that cannot run fails the gate, with the reason
            log.exception("path %s failed to run in the gate", name)
            results[name] = PathResult(False, error=f"{type(exc).__name__}: {exc}")
        log.info("gate %s: %s", name, results[name])
    return results


def gate_file(model: str, directory: Path | None = None, model_dir: Path | None = None) -> Path:
    """Where the gate of ``model`` lives: ``<model_dir>/gate.json`` for weights in a model directory,
    else ``<directory>/<model>.json`` (default :data:`RESULTS_DIR`)."""
    if model_dir is not None:
        return Path(model_dir) / GATE_FILE
    return Path(directory or RESULTS_DIR) / f"{model}.json"


def save_gate_results(
    model: str,
    results: dict[str, PathResult],
    weights: str,
    scenes: list[GateScene],
    grid: tuple[int, int, int],
    directory: Path | None = None,
    weights_sha256: str | None = None,
    model_dir: Path | None = None,
) -> Path:
    """Write (merge into) :func:`gate_file`; ``weights`` describes the weights gated (e.g.
    ``"random-init seed 0"``), ``weights_sha256`` is the sha256 of the checkpoint file they were loaded
    from (the model card's ``files`` entry), when they came from one. Returns the file path."""
    path = gate_file(model, directory, model_dir)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = json.loads(path.read_text()) if path.is_file() else {}
    if (
        data.get("weights") != weights
        or data.get("weights_sha256") != weights_sha256
        or tuple(data.get("grid", ())) != tuple(grid)
    ):
        data = {}  # different weights or grid: old results do not apply
    data.update(
        {
            "model": model,
            "weights": weights,
            "weights_sha256": weights_sha256,
            "grid": list(grid),
            "thresholds": {"min_agreement": MIN_AGREEMENT, "max_miou_delta_pp": MAX_MIOU_DELTA_PP},
            "scenes": [{"name": s.name, "source": s.source, "scored": s.target is not None} for s in scenes],
            "updated": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        }
    )
    data.setdefault("paths", {}).update({name: asdict(r) for name, r in results.items()})
    path.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")
    return path


def load_gate_results(
    model: str | None,
    directory: Path | None = None,
    weights: str | None = None,
    weights_sha256: str | None = None,
    model_dir: Path | None = None,
) -> dict:
    """``{path name: result dict}`` stored for ``model`` ({} if none): the record beside the weights
    (``model_dir``) when there is one (the only one read when ``model`` is None), else the one under
    ``directory``. With ``weights`` (the
    description) or ``weights_sha256`` (the checkpoint file's sha256) given, results recorded for other
    weights, or with no sha256 on record, are ignored: a gate speaks only for the weights it measured."""
    if not model and model_dir is None:
        return {}
    path = gate_file(model, directory, model_dir)
    if model and model_dir is not None and not path.is_file():
        path = gate_file(model, directory)  # no record beside the weights: the package's, if any
    if not path.is_file():
        return {}
    data = json.loads(path.read_text())
    if weights is not None and data.get("weights") != weights:
        return {}
    if weights_sha256 is not None and data.get("weights_sha256") != weights_sha256:
        if data.get("paths"):
            log.warning(
                "gate results for %s were measured on other weights (sha256 %s, these %s): ignored",
                model,
                str(data.get("weights_sha256"))[:16],
                weights_sha256[:16],
            )
        return {}
    return dict(data.get("paths", {}))


def card_weights_sha256(card) -> str | None:
    """The sha256 of the file ``load_checkpoint`` loads for this card (EMA weights when present)."""
    from models.checkpoints import EMA_FILE, MODEL_FILE

    files = getattr(card, "files", None) or {}
    return files.get(EMA_FILE) or files.get(MODEL_FILE)


def train_copy_stand_in(
    config: str, scenes: list[GateScene], steps: int = 150, crop: int = 32, lr: float = 1e-3, seed: int = 0
):
    """A stand-in for trained weights when none exist (s2d2-full here): the network trained for ``steps``
    Adam steps, batch 1, on random ``crop x crop x Z`` windows of ``scenes`` (training-split frames, never
    the held-out ones), to reproduce its input: cross-entropy of ``f(one-hot x_src, t = 99, ...)`` against
    the base labels. Not a useful refiner; it only puts the logits in the confident regime a trained
    refiner is in (which decides how many labels a bf16 rounding can flip), so the fidelity of
    reduced-precision paths can be measured on the full-size architecture. Returns the eval module."""
    from tqdm import tqdm

    from models.refiner import S2D2Denoiser

    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    model = S2D2Denoiser(config).train()
    model.lidar_encoder.eval()  # BatchNorm on a crop's few active sites: keep the running statistics
    optim = torch.optim.Adam(model.parameters(), lr=lr)
    for _ in tqdm(range(steps), desc=f"copy-training {config}"):
        s = scenes[int(rng.integers(len(scenes)))]
        x0, y0 = (int(rng.integers(0, n - crop + 1)) for n in s.base_labels.shape[:2])
        window = (slice(x0, x0 + crop), slice(y0, y0 + crop))
        base, occ = s.base_labels[window], s.occupancy[window]
        x_t, t, x_src, bev, lidar = denoiser_inputs(base, occ, model.config.num_classes)
        logits = model(x_t, t, x_src, bev, lidar)
        loss = F.cross_entropy(logits, torch.from_numpy(base.astype(np.int64))[None])
        optim.zero_grad()
        loss.backward()
        optim.step()
    log.info("copy-trained %s for %d steps; last loss %.4f", config, steps, float(loss.detach()))
    return model.eval()
