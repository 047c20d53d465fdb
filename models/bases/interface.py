"""The shared interface of every frozen base and the small helpers the bases share.

A base maps one sweep to 20-class scores over the grid, in our ``(x, y, z)`` order:

- ``occupancy``: ``[B, 1, X, Y, Z]`` float32, binary (1 = the sweep hit the voxel);
- ``scans``: for bases with ``needs_scan = True``, a list of ``B`` float32 tensors ``[N_b, 4]``
  (x, y, z, remission in the LiDAR frame, metres);
- output: ``[B, 20, X, Y, Z]`` float32 logits (or, for label-only bases, one-hot scores).
"""

from __future__ import annotations

import dataclasses
import logging
import os
from typing import Callable, Mapping, Sequence

import torch
from torch import nn

from models.semkitti import NUM_CLASSES

log = logging.getLogger(__name__)


class CheckpointError(ValueError):
    """An official checkpoint that cannot be loaded: wrong container, missing or unexpected keys, bad shapes."""


class SSCBase(nn.Module):
    """A frozen semantic-scene-completion base.

    Subclasses set ``needs_scan`` (whether :meth:`forward` needs the raw scans) and implement
    ``forward(occupancy [B,1,X,Y,Z] float32, scans: list[Tensor[N,4]] | None) -> [B,20,X,Y,Z]``.
    ``config`` holds the constructor arguments (JSON-able) so a model card can rebuild the module.
    """

    needs_scan: bool = False
    num_classes: int = NUM_CLASSES

    def __init__(self) -> None:
        super().__init__()
        self.config: dict = {}

    @torch.no_grad()
    def predict_labels(self, occupancy: torch.Tensor, scans: Sequence[torch.Tensor] | None = None) -> torch.Tensor:
        """Argmax labels ``[B, X, Y, Z]`` uint8 (train ids 0..19) of :meth:`forward`."""
        return self(occupancy, scans).argmax(dim=1).to(torch.uint8)

    def parameter_count(self) -> int:
        return sum(p.numel() for p in self.parameters())


def check_occupancy(
    occupancy: torch.Tensor, *, divisible_by: Sequence[int] = (1, 1, 1), depth: int | None = None, who: str = "base"
) -> None:
    """Validate an occupancy batch ``[B, 1, X, Y, Z]`` (floating point); raise ``ValueError`` naming the problem."""
    if not isinstance(occupancy, torch.Tensor):
        raise TypeError(f"{who}: occupancy must be a torch.Tensor [B,1,X,Y,Z], got {type(occupancy).__name__}")
    if occupancy.dim() != 5 or occupancy.shape[1] != 1:
        raise ValueError(f"{who}: occupancy must be [B,1,X,Y,Z], got shape {tuple(occupancy.shape)}")
    if not occupancy.is_floating_point():
        raise ValueError(f"{who}: occupancy must be floating point (0/1 values), got {occupancy.dtype}")
    dims = tuple(occupancy.shape[2:])
    for axis, (n, d) in enumerate(zip(dims, divisible_by)):
        if n % d:
            raise ValueError(f"{who}: grid {dims} axis {'XYZ'[axis]} = {n} is not divisible by {d}")
    if depth is not None and dims[2] != depth:
        raise ValueError(f"{who}: this model was built for Z = {depth} (its channel count), got grid {dims}")


def check_scans(scans, batch: int, who: str) -> list[torch.Tensor]:
    """Validate the raw scans of a scan-based base: a list of ``batch`` float tensors ``[N, 4]``."""
    if scans is None:
        raise ValueError(f"{who} needs the raw LiDAR scans (x, y, z, remission); got scans=None")
    scans = list(scans)
    if len(scans) != batch:
        raise ValueError(f"{who}: {len(scans)} scans for a batch of {batch} occupancy grids")
    out = []
    for i, s in enumerate(scans):
        s = torch.as_tensor(s)
        if s.dim() != 2 or s.shape[1] < 4:
            raise ValueError(f"{who}: scan {i} must be [N, 4] (x, y, z, remission), got shape {tuple(s.shape)}")
        out.append(s[:, :4].float())
    return out


def check_scan_inputs(occupancy: torch.Tensor, scans, grid: Sequence[int], who: str) -> list[torch.Tensor]:
    """The inputs of a scan-based base: occupancy ``[B,1,*grid]`` (fixes batch and grid) and ``B`` scans."""
    check_occupancy(occupancy, who=who)
    if tuple(occupancy.shape[2:]) != tuple(grid):
        raise ValueError(f"{who} was built for grid {tuple(grid)}, got {tuple(occupancy.shape[2:])}")
    return check_scans(scans, occupancy.shape[0], who)


# ---------------------------------------------------------------------------------------------
# Loading official state dicts


WRAPPER_PREFIXES = ("module.", "_orig_mod.")  # DataParallel / DDP and torch.compile wrappers


def one_line(exc: BaseException) -> str:
    """The informative line of an exception's text (torch's weights-only refusal spans a dozen lines:
    keep the one naming the refused global)."""
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    for ln in lines:
        if "WeightsUnpickler error" in ln or "GLOBAL" in ln or "Unsupported global" in ln:
            return ln
    return lines[0] if lines else type(exc).__name__


def strip_wrapper_prefixes(state: Mapping[str, torch.Tensor], *, who: str) -> dict[str, torch.Tensor]:
    """The one ``module.`` rule of every model: each key loses its leading ``module.`` / ``_orig_mod.``
    wrapper prefixes (any order, any count); two keys that collide once stripped are an error."""
    out: dict[str, torch.Tensor] = {}
    for key, value in state.items():
        name = key
        while name.startswith(WRAPPER_PREFIXES):
            name = name.removeprefix("module.").removeprefix("_orig_mod.")
        if name in out:
            raise CheckpointError(f"{who}: keys collide once the module./_orig_mod. prefixes are stripped: {name}")
        out[name] = value
    return out


