"""``gssc refine --ray``: the batch refinement of :mod:`clients.refine` on Ray Data.

The frames become a Ray Dataset of ``{sequence, frame_id}`` rows; ``map_batches`` runs them through an
actor pool whose actors each hold one loaded refiner (:class:`RefineActor`), so the checkpoint is
loaded and verified once per actor, not once per frame. Each actor reads the sweep and the base
prediction from the shared file system and writes the refined prediction with the same atomic
write and the same per-frame function as the local run, so the files are byte-identical to it.
The driver records every finished frame in the same ``done.jsonl``, so a Ray run can be resumed
locally and the other way round; failed frames are retried inside the actor and then reported.
"""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from clients.refine import (
    LocalRefiner,
    RefineError,
    RefineJob,
    RefineReport,
    check_refiner_card,
    finish_zip,
    plan_frames,
    refine_frame,
    refiner_identity,
    resolve_execution_path,
    with_retries,
)
from models.bases.precomputed import PredictionFolder
from models.checkpoints import ModelCard, verify_files
from models.semkitti import Frame

log = logging.getLogger(__name__)


class RefineActor:
    """One Ray actor: loads the refiner once, then refines batches of frames.

    ``__call__`` takes a batch ``{"sequence": [..], "frame_id": [..]}`` (numpy columns) and returns
    ``{"frame": [..], "sha256": [..], "error": [..]}`` (an empty string where there is none)."""

    def __init__(
        self,
        model_dir: str,
        dataset: str,
        base_predictions: str,
        output: str,
        steps: int,
        tta: str,
        retries: int,
        backoff_s: float,
        device: str = "cpu",
        threads: int = 1,
        base_layout: str | None = None,
        execution_path: str = "eager",
    ):
        self.refiner = LocalRefiner(model_dir, device=device, threads=threads, execution_path=execution_path)
        self.dataset, self.output = Path(dataset), Path(output)
        self.base = PredictionFolder(base_predictions, layout=base_layout)
        self.steps, self.tta, self.retries, self.backoff_s = steps, tta, retries, backoff_s

    def __call__(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        keys, hashes, errors = [], [], []
        for seq, fid in zip(batch["sequence"], batch["frame_id"]):
            frame = Frame(self.dataset, str(seq), str(fid))
            keys.append(frame.key)
            try:
                sha = with_retries(
                    lambda frame=frame: refine_frame(frame, self.base, self.output, self.refiner, self.steps, self.tta),
                    self.retries,
                    self.backoff_s,
                    frame.key,
                )
                hashes.append(sha)
                errors.append("")
            except Exception as exc:  # noqa: BLE001 - reported by the driver, never dropped
                hashes.append("")
                errors.append(f"{type(exc).__name__}: {exc}")
        return {"frame": np.array(keys), "sha256": np.array(hashes), "error": np.array(errors)}


def _init_ray(address: str | None, num_cpus: int | None):
    import ray

    if ray.is_initialized():
        return ray, False
    kwargs = {"log_to_driver": False, "include_dashboard": False}
    if address in (None, "local"):
        ray.init(num_cpus=num_cpus, **kwargs)
    else:
        ray.init(address=address, **kwargs)
    return ray, True


def run_refine_ray(
    job: RefineJob,
    model_dir: str | os.PathLike,
    *,
    address: str | None = "local",
    num_cpus: int | None = None,
    device: str = "cpu",
    threads: int | None = None,
    execution_path: str | None = None,
) -> RefineReport:
    """Run ``job`` on Ray: ``job.workers`` actors, each holding the refiner from ``model_dir`` on
    ``execution_path`` (``auto`` / None resolved here, on the driver, so every actor runs the same path)
    and reserving ``threads`` CPUs (default 1) for as many torch threads.

    ``address``: ``"local"`` (start a local Ray instance with ``num_cpus`` CPUs), ``"auto"`` (the
    cluster this process runs on) or a ``ray://`` / ``host:port`` address. Outputs equal a local run
    with the same ``--threads`` byte for byte (see :class:`clients.refine.LocalRefiner`)."""
    t0 = time.perf_counter()
    model_dir = Path(model_dir).resolve()
    threads = int(threads or 1)
    # Verify the checkpoint on the driver before any actor starts; the job's identity (weights,
    # device, threads) is the one each actor's LocalRefiner has, so local and Ray runs resume each other.
    card = ModelCard.read(model_dir)
    verify_files(model_dir, card)
    check_refiner_card(card, model_dir)
    execution_path = resolve_execution_path(execution_path, card, device, model_dir)  # its gate.json
    identity = refiner_identity(card, device, threads, execution_path)
    frames = job.frames()
    todo, verified, done_log = plan_frames(job, frames, identity)
    report = RefineReport(total=len(frames), resumed=verified)
    if todo:
        ray, started = _init_ray(address, num_cpus)
        try:
            ds = ray.data.from_items(
                [{"sequence": f.sequence, "frame_id": f.frame_id} for f in todo], override_num_blocks=len(todo)
            )
            results = ds.map_batches(
                RefineActor,
                fn_constructor_kwargs=dict(
                    model_dir=str(model_dir),
                    dataset=str(job.dataset.resolve()),
                    base_predictions=str(job.base_predictions.resolve()),
                    output=str(job.output.resolve()),
                    steps=job.steps,
                    tta=job.tta,
                    retries=job.retries,
                    backoff_s=job.backoff_s,
                    device=device,
                    threads=threads,
                    base_layout=job.base_layout,
                    execution_path=execution_path,
                ),
                batch_size=1,
                concurrency=max(1, min(job.workers, len(todo))),
                num_cpus=threads,
                batch_format="numpy",
            )
            with tqdm(total=len(frames), initial=verified, unit="frame", desc="refine (ray)") as bar:
                for row in results.iter_rows():
                    key, sha, err = str(row["frame"]), str(row["sha256"]), str(row["error"])
                    if err:
                        report.failed[key] = err
                        log.error("frame %s failed: %s", key, err)
                    else:
                        done_log.record(key, sha)
                        report.refined += 1
                    bar.update(1)
        finally:
            if started:
                ray.shutdown()
    missing = {f.key for f in todo} - set(report.failed) - set(done_log.load())
    for key in sorted(missing):  # a frame Ray never answered for is a failure, never a silent gap
        report.failed[key] = "no result came back from the Ray job"
    if report.refined + report.resumed + len(report.failed) != report.total:
        raise RefineError(f"Ray job accounting is off: {report.to_dict()}")
    report.seconds = time.perf_counter() - t0
    finish_zip(job, frames, report)
    return report
