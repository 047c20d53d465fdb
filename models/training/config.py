"""Training configuration: one YAML file per run (``models/configs/train/*.yaml``).

Top-level keys: ``task`` (base | refiner | sgsc), ``name``, ``seed``, ``model``, ``data``,
``optim``, ``loss``, ``schedule``, ``output``, ``notes``. Unknown keys raise, naming the key, so a
typo never silently falls back to a default.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import yaml

TASKS = ("base", "refiner", "sgsc")


def _strict(cls, d: dict | None, where: str):
    d = dict(d or {})
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - known)
    if unknown:
        raise ValueError(f"{where}: unknown keys {unknown}; known: {sorted(known)}")
    return cls(**d)


@dataclasses.dataclass
class ModelSection:
    architecture: str
    config: dict = dataclasses.field(default_factory=dict)
    channels_last: bool = False  # train on channels-last activations where the model offers it
    # warm start (fine-tuning): a .safetensors file, or a checkpoint directory (its model.safetensors),
    # whose weights initialise the model before step 0; a resumed run reads its state.pt instead
    init_from: str | None = None


@dataclasses.dataclass
class DataSection:
    sources: list = dataclasses.field(default_factory=list)
    crop_xy: list | None = None
    crop_around_occupied: bool = False  # centre crops on a random observed voxel
    flips: bool = True
    rot90: bool = True
    weighted: bool = False


@dataclasses.dataclass
class OptimSection:
    optimizer: str = "adamw"  # adamw | adam
    lr: float = 1e-4
    weight_decay: float = 0.01
    betas: list = dataclasses.field(default_factory=lambda: [0.9, 0.999])
    lr_schedule: str = "cosine"  # cosine | exponential_epoch | constant
    min_lr: float = 1e-6  # cosine floor
    gamma: float = 0.98  # exponential_epoch: lr × gamma per epoch of the pool
    grad_clip: float | None = 1.0
    steps: int = 1000
    batch_size: int = 4  # global batch (over all processes)
    micro_batch: int = 1  # samples per forward (gradient accumulation inside a step)
    ema_decay: float = 0.9999
    time_limit_s: float | None = None  # stop (checkpointed, resumable) once this much wall time is spent


@dataclasses.dataclass
class ScheduleSection:
    num_timesteps: int = 100
    beta_start: float = 1e-4
    beta_end: float = 0.1


@dataclasses.dataclass
class OutputSection:
    dir: str = "runs/train"
    log_every: int = 10
    checkpoint_every: int = 100
    export_dir: str | None = None
    onnx: bool = False
    deploy_weights: str = "ema"  # ema | live: which weights the export offers to deployment

    def __post_init__(self):
        if self.deploy_weights not in ("ema", "live"):
            raise ValueError(f"output.deploy_weights must be 'ema' or 'live', got {self.deploy_weights!r}")


@dataclasses.dataclass
class TrainConfig:
    task: str
    name: str
    model: ModelSection
    data: DataSection
    optim: OptimSection
    output: OutputSection
    seed: int = 42
    loss: dict = dataclasses.field(default_factory=dict)
    schedule: ScheduleSection = dataclasses.field(default_factory=ScheduleSection)
    notes: str = ""

    def __post_init__(self):
        if self.task not in TASKS:
            raise ValueError(f"task must be one of {TASKS}, got {self.task!r}")
        if self.optim.batch_size < 1 or self.optim.micro_batch < 1 or self.optim.steps < 1:
            raise ValueError("optim.batch_size, optim.micro_batch and optim.steps must be >= 1")
        if not self.data.sources:
            raise ValueError("data.sources must list at least one dataset root")

    @classmethod
    def from_dict(cls, d: dict, *, base_dir: str | os.PathLike | None = None) -> "TrainConfig":
        d = dict(d)
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"training config: unknown top-level keys {unknown}; known: {sorted(known)}")
        for key in ("task", "name", "model", "data"):
            if key not in d:
                raise ValueError(f"training config: missing required key {key!r}")
        return cls(
            task=d["task"],
            name=d["name"],
            seed=int(d.get("seed", 42)),
            model=_strict(ModelSection, d["model"], "model"),
            data=_strict(DataSection, d["data"], "data"),
            optim=_strict(OptimSection, d.get("optim"), "optim"),
            output=_strict(OutputSection, d.get("output"), "output"),
            loss=dict(d.get("loss") or {}),
            schedule=_strict(ScheduleSection, d.get("schedule"), "schedule"),
            notes=str(d.get("notes", "")),
        )

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def load_config(path: str | os.PathLike, overrides: dict | None = None) -> TrainConfig:
    """Read a YAML training config; ``overrides`` maps dotted keys (``optim.steps``) to values."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"training config {path} does not exist")
    with path.open() as fh:
        data = yaml.safe_load(fh)
    if not isinstance(data, dict):
        raise ValueError(f"{path}: a training config is a YAML mapping, got {type(data).__name__}")
    for dotted, value in (overrides or {}).items():
        node = data
        *parents, leaf = dotted.split(".")
        for p in parents:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ValueError(f"override {dotted}: {p} is not a mapping")
        node[leaf] = value
    return TrainConfig.from_dict(data)
