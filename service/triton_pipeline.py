"""The whole pipeline (base, BEV, N refiner steps, D4 TTA, every output) as a Triton Inference Server
Python-backend model, so that Triton serves what ``gssc serve`` serves. Layout::

    REPO/<name>/config.pbtxt        backend "python", dynamic batching, instance group
    REPO/<name>/1/model.py          service/triton_backend.py (TritonPythonModel)
    REPO/<name>/1/refiner/          the refiner's folder (config.json, weights, card), copied
    REPO/<name>/1/base/             the base's folder, copied

The inputs and outputs (names, datatypes, shapes) are derived from :data:`service.inputs.INPUTS` and
:data:`models.outputs.OUTPUTS`, as ``gssc serve``'s inference-protocol model metadata is; the request
parameters are those of :data:`service.parameters.PARAMETER_TYPES`. The repository needs the installed
package (``gssc-serve``) in the Python that runs Triton's backend stub, nothing else.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from pathlib import Path

log = logging.getLogger(__name__)

BACKEND_SOURCE = Path(__file__).with_name("triton_backend.py")
VERSION = "1"


def pipeline_tensors(grid: tuple[int, int, int]) -> tuple[list[dict], list[dict]]:
    """(inputs, outputs) as ``gssc serve``'s model metadata gives them (``{"name", "datatype",
    "shape"}``, a batched tensor's first axis ``-1``) on ``grid``, plus ``batched``: whether the
    metadata's shape starts with the batch axis (a scan is one frame, ``[N, 4]``)."""
    from models.outputs import OUTPUTS, output_names
    from service.codecs import Grid
    from service.inputs import INPUTS, input_names

    inputs = [{**INPUTS.get(n).metadata(Grid(tuple(grid))), "batched": INPUTS.get(n).batched} for n in input_names()]
    outputs = [{**OUTPUTS.get(n).metadata(tuple(grid)), "batched": True} for n in output_names()]
    return inputs, outputs


def _block(t: dict, optional: bool) -> str:
    # Triton puts the batch axis in front of every tensor of a batching model: a batched tensor's
    # dims leave its -1 out; a one-frame tensor (the scan, [N, 4]) keeps its own axes and is sent as
    # [1, N, 4], its point count free across a batch (allow_ragged_batch)
    dims = t["shape"][1:] if t["batched"] else t["shape"]
    lines = [
        f'    name: "{t["name"]}"',
        f"    data_type: TYPE_{t['datatype']}",
        f"    dims: [ {', '.join(map(str, dims))} ]",
    ]
    if optional:
        lines.append("    optional: true")  # a request sends a subset of the inputs
    if not t["batched"]:
        lines.append("    allow_ragged_batch: true")
    return "  {\n" + "\n".join(lines) + "\n  }"


def pipeline_config_pbtxt(
    name: str,
    grid: tuple[int, int, int],
    *,
    max_batch_size: int = 4,
    max_queue_delay_us: int = 5000,
    kind: str = "KIND_CPU",
    count: int = 1,
    parameters: dict[str, str] | None = None,
) -> str:
    """The Triton model configuration (protobuf text format) of the pipeline model; ``parameters``
    (strings) reach the model's ``initialize`` (its execution path, default steps and TTA)."""
    if kind not in ("KIND_CPU", "KIND_GPU"):
        raise ValueError(f"instance kind must be KIND_CPU or KIND_GPU, got {kind!r}")
    if max_batch_size < 1:
        raise ValueError(f"max_batch_size must be >= 1 (dynamic batching), got {max_batch_size}")
    inputs, outputs = pipeline_tensors(grid)
    params = [
        f'parameters {{\n  key: "{k}"\n  value: {{ string_value: {json.dumps(str(v))} }}\n}}'
        for k, v in (parameters or {}).items()
    ]
    return "\n".join(
        [
            f'name: "{name}"',
            'backend: "python"',
            f"max_batch_size: {max_batch_size}",
            "input [\n" + ",\n".join(_block(t, True) for t in inputs) + "\n]",
            "output [\n" + ",\n".join(_block(t, False) for t in outputs) + "\n]",
            "dynamic_batching {",
            f"  max_queue_delay_microseconds: {max_queue_delay_us}",
            "}",
            f"instance_group [\n  {{\n    count: {count}\n    kind: {kind}\n  }}\n]",
            *params,
            "",
        ]
    )


def export_pipeline_repository(
    out: str | os.PathLike,
    *,
    name: str | None = None,
    model: str | os.PathLike | None = None,
    base: str | os.PathLike | None = None,
    max_batch_size: int = 4,
    max_queue_delay_us: int = 5000,
    kind: str = "KIND_CPU",
    count: int = 1,
    execution_path: str = "eager",
    default_steps: int | None = None,
    default_tta: str | None = None,
) -> Path:
    """Write the pipeline model into the Triton repository ``out``; returns the model's folder.
    ``model`` / ``base``: model directories or names in the bundled zoo (None: the deployment's,
    :func:`models.deployment.resolve_model_dir`); both folders are copied into the version folder.
    The grid is the refiner card's; ``default_steps`` / ``default_tta``: what a request that names
    none gets (None: ``gssc serve``'s defaults). Raises ``ValueError`` naming the problem."""
    from models.checkpoints import ModelCard
    from models.deployment import resolve_model_dir
    from service.settings import ServiceSettings

    refiner_dir = resolve_model_dir(model, "refiner")
    base_dir = resolve_model_dir(base, "base")
    refiner_card, base_card = ModelCard.read(refiner_dir), ModelCard.read(base_dir)
    if refiner_card.kind != "refiner":
        raise ValueError(f"{refiner_dir}: {refiner_card.name!r} is a {refiner_card.kind!r}, not a refiner")
    if base_card.kind != "base":
        raise ValueError(f"{base_dir}: {base_card.name!r} is a {base_card.kind!r}, not a base")
    grid = tuple(refiner_card.grid)
    if tuple(base_card.grid) != grid:
        raise ValueError(f"the base's grid {tuple(base_card.grid)} differs from the refiner's {grid}")
    fields = ServiceSettings.model_fields
    parameters = {
        "execution_path": execution_path,
        "default_steps": fields["default_steps"].default if default_steps is None else default_steps,
        "default_tta": fields["default_tta"].default if default_tta is None else default_tta,
        "max_steps": fields["max_steps"].default,
        "max_scan_points": fields["max_scan_points"].default,
        "base_name": base_card.name,
        "grid": json.dumps(list(grid)),
    }
    name = name or refiner_card.name
    folder = Path(out) / name
    version = folder / VERSION
    for sub in ("refiner", "base"):
        if (version / sub).exists():
            shutil.rmtree(version / sub)
    version.mkdir(parents=True, exist_ok=True)
    shutil.copytree(refiner_dir, version / "refiner")
    shutil.copytree(base_dir, version / "base")
    shutil.copyfile(BACKEND_SOURCE, version / "model.py")
    (folder / "config.pbtxt").write_text(
        pipeline_config_pbtxt(
            name,
            grid,
            max_batch_size=max_batch_size,
            max_queue_delay_us=max_queue_delay_us,
            kind=kind,
            count=count,
            parameters=parameters,
        )
    )
    log.info("Triton pipeline model %s: refiner %s, base %s, grid %s", name, refiner_card.name, base_card.name, grid)
    return folder
