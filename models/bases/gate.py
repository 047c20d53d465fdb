"""The fidelity gate of the bases' fast execution paths (:mod:`models.bases.paths`).

The same rule as the refiner's (:mod:`models.fidelity`): a path passes iff its labels agree with the
float32 ``eager`` reference's on >= 99.9 % of the voxels, pooled over the scenes, and the mIoU it reaches
differs from the reference's by at most 0.05 percentage points. Scenes: the real validation sweeps of
sequence 08 that have point labels (target: their voxelised point labels on the labelled voxels) and
synthetic scenes of the validation seed 3000 (target: the scene's labels, ``.invalid`` voxels not
scored). The record is written beside the weights it measured (``gate.json`` in the model directory),
bound to their sha256, so any model repository carries its own and a retrained base under the same
name runs exact float32 until it is gated itself.

Timing is fair: every scene runs every path in turn (interleaved), after one untimed call per path
(a compiling path compiles there); a path's ``seconds`` is its median over the scenes.
"""

from __future__ import annotations

import datetime as _dt
import json
import logging
import platform
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from models.bases.paths import AUTO, REFERENCE, build_base_runner, resolve_base_path
from models.fidelity import MAX_MIOU_DELTA_PP, MIN_AGREEMENT, PathResult, _miou_pp

log = logging.getLogger(__name__)

GATE_FILE = "gate.json"
VALIDATION_SEED = 3000  # docs/heldout.md: the validation seed, where choices are made


@dataclass
class BaseGateScene:
    """``occupancy`` bool ``[X, Y, Z]``; ``target`` uint8 train ids, 255 = not scored."""

    name: str
    occupancy: np.ndarray
    target: np.ndarray
    source: str


def gate_scenes(
    real_root: Path | None = None,
    synthetic: int = 4,
    seed: int = VALIDATION_SEED,
    grid: tuple[int, int, int] = (256, 256, 32),
) -> list[BaseGateScene]:
    """The real labelled sweeps of sequence 08 and ``synthetic`` scenes of ``seed``; other grids than
    256x256x32 are nearest-subsampled (as :func:`models.fidelity.heldout_scenes` does)."""
    from models.fidelity import heldout_scenes
    from models.semkitti import GRID_SHAPE

    scenes = [BaseGateScene(s.name, s.occupancy, s.target, s.source) for s in heldout_scenes(real_root, grid=grid)]
    if synthetic:
        from models.synthesis import generate_pair

        idx = np.ix_(*[np.linspace(0, full - 1, n).round().astype(int) for n, full in zip(grid, GRID_SHAPE)])
        for index in range(synthetic):
            pair = generate_pair(seed, index)
            target = np.where(pair.invalid, 255, pair.labels).astype(np.uint8)[idx]
            occupancy = pair.occupancy.astype(bool)[idx]
            scenes.append(
                BaseGateScene(
                    f"synthetic {seed}/{index}",
                    occupancy,
                    target,
                    f"synthetic scene {index} of seed {seed} (its labels, .invalid not scored)",
                )
            )
    return scenes


def run_base_gate(
    module: nn.Module,
    paths: list[str],
    scenes: list[BaseGateScene],
    min_agreement: float = MIN_AGREEMENT,
    max_miou_delta_pp: float = MAX_MIOU_DELTA_PP,
) -> dict[str, PathResult]:
    """Gate ``paths`` of ``module`` (float32, eval) against ``eager`` on ``scenes`` (the reference is
    gated too, trivially, so its time is recorded beside the others)."""
    if not scenes:
        raise ValueError("the base gate needs at least one scene")
    names = [REFERENCE] + [p for p in paths if p != REFERENCE]
    runners, errors = {}, {}
    first = torch.from_numpy(scenes[0].occupancy).float()[None, None]
    for name in names:
        try:
            runner = build_base_runner(name, module)
            with torch.inference_mode():
                runner(first)  # untimed: a compiling path compiles here
            runners[name] = runner
        except Exception as exc:  # a path that cannot run fails the gate, with the reason
            log.exception("base path %s failed to run in the gate", name)
            errors[name] = f"{type(exc).__name__}: {exc}"
    if REFERENCE not in runners:
        raise RuntimeError(f"the eager reference failed: {errors.get(REFERENCE)}")
    labels = {name: [] for name in runners}
    seconds = {name: [] for name in runners}
    max_diff = dict.fromkeys(runners, 0.0)
    for scene in scenes:
        occupancy = torch.from_numpy(scene.occupancy).float()[None, None]
        reference_logits = None
        for name, runner in runners.items():  # interleaved: every path on this scene, in turn
            start = time.perf_counter()
            with torch.inference_mode():
                logits = runner(occupancy)
            seconds[name].append(time.perf_counter() - start)
            if name == REFERENCE:
                reference_logits = logits
            else:
                max_diff[name] = max(max_diff[name], float((logits - reference_logits).abs().max()))
            labels[name].append(logits.argmax(1)[0].numpy().astype(np.uint8))
    targets = np.stack([s.target for s in scenes])
    reference = np.stack(labels[REFERENCE])
    reference_miou = _miou_pp(reference, targets)
    results = {name: PathResult(False, error=error) for name, error in errors.items()}
    for name in runners:
        predicted = np.stack(labels[name])
        same = int((predicted == reference).sum())
        miou = _miou_pp(predicted, targets)
        delta = miou - reference_miou
        agreement = same / predicted.size
        passed = agreement >= min_agreement and abs(delta) <= max_miou_delta_pp
        per_scene = {s.name: float((p == r).mean()) for s, p, r in zip(scenes, predicted, reference)}
        results[name] = PathResult(
            passed,
            agreement,
            predicted.size - same,
            predicted.size,
            miou,
            reference_miou,
            delta,
            max_diff[name],
            float(np.median(seconds[name])),
            per_scene_agreement=per_scene,
        )
        log.info(
            "base gate %s: agreement %.5f %%, dmIoU %+.4f pp, %.3f s, %s",
            name,
            100 * agreement,
            delta,
            results[name].seconds,
            "passed" if passed else "FAILED",
        )
    return {name: results[name] for name in names}


