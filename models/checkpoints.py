"""Model cards, safetensors checkpoints with sha256 verification, the official S2D2 importer and ONNX
export of one denoiser step.

A checkpoint directory holds ``config.json`` (the :class:`ModelCard`), ``model.safetensors`` and
``model_ema.safetensors`` (the EMA weights deployment uses). Every file the card lists is hashed and
verified before anything is deserialised. Weights are only ever read from safetensors (or, for the
official upstream ``.pt``, with ``torch.load(weights_only=True)``): pickled code never runs.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import importlib.util
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file
from torch import nn

# One error type and one strict loader for every checkpoint in the project (defined beside the bases'
# importers, which need them without importing this module).
from models.bases.interface import CheckpointError, strict_load
from models.registry import ARCHITECTURES

log = logging.getLogger(__name__)

CARD_FILE = "config.json"
MODEL_FILE = "model.safetensors"
EMA_FILE = "model_ema.safetensors"
CARD_KINDS = ("base", "refiner", "sgsc")
# Packages whose import registers architectures (explicit list, no discovery).
ARCHITECTURE_PACKAGES = ("models.refiner", "models.bases")


def ensure_architectures() -> None:
    """Import the packages that register architectures (those that exist in this checkout)."""
    for name in ARCHITECTURE_PACKAGES:
        if importlib.util.find_spec(name) is not None:
            importlib.import_module(name)


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(chunk), b""):
            digest.update(block)
    return digest.hexdigest()


@dataclass
class ModelCard:
    """The typed record of one set of weights (saved as ``config.json``).

    ``metrics``: validated values plus ``"data"`` naming what they were measured on (empty when the
    weights were never validated: say so in ``notes``). ``files``: {filename: sha256}."""

    name: str
    kind: str
    architecture: str
    config: dict = field(default_factory=dict)
    grid: tuple[int, int, int] = (256, 256, 32)
    num_classes: int = 20
    class_names: list[str] = field(default_factory=list)
    schedule: dict | None = None
    metrics: dict = field(default_factory=dict)
    parameter_count: int = 0
    files: dict[str, str] = field(default_factory=dict)
    notes: str = ""

    def __post_init__(self):
        if self.kind not in CARD_KINDS:
            raise CheckpointError(f"model card kind must be one of {CARD_KINDS}, got {self.kind!r}")
        if not self.name or not self.architecture:
            raise CheckpointError("a model card needs a name and an architecture")
        self.grid = tuple(int(g) for g in self.grid)
        if len(self.grid) != 3:
            raise CheckpointError(f"grid must be (X, Y, Z), got {self.grid}")

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["grid"] = list(self.grid)
        return d

    @classmethod
    def from_dict(cls, data: dict) -> "ModelCard":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise CheckpointError(f"unknown model card fields: {', '.join(unknown)}")
        missing = [n for n in ("name", "kind", "architecture") if n not in data]
        if missing:
            raise CheckpointError(f"model card lacks {', '.join(missing)}")
        return cls(**data)

    @classmethod
    def read(cls, directory) -> "ModelCard":
        path = Path(directory) / CARD_FILE
        if not path.is_file():
            raise CheckpointError(f"no model card: {path} does not exist")
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise CheckpointError(f"{path} is not valid JSON: {exc}") from None
        return cls.from_dict(data)


def build_architecture(architecture: str, config: dict | None) -> nn.Module:
    """Build a registered architecture from its config dict (random weights)."""
    ensure_architectures()
    return ARCHITECTURES.get(architecture)(dict(config or {}))


def save_checkpoint(directory, model: nn.Module, card: ModelCard, ema_state_dict: dict | None = None) -> ModelCard:
    """Write ``model.safetensors`` (``model.state_dict()``), ``model_ema.safetensors`` (when an EMA state
    is given) and ``config.json``; fills ``card.files`` (sha256) and ``card.parameter_count``."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    states = {MODEL_FILE: model.state_dict()}
    if ema_state_dict is not None:
        own = states[MODEL_FILE]
        if set(ema_state_dict) != set(own):
            raise CheckpointError(f"EMA state keys differ from the model's: missing "
                                  f"{sorted(set(own) - set(ema_state_dict))[:5]}, extra {sorted(set(ema_state_dict) - set(own))[:5]}")
        states[EMA_FILE] = ema_state_dict
    files = {}
    for filename, state in states.items():
        tensors = {k: v.detach().to("cpu").contiguous() for k, v in state.items()}
        save_file(tensors, str(directory / filename), metadata={"format": "pt", "name": card.name})
        files[filename] = sha256_file(directory / filename)
    card.files = files
    card.parameter_count = int(sum(p.numel() for p in model.parameters()))
    (directory / CARD_FILE).write_text(json.dumps(card.to_dict(), indent=2) + "\n")
    log.info("saved checkpoint %s (%s) to %s", card.name, ", ".join(files), directory)
    return card


