"""The S2D2 denoiser network and its conditioning encoders (no sampling loop, no schedule).

Importing this package registers the "s2d2" architecture in ``models.registry.ARCHITECTURES``."""

from models.refiner.config import REFINER_CONFIGS, RefinerConfig, resolve_config
from models.refiner.lidar_encoder import SparseLiDAREncoder, SpconvLiDAREncoder, spconv_available
from models.refiner.unet import S2D2Denoiser, build_s2d2, timestep_embedding
from models.registry import ARCHITECTURES

if "s2d2" not in ARCHITECTURES:
    ARCHITECTURES.register("s2d2", build_s2d2)

__all__ = [
    "REFINER_CONFIGS",
    "RefinerConfig",
    "resolve_config",
    "S2D2Denoiser",
    "build_s2d2",
    "timestep_embedding",
    "SparseLiDAREncoder",
    "SpconvLiDAREncoder",
    "spconv_available",
]
