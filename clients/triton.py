"""A Triton Inference Server model repository for the refiner: the ONNX export of ONE denoiser step
(``models.checkpoints.export_onnx``) and a ``config.pbtxt`` with dynamic batching whose inputs and
outputs are read from the exported graph itself (names, element types, shapes), so the two never
disagree. Layout::

    REPO/<name>/config.pbtxt
    REPO/<name>/1/model.onnx

Triton then batches single steps across requests; the sampling loop (N steps, D4 views) stays with
the caller, as in ``models.pipeline`` (one network call per step, no loop inside the network).
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

log = logging.getLogger(__name__)

# onnx TensorProto element type -> Triton data type
ONNX_TO_TRITON = {
    1: "TYPE_FP32",
    2: "TYPE_UINT8",
    3: "TYPE_INT8",
    5: "TYPE_INT16",
    6: "TYPE_INT32",
    7: "TYPE_INT64",
    9: "TYPE_BOOL",
    10: "TYPE_FP16",
    11: "TYPE_FP64",
    16: "TYPE_BF16",
}


def graph_signature(onnx_path: str | os.PathLike) -> tuple[list[dict], list[dict]]:
    """(inputs, outputs) of an ONNX graph: ``{"name", "data_type", "shape"}`` with ``-1`` for a
    symbolic dimension; initializers are not inputs."""
    import onnx

    model = onnx.load(str(onnx_path), load_external_data=False)
    initializers = {i.name for i in model.graph.initializer}

    def describe(values):
        out = []
        for v in values:
            if v.name in initializers:
                continue
            t = v.type.tensor_type
            dims = [d.dim_value if d.HasField("dim_value") else -1 for d in t.shape.dim]
            if t.elem_type not in ONNX_TO_TRITON:
                raise ValueError(
                    f"{onnx_path}: tensor {v.name!r} has ONNX element type {t.elem_type} with no Triton type"
                )
            out.append({"name": v.name, "data_type": ONNX_TO_TRITON[t.elem_type], "shape": dims})
        return out

    return describe(model.graph.input), describe(model.graph.output)


def _tensor_block(t: dict) -> str:
    if t["shape"] and t["shape"][0] != -1:
        raise ValueError(f"tensor {t['name']!r}: dynamic batching needs a dynamic first (batch) axis, got {t['shape']}")
    dims = t["shape"][1:]
    lines = [f'    name: "{t["name"]}"', f"    data_type: {t['data_type']}"]
    if dims:
        lines.append(f"    dims: [ {', '.join(str(d) for d in dims)} ]")
    else:  # a per-batch scalar (the timestep t [B]): Triton wants dims [1], reshaped away
        lines += ["    dims: [ 1 ]", "    reshape: { shape: [ ] }"]
    return "  {\n" + "\n".join(lines) + "\n  }"


def config_pbtxt(
    name: str,
    inputs: list[dict],
    outputs: list[dict],
    *,
    max_batch_size: int = 4,
    preferred_batch_sizes: tuple[int, ...] = (2, 4),
    max_queue_delay_us: int = 5000,
    kind: str = "KIND_CPU",
    count: int = 1,
) -> str:
    """The Triton model configuration (protobuf text format) for an onnxruntime model."""
    if kind not in ("KIND_CPU", "KIND_GPU"):
        raise ValueError(f"instance kind must be KIND_CPU or KIND_GPU, got {kind!r}")
    preferred = [b for b in preferred_batch_sizes if b <= max_batch_size] or [max_batch_size]
    return "\n".join(
        [
            f'name: "{name}"',
            'backend: "onnxruntime"',
            f"max_batch_size: {max_batch_size}",
            "input [\n" + ",\n".join(_tensor_block(t) for t in inputs) + "\n]",
            "output [\n" + ",\n".join(_tensor_block(t) for t in outputs) + "\n]",
            "dynamic_batching {",
            f"  preferred_batch_size: [ {', '.join(str(b) for b in preferred)} ]",
            f"  max_queue_delay_microseconds: {max_queue_delay_us}",
            "}",
            f"instance_group [\n  {{\n    count: {count}\n    kind: {kind}\n  }}\n]",
            "",
        ]
    )


def export_triton_repository(
    model_dir: str | os.PathLike,
    out: str | os.PathLike,
    *,
    name: str | None = None,
    max_batch_size: int = 4,
    kind: str = "KIND_CPU",
    max_queue_delay_us: int = 5000,
) -> Path:
    """Export the refiner checkpoint in ``model_dir`` into the Triton repository ``out``; returns
    the model's folder. The graph is exported at the card's grid (ONNX fixes the grid)."""
    from models.checkpoints import export_onnx, load_checkpoint

    module, card = load_checkpoint(Path(model_dir))
    if card.kind not in ("refiner", "sgsc"):
        raise ValueError(f"{model_dir}: {card.name!r} is a {card.kind!r}; Triton export covers the denoiser (refiner)")
    name = name or card.name
    folder = Path(out) / name
    onnx_path = export_onnx(module, folder / "1" / "model.onnx", card.grid)
    inputs, outputs = graph_signature(onnx_path)
    (folder / "config.pbtxt").write_text(
        config_pbtxt(
            name, inputs, outputs, max_batch_size=max_batch_size, kind=kind, max_queue_delay_us=max_queue_delay_us
        )
    )
    log.info(
        "Triton model %s: %s + config.pbtxt (inputs %s, outputs %s)",
        name,
        onnx_path,
        [t["name"] for t in inputs],
        [t["name"] for t in outputs],
    )
    return folder
