"""The one composition used by the service, the CLI and the batch job (ARCHITECTURE.md):

base labels (from the frozen base, or given by the client) + the sweep's occupancy -> BEV -> views ->
N correction steps (one denoiser forward per step for the whole batch) -> fused probabilities -> labels.

Arrays at the edges are numpy (uint8 train-id labels, bool occupancy, float32 scan ``[N, 4]``); torch
tensors inside. Grids of any size divisible by the refiner's ``grid_divisor`` work (tests use 32x32x16).
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
import torch

from models.backends import TorchBackend
from models.backends.compile_cache import use_compile_cache
from models.backends.paths import AUTO, EXECUTION_PATHS, build_backend, path_for_card
from models.bases.gate import base_path_for_card, base_path_setting
from models.bases.paths import BASE_PATHS, REFERENCE, build_base_runner
from models.checkpoints import ModelCard, load_checkpoint
from models.deployment import resolve_model_dir
from models.geometry import bev_topmost
from models.labels import labels_and_confidence, one_hot_channels
from models.schedulers import CorrectionScheduler, DiffusionSchedule
from models.tta import TTA_MODES, View, fuse_views, make_view, tta_elements

log = logging.getLogger(__name__)

NUM_CLASSES_DEFAULT = 20


@dataclass
class PipelineRequest:
    """One frame: ``occupancy`` ``[X, Y, Z]`` bool (the sweep; needed when steps >= 1 or no base labels),
    ``base_labels`` ``[X, Y, Z]`` uint8 train ids (client-supplied; else the base runs), ``scan``
    ``[N, 4]`` float32 (for scan-based bases), ``steps`` N >= 0 (0 = base only), ``tta`` "none" | "d4",
    ``bev`` the refiner's BEV condition: "base" (the documented rule, the top-most label of the base per
    column) or "zero" (an all-zero BEV, as the official no-TTA script ``scripts/infer.py`` conditions)."""

    occupancy: np.ndarray | torch.Tensor | None = None
    base_labels: np.ndarray | torch.Tensor | None = None
    scan: np.ndarray | torch.Tensor | None = None
    steps: int = 1
    tta: str = "none"
    return_probs: bool = False
    temperature: float = 1.0
    bev: str = "base"


BEV_MODES = ("base", "zero")


@dataclass
class PipelineOutput:
    """``labels`` ``[X, Y, Z]`` uint8, ``base_labels`` uint8, ``bev`` ``[X, Y]`` uint8 (of the refined
    labels), ``probs`` ``[K, X, Y, Z]`` float32 or None, ``confidence`` ``[X, Y, Z]`` float32 (max fused
    probability; None when steps = 0), ``timings`` seconds per stage: base, bev, refiner, tta, total,
    ``refiner_steps`` (one entry per correction step of a view: its denoiser forward and the
    scheduler's update) and ``refiner_conditioning`` (one entry per view: preparing what its steps
    share, once a view whatever its step count)."""

    labels: np.ndarray
    base_labels: np.ndarray
    bev: np.ndarray
    probs: np.ndarray | None
    confidence: np.ndarray | None
    timings: dict = field(default_factory=dict)


class PipelineCancelled(Exception):
    """Raised by :meth:`RefinementPipeline.run_batch` when its ``cancelled`` check returned True between
    two correction steps (or TTA views): nobody waits for the batch any more. ``steps`` is the number
    of correction steps the batch had run (over all its views), ``last_step_s`` the seconds of the last
    of them (None before the first): about the most a stop can come after the check that would have
    stopped it (a view's first step also waits for its conditioning)."""

    def __init__(self, step_times: list[float]):
        self.steps = len(step_times)
        self.last_step_s = step_times[-1] if step_times else None
        super().__init__(f"cancelled after {self.steps} correction steps")


def _as_tensor(value, name: str) -> torch.Tensor:
    if isinstance(value, torch.Tensor):
        return value.detach().cpu()
    if isinstance(value, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(value))
    raise TypeError(f"{name} must be a numpy array or torch tensor, got {type(value).__name__}")


class RefinementPipeline:
    """``RefinementPipeline(refiner, base=None, schedule=None, device="cpu")``.

    ``refiner``: a :class:`~models.backends.base.DenoiserBackend` (or an ``S2D2Denoiser``, wrapped in the
    eager torch backend); the pipeline holds each view's conditioning (``refiner.prepare``) for its
    correction steps (``refiner.step``, ``first=True`` on the first, where the state is the one-hot base);
    ``base``: an ``SSCBase`` (``forward(occupancy [B,1,X,Y,Z], scans) -> logits``) or None when base labels
    always come from the client."""

    def __init__(
        self,
        refiner,
        base=None,
        schedule: DiffusionSchedule | None = None,
        device="cpu",
        num_classes: int | None = None,
    ):
        if isinstance(refiner, torch.nn.Module):
            refiner = TorchBackend(refiner, device)
        self.refiner = refiner
        self.base = base.eval() if base is not None else None
        self.schedule = schedule or DiffusionSchedule()
        self.device = torch.device(device)
        config = getattr(refiner, "config", None)
        self.num_classes = int(num_classes or getattr(config, "num_classes", NUM_CLASSES_DEFAULT))
        self.grid_divisor = int(getattr(config, "grid_divisor", 16))
        # what from_pretrained assembled (None: built from parts by hand)
        self.card = self.model_dir = self.execution_path = self.base_execution_path = None
        self._shapes_run: set[tuple] = set()  # (grid, batch size, base runs): compiling paths log a new one

    @classmethod
    def from_pretrained(
        cls,
        refiner: str | os.PathLike | None = None,
        *,
        repository: str | os.PathLike | None = None,
        base=None,
        execution_path: str = AUTO,
        base_execution_path: str | None = None,
        device: str = "cpu",
        use_ema: bool = True,
        compile_cache_dir: str | os.PathLike | None = None,
        card=None,
        module=None,
        backend=None,
    ) -> "RefinementPipeline":
        """The one way a pipeline is assembled: it loads the models and decides how each one runs, the
        way the service does (the service, ``gssc refine``, ``gssc heldout``, ``gssc baselines``, the
        validation scripts and ``deploy/gpu_bench.py`` all come here).

        ``refiner``: a model directory (a project folder with ``config.json``, or an official run
        directory / checkpoint file), a model name in ``repository`` (default the bundled
        ``models/zoo``), or None for the refiner its ``deployment.json`` names; loaded here (hashes
        verified; EMA weights unless ``use_ema=False``). ``base``: None (base labels come with each
        request), a directory / name in ``repository`` / ``"default"`` (the deployment's base, loaded
        here), or a base module or runner (used as is).

        ``execution_path``: the refiner's path, a name in :data:`models.backends.paths.EXECUTION_PATHS`
        or ``auto`` (the fastest path its fidelity gate record, ``gate.json`` beside its weights, allows
        on ``device``). ``base_execution_path``: the base's, a name in
        :data:`models.bases.paths.BASE_PATHS` or ``auto`` (the fastest path its gate record passed);
        None: ``auto``, or ``eager`` when ``execution_path`` is ``eager`` (every stage exact float32).
        A compiling path gets the persistent compile cache (``compile_cache_dir``, default the user
        cache) and compiles on its first call per input shape (logged when it starts).

        Components replace what would be loaded, nothing else: ``module`` the refiner network,
        ``card`` its model card (with ``module`` and no ``refiner``: a network that was never saved,
        such as a training state), ``backend`` an already built refiner backend to share (one
        compilation for several pipelines; ``execution_path`` then names its path).

        The pipeline's ``card``, ``model_dir``, ``execution_path`` and ``base_execution_path`` say what
        was assembled. Raises ``ValueError`` naming the problem (unknown model, not a refiner / base,
        unknown or unavailable path)."""
        model_dir = None if refiner is None and card is not None else resolve_model_dir(refiner, "refiner", repository)
        if module is None and backend is None:
            loaded, loaded_card = load_checkpoint(model_dir, use_ema=use_ema, device=device)
            module, card = loaded, card if card is not None else loaded_card
        elif card is None:
            card = ModelCard.read(model_dir)
        if card.kind != "refiner":
            raise ValueError(f"{model_dir or card.name}: model {card.name!r} is a {card.kind!r}, not a refiner")
        requested = execution_path
        if backend is None:
            execution_path = path_for_card(execution_path, card, device, model_dir)  # auto: by the gate record
            if EXECUTION_PATHS.get(execution_path).compiles:
                use_compile_cache(compile_cache_dir)  # the next process reuses the kernels compiled here
            backend = build_backend(execution_path, module, device)
            log.info("refiner %s runs on execution path %s (asked: %s)", card.name, execution_path, requested)
        base_path = getattr(base, "path", REFERENCE) if base is not None else None
        if isinstance(base, (str, os.PathLike)):
            base_dir = resolve_model_dir(None if base == "default" else base, "base", repository)
            base_module, base_card = load_checkpoint(base_dir, device=device)
            if base_card.kind != "base":
                raise ValueError(f"{base_dir}: model {base_card.name!r} is a {base_card.kind!r}, not a base")
            base_module = base_module.to(device)
            base_path = base_path_for_card(
                base_path_setting(requested, base_execution_path), base_module, base_card, base_dir, device
            )
            if BASE_PATHS.get(base_path).compiles:
                use_compile_cache(compile_cache_dir)
            base = build_base_runner(base_path, base_module, device)
        pipe = cls(backend, base, DiffusionSchedule.from_dict(card.schedule or {}), device=device)
        pipe.card, pipe.execution_path, pipe.model_dir = card, execution_path, model_dir
        pipe.base_execution_path = base_path
        return pipe

    # -- public API ---------------------------------------------------------------------------
    def __call__(
        self,
        occupancy=None,
        base_labels=None,
        scan=None,
        steps: int = 1,
        tta: str = "none",
        return_probs: bool = False,
        temperature: float = 1.0,
        bev: str = "base",
    ) -> PipelineOutput:
        request = PipelineRequest(occupancy, base_labels, scan, steps, tta, return_probs, temperature, bev)
        return self.run_batch([request])[0]

    def run_batch(
        self, requests: Sequence[PipelineRequest], *, cancelled: Callable[[], bool] | None = None
    ) -> list[PipelineOutput]:
        """Refine a batch: requests sharing (grid, steps, tta, temperature) share one denoiser forward per
        step. Returns one output per request, in order. ``cancelled`` (optional) is asked before every
        correction step of every view (so between TTA views too); when it returns True the batch stops
        there with :class:`PipelineCancelled`, at most one step after nobody waits for it."""
        requests = list(requests)
        if not requests:
            return []
        prepared = [self._validate(i, r) for i, r in enumerate(requests)]
        outputs: list[PipelineOutput | None] = [None] * len(requests)
        groups: dict[tuple, list[int]] = {}
        for i, (req, grid) in enumerate(prepared):
            groups.setdefault((grid, req.steps, req.tta, float(req.temperature), req.bev), []).append(i)
        for (grid, steps, tta, temperature, bev), indices in groups.items():
            group = [prepared[i][0] for i in indices]
            for i, out in zip(indices, self._run_group(group, grid, steps, tta, temperature, bev, cancelled)):
                outputs[i] = out
        return outputs  # type: ignore[return-value]

    # -- internals ----------------------------------------------------------------------------
    def _validate(self, index: int, req: PipelineRequest) -> tuple[PipelineRequest, tuple[int, int, int]]:
        who = f"request {index}"
        if not isinstance(req.steps, (int, np.integer)) or isinstance(req.steps, bool) or req.steps < 0:
            raise ValueError(f"{who}: steps must be an integer >= 0, got {req.steps!r}")
        if req.tta not in TTA_MODES:
            raise ValueError(f"{who}: tta must be one of {TTA_MODES}, got {req.tta!r}")
        if not req.temperature > 0:
            raise ValueError(f"{who}: temperature must be > 0, got {req.temperature}")
        if req.bev not in BEV_MODES:
            raise ValueError(f"{who}: bev must be one of {BEV_MODES}, got {req.bev!r}")
        grid = None
        occupancy = base_labels = None
        if req.occupancy is not None:
            occupancy = _as_tensor(req.occupancy, f"{who}: occupancy")
            if occupancy.ndim != 3:
                raise ValueError(f"{who}: occupancy must be [X, Y, Z], got shape {tuple(occupancy.shape)}")
            if occupancy.dtype != torch.bool:
                values = torch.unique(occupancy)
                if not bool(((values == 0) | (values == 1)).all()):
                    raise ValueError(f"{who}: occupancy must be binary, found values {values[:5].tolist()}")
                occupancy = occupancy != 0
            grid = tuple(occupancy.shape)
        if req.base_labels is not None:
            base_labels = _as_tensor(req.base_labels, f"{who}: base_labels")
            if base_labels.ndim != 3:
                raise ValueError(f"{who}: base_labels must be [X, Y, Z], got shape {tuple(base_labels.shape)}")
            if base_labels.is_floating_point() or base_labels.dtype == torch.bool:
                raise ValueError(f"{who}: base_labels must be integer train ids, got {base_labels.dtype}")
            lo, hi = int(base_labels.min()), int(base_labels.max())
            if lo < 0 or hi >= self.num_classes:
                raise ValueError(f"{who}: base_labels must be train ids 0..{self.num_classes - 1}, found {lo}..{hi}")
            if grid is not None and tuple(base_labels.shape) != grid:
                raise ValueError(f"{who}: base_labels shape {tuple(base_labels.shape)} differs from occupancy {grid}")
            grid = tuple(base_labels.shape)
        if base_labels is None:
            if self.base is None:
                raise ValueError(f"{who}: no base model is loaded, so base_labels must be given")
            if occupancy is None:
                raise ValueError(f"{who}: the base needs the sweep's occupancy")
            if getattr(self.base, "needs_scan", False) and req.scan is None:
                raise ValueError(
                    f"{who}: base {type(getattr(self.base, 'module', self.base)).__name__} needs the raw scan"
                )
        if req.steps >= 1 and occupancy is None:
            raise ValueError(f"{who}: the refiner conditions on the sweep: occupancy is required when steps >= 1")
        if grid is None:
            raise ValueError(f"{who}: give occupancy and/or base_labels")
        d = self.grid_divisor
        if req.steps >= 1 and any(g % d for g in grid):
            raise ValueError(f"{who}: grid {grid} must be divisible by {d} on every axis")
        if req.steps >= 1:
            tta_elements(req.tta, grid)
        scan = None if req.scan is None else _as_tensor(req.scan, f"{who}: scan").float()
        checked = PipelineRequest(
            occupancy, base_labels, scan, int(req.steps), req.tta, req.return_probs, float(req.temperature), req.bev
        )
        return checked, grid

    def _log_first_compilation(self, grid, batch: int, base_runs: bool, steps: int) -> None:
        """One log line before a compiling path meets a new input shape: its first call compiles (about a
        minute for the full grid on a CPU; the service does it at warm-up), later calls reuse the graph."""
        key = (grid, batch, base_runs and self.base is not None, steps >= 1)
        if key in self._shapes_run:
            return
        self._shapes_run.add(key)
        stages = []
        if steps >= 1 and self.execution_path in EXECUTION_PATHS and EXECUTION_PATHS.get(self.execution_path).compiles:
            stages.append(f"refiner path {self.execution_path}")
        if key[2] and self.base_execution_path in BASE_PATHS and BASE_PATHS.get(self.base_execution_path).compiles:
            stages.append(f"base path {self.base_execution_path}")
        if stages:
            log.info(
                "compiling %s for grid %s, batch %d: the first call per shape compiles (about a minute for "
                "256x256x32 on a CPU), later calls reuse it",
                " and ".join(stages),
                "x".join(map(str, grid)),
                batch,
            )

    def _run_base(self, reqs: list[PipelineRequest]) -> torch.Tensor:
        need = [i for i, r in enumerate(reqs) if r.base_labels is None]
        labels = [None if r.base_labels is None else r.base_labels.to(torch.int64) for r in reqs]
        if need:
            occ = torch.stack([reqs[i].occupancy for i in need]).unsqueeze(1).to(self.device, torch.float32)
            scans = [reqs[i].scan for i in need] if getattr(self.base, "needs_scan", False) else None
            labels_of = getattr(self.base, "labels", None)  # a compiled base path: its argmax in its graph
            predicted = labels_of(occ, scans) if callable(labels_of) else None
            if predicted is None:
                with torch.inference_mode():
                    logits = self.base(occ, scans)
                if logits.device.type == "cpu":  # the strided argmax is slow on CPU; the same labels, cheaper
                    predicted = labels_and_confidence(logits)[0]
                else:
                    predicted = logits.argmax(dim=1).cpu()
            for j, i in enumerate(need):
                labels[i] = predicted[j].to(torch.int64)
        return torch.stack(labels)

    def _sample(
        self,
        view: View,
        steps: int,
        temperature: float,
        step_times: list,
        conditioning_times: list,
        bev_mode: str = "base",
        final=None,
        cancelled: Callable[[], bool] | None = None,
    ):
        """The correction loop on one view: ``[B, K, X, Y, Z]`` float32 probabilities (x̂_0 of the last step).
        ``step_times`` gets each correction step's seconds (the denoiser forward and the scheduler's
        update, or the last step's ``final``), ``conditioning_times`` (once) the seconds of preparing what
        the view's steps share: its one-hot inputs, the LiDAR encoder and the BEV embedding. Between them
        they hold all of the view's time but the final copy to the CPU.
        ``bev_mode`` "zero": the BEV condition is all zeros (no class set), else the view's base BEV one-hot.
        ``final``: the backend's ``final_labels`` (``models.backends.base``), called for the last step
        instead of ``step`` and the sampler's softmax (temperature 1 only): returns ``(labels, confidence)``."""
        k = self.num_classes
        scheduler = CorrectionScheduler(self.schedule)
        scheduler.set_timesteps(steps)
        start = time.perf_counter()
        x_src = one_hot_channels(view.base_labels, k, self.device)
        bev = one_hot_channels(view.bev, k, self.device)
        if bev_mode == "zero":
            bev = torch.zeros_like(bev)
        lidar = view.lidar.to(self.device)
        x = x_src
        batch = x_src.shape[0]
        if cancelled is not None and cancelled():  # before this view's conditioning, its first step
            raise PipelineCancelled(step_times)
        cond = self.refiner.prepare(x_src, bev, lidar)  # this view's conditioning, held here for its steps
        conditioning_times.append(time.perf_counter() - start)  # once a view: priced apart from the steps
        last = len(scheduler.timesteps) - 1
        for i, t in enumerate(scheduler.timesteps):
            if i and cancelled is not None and cancelled():  # between two correction steps
                raise PipelineCancelled(step_times)
            start = time.perf_counter()
            t_batch = torch.full((batch,), t, dtype=torch.int64, device=self.device)
            if final is not None and i == last:  # x <- x̂_0 = softmax(logits): straight to its argmax and max
                answer = final(x, t_batch, cond, first=i == 0)
                step_times.append(time.perf_counter() - start)
                return answer
            logits = self.refiner.step(x, t_batch, cond, first=i == 0)
            x = scheduler.step(logits.to(self.device), t, x, x_src, temperature=temperature).prev_sample
            step_times.append(time.perf_counter() - start)
        return x

    def _run_group(
        self,
        reqs: list[PipelineRequest],
        grid,
        steps: int,
        tta: str,
        temperature: float,
        bev_mode: str = "base",
        cancelled: Callable[[], bool] | None = None,
    ) -> list[PipelineOutput]:
        total_start = time.perf_counter()
        self._log_first_compilation(grid, len(reqs), any(r.base_labels is None for r in reqs), steps)
        timings = {"base": 0.0, "bev": 0.0, "refiner": 0.0, "tta": 0.0}
        start = time.perf_counter()
        base_labels = self._run_base(reqs)  # [B, X, Y, Z] int64
        timings["base"] = time.perf_counter() - start
        step_times: list[float] = []
        conditioning_times: list[float] = []
        probs = None
        if steps == 0:
            labels = base_labels
        else:
            lidar = torch.stack([r.occupancy for r in reqs]).unsqueeze(1).to(torch.float32)

            def run_view(view: View, final=None):
                start_v = time.perf_counter()
                out = self._sample(view, steps, temperature, step_times, conditioning_times, bev_mode, final, cancelled)
                timings["refiner"] += time.perf_counter() - start_v
                return out if final is not None else out.cpu()

            final = getattr(self.refiner, "final_labels", None)
            if final is not None and tta == "none" and temperature == 1.0 and not any(r.return_probs for r in reqs):
                # the identity view (the request's own frame), its last step straight to labels
                labels, confidence = run_view(make_view(0, base_labels, lidar, timings), final)
            else:
                probs = fuse_views(run_view, base_labels, lidar, tta, timings)
                labels, confidence = labels_and_confidence(probs)
        refined_bev = bev_topmost(labels.numpy())  # numpy: one pass, no int64 temporaries (torch: ~10x slower)
        elapsed = time.perf_counter() - total_start
        outputs = []
        for b, req in enumerate(reqs):
            out_timings = dict(
                timings,
                total=elapsed,
                refiner_steps=list(step_times),
                refiner_conditioning=list(conditioning_times),
                batch_size=len(reqs),
            )
            outputs.append(
                PipelineOutput(
                    labels=labels[b].to(torch.uint8).numpy(),
                    base_labels=base_labels[b].to(torch.uint8).numpy(),
                    bev=refined_bev[b].astype(np.uint8, copy=False),
                    probs=probs[b].numpy().astype(np.float32) if (req.return_probs and probs is not None) else None,
                    confidence=None if steps == 0 else confidence[b].numpy().astype(np.float32, copy=False),
                    timings=out_timings,
                )
            )
        return outputs