def verify_files(directory, card: ModelCard) -> None:
    """Check every file the card lists exists and matches its sha256."""
    directory = Path(directory)
    if not card.files:
        raise CheckpointError(f"model card of {directory} lists no files (no hashes to verify)")
    for filename, expected in card.files.items():
        path = directory / filename
        if not path.is_file():
            raise CheckpointError(f"{path} is listed in the model card but does not exist")
        actual = sha256_file(path)
        if actual != expected:
            raise CheckpointError(f"sha256 mismatch for {path}: card says {expected}, file is {actual}")


def load_state_strict(model: nn.Module, state: dict, source: str) -> None:
    """``load_state_dict`` that names missing / unexpected keys and shape mismatches in one error."""
    strict_load(model, state, who=source)


def load_checkpoint(directory, use_ema: bool = True, device: str | torch.device = "cpu") -> tuple[nn.Module, ModelCard]:
    """Verify every sha256, rebuild the architecture from the card, load the weights strictly.

    ``use_ema``: load ``model_ema.safetensors`` when the card lists it (else ``model.safetensors``,
    logged). Returns ``(module in eval mode, card)``."""
    directory = Path(directory)
    card = ModelCard.read(directory)
    verify_files(directory, card)
    filename = EMA_FILE if use_ema and EMA_FILE in card.files else MODEL_FILE
    if use_ema and filename != EMA_FILE:
        log.info("%s has no EMA weights; loading %s", directory, MODEL_FILE)
    if filename not in card.files:
        raise CheckpointError(f"{directory}: the model card lists neither {EMA_FILE} nor {MODEL_FILE}")
    model = build_architecture(card.architecture, card.config)
    state = load_file(str(directory / filename))
    load_state_strict(model, state, str(directory / filename))
    return model.to(device).eval(), card


# ---------------------------------------------------------------------------------------------
# The official GSSC-S2D2 release (reference/gssc_s2d2_state_dict.md)

OFFICIAL_CONFIG_DEFAULTS = {"num_classes": 20, "base_channels": 32, "no_bev": False, "ssc_multiscale": False}


def _official_config(directory: Path) -> dict:
    path = directory / CARD_FILE
    config = dict(OFFICIAL_CONFIG_DEFAULTS)
    if path.is_file():
        data = json.loads(path.read_text())
        # an upstream config.json may nest the model settings; read the four the loader reads
        source = data.get("model", data) if isinstance(data.get("model"), dict) else data
        for key in OFFICIAL_CONFIG_DEFAULTS:
            if key in source:
                config[key] = source[key]
    if config["no_bev"] or config["ssc_multiscale"]:
        raise CheckpointError(f"{directory}: official configuration no_bev={config['no_bev']}, "
                              f"ssc_multiscale={config['ssc_multiscale']} is not supported (only the headline "
                              "no_bev=False, ssc_multiscale=False)")
    return config


def import_official_refiner(path, use_ema: bool = True, sparse_backend: str = "dense") -> nn.Module:
    """Load an official GSSC-S2D2 checkpoint into :class:`S2D2Denoiser`, strictly.

    ``path``: a ``<group>/<name>/`` directory (``model_ema.safetensors`` or ``model.safetensors``, plus
    its ``config.json``), a ``.safetensors`` file, or a v1.0.0 ``.pt`` holding ``model_state_dict``
    (278 entries) and ``ema_shadow`` (233 parameters; overrides them when ``use_ema``). Keys are matched
    by name; every key must be consumed and every shape equal."""
    from models.refiner import RefinerConfig, S2D2Denoiser

    path = Path(path)
    directory = path if path.is_dir() else path.parent
    if path.is_dir():
        candidates = [EMA_FILE, MODEL_FILE] if use_ema else [MODEL_FILE]
        found = [path / c for c in candidates if (path / c).is_file()]
        if not found:
            raise CheckpointError(f"{path} holds none of {candidates}")
        path = found[0]
    if not path.is_file():
        raise CheckpointError(f"{path} does not exist")
    official = _official_config(directory)
    config = RefinerConfig(num_classes=int(official["num_classes"]), base_channels=int(official["base_channels"]),
                           sparse_backend=sparse_backend)
    if path.suffix == ".safetensors":
        state = load_file(str(path))
    elif path.suffix in (".pt", ".pth"):
        blob = torch.load(str(path), map_location="cpu", weights_only=True)
        if not isinstance(blob, dict) or "model_state_dict" not in blob:
            raise CheckpointError(f"{path}: expected a dict with 'model_state_dict' (official v1.0.0 .pt)")
        state = dict(blob["model_state_dict"])
        if use_ema:
            shadow = blob.get("ema_shadow")
            if not isinstance(shadow, dict):
                raise CheckpointError(f"{path}: use_ema=True but the file has no 'ema_shadow'")
            extra = sorted(set(shadow) - set(state))
            if extra:
                raise CheckpointError(f"{path}: ema_shadow names unknown parameters {extra[:3]}")
            state.update(shadow)
    else:
        raise CheckpointError(f"{path}: expected .safetensors or .pt, got {path.suffix!r}")
    state = {k.removeprefix("module.").removeprefix("_orig_mod."): v for k, v in state.items()}
    model = S2D2Denoiser(config)
    load_state_strict(model, state, str(path))
    return model.eval()


