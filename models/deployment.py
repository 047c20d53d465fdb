"""The bundled model repository ``models/zoo/``: one directory per model (``config.json`` model card,
``model.safetensors``, ``model_ema.safetensors``) and ``deployment.json`` naming the default base and
refiner the service loads (``{"base": NAME, "refiner": NAME}``). The command line (dump-base, heldout, refine) resolves its
default models here; the service's ModelRepository reads the same file from these constants."""

from __future__ import annotations

import json
from pathlib import Path

ZOO_DIR = Path(__file__).resolve().parent / "zoo"
# Earlier bundled models kept for the measurements made with them (docs/performance.md, the fidelity
# gates of models/configs/fidelity): loadable by directory, never a default.
LEGACY_DIR = Path(__file__).resolve().parent / "legacy"
DEPLOYMENT_FILE = "deployment.json"


def deployment_model_dir(kind: str, repository: str | Path | None = None) -> Path:
    """The directory of the deployment's default ``kind`` ("base" or "refiner")."""
    repo = Path(repository) if repository else ZOO_DIR
    path = repo / DEPLOYMENT_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist: no default {kind} to use (pass the model directory)")
    spec = json.loads(path.read_text())
    name = spec.get(kind)
    if isinstance(name, dict):
        name = name.get("name")
    if not name:
        raise ValueError(f"{path} names no default {kind!r} (keys: {sorted(spec)})")
    model_dir = repo / name
    if not (model_dir / "config.json").is_file():
        raise FileNotFoundError(f"{path} names {kind} {name!r}, but {model_dir}/config.json does not exist")
    return model_dir


def write_deployment(base: str, refiner: str, repository: str | Path | None = None) -> Path:
    repo = Path(repository) if repository else ZOO_DIR
    path = repo / DEPLOYMENT_FILE
    path.write_text(json.dumps({"base": base, "refiner": refiner}, indent=2) + "\n")
    return path
