"""Export a trained model through :mod:`models.checkpoints`: ``config.json`` (the model card),
``model.safetensors`` (live weights), ``model_ema.safetensors`` (EMA weights, what deployment loads)
and optionally ``model.onnx`` (from the EMA weights)."""

from __future__ import annotations

import copy
import json
import logging
from pathlib import Path

from models.semkitti import CLASS_NAMES, GRID_SHAPE, NUM_CLASSES

log = logging.getLogger(__name__)


def model_config_dict(model) -> dict:
    """The JSON-able constructor config a model card stores for ``model``."""
    cfg = getattr(model, "config", {})
    if hasattr(cfg, "to_dict"):
        cfg = cfg.to_dict()
    return json.loads(json.dumps(cfg))


def export_trained(trainer, directory: str | Path, *, completed: bool = True, metrics: dict | None = None) -> Path:
    """Write the trainer's model (and EMA) to ``directory`` with its model card; returns the path."""
    from models.checkpoints import ModelCard, export_onnx, save_checkpoint

    cfg = trainer.cfg
    model = trainer.model
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    schedule = trainer.task.schedule.to_dict() if trainer.task.schedule is not None else None
    data_desc = [
        {k: v for k, v in s.items() if k in ("root", "split", "sequences", "first", "limit")} for s in cfg.data.sources
    ]
    notes = (
        f"trained by `gssc train {cfg.task}` ({cfg.name}): {trainer.step} of {cfg.optim.steps} steps, "
        f"global batch {cfg.optim.batch_size}, {cfg.optim.optimizer} lr {cfg.optim.lr} "
        f"({cfg.optim.lr_schedule}), EMA decay {cfg.optim.ema_decay}, seed {cfg.seed}, "
        f"crop {cfg.data.crop_xy}, data {data_desc}."
        + ("" if completed else " STOPPED EARLY at the time limit.")
        + (f" {cfg.notes}" if cfg.notes else "")
    )
    card = ModelCard(
        name=cfg.name,
        kind=cfg.task,
        architecture=cfg.model.architecture,
        config=model_config_dict(model),
        grid=list(GRID_SHAPE),
        num_classes=NUM_CLASSES,
        class_names=list(CLASS_NAMES),
        schedule=schedule,
        metrics=dict(metrics or {}),
        parameter_count=sum(p.numel() for p in model.parameters()),
        files={},
        notes=notes,
    )
    ema_state = trainer.ema.state_dict_for(model)
    if getattr(cfg.output, "deploy_weights", "ema") == "live":
        # the live weights are what deployment loads: no EMA file, so loaders fall back to model.safetensors
        card.notes += " Deployed weights: the live weights (output.deploy_weights: live), not the EMA."
        (directory / "model_ema.safetensors").unlink(missing_ok=True)
        save_checkpoint(directory, model, card)
    else:
        save_checkpoint(directory, model, card, ema_state_dict=ema_state)
    if cfg.output.onnx:
        ema_model = copy.deepcopy(model)
        ema_model.load_state_dict(ema_state)
        export_onnx(ema_model.eval(), directory / "model.onnx", GRID_SHAPE)
    log.info("exported %s to %s", cfg.name, directory)
    return directory