def weights_sha256_of(card) -> str | None:
    """The sha256 of the weights a base card loads: the project card's weights file, or the official
    checkpoint a derived card was read from (its ``provenance.source_files``)."""
    from models.fidelity import card_weights_sha256

    sha = card_weights_sha256(card)
    if sha:
        return sha
    sources = (getattr(card, "provenance", None) or {}).get("source_files") or {}
    weights = [v for k, v in sources.items() if k != "config.json"]
    return weights[0] if len(weights) == 1 else None


def save_base_gate(
    path: Path,
    model: str,
    weights_sha256: str | None,
    results: dict[str, PathResult],
    scenes: list[BaseGateScene],
    command: str = "",
) -> Path:
    """Write the record (normally ``<model directory>/gate.json``) for the weights with this sha256."""
    from models.backends.paths import native_bf16

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = {
        "model": model,
        "kind": "base",
        "weights_sha256": weights_sha256,
        "reference": REFERENCE,
        "thresholds": {"min_agreement": MIN_AGREEMENT, "max_miou_delta_pp": MAX_MIOU_DELTA_PP},
        "scenes": [{"name": s.name, "source": s.source} for s in scenes],
        "machine": {
            "processor": platform.processor() or platform.machine(),
            "torch": torch.__version__,
            "threads": torch.get_num_threads(),
            "native_bf16": native_bf16()[1],
        },
        "command": command,
        "updated": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "paths": {name: asdict(r) for name, r in results.items()},
    }
    path.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")
    return path


def load_base_gate(directory: Path | None, weights_sha256: str | None) -> dict:
    """``{path: result}`` of ``<directory>/gate.json`` if it was measured on these weights, else {}."""
    if directory is None or weights_sha256 is None:
        return {}
    path = Path(directory) / GATE_FILE
    if not path.is_file():
        return {}
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        log.warning("%s is unreadable (%s): the base runs eager", path, exc)
        return {}
    if data.get("weights_sha256") != weights_sha256:
        log.warning(
            "%s was measured on other weights (sha256 %s, these %s): ignored",
            path,
            str(data.get("weights_sha256"))[:16],
            weights_sha256[:16],
        )
        return {}
    return dict(data.get("paths", {}))


def base_path_setting(execution_path: str, base_execution_path: str | None = None) -> str:
    """What the base's execution path setting is, given the refiner's: ``eager`` for the refiner makes
    every stage eager (exact float32 end to end, what the scorers compare); otherwise the base's own
    setting, ``auto`` when None. The service and :meth:`RefinementPipeline.from_pretrained` both ask here."""
    return REFERENCE if execution_path == REFERENCE else (base_execution_path or AUTO)


def base_path_for_card(setting: str, module: nn.Module, card, directory: Path | None, device: str = "cpu") -> str:
    """The concrete path ``setting`` means for the base ``module`` of ``card`` loaded from ``directory``:
    ``auto`` is the fastest path its gate record (``gate.json`` beside the weights, for their sha256)
    measured and passed, else ``eager``; a registered name is itself. Logs the choice and its reason.
    Raises ``ValueError`` for an unknown name."""
    gate = load_base_gate(directory, weights_sha256_of(card))
    path = resolve_base_path(setting, module, gate, device)
    passed = ", ".join(n for n, r in gate.items() if r.get("passed"))
    log.info(
        "base %s runs on execution path %s (%s)",
        card.name,
        path,
        f"gate record: {passed or 'none'} passed" if gate else "no gate record for these weights",
    )
    return path
