"""What ``gssc describe`` reports of a model: the architecture summary of a refiner configuration
("s2d2-full", "s2d2-small", ...) or of any architecture registered in ``models.registry.ARCHITECTURES``
(built with its default config ``{}``; its kind: refiner, base or architecture): parameters, state
tensors, parameters per top-level module, FLOPs at a grid, and the model card (hashes verified) of a
checkpoint (a model directory, or a model of the bundled ``models/zoo``).

FLOPs are 2 x multiply-accumulates of every Conv/ConvTranspose/Linear, counted by forward hooks. For
the refiner the dense network is counted at a small grid with the same level structure and scaled by
the voxel ratio (exact: every level's size scales by the same factor); the sparse LiDAR encoder's cost
depends on the sweep: exact for a given sweep, else estimated at an occupancy.
"""

from __future__ import annotations

import logging
from pathlib import Path

import torch
from torch import nn

from models.flops import CONV_TYPES, count_macs

logger = logging.getLogger(__name__)

FULL_GRID = (256, 256, 32)


# --- building -------------------------------------------------------------------------------------


def _registries():
    import models.refiner  # noqa: F401  (registers "s2d2")
    from models.checkpoints import ensure_architectures
    from models.refiner import REFINER_CONFIGS
    from models.registry import ARCHITECTURES

    ensure_architectures()  # models.bases registers its architectures on import, when present
    return REFINER_CONFIGS, ARCHITECTURES


def build(name: str, config: dict | None = None) -> tuple[nn.Module, dict]:
    """(module, info) for a refiner config name or an architecture name."""
    refiner_configs, architectures = _registries()
    from models.refiner import S2D2Denoiser

    if config is None and name in refiner_configs:
        cfg = refiner_configs.get(name)
        return S2D2Denoiser(cfg), {"kind": "refiner", "architecture": "s2d2", "config": cfg.to_dict()}
    if name in architectures:
        from models.bases import BASES

        module = architectures.get(name)(dict(config or {}))
        kind = "refiner" if name == "s2d2" else "base" if name in BASES else "architecture"
        cfg = (
            module.config.to_dict()
            if hasattr(getattr(module, "config", None), "to_dict")
            else dict(getattr(module, "config", None) or config or {})
        )
        return module, {"kind": kind, "architecture": name, "config": cfg}
    known = sorted(set(refiner_configs.names()) | set(architectures.names()))
    raise ValueError(
        f"unknown model {name!r}; known: {', '.join(known)}, a model directory or a model in models/zoo "
        f"({', '.join(zoo_models())})"
    )


def zoo_models() -> list[str]:
    """The model folders of the bundled repository."""
    from models.checkpoints import is_model_folder
    from models.deployment import ZOO_DIR

    return sorted(p.name for p in ZOO_DIR.iterdir() if is_model_folder(p)) if ZOO_DIR.is_dir() else []


def model_directory(name: str) -> Path | None:
    """The checkpoint ``name`` means when it is no configuration or architecture name: a model directory
    (or official checkpoint file), or a model of the bundled ``models/zoo``; None otherwise."""
    from models.checkpoints import is_model_folder
    from models.deployment import ZOO_DIR

    refiner_configs, architectures = _registries()
    if name in refiner_configs or name in architectures:
        return None
    path = Path(name)
    if is_model_folder(path) or path.is_file():
        return path
    return ZOO_DIR / name if is_model_folder(ZOO_DIR / name) else None


# --- counting -------------------------------------------------------------------------------------


def parameter_summary(module: nn.Module) -> dict:
    state = module.state_dict()
    params = list(module.named_parameters())
    buffers = list(module.named_buffers())
    per_module: dict[str, int] = {}
    for name, p in params:
        top = name.split(".", 1)[0]
        per_module[top] = per_module.get(top, 0) + p.numel()
    return {
        "parameters": int(sum(p.numel() for _, p in params)),
        "trainable_parameters": int(sum(p.numel() for _, p in params if p.requires_grad)),
        "state_tensors": len(state),
        "parameter_tensors": len(params),
        "buffer_tensors": len(buffers),
        "buffer_elements": int(sum(b.numel() for _, b in buffers)),
        "per_module": per_module,
    }


def _small_grid(grid, divisor: int) -> tuple[int, int, int]:
    """The smallest grid with every axis a multiple of ``divisor`` that divides ``grid`` evenly per axis."""
    return tuple(divisor if g % divisor == 0 else g for g in grid)  # type: ignore[return-value]