# ---------------------------------------------------------------------------------------------
# ONNX export of one denoiser step

ONNX_INPUTS = ("x_t", "t", "x_src", "bev", "lidar")
ONNX_OUTPUT = "logits"


def example_inputs(grid, num_classes: int = 20, batch: int = 1, density: float = 0.02, seed: int = 0):
    """Deterministic example inputs of one denoiser step at ``grid`` (X, Y, Z): one-hot x_t = x_src of
    random labels, t = 99, its BEV one-hot, a random sweep with ``density`` occupied voxels."""
    from models.geometry import bev_topmost

    g = torch.Generator().manual_seed(seed)
    nx, ny, nz = (int(v) for v in grid)
    labels = torch.randint(0, num_classes, (batch, nx, ny, nz), generator=g)
    labels[torch.rand(labels.shape, generator=g) < 0.8] = 0
    x_src = nn.functional.one_hot(labels, num_classes).permute(0, 4, 1, 2, 3).float()
    bev = nn.functional.one_hot(bev_topmost(labels), num_classes).permute(0, 3, 1, 2).float()
    lidar = (torch.rand(batch, 1, nx, ny, nz, generator=g) < density).float()
    t = torch.full((batch,), 99, dtype=torch.int64)
    return x_src.clone(), t, x_src, bev, lidar


class ExportGroupNorm(nn.Module):
    """GroupNorm with a two-level mean/variance reduction, used only in the exported graph.

    onnxruntime's InstanceNormalization / ReduceMean accumulate a whole group (millions of voxels at
    full resolution) in one float32 sum: measured 1.35e-3 max error on a [1, 32, 256, 256, 32] input
    of mean 3 (torch: 8e-7). Reducing over the last two spatial axes first, then the rest, brings it to
    4e-6. Same parameters (``weight``, ``bias``), same function."""

    def __init__(self, norm: nn.GroupNorm):
        super().__init__()
        self.num_groups, self.eps = norm.num_groups, norm.eps
        self.weight, self.bias = norm.weight, norm.bias

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, c = x.shape[0], x.shape[1]
        inner = x.shape[-1] * x.shape[-2]
        h = x.reshape(b, self.num_groups, -1, inner)
        mean = h.mean(-1, keepdim=True).mean(-2, keepdim=True)
        centred = h - mean
        var = (centred * centred).mean(-1, keepdim=True).mean(-2, keepdim=True)
        y = (centred / torch.sqrt(var + self.eps)).reshape(x.shape)
        shape = (1, c) + (1,) * (x.ndim - 2)
        return y * self.weight.view(shape) + self.bias.view(shape)


def _with_export_group_norms(model: nn.Module) -> nn.Module:
    """A deep copy of ``model`` whose nn.GroupNorm layers (affine, >= 2 spatial dims) are ExportGroupNorm."""
    import copy

    clone = copy.deepcopy(model)
    for parent in clone.modules():
        for name, child in list(parent.named_children()):
            if isinstance(child, nn.GroupNorm) and child.affine:
                setattr(parent, name, ExportGroupNorm(child))
    return clone


def export_onnx(model: nn.Module, path, grid, batch: int = 1, opset: int = 17) -> Path:
    """Export one denoiser step ``(x_t, t, x_src, bev, lidar) -> logits`` at a fixed grid.

    The number of active LiDAR sites is dynamic (the gather-based encoder uses NonZero / Gather /
    ScatterND), so one file serves any sweep at that grid; the batch axis is dynamic too. The grid is
    fixed at export (index arithmetic is specialised to it): export once per grid. Needs the dense
    (gather-based) LiDAR encoder; spconv does not export. GroupNorms are exported as
    :class:`ExportGroupNorm` (onnxruntime's one-pass float32 reductions are inaccurate over large groups)."""
    from models.refiner.lidar_encoder import SpconvLiDAREncoder

    if isinstance(getattr(model, "lidar_encoder", None), SpconvLiDAREncoder):
        raise ValueError("ONNX export needs sparse_backend='dense' (spconv ops do not export)")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    num_classes = getattr(getattr(model, "config", None), "num_classes", 20)
    inputs = example_inputs(grid, num_classes, batch)
    model = _with_export_group_norms(model.eval())
    dynamic = {name: {0: "batch"} for name in ONNX_INPUTS}
    dynamic[ONNX_OUTPUT] = {0: "batch"}
    import warnings

    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")  # tracer warnings about python ints of the fixed grid
        torch.onnx.export(model, inputs, str(path), dynamo=False, input_names=list(ONNX_INPUTS),
                          output_names=[ONNX_OUTPUT], opset_version=opset, dynamic_axes=dynamic,
                          do_constant_folding=True)
    log.info("exported one denoiser step at grid %s to %s", tuple(grid), path)
    return path
