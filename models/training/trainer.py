"""The trainer: AdamW (or Adam) + cosine to a floor, grad-norm clip, EMA every step, exact resume,
deterministic seeds, a tqdm progress bar, a JSONL metrics log, torch DDP through ``torchrun``.

Determinism: step ``s`` of a run with global batch ``G`` trains on the pool positions
``s·G .. s·G + G − 1``; everything random about a position (which frame, its crop and D4 element,
its timestep and draw) is seeded by (seed, position). Under DDP, rank ``r`` of ``W`` takes positions
``s·G + r·G/W ..`` and gradients are averaged; every loss is a mean of per-sample losses, so ``W``
processes train exactly like one process holding the whole batch (up to float summation order).
Resume restores model, EMA, optimiser and LR schedule and continues at the saved step: the
remaining steps are bit-for-bit those of an uninterrupted run.

Files under ``output.dir``: ``state.pt`` (resume state, read with ``weights_only=True``),
``metrics.jsonl`` (one JSON object per logged step), ``config.yaml`` (the resolved config) and,
on completion, the exported model directory (``output.export_dir`` or ``<dir>/export``).
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from pathlib import Path

import torch
import torch.distributed as dist
import yaml
from torch import nn
from tqdm import tqdm

from models.training.config import TrainConfig
from models.training.datasets import SourceSpec, TrainingPool
from models.training.ema import EMA
from models.training.tasks import MultiscaleForward, build_model, make_task

log = logging.getLogger(__name__)

STATE_FILE = "state.pt"
METRICS_FILE = "metrics.jsonl"


def _lr_lambda(cfg: TrainConfig, pool_size: int):
    o = cfg.optim
    if o.lr_schedule == "cosine":
        floor = o.min_lr / o.lr
        return lambda step: floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * min(step, o.steps) / o.steps))
    if o.lr_schedule == "exponential_epoch":
        return lambda step: o.gamma ** ((step * o.batch_size) // max(pool_size, 1))
    if o.lr_schedule == "constant":
        return lambda step: 1.0
    raise ValueError(f"unknown lr_schedule {o.lr_schedule!r}; known: cosine, exponential_epoch, constant")


def _optimizer(cfg: TrainConfig, params) -> torch.optim.Optimizer:
    o = cfg.optim
    if o.optimizer == "adamw":
        return torch.optim.AdamW(params, lr=o.lr, weight_decay=o.weight_decay, betas=tuple(o.betas))
    if o.optimizer == "adam":
        return torch.optim.Adam(params, lr=o.lr, weight_decay=o.weight_decay, betas=tuple(o.betas))
    raise ValueError(f"unknown optimizer {o.optimizer!r}; known: adamw, adam")


def _init_weights(model: nn.Module, path: Path) -> None:
    """Load ``model.init_from`` (a .safetensors file or a checkpoint directory's ``model.safetensors``)
    into ``model``; every parameter and buffer must match by name and shape."""
    from safetensors.torch import load_file

    file = path / "model.safetensors" if path.is_dir() else path
    if not file.is_file():
        raise ValueError(f"model.init_from: {file} is not a file")
    state = load_file(str(file))
    own = model.state_dict()
    missing, unexpected = sorted(set(own) - set(state)), sorted(set(state) - set(own))
    bad = sorted(k for k in set(own) & set(state) if own[k].shape != state[k].shape)
    if missing or unexpected or bad:
        raise ValueError(
            f"model.init_from: {file} does not fit this model (missing {missing[:5]}, "
            f"unexpected {unexpected[:5]}, shape mismatch {bad[:5]})"
        )
    model.load_state_dict(state)
    log.info("initialised from %s", file)


class Trainer:
    """Train one model from a :class:`TrainConfig`. ``fit()`` runs to ``optim.steps`` (or the time
    limit), checkpointing every ``output.checkpoint_every`` steps, and exports on completion."""

    def __init__(self, config: TrainConfig, *, resume: bool = True, show_progress: bool = True):
        self.cfg = config
        self.out_dir = Path(config.output.dir)
        self.distributed = int(os.environ.get("WORLD_SIZE", "1")) > 1
        if self.distributed and not dist.is_initialized():
            dist.init_process_group(backend="gloo" if not torch.cuda.is_available() else "nccl")
        self.rank = dist.get_rank() if self.distributed else 0
        self.world = dist.get_world_size() if self.distributed else 1
        if config.optim.batch_size % self.world:
            raise ValueError(f"global batch {config.optim.batch_size} is not divisible by {self.world} processes")
        self.local_batch = config.optim.batch_size // self.world
        if self.local_batch % config.optim.micro_batch:
            raise ValueError(
                f"local batch {self.local_batch} is not divisible by micro_batch {config.optim.micro_batch}"
            )
        torch.manual_seed(config.seed)
        self.task = make_task(config.task, config.loss, vars(config.schedule))
        sources = [SourceSpec.from_dict(s) for s in config.data.sources]
        if self.task.needs_base_predictions and any(s.base_predictions is None for s in sources):
            raise ValueError("refiner training needs base_predictions on every data source (run `gssc dump-base`)")
        self.pool = TrainingPool(
            sources,
            seed=config.seed,
            crop_xy=tuple(config.data.crop_xy) if config.data.crop_xy else None,
            flips=config.data.flips,
            rot90=config.data.rot90,
            weighted=config.data.weighted,
            crop_around_occupied=config.data.crop_around_occupied,
        )
        self.model = build_model(config.model.architecture, config.model.config)
        if config.model.channels_last:
            if not hasattr(self.model, "use_channels_last"):
                raise ValueError(f"model.channels_last: {config.model.architecture} has no channels-last training path")
            self.model.use_channels_last(True)
        if config.model.init_from:
            _init_weights(self.model, Path(config.model.init_from))
        self.train_module: nn.Module = MultiscaleForward(self.model) if config.task == "base" else self.model
        self.params = [p for p in self.model.parameters() if p.requires_grad]
        self.optimizer = _optimizer(config, self.params)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, _lr_lambda(config, len(self.pool)))
        self.ema = EMA(self.model, config.optim.ema_decay)
        self.step = 0
        self.show_progress = show_progress and self.rank == 0
        if resume and (self.out_dir / STATE_FILE).exists():
            self.load_state(self.out_dir / STATE_FILE)
        self.wrapped = self.train_module
        if self.distributed:
            self.wrapped = nn.parallel.DistributedDataParallel(self.train_module)

    # -- state -------------------------------------------------------------------------------

    def state_dict(self) -> dict:
        return {
            "step": self.step,
            "model": self.model.state_dict(),
            "ema": self.ema.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "config": json.dumps(self.cfg.to_dict()),
        }

    def save_state(self) -> Path:
        self.out_dir.mkdir(parents=True, exist_ok=True)
        path = self.out_dir / STATE_FILE
        tmp = path.with_suffix(".tmp")
        torch.save(self.state_dict(), tmp)
        os.replace(tmp, path)
        return path

    def load_state(self, path: Path) -> None:
        state = torch.load(path, map_location="cpu", weights_only=True)
        saved = json.loads(state["config"])
        for key in ("task", "model"):
            if saved[key] != self.cfg.to_dict()[key]:
                raise ValueError(
                    f"{path}: cannot resume, the saved run's {key} differs from this config "
                    f"({saved[key]} vs {self.cfg.to_dict()[key]})"
                )
        self.model.load_state_dict(state["model"])
        self.ema.load_state_dict(state["ema"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.step = int(state["step"])
        log.info("resumed %s at step %d", path, self.step)

    # -- one step ----------------------------------------------------------------------------

    def positions(self, step: int) -> list[int]:
        start = step * self.cfg.optim.batch_size + self.rank * self.local_batch
        return list(range(start, start + self.local_batch))

    def train_step(self) -> dict[str, float]:
        """One optimiser step over this process's share of the global batch; returns logged values."""
        self.train_module.train()
        self.optimizer.zero_grad(set_to_none=True)
        positions = self.positions(self.step)
        micro = self.cfg.optim.micro_batch
        chunks = [positions[i : i + micro] for i in range(0, len(positions), micro)]
        sums: dict[str, float] = {}
        for k, chunk in enumerate(chunks):
            batch = self.pool.batch(chunk)
            last = k == len(chunks) - 1
            sync = self.wrapped.no_sync() if (self.distributed and not last) else _nullcontext()
            with sync:
                terms = self.task.loss(self.wrapped, batch, chunk, self.cfg.seed)
                (terms["loss"] * (len(chunk) / len(positions))).backward()
            for name, v in terms.items():
                sums[name] = sums.get(name, 0.0) + float(v.detach()) * len(chunk) / len(positions)
        grad_norm = None
        if self.cfg.optim.grad_clip is not None:
            grad_norm = float(torch.nn.utils.clip_grad_norm_(self.params, self.cfg.optim.grad_clip))
        lr = self.optimizer.param_groups[0]["lr"]
        self.optimizer.step()
        self.scheduler.step()
        self.ema.update(self.model)
        self.step += 1
        if self.distributed:
            values = torch.tensor([sums[k] for k in sorted(sums)], dtype=torch.float64)
            dist.all_reduce(values)
            sums = {k: float(v) / self.world for k, v in zip(sorted(sums), values)}
        out = dict(sums)
        out["lr"] = lr
        if grad_norm is not None:
            out["grad_norm"] = grad_norm
        return out

    # -- the run -----------------------------------------------------------------------------

    def fit(self, export: bool = True) -> Path | None:
        """Train to ``optim.steps``; returns the export directory (rank 0, ``export``) or None."""
        cfg = self.cfg
        if self.rank == 0:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            (self.out_dir / "config.yaml").write_text(yaml.safe_dump(cfg.to_dict(), sort_keys=False))
        start_time = time.time()
        bar = tqdm(
            total=cfg.optim.steps,
            initial=self.step,
            desc=f"train {cfg.task} {cfg.name}",
            disable=not self.show_progress,
            dynamic_ncols=True,
        )
        stopped_early = False
        with (self.out_dir / METRICS_FILE).open("a") if self.rank == 0 else _nullcontext() as metrics:
            while self.step < cfg.optim.steps:
                t0 = time.time()
                values = self.train_step()
                step_s = time.time() - t0
                bar.update(1)
                bar.set_postfix(loss=f"{values['loss']:.4f}", lr=f"{values['lr']:.2e}")
                if self.rank == 0 and (self.step % cfg.output.log_every == 0 or self.step == cfg.optim.steps):
                    record = {
                        "step": self.step,
                        **values,
                        "step_s": step_s,
                        "elapsed_s": time.time() - start_time,
                        "world_size": self.world,
                    }
                    metrics.write(json.dumps(record) + "\n")
                    metrics.flush()
                if self.step % cfg.output.checkpoint_every == 0 and self.rank == 0:
                    self.save_state()
                limit = cfg.optim.time_limit_s
                if limit is not None:
                    over = time.time() - start_time > limit and self.step < cfg.optim.steps
                    if _agree(self.distributed, over):  # every rank asks every step: no deadlock
                        stopped_early = True
                        break
        bar.close()
        if self.rank == 0:
            self.save_state()
        if self.distributed:
            dist.barrier()
        if stopped_early:
            log.warning(
                "time limit %.0f s reached at step %d of %d: state saved, run `gssc train` again to "
                "resume; exporting the partial model",
                cfg.optim.time_limit_s,
                self.step,
                cfg.optim.steps,
            )
        if self.rank != 0 or not export:
            return None
        from models.training.export import export_trained

        export_dir = Path(cfg.output.export_dir) if cfg.output.export_dir else self.out_dir / "export"
        return export_trained(self, export_dir, completed=not stopped_early)


class _nullcontext:
    def __enter__(self):
        return None

    def __exit__(self, *exc):
        return False


def _agree(distributed: bool, flag: bool) -> bool:
    """All ranks stop together: rank 0's wall clock decides."""
    if not distributed:
        return flag
    value = torch.tensor([1 if flag else 0])
    dist.broadcast(value, src=0)
    return bool(value.item())
