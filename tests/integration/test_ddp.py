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
        "task": "refiner",
        "name": "ddp-test",
        "seed": 5,
        "model": {"architecture": "s2d2", "config": {"preset": "s2d2-tiny"}},
        "data": {
            "sources": [{"root": str(root), "sequences": ["00"], "base_predictions": str(root / "base_predictions")}],
            "crop_xy": [16, 16],
        },
        "optim": {"steps": 1, "batch_size": 2, "micro_batch": 1, "lr": 1e-3, "ema_decay": 0.5},
        "output": {"dir": str(out), "log_every": 1, "checkpoint_every": 1000},
    }


@pytest.mark.slow
def test_two_process_ddp_matches_one_process(tmp_path):
    root = write_toy_root(tmp_path / "toy", frames=2, seed=1)
    single = Trainer(TrainConfig.from_dict(_config_dict(root, tmp_path / "single")), show_progress=False)
    single.fit(export=False)

    script = tmp_path / "ddp_run.py"
    script.write_text(
        textwrap.dedent(f"""
        import json, torch, torch.distributed as dist
        from models.training.config import TrainConfig
        from models.training.trainer import Trainer
        cfg = TrainConfig.from_dict(json.loads({json.dumps(_config_dict(root, tmp_path / 'ddp'))!r}))
        trainer = Trainer(cfg, show_progress=False)
        assert trainer.world == 2 and trainer.local_batch == 1
        trainer.fit(export=False)
        if trainer.rank == 0:
            torch.save({{"model": trainer.model.state_dict(), "ema": trainer.ema.shadow,
                            "adam": [trainer.optimizer.state[p]["exp_avg"] for p in trainer.params]}}, {str(tmp_path / 'ddp.pt')!r})
        dist.destroy_process_group()
    """)
    )
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    torchrun = Path(sys.executable).with_name("torchrun")
    proc = subprocess.run(
        [str(torchrun), "--standalone", "--nproc_per_node", "2", str(script)],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    ddp = torch.load(tmp_path / "ddp.pt", weights_only=True)
    changed = False
    start = Trainer(TrainConfig.from_dict({**_config_dict(root, tmp_path / "fresh")}), show_progress=False)
    initial = dict(start.model.named_parameters())
    names = [n for n, p in single.model.named_parameters() if p.requires_grad]
    # Adam's first moment after one step is (1 - beta1) * the clipped global-batch gradient: linear in
    # the gradient, so DDP's all-reduced mean must equal the single process's accumulated gradient up
    # to rounding.
    # Gradients that are zero in exact arithmetic are pure rounding noise: the absolute tolerance is
    # relative to the largest gradient of the model.
    scale = max(float(single.optimizer.state[p]["exp_avg"].abs().max()) for p in single.params)
    for name, p, ddp_m in zip(names, single.params, ddp["adam"]):
        m = single.optimizer.state[p]["exp_avg"]
        torch.testing.assert_close(ddp_m, m, rtol=1e-4, atol=1e-6 * scale, msg=name)
    # Adam's update lr * m / (sqrt(v) + eps) turns rounding noise into a full +-lr step where the
    # gradient is zero in exact arithmetic (e.g. conv biases feeding a GroupNorm), so the parameters
    # are compared where the gradient is well above rounding level.
    for name, p in single.model.named_parameters():
        m = single.optimizer.state[p]["exp_avg"]
        informative = m.abs() > 1e-4 * scale
        torch.testing.assert_close(
            ddp["model"][name][informative], p.detach()[informative], rtol=1e-5, atol=1e-6, msg=name
        )
        torch.testing.assert_close(
            ddp["ema"][name][informative], single.ema.shadow[name][informative], rtol=1e-5, atol=1e-6, msg=name
        )
        changed |= not torch.equal(p.detach(), initial[name].detach())
    assert changed  # training moved the weights, so the comparison is not between two initial states
