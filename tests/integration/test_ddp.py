"""A 2-process DDP run (torchrun, gloo on CPU) trains the same as one process with the same global batch."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

from models.training.config import TrainConfig
from models.training.toy import write_toy_root
from models.training.trainer import Trainer

REPO = Path(__file__).resolve().parents[2]


def _config_dict(root: Path, out: Path) -> dict:
    return {
        "task": "refiner", "name": "ddp-test", "seed": 5,
        "model": {"architecture": "s2d2", "config": {"preset": "s2d2-tiny"}},
        "data": {"sources": [{"root": str(root), "sequences": ["00"],
                              "base_predictions": str(root / "base_predictions")}], "crop_xy": [16, 16]},
        "optim": {"steps": 2, "batch_size": 2, "micro_batch": 1, "lr": 1e-3, "ema_decay": 0.5},
        "output": {"dir": str(out), "log_every": 1, "checkpoint_every": 1000},
    }


@pytest.mark.slow
def test_two_process_ddp_matches_one_process(tmp_path):
    root = write_toy_root(tmp_path / "toy", frames=2, seed=1)
    single = Trainer(TrainConfig.from_dict(_config_dict(root, tmp_path / "single")), show_progress=False)
    single.fit(export=False)

    script = tmp_path / "ddp_run.py"
    script.write_text(textwrap.dedent(f"""
        import json, torch, torch.distributed as dist
        from models.training.config import TrainConfig
        from models.training.trainer import Trainer
        cfg = TrainConfig.from_dict(json.loads({json.dumps(_config_dict(root, tmp_path / 'ddp'))!r}))
        trainer = Trainer(cfg, show_progress=False)
        assert trainer.world == 2 and trainer.local_batch == 1
        trainer.fit(export=False)
        if trainer.rank == 0:
            torch.save({{"model": trainer.model.state_dict(), "ema": trainer.ema.shadow}}, {str(tmp_path / 'ddp.pt')!r})
        dist.destroy_process_group()
    """))
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    torchrun = Path(sys.executable).with_name("torchrun")
    proc = subprocess.run([str(torchrun), "--standalone", "--nproc_per_node", "2", str(script)],
                          cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    ddp = torch.load(tmp_path / "ddp.pt", weights_only=True)
    changed = False
    start = Trainer(TrainConfig.from_dict({**_config_dict(root, tmp_path / "fresh")}), show_progress=False)
    for name, p in single.model.named_parameters():
        torch.testing.assert_close(ddp["model"][name], p.detach(), rtol=1e-5, atol=1e-6, msg=name)
        torch.testing.assert_close(ddp["ema"][name], single.ema.shadow[name], rtol=1e-5, atol=1e-6, msg=name)
        changed |= not torch.equal(p.detach(), dict(start.model.named_parameters())[name].detach())
    assert changed  # training moved the weights, so the comparison is not between two initial states
