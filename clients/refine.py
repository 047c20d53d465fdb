"""Resumable batch refinement of a folder of base predictions into S²D²-refined predictions.

``gssc refine`` walks a SemanticKITTI root (``sequences/XX/voxels/NNNNNN.bin``: the input sweep),
reads the frozen base's prediction of every frame from ``--base-predictions ROOT``
(``sequences/XX/predictions/NNNNNN.label``, uint16 raw ids), refines it in-process or through a
running server, and writes ``--output ROOT/sequences/XX/predictions/NNNNNN.label`` (uint16 raw ids).

Guarantees:
- every file is written atomically (a temporary file in the same folder, fsync, then rename), so a
  killed run never leaves a truncated prediction under its final name;
- each finished frame is recorded with the sha256 of its file in ``ROOT/.gssc-refine/done.jsonl``;
  ``--resume`` skips exactly the frames whose file is present and matches its recorded hash, and
  refuses to resume into an output written with different options (model, weights, steps, TTA);
- a failing frame is retried with backoff; a frame that keeps failing is reported at the end and the
  run exits non-zero; no frame is ever skipped silently and no zip is written while one is missing.
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import hashlib
import json
import logging
import os
import threading
import time
from pathlib import Path
from typing import Callable, Protocol, Sequence

import numpy as np
from tqdm import tqdm

from models.bases.precomputed import PredictionFolder
from models.checkpoints import sha256_file
from models.semkitti import GRID_SHAPE, LABEL_BYTES, FormatError, Frame, list_frames, read_bits, train_to_raw
from models.tta import TTA_MODES

log = logging.getLogger(__name__)

STATE_DIR = ".gssc-refine"
JOB_FILE = "job.json"
DONE_FILE = "done.jsonl"


class RefineError(RuntimeError):
    """The job cannot start or finish as asked (bad options, inconsistent output folder)."""


class FrameRefiner(Protocol):
    """Refines one frame: ``occupancy`` bool [X,Y,Z] + ``base_labels`` uint8 train ids [X,Y,Z] ->
    refined uint8 train ids [X,Y,Z]."""

    identity: dict

    def __call__(self, occupancy: np.ndarray, base_labels: np.ndarray, *, steps: int, tta: str) -> np.ndarray: ...


# ---------------------------------------------------------------------------------------------
# Model resolution and the two refiners (in-process, through a server)


def resolve_model_dir(model: str | None, repository: str | os.PathLike | None = None) -> Path:
    """A checkpoint directory from ``model``: an existing directory path, or a name inside the
    model repository, or (``None``) the refiner named by the repository's ``deployment.json``
    (:func:`models.deployment.resolve_model_dir`; its errors as :class:`RefineError`)."""
    from models.deployment import deployment_model_dir
    from models.deployment import resolve_model_dir as resolve

    try:
        if model is None:
            return deployment_model_dir("refiner", repository)
        return resolve(model, "refiner", repository)
    except (FileNotFoundError, ValueError) as exc:
        raise RefineError(
            f"no --model given and no usable default refiner: {exc}" if model is None else str(exc)
        ) from None


def check_refiner_card(card, model_dir) -> None:
    """A refiner checkpoint at the SemanticKITTI grid, or a :class:`RefineError` naming what it is."""
    if card.kind != "refiner":
        raise RefineError(f"{model_dir}: model {card.name!r} is a {card.kind!r}, not a refiner")
    if tuple(card.grid) != GRID_SHAPE:
        raise RefineError(
            f"{model_dir}: model {card.name!r} works on grid {tuple(card.grid)}; SemanticKITTI files need {GRID_SHAPE}"
        )


def default_execution_path() -> str:
    """``$GSSC_EXECUTION_PATH`` (the service's setting, ``models.backends.paths.EXECUTION_PATH_SETTING``)
    or ``auto`` (the fastest path the refiner's stored fidelity gate allows)."""
    from models.backends.paths import AUTO, EXECUTION_PATH_SETTING

    return os.environ.get(EXECUTION_PATH_SETTING) or AUTO


def resolve_execution_path(name: str | None, card, device: str, model_dir=None) -> str:
    """The concrete execution path ``name`` (None: :func:`default_execution_path`) means for this
    refiner (``auto``: by its card's stored gate, :func:`models.backends.paths.path_for_card`)."""
    from models.backends.paths import path_for_card

    try:
        return path_for_card(name or default_execution_path(), card, device, model_dir)
    except ValueError as exc:
        raise RefineError(str(exc)) from None


def refiner_identity(card, device: str, torch_threads: int | None, execution_path: str = "eager") -> dict:
    """What makes two runs' outputs comparable byte for byte: the weights, the device, the execution
    path and, on CPU, the torch thread count (oneDNN's summation order, hence a few argmax ties a frame,
    depends on it)."""
    return {
        "model": card.name,
        "weights": dict(sorted(card.files.items())),
        "device": device,
        "execution_path": execution_path,
        "torch_threads": torch_threads if device == "cpu" else None,
    }


class LocalRefiner:
    """Runs the project's :class:`models.pipeline.RefinementPipeline` in this process on the
    refiner checkpoint in ``model_dir`` (hashes verified on load, EMA weights).

    ``threads``: torch intra-op threads (process-wide; None keeps torch's default). ``execution_path``:
    a name of ``models.backends.EXECUTION_PATHS`` or ``auto`` (None: :func:`default_execution_path`).
    Both are part of the job's identity (:func:`refiner_identity`): byte-identical outputs need the
    same thread count and path. A compiling path runs one frame at a time (``--workers`` then only
    overlaps reading and writing)."""

    def __init__(
        self,
        model_dir: str | os.PathLike,
        device: str = "cpu",
        threads: int | None = None,
        execution_path: str | None = None,
        bev: str = "base",
    ):
        import torch

        from models.backends.paths import EXECUTION_PATHS
        from models.checkpoints import CheckpointError, ModelCard
        from models.pipeline import RefinementPipeline

        if threads is not None:
            if threads < 1:
                raise RefineError(f"--threads must be >= 1, got {threads}")
            torch.set_num_threads(threads)
        check_refiner_card(ModelCard.read(Path(model_dir)), model_dir)  # before loading: a wrong model fails fast
        path = execution_path or default_execution_path()
        try:
            self.pipeline = RefinementPipeline.from_pretrained(model_dir, execution_path=path, device=device)
        except CheckpointError:  # the weights themselves (a hash, a key): as load_checkpoint says it
            raise
        except (RuntimeError, ValueError) as exc:  # unknown, unavailable here, or for another device
            raise RefineError(f"execution path {path!r}: {exc}") from None
        self.card = card = self.pipeline.card
        self.execution_path = self.pipeline.execution_path
        self._serial = threading.Lock() if EXECUTION_PATHS.get(self.execution_path).compiles else None
        self.identity = refiner_identity(card, device, torch.get_num_threads(), self.execution_path)
        from models.pipeline import BEV_MODES

        if bev not in BEV_MODES:
            raise RefineError(f"--bev must be one of {BEV_MODES}, got {bev!r}")
        self.bev = bev
        if bev != "base":  # a resumed run must not mix BEV rules (the default keeps older done logs valid)
            self.identity["bev"] = bev

    def __call__(self, occupancy: np.ndarray, base_labels: np.ndarray, *, steps: int, tta: str) -> np.ndarray:
        if self._serial is not None:
            with self._serial:  # compiled graphs: one caller at a time (and one compilation)
                out = self.pipeline(occupancy=occupancy, base_labels=base_labels, steps=steps, tta=tta, bev=self.bev)
        else:
            out = self.pipeline(occupancy=occupancy, base_labels=base_labels, steps=steps, tta=tta, bev=self.bev)
        return np.asarray(out.labels, dtype=np.uint8)


class RemoteRefiner:
    """Sends each frame to a running gssc server: ``POST /v1/complete`` with :class:`GSSCClient`, or
    for ``grpc://HOST:PORT`` the KServe v2 gRPC protocol's ModelInfer (:class:`clients.grpc_client.GrpcClient`;
    the protocol names the model, so ``model`` is required)."""

    def __init__(self, server: str, model: str | None = None, token: str | None = None, timeout_s: float = 300.0):
        from clients.client import GSSCClient
        from clients.grpc_client import GrpcClient, is_grpc_url

        self.grpc = is_grpc_url(server)
        if self.grpc and not model:
            raise RefineError(
                f"--server {server}: the gRPC protocol names the model; give --model (the served refiner)"
            )
        self.client = (
            GrpcClient(server, token=token, timeout_s=timeout_s)
            if self.grpc
            else GSSCClient(server, token=token, timeout_s=timeout_s)
        )
        self.model = model
        self.identity = {"model": model or "(server default)", "server": server.rstrip("/")}

    def __call__(self, occupancy: np.ndarray, base_labels: np.ndarray, *, steps: int, tta: str) -> np.ndarray:
        if self.grpc:
            return self.client.complete_v2(
                self.model, occupancy, base_labels, steps=steps, tta=tta, outputs=("labels",)
            ).labels
        result = self.client.complete(
            occupancy=occupancy, base_labels=base_labels, model=self.model, steps=steps, tta=tta
        )
        return result.labels


# ---------------------------------------------------------------------------------------------
# One frame


def write_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder + fsync + rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def refine_frame(
    frame: Frame, base: PredictionFolder, output_root: Path, refiner: FrameRefiner, steps: int, tta: str
) -> str:
    """Refine one frame and write its prediction atomically; returns the file's sha256."""
    occupancy = read_bits(frame.occupancy_path)
    base_labels = base.read(frame.key)
    labels = refiner(occupancy, base_labels, steps=steps, tta=tta)
    if labels.shape != GRID_SHAPE or labels.dtype != np.uint8:
        raise FormatError(f"{frame.key}: refiner returned {labels.dtype} {labels.shape}, expected uint8 {GRID_SHAPE}")
    data = np.ascontiguousarray(train_to_raw(labels)).tobytes()
    assert len(data) == LABEL_BYTES
    write_atomic(frame.prediction_path(output_root), data)
    return hashlib.sha256(data).hexdigest()


# ---------------------------------------------------------------------------------------------
# The job


@dataclasses.dataclass
class RefineReport:
    """What a run did. ``failed`` maps frame keys (``XX/NNNNNN``) to their last error."""

    total: int = 0
    refined: int = 0
    resumed: int = 0
    failed: dict[str, str] = dataclasses.field(default_factory=dict)
    seconds: float = 0.0
    zip_path: str | None = None

    @property
    def ok(self) -> bool:
        return not self.failed and self.refined + self.resumed == self.total

    def to_dict(self) -> dict:
        return dataclasses.asdict(self) | {"ok": self.ok}


class DoneLog:
    """The append-only record of finished frames (``done.jsonl``): frame key -> sha256."""

    def __init__(self, state_dir: Path):
        self.path = state_dir / DONE_FILE
        self._lock = threading.Lock()

    def load(self) -> dict[str, str]:
        done: dict[str, str] = {}
        if self.path.is_file():
            for line in self.path.read_text().splitlines():
                try:
                    rec = json.loads(line)
                    done[rec["frame"]] = rec["sha256"]
                except (ValueError, KeyError):
                    continue  # a line cut by a kill: that frame is simply redone
        return done

    def reset(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.path.write_text("")

    def record(self, key: str, sha256: str) -> None:
        line = json.dumps({"frame": key, "sha256": sha256}) + "\n"
        with self._lock, open(self.path, "a") as fh:
            fh.write(line)
            fh.flush()
            os.fsync(fh.fileno())


@dataclasses.dataclass
class RefineJob:
    """The options of one ``gssc refine`` run (see the module docstring)."""

    dataset: Path
    base_predictions: Path
    output: Path
    split: str = "valid"
    sequences: Sequence[str] | None = None
    steps: int = 1
    tta: str = "none"
    workers: int = 1
    resume: bool = False
    zip_path: Path | None = None
    retries: int = 2
    backoff_s: float = 0.5
    description: str | None = None
    base_layout: str | None = None  # None: detect; "semantickitti" or "refiner" when a root holds both

    def frames(self) -> list[Frame]:
        """Every frame of the job; raises one :class:`MissingFilesError` listing every missing
        input file (sweeps or base predictions) before any work starts."""
        frames = list_frames(self.dataset, self.split, self.sequences, require=("occupancy",))
        if not frames:
            raise RefineError(
                f"no frames (voxels/*.bin) under {self.dataset} for split {self.split!r}"
                + (f", sequences {list(self.sequences)}" if self.sequences else "")
            )
        self.base_folder().check_frames([f.key for f in frames])
        return frames

    def base_folder(self) -> PredictionFolder:
        """The base predictions (SemanticKITTI layout, or the official refiner's ``XX/NNNNNN_pred.npy``)."""
        return PredictionFolder(self.base_predictions, layout=self.base_layout)

    def job_spec(self, refiner_identity: dict) -> dict:
        return {"refiner": refiner_identity, "steps": self.steps, "tta": self.tta}


def plan_frames(job: RefineJob, frames: list[Frame], identity: dict) -> tuple[list[Frame], int, DoneLog]:
    """Prepare the output folder; returns (frames still to do, frames verified done, done log)."""
    state = job.output / STATE_DIR
    state.mkdir(parents=True, exist_ok=True)
    spec = job.job_spec(identity)
    done_log = DoneLog(state)
    job_file = state / JOB_FILE
    for f in {f.prediction_path(job.output).parent for f in frames}:
        for stale in f.glob(".*.tmp") if f.is_dir() else ():
            stale.unlink(missing_ok=True)  # left by a killed run
    if job.resume and job_file.is_file():
        previous = json.loads(job_file.read_text())
        if previous != spec:
            raise RefineError(
                f"{job.output} was written by a different job ({previous}); this run is {spec}. "
                "Use the same options to resume, or a fresh --output"
            )
        recorded = done_log.load()
        todo, verified = [], 0
        for f in frames:
            path = f.prediction_path(job.output)
            sha = recorded.get(f.key)
            if sha and path.is_file() and path.stat().st_size == LABEL_BYTES and sha256_file(path) == sha:
                verified += 1
            else:
                todo.append(f)
        log.info("resume: %d of %d frames already written and verified", verified, len(frames))
        return todo, verified, done_log
    write_atomic(job_file, json.dumps(spec, sort_keys=True).encode())
    done_log.reset()
    return list(frames), 0, done_log


def with_retries(fn: Callable[[], str], retries: int, backoff_s: float, key: str) -> str:
    """``fn()`` with up to ``retries`` retries after ``backoff_s * 2**k`` seconds; the last error propagates."""
    for attempt in range(retries + 1):
        try:
            return fn()
        except Exception as exc:  # noqa: BLE001 - every failure is retried, then reported
            if attempt == retries:
                raise
            delay = backoff_s * 2**attempt
            log.warning(
                "frame %s failed (%s: %s); retry %d/%d in %.1f s",
                key,
                type(exc).__name__,
                exc,
                attempt + 1,
                retries,
                delay,
            )
            time.sleep(delay)
    raise AssertionError("unreachable")


def finish_zip(job: RefineJob, frames: list[Frame], report: RefineReport) -> None:
    """Write and check the submission zip when asked and every frame is done."""
    from clients.submission import check_submission_zip, frames_by_sequence, write_submission_zip

    if job.zip_path is None:
        return
    if not report.ok:
        log.error("not writing %s: %d frame(s) failed", job.zip_path, len(report.failed))
        return
    write_submission_zip(job.output, job.zip_path, frames, split=job.split, description=job.description)
    check_submission_zip(job.zip_path, frames_by_sequence(frames), split=job.split)
    report.zip_path = str(job.zip_path)
    log.info("submission zip %s passes the validator's rules (%d frames)", job.zip_path, len(frames))


def run_refine(job: RefineJob, refiner: FrameRefiner) -> RefineReport:
    """Run ``job`` with ``refiner`` on a thread pool of ``job.workers``; see the module docstring."""
    if job.tta not in TTA_MODES:
        raise RefineError(f"--tta must be 'none' or 'd4', got {job.tta!r}")
    if job.steps < 1:
        raise RefineError(f"--steps must be >= 1, got {job.steps}")
    if job.workers < 1:
        raise RefineError(f"--workers must be >= 1, got {job.workers}")
    t0 = time.perf_counter()
    frames = job.frames()
    todo, verified, done_log = plan_frames(job, frames, refiner.identity)
    report = RefineReport(total=len(frames), resumed=verified)
    base = job.base_folder()

    def work(frame: Frame) -> str:
        return with_retries(
            lambda: refine_frame(frame, base, job.output, refiner, job.steps, job.tta),
            job.retries,
            job.backoff_s,
            frame.key,
        )

    with (
        tqdm(total=len(frames), initial=verified, unit="frame", desc="refine") as bar,
        cf.ThreadPoolExecutor(max_workers=job.workers) as pool,
    ):
        futures = {pool.submit(work, f): f for f in todo}
        for fut in cf.as_completed(futures):
            frame = futures[fut]
            try:
                done_log.record(frame.key, fut.result())
                report.refined += 1
            except Exception as exc:  # noqa: BLE001
                report.failed[frame.key] = f"{type(exc).__name__}: {exc}"
                log.error("frame %s failed after %d attempts: %s", frame.key, job.retries + 1, exc)
            bar.update(1)
    report.seconds = time.perf_counter() - t0
    finish_zip(job, frames, report)
    return report
