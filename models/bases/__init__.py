"""The frozen bases: LMSCNet, LMSCNet-SS, SCPNet, JS3C-Net, client-supplied predictions, SGSC.

Every base is an :class:`SSCBase`: ``forward(occupancy [B,1,X,Y,Z] float32, scans=None) ->
[B,20,X,Y,Z]`` float32 in our (x, y, z) order. ``BASES`` maps a base name to its
:class:`BaseSpec` (builder, official parameter count, official-checkpoint importer);
``get_base(name, config)`` builds one. Each builder is also registered in
``models.registry.ARCHITECTURES`` under the same name, so model cards rebuild it.
"""

from __future__ import annotations

from models.bases.interface import BaseSpec, CheckpointError, SSCBase, check_occupancy, check_scans
from models.bases.js3c import JS3CNet, build_js3c, load_official_js3c
from models.bases.lmscnet import (
    OFFICIAL_PARAMETERS as _LMSCNET_PARAMETERS,
)
from models.bases.lmscnet import (
    LMSCNet,
    build_lmscnet,
    build_lmscnet_ss,
    load_official_lmscnet,
)
from models.bases.precomputed import LAYOUTS as PREDICTION_LAYOUTS
from models.bases.precomputed import PrecomputedBase, PredictionFolder, build_precomputed
from models.bases.scpnet import OFFICIAL_PARAMETERS as _SCPNET_PARAMETERS
from models.bases.scpnet import SCPNet, build_scpnet, load_official_scpnet
from models.bases.sgsc import SGSC, build_sgsc
from models.registry import ARCHITECTURES, Registry

BASES: Registry[BaseSpec] = Registry("base")


def _register(spec: BaseSpec, architecture: bool = True) -> None:
    BASES.register(spec.name, spec)
    if architecture:
        ARCHITECTURES.register(spec.name, spec.builder)


_register(
    BaseSpec(
        name="lmscnet",
        builder=build_lmscnet,
        needs_scan=False,
        description="LMSCNet (Roldao et al. 2020): 2D U-Net over (x, y) with z as channels, 3D heads at 4 scales",
        official_parameter_count=_LMSCNET_PARAMETERS["lmscnet"],
        import_official=lambda path, config=None: load_official_lmscnet(path, config, single_scale=False),
    )
)
_register(
    BaseSpec(
        name="lmscnet-ss",
        builder=build_lmscnet_ss,
        needs_scan=False,
        description="LMSCNet-SS: LMSCNet with only the full-scale 3D head",
        official_parameter_count=_LMSCNET_PARAMETERS["lmscnet-ss"],
        import_official=lambda path, config=None: load_official_lmscnet(path, config, single_scale=True),
    )
)
_register(
    BaseSpec(
        name="scpnet",
        builder=build_scpnet,
        needs_scan=True,
        description="SCPNet (Xia et al. 2023): point MLP, dense multi-path completion block, asymmetric sparse U-Net",
        official_parameter_count=_SCPNET_PARAMETERS,
        import_official=load_official_scpnet,
    )
)
# JS3C-Net's count for the shipped log/JS3C-Net-kitti/args.txt (residual SCN blocks); the default yaml's
# VGG blocks give 3,199,121 (the "about 3.2 M" quoted for it). Derivation: docs/bases.md.
JS3C_PARAMETERS = 4_843_953
_register(
    BaseSpec(
        name="js3c",
        builder=build_js3c,
        needs_scan=True,
        description="JS3C-Net (Yan et al. 2021): SCN point U-Net, voxel pooling, SSCNet decoder with point-voxel kNN interaction",
        official_parameter_count=JS3C_PARAMETERS,
        import_official=load_official_js3c,
    )
)
_register(
    BaseSpec(
        name="sgsc",
        builder=build_sgsc,
        needs_scan=False,
        description="SGSC: multinomial diffusion from noise with the S2D2 denoiser, conditioned on the sweep "
        "(sparse encoder) and a learned BEV head (deviation from the paper: no segmentation backbone)",
    )
)

# Not an architecture (nothing to save in a model card): predictions computed elsewhere.
_register(
    BaseSpec(
        name="precomputed",
        builder=build_precomputed,
        needs_scan=False,
        description="client-supplied base predictions (with the request, or a folder in either layout)",
    ),
    architecture=False,
)


def get_base(name: str, config: dict | None = None) -> SSCBase:
    """Build the base ``name`` (random weights) from ``config`` (``{}``/``None`` = official configuration)."""
    return BASES.get(name).builder(dict(config or {}))


def base_names() -> list[str]:
    return BASES.names()


def import_official(name: str, path, config: dict | None = None) -> SSCBase:
    """Load the upstream checkpoint of base ``name`` from ``path`` (strict; see each base's importer)."""
    spec = BASES.get(name)
    if spec.import_official is None:
        raise ValueError(f"base {name!r} has no official upstream checkpoint to import")
    return spec.import_official(path, config)


__all__ = [
    "BASES",
    "BaseSpec",
    "CheckpointError",
    "JS3CNet",
    "LMSCNet",
    "PREDICTION_LAYOUTS",
    "PrecomputedBase",
    "PredictionFolder",
    "SCPNet",
    "SGSC",
    "SSCBase",
    "base_names",
    "check_occupancy",
    "check_scans",
    "get_base",
    "import_official",
    "load_official_js3c",
    "load_official_lmscnet",
    "load_official_scpnet",
]
