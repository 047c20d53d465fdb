"""The model repository the service loads: a directory holding one folder per model
(``<name>/config.json`` + safetensors, as written by ``models.checkpoints.save_checkpoint``) and
``deployment.json`` naming the default base and refiner::

    {"base": "lmscnet-zoo", "refiner": "s2d2-zoo"}

Every model is loaded (sha256 verified by ``load_checkpoint``) and checked against the served grid;
pipelines are built per (refiner, base) pair on first use and cached; the pairs of one refiner share
its execution backend (``execution_path``; ``auto`` = the fastest path the refiner's stored fidelity
gate allows, compiled once at warm-up). Owns no math: the composition is
``models.pipeline.RefinementPipeline``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from models.bases.gate import base_path_setting
from models.deployment import DEPLOYMENT_FILE, read_deployment
from models.deployment import ZOO_DIR as BUNDLED_REPOSITORY
from models.semkitti import CLASS_NAMES, VRU_CLASSES
from service.errors import BadInput, NotFound

logger = logging.getLogger(__name__)

CLIENT_BASE = "client"  # the base name meaning "the client sent its own base prediction"


class RepositoryError(RuntimeError):
    """The model repository cannot be served (missing files, wrong grid, unknown defaults)."""


BF16_PATHS = ("bf16", "bf16_autocast")


def resolve_execution_path(path: str, dtype: str) -> str:
    """The refiner's execution path for the ``dtype`` setting: bfloat16 turns eager and the default
    ``auto`` into bf16 autocast (the dtype setting is the older, explicit choice); an explicit path
    must agree with the dtype."""
    if dtype == "bfloat16":
        if path in ("eager", "auto"):
            return "bf16_autocast"
        if path not in BF16_PATHS:
            raise RepositoryError(f"dtype bfloat16 needs execution path eager, bf16 or bf16_autocast, not {path!r}")
    elif path in BF16_PATHS:
        raise RepositoryError(f"execution path {path!r} computes in bfloat16; set dtype=bfloat16 as well")
    return path


@dataclass
class LoadedModel:
    card: Any  # models.checkpoints.ModelCard
    module: torch.nn.Module
    directory: Path

    @property
    def name(self) -> str:
        return self.card.name

    @property
    def kind(self) -> str:
        return self.card.kind


def validated_vru_iou(card: Any) -> tuple[float, float, float] | None:
    """(person, bicyclist, motorcyclist) IoU fractions from a card's validated metrics, or None.

    Reads ``metrics["per_class"]`` (the ``gssc eval --json`` schema: class name -> IoU in percent) or
    ``metrics["per_class_iou"]`` (fractions; a mapping class name -> IoU or a list of 20 IoUs)."""
    metrics = getattr(card, "metrics", None) or {}
    if "per_class" in metrics:
        per_class, scale = metrics["per_class"], 0.01
    elif "per_class_iou" in metrics:
        per_class, scale = metrics["per_class_iou"], 1.0
    else:
        return None
    try:
        if isinstance(per_class, dict):
            values = [float(per_class[CLASS_NAMES[c]]) * scale for c in VRU_CLASSES]
        else:
            if len(per_class) != len(CLASS_NAMES):
                return None
            values = [float(per_class[c]) * scale for c in VRU_CLASSES]
    except (KeyError, TypeError, ValueError):
        return None
    if any(not (0.0 <= v <= 1.0) for v in values):
        logger.warning("model %s: validated VRU IoUs %s are not fractions; no DW-IoU estimate", card.name, values)
        return None
    return tuple(values)  # type: ignore[return-value]


PROVENANCE_PATHS = ("weights", "source")  # provenance entries that hold a file path on the server


def public_provenance(provenance: dict, repository: Path) -> dict:
    """``provenance`` with its file paths shown relative to the model ``repository`` (None for one outside
    it): a client learns which file of the repository was read, not the server's directory layout."""
    shown = dict(provenance)
    for key in PROVENANCE_PATHS:
        if isinstance(shown.get(key), str):
            path = Path(shown[key])
            inside = path.is_absolute() and path.is_relative_to(repository.resolve())
            shown[key] = str(path.relative_to(repository.resolve())) if inside else None
    return shown


def card_summary(model: LoadedModel, default: bool, execution_path: str | None = None) -> dict:
    """The public description of a model (``GET /v1/models``): its card, plus where it serves and, for
    a refiner, the execution path it runs on (``None`` until its backend is built)."""
    card = dataclasses.asdict(model.card) if dataclasses.is_dataclass(model.card) else dict(vars(model.card))
    card["provenance"] = public_provenance(card.get("provenance") or {}, model.directory.parent)
    card["default"] = default
    card["execution_path"] = execution_path  # refiners and bases alike
    vru = validated_vru_iou(model.card)
    card["validated_vru_iou"] = list(vru) if vru is not None else None
    return json.loads(json.dumps(card, default=str))


