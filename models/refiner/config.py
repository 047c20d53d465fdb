"""Configuration of the S2D2 denoiser (docs/method.md, "The S2D2 denoiser"): every width, depth, group
count and embedding size.

A different width or depth is a config change, not a code change. ``RefinerConfig.to_dict()`` is what a
model card stores; ``RefinerConfig.from_dict()`` rebuilds it (unknown keys raise).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from models.registry import Registry


@dataclass(frozen=True)
class RefinerConfig:
    """Hyper-parameters of :class:`models.refiner.unet.S2D2Denoiser`.

    ``base_channels`` is the L0 width; level i has ``base_channels * channel_mult[i]`` channels and the
    bottleneck keeps the last level's width. ``base_channels`` is also the width of the BEV embedding
    and the dimension of the sinusoidal timestep embedding (as in the official code).
    ``lidar_channels`` has one entry per U-Net level plus the bottleneck (len(channel_mult) + 1).
    ``sparse_backend`` picks the LiDAR encoder implementation: "dense" (exact gather-based emulation,
    exportable) or "spconv" (spconv 2.x, optional); both have the same parameter names and shapes.
    """

    num_classes: int = 20
    base_channels: int = 32
    channel_mult: tuple[int, ...] = (1, 2, 4, 8)
    time_emb_dim: int = 128
    num_groups: int = 8
    num_mid_blocks: int = 2
    lidar_in_channels: int = 1
    lidar_channels: tuple[int, ...] = (16, 32, 64, 128, 128)
    lidar_out_channels: int = 32
    max_period: float = 10000.0
    sparse_backend: str = "dense"

    def __post_init__(self):
        object.__setattr__(self, "channel_mult", tuple(int(m) for m in self.channel_mult))
        object.__setattr__(self, "lidar_channels", tuple(int(c) for c in self.lidar_channels))
        if self.num_classes < 2:
            raise ValueError(f"num_classes must be >= 2, got {self.num_classes}")
        if self.base_channels < 2 or self.base_channels % 2:
            raise ValueError(
                f"base_channels must be an even number >= 2 (sinusoidal embedding), got {self.base_channels}"
            )
        if not self.channel_mult or any(m < 1 for m in self.channel_mult):
            raise ValueError(f"channel_mult must be a non-empty tuple of positive ints, got {self.channel_mult}")
        if len(self.lidar_channels) != len(self.channel_mult) + 1:
            raise ValueError(
                f"lidar_channels needs len(channel_mult) + 1 = {len(self.channel_mult) + 1} entries "
                f"(one per level plus the bottleneck), got {len(self.lidar_channels)}"
            )
        if any(c < 1 for c in self.lidar_channels) or self.lidar_out_channels < 1 or self.time_emb_dim < 1:
            raise ValueError("all channel counts must be positive")
        if self.num_groups < 1 or self.num_mid_blocks < 0:
            raise ValueError("num_groups must be >= 1 and num_mid_blocks >= 0")
        if self.sparse_backend not in ("dense", "spconv"):
            raise ValueError(f"sparse_backend must be 'dense' or 'spconv', got {self.sparse_backend!r}")

    @property
    def level_channels(self) -> tuple[int, ...]:
        """U-Net widths per level, e.g. (32, 64, 128, 256)."""
        return tuple(self.base_channels * m for m in self.channel_mult)

    @property
    def num_levels(self) -> int:
        return len(self.channel_mult)

    @property
    def grid_divisor(self) -> int:
        """X, Y and Z must be divisible by this (one factor 2 per down-sampling)."""
        return 2**self.num_levels

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["channel_mult"] = list(self.channel_mult)
        d["lidar_channels"] = list(self.lidar_channels)
        return d

    @classmethod
    def from_dict(cls, data: dict | None) -> "RefinerConfig":
        data = dict(data or {})
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown RefinerConfig keys: {', '.join(unknown)}; known: {', '.join(sorted(known))}")
        return cls(**data)

    def replace(self, **changes) -> "RefinerConfig":
        return dataclasses.replace(self, **changes)


REFINER_CONFIGS: Registry[RefinerConfig] = Registry("refiner config")

# The official headline configuration (34,714,724 parameters, 278 state tensors).
REFINER_CONFIGS.register("s2d2-full", RefinerConfig())
# Small configurations for tests, demos and CPU serving: same topology, narrower.
REFINER_CONFIGS.register(
    "s2d2-small",
    RefinerConfig(base_channels=8, time_emb_dim=32, lidar_channels=(4, 8, 16, 32, 32), lidar_out_channels=8),
)
REFINER_CONFIGS.register(
    "s2d2-tiny",
    RefinerConfig(base_channels=4, time_emb_dim=16, num_groups=4, lidar_channels=(4, 4, 8, 8, 8), lidar_out_channels=4),
)


def resolve_config(config: "RefinerConfig | dict | str | None") -> RefinerConfig:
    """A RefinerConfig from a config object, a dict (``{"preset": name, **overrides}`` allowed), or a
    registered name. ``None`` or ``{}`` gives the official headline configuration."""
    if isinstance(config, RefinerConfig):
        return config
    if config is None:
        return REFINER_CONFIGS.get("s2d2-full")
    if isinstance(config, str):
        return REFINER_CONFIGS.get(config)
    if isinstance(config, dict):
        data = dict(config)
        preset = data.pop("preset", None)
        if preset is not None:
            base = REFINER_CONFIGS.get(preset)
            return RefinerConfig.from_dict({**base.to_dict(), **data})
        return RefinerConfig.from_dict(data)
    raise TypeError(f"cannot make a RefinerConfig from {type(config).__name__}")
