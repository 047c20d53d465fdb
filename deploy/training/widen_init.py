"""Warm-start weights for a wider refiner: a trained refiner checkpoint widened function-preservingly
(models.refiner.widen, Net2WiderNet) to a wider preset, with a small seeded perturbation that breaks the
symmetry of the copied channels (identical copies get identical gradients and would stay copies).

The result is a ``.safetensors`` file for a training config's ``model.init_from``:

    .venv/bin/python deploy/training/widen_init.py --from models/candidates/s2d2-tiny-ps3-v2 \
        --preset s2d2-small --out runs/refiner_v3/init.safetensors

It prints how far the perturbation moves the logits on a random input (relative to their spread).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))


def main(argv=None) -> int:
    import torch
    from safetensors.torch import save_file

    from models.checkpoints import load_checkpoint
    from models.refiner.widen import widen_denoiser

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--from", dest="source", type=Path, required=True, help="trained refiner checkpoint directory")
    p.add_argument("--preset", default="s2d2-small", help="the wider refiner preset")
    p.add_argument(
        "--noise",
        type=float,
        default=0.01,
        help="perturbation std, relative to each weight tensor's std (default 0.01)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)

    narrow, _ = load_checkpoint(args.source)
    narrow.eval()
    wide = widen_denoiser(narrow, args.preset)
    gen = torch.Generator().manual_seed(args.seed)
    state = {}
    for name, value in wide.state_dict().items():
        value = value.detach().clone().contiguous()
        if value.is_floating_point() and name.endswith(".weight") and value.ndim >= 2 and value.numel() > 1:
            value += torch.randn(value.shape, generator=gen) * (args.noise * float(value.std()))
        state[name] = value
    wide.load_state_dict(state)

    g = torch.Generator().manual_seed(1)
    k = narrow.config.num_classes
    grid = (1, k, 32, 32, 16)
    x = (
        torch.nn.functional.one_hot(torch.randint(0, k, grid[:1] + grid[2:], generator=g), k)
        .permute(0, 4, 1, 2, 3)
        .float()
    )
    bev = torch.randint(0, k, (1, 32, 32), generator=g)
    lidar = (torch.rand((1, 1, 32, 32, 16), generator=g) < 0.05).float()
    t = torch.tensor([99])
    with torch.no_grad():
        ref = narrow(x, t, x, bev, lidar)
        out = wide(x, t, x, bev, lidar)
    rel = float((out - ref).abs().max() / ref.std())
    agree = float((out.argmax(1) == ref.argmax(1)).float().mean())
    args.out.parent.mkdir(parents=True, exist_ok=True)
    save_file(state, str(args.out))
    print(
        f"{args.source} -> {args.preset} ({sum(v.numel() for v in state.values()):,} values) -> {args.out}; "
        f"perturbation: max |d logits| = {rel:.3g} x their std, argmax agreement {agree:.4%}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
