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
from safetensors.torch import save_file
from torch import nn

# One error type, one reader per container and one strict loader for every checkpoint in the project
# (defined beside the bases' importers, which need them without importing this module).
from models.bases.interface import (
    CheckpointError,
    lfs_pointer,
    one_line,
    read_safetensors,
    strict_load,
    strip_wrapper_prefixes,
    torch_load_weights_only,
)
from models.registry import ARCHITECTURES
from models.semkitti import CLASS_NAMES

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
    provenance: dict = field(default_factory=dict)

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
        """The card of a checkpoint: a project directory's ``config.json``, or, for an official release
        as it ships (a run directory with ``model_ema.safetensors`` and optionally the official trainer's
        ``config.json``, a v1.0.0 ``.pt``, an official base checkpoint; a directory or the file itself),
        a card derived from it (:func:`official_card`)."""
        path = Path(directory)
        if path.is_file():
            return official_card(path)
        card_path = path / CARD_FILE
        if card_path.is_file():
            data = read_json(card_path)
            if not isinstance(data, dict):
                raise CheckpointError(f"{card_path}: expected a JSON object, got {type(data).__name__}")
            if "kind" not in data and "architecture" not in data:  # the official trainer's config.json
                return official_card(path)
            try:
                return cls.from_dict(data)
            except CheckpointError as exc:
                raise CheckpointError(f"{card_path}: {exc}") from None
            except (TypeError, ValueError) as exc:
                raise CheckpointError(f"{card_path}: bad model card: {one_line(exc)}") from None
        if path.is_dir() and _official_weights_in(path):
            return official_card(path)
        raise CheckpointError(
            f"no model card: {card_path} does not exist and {path} holds no official "
            f"checkpoint ({EMA_FILE}, {MODEL_FILE} or one of *{', *'.join(TORCH_SUFFIXES)})"
        )


