"""Official releases built in the test, as they ship: random tensors named, ordered and shaped exactly
as the listings of ../shared/reference/ (the S2D2 run directory with the trainer's config.json, the
v1.0.0 .pt, the LMSCNet torch dict, the SCPNet and JS3C-Net state dicts)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import torch

from models.bases.reference import read_layout

REFERENCE = Path(__file__).resolve().parents[1].parent / "shared" / "reference"
# the four settings the official loader reads from config.json, as the official trainer writes them
# (gssc_s2d2_state_dict.md, "Construction for inference")
OFFICIAL_TRAINER_CONFIG = {"num_classes": 20, "base_channels": 32, "no_bev": False, "ssc_multiscale": False}
OFFICIAL_REFINER_PARAMETERS = 34_714_724  # gssc_s2d2_state_dict.md, "Counts"
BUFFER = re.compile(r"running_(mean|var)$|num_batches_tracked$")


def listing(name: str) -> dict[str, tuple[int, ...]]:
    """``{key: shape}`` of a reference listing, in its order."""
    layout, _ = read_layout(REFERENCE / name)
    return layout


def random_tensors(layout: dict[str, tuple[int, ...]], seed: int = 0) -> dict[str, torch.Tensor]:
    """Seeded random values for a layout, in its order (BatchNorm statistics kept plausible)."""
    g = torch.Generator().manual_seed(seed)
    state = {}
    for key, shape in layout.items():
        if key.endswith("num_batches_tracked"):
            state[key] = torch.tensor(1000, dtype=torch.int64)
        elif key.endswith("running_var"):
            state[key] = torch.rand(shape, generator=g) + 0.5
        else:
            state[key] = torch.randn(shape, generator=g) * 0.02
    return state


def refiner_state(seed: int = 0) -> dict[str, torch.Tensor]:
    return random_tensors(listing("gssc_s2d2_state_dict.md"), seed)


def write_run_directory(directory: Path, state: dict[str, torch.Tensor], with_config: bool = True) -> Path:
    """``<group>/<name>/model_ema.safetensors`` (+ the trainer's ``config.json``) as the release ships."""
    from safetensors.torch import save_file

    directory.mkdir(parents=True, exist_ok=True)
    save_file(state, str(directory / "model_ema.safetensors"))
    if with_config:
        (directory / "config.json").write_text(json.dumps(OFFICIAL_TRAINER_CONFIG, indent=2))
    return directory


def write_v1_pt(path: Path, state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The v1.0.0 ``.pt``: ``model_state_dict`` (278) + ``ema_shadow`` (the 233 parameters, offset so the
    EMA weights differ from the live ones). Returns the EMA view the loader must produce."""
    shadow = {k: v + 0.01 for k, v in state.items() if not BUFFER.search(k)}
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"model_state_dict": state, "ema_shadow": shadow, "epoch": 40}, path)
    return {**state, **shadow}


def write_lmscnet(path: Path, seed: int = 0) -> dict[str, torch.Tensor]:
    state = random_tensors(listing("lmscnet_state_dict.txt"), seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"model": state, "epoch": 80, "optimizer": {}}, path)
    return state


def write_scpnet(path: Path, seed: int = 0) -> dict[str, torch.Tensor]:
    state = random_tensors(listing("scpnet_state_dict.txt"), seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(state, path)
    return state


def write_js3c(path: Path, seed: int = 0) -> dict[str, torch.Tensor]:
    """JS3C-Net's listing elides the SCN U-Net: every key from the module, the U-Net's kernels in the
    SCN layout ``[k^3, 1, Cin, Cout]``, the listed keys checked against the listing's shapes."""
    from models.bases import get_base

    g = torch.Generator().manual_seed(seed)
    state = {}
    for key, value in get_base("js3c").state_dict().items():
        if key.endswith("running_var"):  # BatchNorm statistics kept plausible (a negative variance is NaN)
            v = torch.rand(value.shape, generator=g) + 0.5
        else:
            v = torch.randn(value.shape, generator=g) * 0.02 if value.is_floating_point() else torch.tensor(5)
        if key.startswith("seg_head.sparseModel") and v.dim() == 5:
            v = v.permute(1, 2, 3, 4, 0).reshape(-1, 1, v.shape[-1], v.shape[0])
        state[key] = v
    for key, shape in listing("js3c_state_dict.txt").items():
        assert tuple(state[key].shape) == shape, key
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(state, path)
    return state