def active_sites_per_level(grid, levels: int, occupancy: float, lidar: torch.Tensor | None = None) -> list[int]:
    """Active sites per encoder level: exact for a given sweep ``[X, Y, Z]`` (stride-2 dilation as
    spconv), else an estimate: occupancy x voxels at level 0 and no shrinking below that (capped by each
    level's size; real sweeps shrink, e.g. 10,404 -> 9,393 -> 4,324 -> 1,537 -> 395 on 08/000040)."""
    from models.refiner.lidar_encoder import downsample_mask, lidar_active_mask

    if lidar is not None:
        mask, _ = lidar_active_mask(lidar.reshape(1, 1, *lidar.shape[-3:]).float())
        counts = []
        for i in range(levels):
            counts.append(int(mask.sum()))
            if i < levels - 1:
                mask = downsample_mask(mask)
        return counts
    voxels = grid[0] * grid[1] * grid[2]
    first = max(1, int(round(occupancy * voxels)))
    return [min(first, voxels // 8**i) for i in range(levels)]


def refiner_flops(model, grid, occupancy: float, lidar: torch.Tensor | None = None) -> dict:
    cfg = model.config
    d = cfg.grid_divisor
    if any(g % d for g in grid):
        raise ValueError(f"grid {tuple(grid)} must be divisible by {d} on every axis for this refiner")
    small = _small_grid(grid, d)
    scale = (grid[0] * grid[1] * grid[2]) / (small[0] * small[1] * small[2])
    from models.checkpoints import example_inputs

    inputs = example_inputs(small, cfg.num_classes, 1, density=0.05)
    model = model.eval()
    conv_macs = count_macs(model, lambda: model(*inputs), CONV_TYPES)
    linear_macs = count_macs(model, lambda: model(*inputs), (nn.Linear,))  # time MLP: independent of the grid
    dense = {k: int(round(v * scale)) for k, v in conv_macs.items()}
    for k, v in linear_macs.items():
        dense[k] = dense.get(k, 0) + v
    # the encoder's sparse convs and 1x1x1 projections run as gathers/matmuls (no hooks): projections
    # are counted analytically as the official dense 1x1x1 convs, sparse convs estimated below
    enc = model.lidar_encoder
    ch = enc.channels
    voxels = grid[0] * grid[1] * grid[2]
    # proj_i: a dense 1x1x1 conv over level i (official); the gather encoder applies its weights directly
    dense["lidar_encoder"] = dense.get("lidar_encoder", 0) + sum(
        (voxels // 8**i) * c * enc.out_channels for i, c in enumerate(ch)
    )
    per_site = {"stem": 27 * enc.in_channels * ch[0]}
    for i, c in enumerate(ch):
        per_site[f"level{i}"] = 2 * 27 * c * c
        if i < len(ch) - 1:
            per_site[f"down{i}"] = 27 * c * ch[i + 1]  # per OUTPUT site of level i+1
    sites = active_sites_per_level(grid, len(ch), occupancy, lidar)
    sparse = per_site["stem"] * sites[0]
    for i in range(len(ch)):
        sparse += per_site[f"level{i}"] * sites[i]
        if i < len(ch) - 1:
            sparse += per_site[f"down{i}"] * sites[i + 1]
    total_dense = sum(dense.values())
    return {
        "grid": list(grid),
        "counted_at_grid": list(small),
        "dense_flops": 2 * total_dense,
        "dense_flops_per_module": {k: 2 * v for k, v in dense.items()},
        "sparse_encoder_macs_per_active_site": per_site,
        "sparse_encoder_active_sites": sites,
        "sparse_encoder_flops": 2 * sparse,
        "sparse_sites_source": "the given sweep" if lidar is not None else f"estimate at {occupancy:.2%} occupancy",
        "flops": 2 * total_dense + 2 * sparse,
        "note": "FLOPs = 2 x MACs of conv/linear layers; the sparse encoder as the gather emulation computes it "
        "(27 taps per active site)",
    }


def architecture_flops(module: nn.Module, grid) -> dict:
    occupancy = torch.zeros(1, 1, *grid)
    occupancy[0, 0, ::7, ::5, ::3] = 1.0
    scans = None
    if getattr(module, "needs_scan", False):
        g = torch.Generator().manual_seed(0)
        points = torch.rand(2000, 4, generator=g)
        points[:, 0] *= 51.2
        points[:, 1] = points[:, 1] * 51.2 - 25.6
        points[:, 2] = points[:, 2] * 6.4 - 2.0
        scans = [points]
    macs = count_macs(module.eval(), lambda: module(occupancy, scans))
    return {
        "grid": list(grid),
        "counted_at_grid": list(grid),
        "flops": 2 * sum(macs.values()),
        "dense_flops_per_module": {k: 2 * v for k, v in macs.items()},
        "note": "2 x MACs of dense conv/linear layers run on a synthetic sweep; sparse-conv layers are not counted",
    }


def describe(
    name: str | None,
    grid=FULL_GRID,
    weights: Path | None = None,
    occupancy: float = 0.01,
    flops: bool = True,
    lidar_path: Path | None = None,
) -> dict:
    card = None
    config = None
    loaded = None
    if weights is None and name is not None and (directory := model_directory(name)) is not None:
        weights, name = directory, None  # a path or a zoo model: describe its checkpoint
    if weights is not None:
        from models.checkpoints import load_checkpoint

        # hashes verified and the weights loaded strictly: a file that would not serve fails here
        loaded, card = load_checkpoint(weights)
        if name is not None and name not in (card.name, card.architecture) and name != card.config.get("preset"):
            logger.warning(
                "%s names %r (architecture %r), not %r: describing the card's model",
                weights,
                card.name,
                card.architecture,
                name,
            )
        name, config = card.architecture, card.config
    if name is None:
        raise ValueError("give a model name or --weights DIR")
    module, info = build(name, config)
    module = loaded if loaded is not None else module
    if card is not None:
        info["kind"] = card.kind
    report = {"name": card.name if card else name, **info, **parameter_summary(module)}
    if flops:
        from models.refiner import S2D2Denoiser

        try:
            if isinstance(module, S2D2Denoiser):
                lidar = None
                if lidar_path is not None:
                    from models.semkitti import read_bits

                    lidar = torch.from_numpy(read_bits(lidar_path).reshape(FULL_GRID))
                    if tuple(grid) != FULL_GRID:
                        raise ValueError(f"--lidar sweeps are {FULL_GRID}; use --grid 256x256x32")
                report["flops_at_grid"] = refiner_flops(module, grid, occupancy, lidar)
            else:
                report["flops_at_grid"] = architecture_flops(module, grid)
        except Exception as exc:  # a model that cannot run at this grid: say why, keep the rest
            logger.warning("FLOPs not counted for %s at %s: %s", name, grid, exc)
            report["flops_at_grid"] = {"grid": list(grid), "flops": None, "error": str(exc)}
    if card is not None:
        report["model_card"] = {**card.to_dict(), "files_verified": True}
    return report