class ModelRepository:
    """Loads and serves the models of one repository directory."""

    def __init__(
        self,
        root: Path | None,
        *,
        grid_shape: tuple[int, int, int],
        device: str = "cpu",
        dtype: str = "float32",
        execution_path: str = "eager",
        torch_threads: int | None = None,
        compile_cache_dir: Path | None = None,
        base_execution_path: str = "auto",
    ):
        self.torch_threads = torch_threads
        self.compile_cache_dir = compile_cache_dir  # None: models.backends.compile_cache's default
        self.root = Path(root) if root is not None else BUNDLED_REPOSITORY
        self.grid_shape = tuple(grid_shape)
        self.device = device
        self.dtype = dtype
        self.execution_path = execution_path
        # eager means exact float32 for every stage; otherwise the bases' own setting (auto: gated)
        self.base_execution_path = base_path_setting(execution_path, base_execution_path)
        self.models: dict[str, LoadedModel] = {}
        self.default_base: str | None = None
        self.default_refiner: str | None = None
        self._pipelines: dict[tuple[str, str], Any] = {}
        self._backends: dict[str, tuple[str, Any]] = {}  # refiner -> (resolved path name, backend)
        self._base_runners: dict[str, Any] = {}  # base -> models.bases.paths.BaseRunner (.path: its path)
        self._lock = threading.Lock()

    # --- loading
    def load(self) -> None:
        import models.bases  # noqa: F401  registers the base architectures
        import models.refiner  # noqa: F401  registers the refiner architecture
        from models.checkpoints import is_model_folder, load_checkpoint

        deployment_path = self.root / DEPLOYMENT_FILE
        try:
            deployment = read_deployment(self.root)
        except (FileNotFoundError, ValueError) as exc:
            raise RepositoryError(f"model repository {self.root}: {exc}") from None
        # project folders (<name>/config.json) and official run directories as they ship
        directories = sorted(p for p in self.root.iterdir() if p.is_dir() and is_model_folder(p))
        if not directories:
            raise RepositoryError(
                f"model repository {self.root}: no model folders (<name>/config.json, or an "
                "official run directory with model_ema.safetensors or a torch checkpoint)"
            )
        for directory in directories:
            module, card = load_checkpoint(directory)
            if tuple(card.grid) != self.grid_shape:
                raise RepositoryError(
                    f"{directory}: model grid {tuple(card.grid)} differs from the served grid "
                    f"{self.grid_shape} (setting grid_shape)"
                )
            divisor = int(getattr(getattr(module, "config", None), "grid_divisor", 1) or 1)
            if card.kind == "refiner" and any(g % divisor for g in self.grid_shape):
                raise RepositoryError(
                    f"{directory}: refiner {card.name} needs a grid divisible by {divisor}, "
                    f"the served grid is {self.grid_shape}"
                )
            if card.kind not in ("base", "refiner"):
                logger.info("skipping %s: kind %r is not served", directory, card.kind)
                continue
            if card.name in self.models:
                raise RepositoryError(f"two models named {card.name!r} in {self.root}")
            module.to(self.device).eval()
            self.models[card.name] = LoadedModel(card, module, directory)
            logger.info("loaded %s %s from %s", card.kind, card.name, directory)
        by_directory = {m.directory.name: name for name, m in self.models.items()}

        def default(kind: str) -> str | None:
            value = deployment[kind]  # a model name or its folder name
            return by_directory.get(value, value) if value not in self.models else value

        self.default_base = default("base")
        self.default_refiner = default("refiner")
        if self.default_refiner not in self.refiner_names():
            raise RepositoryError(
                f"{deployment_path}: default refiner {self.default_refiner!r} is not among the "
                f"loaded refiners {self.refiner_names()}"
            )
        if self.default_base is not None and self.default_base not in self.base_names():
            raise RepositoryError(
                f"{deployment_path}: default base {self.default_base!r} is not among the "
                f"loaded bases {self.base_names()}"
            )

    def refiner_names(self) -> list[str]:
        return sorted(n for n, m in self.models.items() if m.kind == "refiner")

    def base_names(self) -> list[str]:
        return sorted(n for n, m in self.models.items() if m.kind == "base")

    # --- resolving request parameters
    def resolve(self, model: str | None, base: str | None, client_base: bool) -> tuple[str, str]:
        """(refiner name, base name or ``CLIENT_BASE``); 404 naming the known models otherwise."""
        refiner = model or self.default_refiner
        if refiner not in self.refiner_names():
            raise NotFound(f"unknown model {refiner!r}; known models: {', '.join(self.refiner_names())}")
        if client_base:
            if base not in (None, CLIENT_BASE):
                raise BadInput(
                    f"base={base!r} conflicts with the base prediction in the request; "
                    f"omit base or pass base={CLIENT_BASE}"
                )
            return refiner, CLIENT_BASE
        base = base or self.default_base
        if base == CLIENT_BASE:
            raise BadInput(f"base={CLIENT_BASE} needs a base prediction in the request")
        if base not in self.base_names():
            raise NotFound(
                f"unknown base {base!r}; known bases: {', '.join(self.base_names())}, or send a base prediction"
            )
        return refiner, base

    def pipeline(self, refiner: str, base: str):
        """The cached ``RefinementPipeline`` for this pair (``base == CLIENT_BASE``: client labels)."""
        key = (refiner, base)
        with self._lock:
            if key not in self._pipelines:
                self._pipelines[key] = self._build_pipeline(refiner, base)
            return self._pipelines[key]

    def execution_path_of(self, name: str) -> str | None:
        """The path refiner or base ``name`` runs on (``auto`` resolved), or None before it is built."""
        if name in self._base_runners:
            return self._base_runners[name].path
        entry = self._backends.get(name)
        return entry[0] if entry else None

    def _base_runner(self, base: str):
        """The base on its execution path, built once and shared by all its pipelines. ``auto``: the
        fastest path its gate record (``gate.json`` beside its weights, for these weights' sha256)
        measured and passed; no record: exact float32 eager."""
        if base not in self._base_runners:
            from models.bases.gate import base_path_for_card
            from models.bases.paths import BASE_PATHS, build_base_runner

            model = self.models[base]
            try:  # the same choice as RefinementPipeline.from_pretrained's (and its log line)
                path = base_path_for_card(
                    self.base_execution_path, model.module, model.card, model.directory, self.device
                )
            except ValueError as exc:
                raise RepositoryError(f"base {base}: {exc} (setting base_execution_path)") from None
            if BASE_PATHS.get(path).compiles:
                self._use_compile_cache()
            try:
                runner = build_base_runner(path, model.module, self.device)
            except ValueError as exc:
                raise RepositoryError(f"base {base}: {exc} (setting base_execution_path)") from None
            self._base_runners[base] = runner
        return self._base_runners[base]

    def _use_compile_cache(self) -> None:
        """A persistent compile cache (refiners and bases alike): a restart reuses the kernels compiled
        at the last warm-up."""
        from models.backends.compile_cache import use_compile_cache

        try:
            use_compile_cache(self.compile_cache_dir)
        except ValueError as exc:
            raise RepositoryError(f"setting compile_cache_dir: {exc}") from None

    def base_compiles(self, base: str) -> bool:
        from models.bases.paths import BASE_PATHS

        path = self.execution_path_of(base)
        return bool(path and BASE_PATHS.get(path).compiles)

    def _backend(self, refiner: str):
        """The refiner's backend, built once and shared by all its pipelines (one compilation); the
        pipelines run one at a time (the batcher's single worker, or warm-up before it starts)."""
        if refiner not in self._backends:
            from models.backends.paths import EXECUTION_PATHS, build_backend, path_for_card

            loaded = self.models[refiner]
            # auto: the fastest path this refiner's stored fidelity gate (for these weights) allows
            path = path_for_card(
                resolve_execution_path(self.execution_path, self.dtype), loaded.card, self.device, loaded.directory
            )
            if EXECUTION_PATHS.get(path).compiles:
                self._use_compile_cache()  # a bad directory: a RepositoryError naming the setting
            backend = build_backend(path, loaded.module, self.device)
            if self.device == "cpu" and self.execution_path == "auto":
                from models.backends.paths import native_bf16

                logger.info("refiner %s runs on execution path %s (auto; %s)", refiner, path, native_bf16()[1])
            else:
                logger.info("refiner %s runs on execution path %s", refiner, path)
            self._backends[refiner] = (path, backend)
        return self._backends[refiner][1]

    def compiles(self, refiner: str) -> bool:
        """Whether the refiner's path compiles per input signature on first use."""
        from models.backends.paths import EXECUTION_PATHS

        path = self.execution_path_of(refiner)
        return bool(path and path in EXECUTION_PATHS and EXECUTION_PATHS.get(path).compiles)

    def _build_pipeline(self, refiner: str, base: str):
        from models.pipeline import RefinementPipeline

        loaded = self.models[refiner]
        base_module = None if base == CLIENT_BASE else self._base_runner(base)
        backend = self._backend(refiner)  # built first: execution_path_of names its path
        return RefinementPipeline.from_pretrained(  # shares the refiner's backend and the base's runner
            loaded.directory,
            backend=backend,
            execution_path=self.execution_path_of(refiner),
            base=base_module,
            device=self.device,
        )

    def apply_threads(self) -> None:
        """Apply the torch thread setting in the calling thread (OpenMP settings are per thread)."""
        if self.torch_threads and torch.get_num_threads() != self.torch_threads:
            torch.set_num_threads(self.torch_threads)

    # --- warm-up
    def warm_up(self, runs: int = 1, max_batch_size: int = 1) -> dict[tuple[str, str, int], float]:
        """Build the pipeline of every refiner with every base (and the client base), then run ``runs``
        dummy requests through each refiner's default ones, so the first real request pays no lazy
        initialisation and a backend that cannot be built fails here, before readiness. A compiling
        path runs N = 2 there: the first step and the later steps are two compiled graphs; it also runs
        one batch of every size 2 .. ``max_batch_size`` (the batcher's limit), since each batch size is
        a graph of its own (compiled with static shapes). The client labels' pipeline shares the
        refiner's backend, so once the base's pipeline has compiled its graphs it runs the default
        request (one step) only.
        Returns the seconds of the last run per (refiner, base, steps): the batcher's first service
        time estimates (``Retry-After`` on a cold server)."""
        for refiner in self.refiner_names():
            for base in self.base_names() + [CLIENT_BASE]:
                self.pipeline(refiner, base)
        timings: dict[tuple[str, str, int], float] = {}
        if runs <= 0:
            return timings
        self.apply_threads()
        occupancy = np.zeros(self.grid_shape, dtype=bool)
        occupancy[: self.grid_shape[0] // 4, :, : max(1, self.grid_shape[2] // 8)] = True  # a ground slab
        base_labels = np.where(occupancy, 9, 0).astype(np.uint8)  # road
        # The exact reformulation takes a level's LiDAR conditioning in sparse form below 10 % active
        # sites and dense above (FastS2D2Denoiser.structured_level), a compiled graph each: a scene
        # active at 1 voxel in 8 compiles the dense form of every level, the slab the sparse one.
        dense = np.zeros(self.grid_shape, dtype=bool)
        dense[::2, ::2, ::2] = True
        for refiner in self.refiner_names():
            compiled = False  # the refiner's graphs (both forms, every batch size) are compiled
            for base in ([self.default_base] if self.default_base else []) + [CLIENT_BASE]:
                pipe = self.pipeline(refiner, base)
                steps = 2 if self.compiles(refiner) else 1
                if compiled and base == CLIENT_BASE:
                    # The pipelines of a refiner share its backend, so the client labels' pipeline meets
                    # graphs the base's pipeline already compiled: one run of the default request warms
                    # what it has of its own (at the full grid on a CPU, a dense run and a batch of each
                    # size would cost half a minute a refiner and compile nothing).
                    for _ in range(runs):
                        started = time.monotonic()
                        pipe(occupancy=occupancy, base_labels=base_labels, steps=1)
                        timings[(refiner, base, 1)] = time.monotonic() - started
                    logger.info("warmed up %s with base %s", refiner, base)
                    continue
                if self.compiles(refiner):
                    pipe(occupancy=dense, base_labels=np.where(dense, 9, 0).astype(np.uint8), steps=steps)
                for _ in range(runs):
                    started = time.monotonic()
                    if base == CLIENT_BASE:
                        pipe(occupancy=occupancy, base_labels=base_labels, steps=steps)
                    else:
                        pipe(occupancy=occupancy, steps=steps)
                    timings[(refiner, base, steps)] = time.monotonic() - started
                if self.compiles(refiner) or (base != CLIENT_BASE and self.base_compiles(base)):
                    from models.pipeline import PipelineRequest

                    one = PipelineRequest(
                        occupancy=occupancy, steps=steps, base_labels=base_labels if base == CLIENT_BASE else None
                    )
                    for size in range(2, max_batch_size + 1):
                        pipe.run_batch([one] * size)
                compiled = self.compiles(refiner)
                logger.info("warmed up %s with base %s", refiner, base)
        return timings
