"""The bundled model repository ``models/zoo/``: one directory per model (``config.json`` model card,
``model.safetensors``, ``model_ema.safetensors``) and ``deployment.json`` naming the default base and
refiner the service loads (``{"base": NAME, "refiner": NAME}``). The command line (dump-base, heldout, refine) resolves its
default models here; the service's ModelRepository reads the same file from these constants."""

from __future__ import annotations

import json
from pathlib import Path

ZOO_DIR = Path(__file__).resolve().parent / "zoo"
# Earlier bundled models kept for the measurements made with them (docs/perf/log.md; a gate record
# beside the weights): loadable by directory, never a default.
LEGACY_DIR = Path(__file__).resolve().parent / "legacy"
DEPLOYMENT_FILE = "deployment.json"


def read_deployment(repository: str | Path | None = None) -> dict[str, str | None]:
    """``{"base": NAME or None, "refiner": NAME or None}`` from the repository's ``deployment.json``
    (default the bundled one); a value may also be written ``{"name": NAME}``. Raises
    ``FileNotFoundError`` when the file is missing and ``ValueError`` when it is not a JSON object of names."""
    repo = Path(repository) if repository else ZOO_DIR
    path = repo / DEPLOYMENT_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{DEPLOYMENT_FILE} is missing ({path}; it names the default base and refiner)")
    try:
        spec = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(spec, dict):
        raise ValueError(f"{path}: must be a JSON object naming the base and the refiner")
    out: dict[str, str | None] = {}
    for kind in ("base", "refiner"):
        name = spec.get(kind)
        if isinstance(name, dict):
            name = name.get("name")
        if name is not None and not isinstance(name, str):
            raise ValueError(f"{path}: {kind!r} must name a model, got {name!r}")
        out[kind] = name or None
    return out


def deployment_model_dir(kind: str, repository: str | Path | None = None) -> Path:
    """The directory of the deployment's default ``kind`` ("base" or "refiner")."""
    repo = Path(repository) if repository else ZOO_DIR
    try:
        name = read_deployment(repo)[kind]
    except FileNotFoundError as exc:
        raise FileNotFoundError(f"{exc}: no default {kind} to use (pass the model directory)") from None
    if not name:
        raise ValueError(f"{repo / DEPLOYMENT_FILE} names no default {kind!r}")
    model_dir = repo / name
    if not (model_dir / "config.json").is_file():
        raise FileNotFoundError(
            f"{repo / DEPLOYMENT_FILE} names {kind} {name!r}, but {model_dir}/config.json does not exist"
        )
    return model_dir


def resolve_model_dir(model: str | Path | None, kind: str = "refiner", repository: str | Path | None = None) -> Path:
    """A model directory from ``model``: an existing path (a project folder, an official run directory
    or checkpoint file), a model folder name in ``repository`` (default the bundled one), or None for
    the deployment's default ``kind``. Raises ``ValueError`` naming the known models."""
    from models.checkpoints import is_model_folder

    repo = Path(repository) if repository else ZOO_DIR
    if model is not None and (Path(model).is_dir() or Path(model).is_file()):
        return Path(model)
    if model is None:
        try:
            return deployment_model_dir(kind, repo)
        except (FileNotFoundError, ValueError) as exc:
            raise ValueError(f"no {kind} given and no usable default {kind}: {exc}") from None
    candidate = repo / str(model)
    if not is_model_folder(candidate):
        known = sorted(p.name for p in repo.iterdir() if is_model_folder(p)) if repo.is_dir() else []
        raise ValueError(f"unknown model {str(model)!r} in {repo}; known: {', '.join(known) or '(none)'}")
    return candidate


def write_deployment(base: str, refiner: str, repository: str | Path | None = None) -> Path:
    repo = Path(repository) if repository else ZOO_DIR
    path = repo / DEPLOYMENT_FILE
    path.write_text(json.dumps({"base": base, "refiner": refiner}, indent=2) + "\n")
    return path