def read_json(path: Path):
    """A JSON file's value; unreadable or invalid JSON is a :class:`CheckpointError` naming the file."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"{path} is not valid JSON: {one_line(exc)}") from None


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
            raise CheckpointError(
                f"EMA state keys differ from the model's: missing "
                f"{sorted(set(own) - set(ema_state_dict))[:5]}, extra {sorted(set(ema_state_dict) - set(own))[:5]}"
            )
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
    """Check every file the card lists exists and matches its sha256 (``directory`` may be the weights
    file of an official checkpoint: its folder is meant)."""
    directory = Path(directory)
    directory = directory.parent if directory.is_file() else directory
    if not card.files:
        raise CheckpointError(f"model card of {directory} lists no files (no hashes to verify)")
    for filename, expected in card.files.items():
        path = directory / filename
        if not path.is_file():
            raise CheckpointError(f"{path} is listed in the model card but does not exist")
        actual = sha256_file(path)
        if actual != expected and (pointer := lfs_pointer(path)) is not None:
            raise CheckpointError(pointer)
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
    if card.provenance.get("layout") == OFFICIAL_LAYOUT:
        return load_official(card, use_ema=use_ema).to(device).eval(), card
    verify_files(directory, card)
    filename = EMA_FILE if use_ema and EMA_FILE in card.files else MODEL_FILE
    if use_ema and filename != EMA_FILE:
        log.info("%s has no EMA weights; loading %s", directory, MODEL_FILE)
    if filename not in card.files:
        raise CheckpointError(f"{directory}: the model card lists neither {EMA_FILE} nor {MODEL_FILE}")
    model = build_architecture(card.architecture, card.config)
    state = read_safetensors(directory / filename, who=card.name)
    load_state_strict(model, state, str(directory / filename))
    return model.to(device).eval(), card


# ---------------------------------------------------------------------------------------------
# The official GSSC-S2D2 release (reference/gssc_s2d2_state_dict.md)

OFFICIAL_CONFIG_DEFAULTS = {"num_classes": 20, "base_channels": 32, "no_bev": False, "ssc_multiscale": False}
OFFICIAL_LAYOUT = "official"  # provenance["layout"] of a card derived from an official release as it ships
IMPORTED_LAYOUT = "imported"  # provenance["layout"] of a project card written by `gssc import official`
TORCH_SUFFIXES = (".pt", ".pth", ".ckpt", ".tar")


def _official_config(directory: Path) -> dict:
    """The four settings the official loader reads from a run directory's ``config.json`` (its
    defaults when there is none); an unreadable file or an unsupported variant is a CheckpointError."""
    path = directory / CARD_FILE
    config = dict(OFFICIAL_CONFIG_DEFAULTS)
    if path.is_file():
        data = read_json(path)
        if not isinstance(data, dict):
            raise CheckpointError(f"{path}: expected a JSON object, got {type(data).__name__}")
        # an upstream config.json may nest the model settings; read the four the loader reads
        source = data.get("model", data) if isinstance(data.get("model"), dict) else data
        for key in OFFICIAL_CONFIG_DEFAULTS:
            if key in source:
                config[key] = source[key]
        for key in ("num_classes", "base_channels"):
            if not isinstance(config[key], int) or isinstance(config[key], bool) or config[key] < 1:
                raise CheckpointError(f"{path}: {key} must be a positive integer, got {config[key]!r}")
    if config["no_bev"] or config["ssc_multiscale"]:
        raise CheckpointError(
            f"{path}: official configuration no_bev={config['no_bev']}, "
            f"ssc_multiscale={config['ssc_multiscale']} is not supported (only the headline "
            "no_bev=False, ssc_multiscale=False)"
        )
    return config


def is_model_folder(path) -> bool:
    """A project checkpoint folder (``config.json``) or an official checkpoint as it ships (a run
    directory with ``model_ema.safetensors`` / ``model.safetensors``, or a torch checkpoint file)."""
    path = Path(path)
    return path.is_dir() and ((path / CARD_FILE).is_file() or bool(_official_weights_in(path)))


def _official_weights_in(directory: Path, use_ema: bool = True) -> list[Path]:
    """The official weights files of a directory, preferred first: the run directory's safetensors
    (EMA first when ``use_ema``), else its torch files."""
    names = [EMA_FILE, MODEL_FILE] if use_ema else [MODEL_FILE, EMA_FILE]
    found = [directory / n for n in names if (directory / n).is_file()]
    return found or sorted(p for p in directory.iterdir() if p.is_file() and p.suffix in TORCH_SUFFIXES)


def _official_weights(path: Path, use_ema: bool = True) -> Path:
    if path.is_file():
        if path.suffix not in (".safetensors",) + TORCH_SUFFIXES:
            raise CheckpointError(
                f"{path}: expected .safetensors or a torch file ({', '.join(TORCH_SUFFIXES)}), got {path.suffix!r}"
            )
        return path
    if not path.is_dir():
        raise CheckpointError(f"{path} does not exist")
    found = _official_weights_in(path, use_ema)
    if not found:
        raise CheckpointError(f"{path} holds none of {EMA_FILE}, {MODEL_FILE}, *{', *'.join(TORCH_SUFFIXES)}")
    if found[0].suffix != ".safetensors" and len(found) > 1:
        raise CheckpointError(
            f"{path} holds several torch checkpoints ({', '.join(p.name for p in found)}); name the file"
        )
    return found[0]


def _official_torch_kind(path: Path, blob) -> tuple[str, str, str]:
    """(kind, architecture, format) of an official torch checkpoint from its structure and key names."""
    if isinstance(blob, dict) and "model_state_dict" in blob:
        return "refiner", "s2d2", "GSSC-S2D2 v1.0.0 .pt (model_state_dict + ema_shadow)"
    if isinstance(blob, dict) and isinstance(blob.get("model"), dict):
        keys = strip_wrapper_prefixes(blob["model"], who=str(path))
        if any(k.startswith("Encoder_block1.") for k in keys):
            single = not any(k.startswith("seg_head_1_2.") for k in keys)
            return "base", "lmscnet-ss" if single else "lmscnet", "LMSCNet torch dict (checkpoint['model'])"
    if isinstance(blob, dict) and all(isinstance(v, torch.Tensor) for v in blob.values()):
        keys = strip_wrapper_prefixes(blob, who=str(path))
        if any(k.startswith("cylinder_3d_") for k in keys):
            return "base", "scpnet", "SCPNet state dict (spconv 1.x kernels)"
        if any(k.startswith(("complet_head.", "voxelpool.")) for k in keys):
            return "base", "js3c", "JS3C-Net state dict (SCN kernels)"
    what = sorted(blob)[:5] if isinstance(blob, dict) else type(blob).__name__
    raise CheckpointError(
        f"{path}: not an official layout this project reads (GSSC-S2D2 v1.0.0 .pt, LMSCNet, "
        f"SCPNet, JS3C-Net); found {what}"
    )


def official_card(path, use_ema: bool = True) -> ModelCard:
    """A card for an official checkpoint as it ships (``path``: its run directory or weights file): the
    architecture detected from the layout, ``files`` = sha256 of what was read, ``provenance`` =
    ``{"layout": "official", "format", "weights": the file, "source_files": {name: sha256}}``."""
    from models.schedulers import DiffusionSchedule

    path = Path(path)
    weights = _official_weights(path, use_ema)
    directory = weights.parent
    if weights.suffix == ".safetensors":
        kind, architecture = "refiner", "s2d2"
        fmt = f"GSSC-S2D2 run directory ({weights.name}" + (
            " + config.json)" if (directory / CARD_FILE).is_file() else ")"
        )
    else:
        kind, architecture, fmt = _official_torch_kind(weights, torch_load_weights_only(weights, who=str(weights)))
    config: dict = {}
    files = {weights.name: sha256_file(weights)}
    if kind == "refiner":
        from models.refiner import RefinerConfig

        official = _official_config(directory)
        config = RefinerConfig(
            num_classes=int(official["num_classes"]), base_channels=int(official["base_channels"])
        ).to_dict()
        if (directory / CARD_FILE).is_file():
            files[CARD_FILE] = sha256_file(directory / CARD_FILE)
    name = directory.name if path.is_dir() or weights.stem in ("model_ema", "model") else weights.stem
    num_classes = int(config.get("num_classes", len(CLASS_NAMES)))
    return ModelCard(
        name=name or weights.stem,
        kind=kind,
        architecture=architecture,
        config=config,
        num_classes=num_classes,
        class_names=list(CLASS_NAMES) if num_classes == len(CLASS_NAMES) else [],  # the SemanticKITTI classes
        schedule=DiffusionSchedule().to_dict() if kind == "refiner" else None,
        files=files,
        notes=f"official checkpoint as it ships ({fmt}); never validated in this project",
        provenance={
            "layout": OFFICIAL_LAYOUT,
            "format": fmt,
            "weights": str(weights.resolve()),
            "source_files": dict(files),
            "use_ema": bool(use_ema),
        },
    )


def load_official(card: ModelCard, use_ema: bool = True) -> nn.Module:
    """The module of a card from :func:`official_card` (strict; every failure a CheckpointError)."""
    weights = Path(card.provenance["weights"])
    if card.kind == "refiner":
        model = import_official_refiner(weights, use_ema=use_ema)
    else:
        from models.bases import import_official

        model = import_official(card.architecture, weights)
    card.parameter_count = int(sum(p.numel() for p in model.parameters()))
    return model


def import_official_refiner(path, use_ema: bool = True, sparse_backend: str = "dense") -> nn.Module:
    """Load an official GSSC-S2D2 checkpoint into :class:`S2D2Denoiser`, strictly.

    ``path``: a ``<group>/<name>/`` directory (``model_ema.safetensors`` or ``model.safetensors``, plus
    its ``config.json``), a ``.safetensors`` file, or a v1.0.0 ``.pt`` holding ``model_state_dict``
    (278 entries) and ``ema_shadow`` (233 parameters; overrides them when ``use_ema``). Keys are matched
    by name (wrapper prefixes stripped as for every model); every key must be consumed, every shape and
    dtype equal. Every failure is a :class:`CheckpointError` naming the file."""
    from models.refiner import RefinerConfig, S2D2Denoiser

    path = _official_weights(Path(path), use_ema)
    official = _official_config(path.parent)
    config = RefinerConfig(
        num_classes=int(official["num_classes"]),
        base_channels=int(official["base_channels"]),
        sparse_backend=sparse_backend,
    )
    who = str(path)
    if path.suffix == ".safetensors":
        state = read_safetensors(path, who=who)
    else:
        blob = torch_load_weights_only(path, who=who)
        if not isinstance(blob, dict) or "model_state_dict" not in blob:
            raise CheckpointError(f"{path}: expected a dict with 'model_state_dict' (official v1.0.0 .pt)")
        state = strip_wrapper_prefixes(blob["model_state_dict"], who=who)
        if use_ema:
            shadow = blob.get("ema_shadow")
            if not isinstance(shadow, dict):
                raise CheckpointError(f"{path}: use_ema=True but the file has no 'ema_shadow'")
            shadow = strip_wrapper_prefixes(shadow, who=who)
            extra = sorted(set(shadow) - set(state))
            if extra:
                raise CheckpointError(f"{path}: ema_shadow names unknown parameters {extra[:3]}")
            state.update(shadow)
    model = S2D2Denoiser(config)
    load_state_strict(model, state, who)
    return model.eval()


def import_official_to_repository(source, out, name: str | None = None, use_ema: bool = True) -> ModelCard:
    """``gssc import official``: load an official checkpoint (strictly) and write it to ``out`` as a
    project checkpoint (``model.safetensors`` + ``config.json``) whose card records the source files'
    sha256 and format in ``provenance`` (layout ``imported``)."""
    source, out = Path(source), Path(out)
    card = official_card(source, use_ema)
    model = load_official(card, use_ema)
    if out.exists() and any(out.iterdir()):
        raise CheckpointError(f"{out} exists and is not empty; choose a new folder")
    provenance = {**card.provenance, "layout": IMPORTED_LAYOUT, "source": str(source.resolve())}
    provenance.pop("weights", None)
    provenance["source_weights"] = Path(card.provenance["weights"]).name
    imported = ModelCard(
        name=name or out.name,
        kind=card.kind,
        architecture=card.architecture,
        config=card.config or dict(getattr(model, "config", {}) or {}),
        num_classes=card.num_classes,
        class_names=list(card.class_names),
        schedule=card.schedule,
        notes=f"imported from the official checkpoint {source} ({card.provenance['format']}); "
        "never validated in this project",
        provenance=provenance,
    )
    return save_checkpoint(out, model, imported)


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
        torch.onnx.export(
            model,
            inputs,
            str(path),
            dynamo=False,
            input_names=list(ONNX_INPUTS),
            output_names=[ONNX_OUTPUT],
            opset_version=opset,
            dynamic_axes=dynamic,
            do_constant_folding=True,
        )
    log.info("exported one denoiser step at grid %s to %s", tuple(grid), path)
    return path