def strict_load(module: nn.Module, state_dict: Mapping[str, torch.Tensor], *, who: str) -> None:
    """Load ``state_dict`` into ``module`` strictly, with one error listing every mismatch (missing or
    unexpected keys, shapes, dtypes); wrapper prefixes are stripped first (:func:`strip_wrapper_prefixes`)."""
    state_dict = strip_wrapper_prefixes(state_dict, who=who)
    own = module.state_dict()
    missing = sorted(set(own) - set(state_dict))
    unexpected = sorted(set(state_dict) - set(own))
    bad_shapes = [
        f"{k}: checkpoint {tuple(state_dict[k].shape)} vs model {tuple(own[k].shape)}"
        for k in own
        if k in state_dict and tuple(state_dict[k].shape) != tuple(own[k].shape)
    ]
    bad_dtypes = [
        f"{k}: checkpoint {state_dict[k].dtype} vs model {own[k].dtype}"
        for k in own
        if k in state_dict and state_dict[k].dtype != own[k].dtype
    ]
    if missing or unexpected or bad_shapes or bad_dtypes:
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing keys (e.g. {', '.join(missing[:5])})")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected keys (e.g. {', '.join(unexpected[:5])})")
        if bad_shapes:
            parts.append(f"{len(bad_shapes)} shape mismatches (e.g. {'; '.join(bad_shapes[:3])})")
        if bad_dtypes:
            parts.append(f"{len(bad_dtypes)} dtype mismatches (e.g. {'; '.join(bad_dtypes[:3])})")
        raise CheckpointError(f"{who}: state dict does not match the architecture: " + "; ".join(parts))
    module.load_state_dict(dict(state_dict), strict=True)


LFS_POINTER_PREFIX = b"version https://git-lfs.github.com/spec/v1"


def lfs_pointer(path: str | os.PathLike) -> str | None:
    """Where ``path`` is a Git LFS pointer (the small text file a clone without ``git lfs`` holds in place
    of the real file), a sentence saying so and what to run; None otherwise."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(512)
    except OSError:
        return None
    if not head.startswith(LFS_POINTER_PREFIX):
        return None
    size = next(
        (line.split()[1] for line in head.decode("ascii", "replace").splitlines() if line.startswith("size ")), "?"
    )
    return (
        f"{os.fspath(path)} is a Git LFS pointer, not the weights (the real file has {size} bytes): "
        "fetch it with `git lfs pull` (or clone with git-lfs installed)"
    )


def read_safetensors(path: str | os.PathLike, *, who: str) -> dict[str, torch.Tensor]:
    """Every tensor of a safetensors file; a missing, truncated, corrupt or non-safetensors file (a Git
    LFS pointer named as such) is one :class:`CheckpointError` naming the file."""
    from safetensors.torch import load_file

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise CheckpointError(f"{who}: checkpoint {path} does not exist")
    if (pointer := lfs_pointer(path)) is not None:
        raise CheckpointError(f"{who}: {pointer}")
    try:
        return load_file(path)
    except Exception as exc:  # SafetensorError, OSError, ...: one line naming the file
        raise CheckpointError(f"{who}: {path} is not a readable safetensors file: {one_line(exc)}") from None


def torch_load_weights_only(path: str | os.PathLike, *, who: str):
    """``torch.load(weights_only=True)`` of an official torch file (never unpickles code); every
    failure (missing, truncated, refused pickle) is one :class:`CheckpointError` naming the file."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise CheckpointError(f"{who}: checkpoint {path} does not exist")
    if (pointer := lfs_pointer(path)) is not None:
        raise CheckpointError(f"{who}: {pointer}")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises UnpicklingError/RuntimeError with long texts
        raise CheckpointError(
            f"{who}: cannot read {path} as a weights-only torch checkpoint: {one_line(exc)}"
        ) from None


def torch_load_state_dict(path: str | os.PathLike, *, entry: str | None, who: str) -> dict[str, torch.Tensor]:
    """Read an official torch checkpoint with ``weights_only=True`` (never unpickles code).

    ``entry``: the key of the state dict inside the saved dict (LMSCNet: ``"model"``), or ``None``
    for a plain state dict (SCPNet, JS3C-Net). Wrapper prefixes are stripped (:func:`strip_wrapper_prefixes`).
    """
    obj = torch_load_weights_only(path, who=who)
    if entry is not None:
        if not isinstance(obj, Mapping) or entry not in obj:
            keys = sorted(obj)[:10] if isinstance(obj, Mapping) else type(obj).__name__
            raise CheckpointError(f"{who}: {path} should be a dict with a {entry!r} entry; found {keys}")
        obj = obj[entry]
    if not isinstance(obj, Mapping) or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise CheckpointError(f"{who}: {path} does not hold a state dict of tensors")
    return strip_wrapper_prefixes(obj, who=who)


# ---------------------------------------------------------------------------------------------
# The registry record of a base


@dataclasses.dataclass(frozen=True)
class BaseSpec:
    """What the registry knows about one base.

    ``builder(config) -> SSCBase`` with ``{}`` giving the official configuration;
    ``import_official(path, config=None) -> SSCBase`` loads an upstream checkpoint (``None`` for
    bases without one); ``official_parameter_count`` is the published/derived count of the
    official configuration (``None`` where no official model exists).
    """

    name: str
    builder: Callable[[dict], SSCBase]
    description: str
    needs_scan: bool
    official_parameter_count: int | None = None
    import_official: Callable[..., SSCBase] | None = None
