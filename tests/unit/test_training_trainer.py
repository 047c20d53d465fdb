"""Trainer behaviour: a step lowers the loss on a fixed batch, resume is bit-for-bit, EMA formula,
augmentation consistency, deterministic sample order."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from models.training.config import TrainConfig
from models.training.datasets import SampleOrder, SourceSpec, TrainingPool
from models.training.ema import EMA
from models.training.toy import write_toy_root
from models.training.trainer import Trainer


@pytest.fixture(scope="module")
def toy_root(tmp_path_factory):
    return write_toy_root(tmp_path_factory.mktemp("toy"), frames=2, seed=0)


def _config(root, out, task="refiner", steps=3, **optim):
    model = (
        {"architecture": "s2d2", "config": {"preset": "s2d2-tiny"}}
        if task == "refiner"
        else {"architecture": "lmscnet-ss", "config": {}}
    )
    return TrainConfig.from_dict(
        {
            "task": task,
            "name": f"test-{task}",
            "seed": 7,
            "model": model,
            "data": {
                "sources": [
                    {"root": str(root), "sequences": ["00"], "base_predictions": str(root / "base_predictions")}
                ],
                "crop_xy": [16, 16] if task == "refiner" else [32, 32],
            },
            "optim": {"steps": steps, "batch_size": 2, "lr": 1e-3, "ema_decay": 0.9, **optim},
            "output": {"dir": str(out), "log_every": 1, "checkpoint_every": 1000},
        }
    )


@pytest.mark.parametrize("task", ["base", "refiner"])
def test_one_step_decreases_the_loss_on_a_fixed_batch(toy_root, tmp_path, task):
    trainer = Trainer(
        _config(toy_root, tmp_path / "run", task=task, grad_clip=None, micro_batch=2), show_progress=False
    )
    positions = trainer.positions(0)
    batch = trainer.pool.batch(positions)
    trainer.pool.batch = lambda _positions: batch  # every step sees this batch
    trainer.train_module.train()
    with torch.no_grad():
        before = float(trainer.task.loss(trainer.train_module, batch, positions, trainer.cfg.seed)["loss"])
    trainer.train_step()
    with torch.no_grad():
        after = float(trainer.task.loss(trainer.train_module, batch, positions, trainer.cfg.seed)["loss"])
    assert after < before


@pytest.mark.slow
def test_resume_continues_bit_for_bit(toy_root, tmp_path):
    straight = Trainer(_config(toy_root, tmp_path / "a"), show_progress=False)
    straight.fit(export=False)

    first = Trainer(_config(toy_root, tmp_path / "b"), show_progress=False)
    first.train_step()
    first.save_state()
    del first
    resumed = Trainer(_config(toy_root, tmp_path / "b"), show_progress=False)
    assert resumed.step == 1
    resumed.fit(export=False)
    assert resumed.step == 3
    for (name, a), (_, b) in zip(straight.model.state_dict().items(), resumed.model.state_dict().items()):
        assert torch.equal(a, b), name
    for name, a in straight.ema.shadow.items():
        assert torch.equal(a, resumed.ema.shadow[name]), name
    assert torch.equal(
        torch.tensor(straight.optimizer.param_groups[0]["lr"]), torch.tensor(resumed.optimizer.param_groups[0]["lr"])
    )
    log_a = [json.loads(l) for l in (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()]
    log_b = [json.loads(l) for l in (tmp_path / "b" / "metrics.jsonl").read_text().splitlines()]
    assert [r["loss"] for r in log_a[1:]] == [r["loss"] for r in log_b]


def test_ema_update_matches_its_formula():
    model = torch.nn.Linear(3, 2)
    ema = EMA(model, decay=0.75)
    start = {k: v.clone() for k, v in model.named_parameters()}
    with torch.no_grad():
        for p in model.parameters():
            p.add_(1.5)
    ema.update(model)
    for name, p in model.named_parameters():
        want = 0.75 * start[name] + 0.25 * p.detach()
        torch.testing.assert_close(ema.shadow[name], want, rtol=0, atol=1e-7)
    frozen = torch.nn.Linear(2, 2)
    frozen.weight.requires_grad_(False)
    assert set(EMA(frozen, 0.9).shadow) == {"bias"}  # trainable parameters only


def test_augmentation_transforms_every_grid_alike(toy_root):
    pool = TrainingPool(
        [SourceSpec(root=str(toy_root), sequences=["00"], base_predictions=str(toy_root / "base_predictions"))],
        seed=3,
        crop_xy=(64, 64),
    )
    seen = set()
    for position in range(12):
        s = pool.sample(position)
        seen.add(s["d4_element"])
        # the toy base prediction only ever erases boxes, so it stays inside the labels' occupancy;
        # a transform applied to one grid but not the other would break that
        assert not np.any((s["base_labels"] > 0) & (s["labels"] == 0))
        assert not np.any(s["occupancy"] & (s["labels"] == 0))
        assert s["labels"].shape == s["occupancy"].shape == s["base_labels"].shape == (64, 64, 32)
        again = pool.sample(position)
        assert np.array_equal(again["labels"], s["labels"])  # a pure function of (seed, position)
    assert len(seen) > 2


def test_sample_order_visits_each_frame_once_per_epoch():
    order = SampleOrder([3, 2], None, seed=1)
    epoch = sorted(order(p) for p in range(5))
    assert epoch == [(0, 0), (0, 1), (0, 2), (1, 0), (1, 1)]
    weighted = SampleOrder([3, 2], [0.0, 1.0], seed=1)
    assert {weighted(p)[0] for p in range(20)} == {1}


def test_bad_config_names_the_problem(toy_root, tmp_path):
    cfg = _config(toy_root, tmp_path).to_dict()
    cfg["optim"]["stpes"] = 3
    with pytest.raises(ValueError, match="stpes"):
        TrainConfig.from_dict(cfg)
    cfg = _config(toy_root, tmp_path).to_dict()
    cfg["data"]["sources"][0]["base_predictions"] = str(tmp_path / "nowhere")
    with pytest.raises(FileNotFoundError, match="dump-base"):
        Trainer(TrainConfig.from_dict(cfg), show_progress=False)


def test_deploy_weights_live_exports_the_live_weights_for_deployment(toy_root, tmp_path):
    from models.checkpoints import load_checkpoint

    cfg = _config(toy_root, tmp_path / "run", task="base", steps=2)
    cfg.output.deploy_weights = "live"
    trainer = Trainer(cfg, show_progress=False)
    out = trainer.fit()
    assert not (out / "model_ema.safetensors").exists()
    model, card = load_checkpoint(out)  # the default (use_ema=True) falls back to the live weights
    live = trainer.model.state_dict()
    assert all(torch.equal(v, live[k]) for k, v in model.state_dict().items())
    assert "live weights" in card.notes and set(card.files) == {"model.safetensors"}
    with pytest.raises(ValueError, match="deploy_weights"):
        TrainConfig.from_dict({**cfg.to_dict(), "output": {**cfg.to_dict()["output"], "deploy_weights": "best"}})


def test_init_from_warm_starts_from_a_checkpoint_and_rejects_one_that_does_not_fit(toy_root, tmp_path):
    from safetensors.torch import save_file

    from models.training.tasks import build_model

    donor = build_model("s2d2", {"preset": "s2d2-tiny"})
    with torch.no_grad():
        for p in donor.parameters():
            p.add_(0.5)  # weights no fresh initialisation has
    save_file({k: v.contiguous() for k, v in donor.state_dict().items()}, str(tmp_path / "donor.safetensors"))
    cfg = _config(toy_root, tmp_path / "run")
    cfg.model.init_from = str(tmp_path / "donor.safetensors")
    trainer = Trainer(cfg, show_progress=False)
    assert trainer.step == 0
    for name, value in donor.state_dict().items():
        assert torch.equal(trainer.model.state_dict()[name], value), name
        if name in trainer.ema.shadow:
            assert torch.equal(trainer.ema.shadow[name], value), name  # the EMA starts from the same weights

    wide = build_model("s2d2", {"preset": "s2d2-small"})
    save_file({k: v.contiguous() for k, v in wide.state_dict().items()}, str(tmp_path / "wide.safetensors"))
    cfg.model.init_from = str(tmp_path / "wide.safetensors")
    with pytest.raises(ValueError, match="does not fit"):
        Trainer(cfg, show_progress=False)
    cfg.model.init_from = str(tmp_path / "missing.safetensors")
    with pytest.raises(ValueError, match="not a file"):
        Trainer(cfg, show_progress=False)
