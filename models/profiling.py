"""Profiling and gating the refiner's execution paths on this machine: the measurements behind
``gssc profile`` (and ``gssc profile --gate``) and ``deploy/gpu_bench.py``.

:func:`run_profile` times every CPU path at a grid against eager float32 (paired rounds, so the machine's
drift cancels), with its nominal GFLOP/s, the machine's peak and the memory it grows;
:func:`run_fidelity_gate` gates paths against eager float32 on the held-out scenes and stores the
record beside the weights. :func:`load_model`, :func:`profile_scene` and :func:`nominal_gflop` are the
pieces both share with the GPU benchmark.
"""

from __future__ import annotations

import json
import logging
import os
import platform
import statistics
import threading
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from models.geometry import parse_grid as _parse_grid

log = logging.getLogger(__name__)

DEFAULT_REAL_SWEEP = ("08", "000000")
DRIFT_TOLERANCE = 0.20  # the reference's timed rounds may differ this much from its first call


def paired_ratios(reference: list[float], candidate: list[float]) -> dict:
    """Per-round speed-ups ``reference[r] / candidate[r]`` of two paths timed in the same rounds, with their
    median and spread: each ratio compares calls made moments apart, so the machine's drift cancels."""
    if len(reference) != len(candidate) or not reference:
        raise ValueError("paired ratios need the same, non-zero number of rounds for both paths")
    ratios = [r / c for r, c in zip(reference, candidate)]
    return {"ratios": ratios, "median": statistics.median(ratios), "min": min(ratios), "max": max(ratios)}


def reference_drift(first_call_s: float, rounds_s: list[float], tolerance: float = DRIFT_TOLERANCE) -> dict:
    """How far the reference's timed rounds (median) moved from its own first call, measured before any
    other path was built. ``flagged`` when more than ``tolerance``: the other paths' presence (caches,
    compiled code, memory) changed the reference, and ratios against it are suspect."""
    median = statistics.median(rounds_s)
    drift = median / first_call_s - 1.0
    return {
        "first_call_s": first_call_s,
        "rounds_median_s": median,
        "drift": drift,
        "tolerance": tolerance,
        "flagged": abs(drift) > tolerance,
    }


def parse_grid(text: str) -> tuple[int, int, int]:
    try:
        return _parse_grid(text)
    except ValueError:
        raise ValueError(f"--grid must look like 256x256x32, got {text!r}") from None


# ---------------------------------------------------------------------------------------------------
# memory


def _rss_bytes() -> int:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


class PeakRSS:
    """Samples this process's resident set every ``interval_s`` in a thread; ``peak - start`` is the
    growth during the ``with`` block (Linux /proc; a freed-and-reused allocation is not counted twice)."""

    def __init__(self, interval_s: float = 0.002):
        self.interval_s = interval_s
        self.start = self.peak = 0
        self._stop = threading.Event()

    def _run(self):
        while not self._stop.is_set():
            self.peak = max(self.peak, _rss_bytes())
            time.sleep(self.interval_s)

    def __enter__(self):
        self.start = self.peak = _rss_bytes()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, _rss_bytes())

    @property
    def growth_mb(self) -> float:
        return (self.peak - self.start) / 2**20


# ---------------------------------------------------------------------------------------------------
# FLOPs


def nominal_gflop(model: torch.nn.Module, grid: tuple[int, int, int]) -> float:
    """The refiner's nominal dense GFLOP per forward at ``grid`` (:func:`models.flops.nominal_refiner_gflop`)."""
    from models.flops import nominal_refiner_gflop

    return nominal_refiner_gflop(model, grid)


# ---------------------------------------------------------------------------------------------------
# inputs


def profile_scene(grid: tuple[int, int, int], real_root: Path | None = None, seed: int = 0):
    """(base_labels uint8, occupancy bool, source) for ``grid``. At 256x256x32 with the real data present:
    a real seq-08 sweep (occupancy) and its voxelised point labels as the base prediction; otherwise
    (or at other grids) that sweep subsampled to the grid, or a seeded synthetic scene when no real
    data is found."""
    from models.semkitti import GRID_SHAPE

    root = (
        real_root or Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real" / "semantickitti_mini_v1.0"
    )
    seq, frame = DEFAULT_REAL_SWEEP
    try:
        from models.fidelity import real_scene

        base, occupancy = real_scene(root, seq, frame)
        source = f"real sweep {seq}/{frame}"
    except (FileNotFoundError, OSError):
        rng = np.random.default_rng(seed)
        occupancy = rng.random(GRID_SHAPE) < 0.006
        base = np.where(occupancy, rng.integers(1, 20, GRID_SHAPE), 0).astype(np.uint8)
        source = f"synthetic (seed {seed}): 0.6 % occupied, random classes"
    if tuple(grid) != tuple(GRID_SHAPE):
        idx = [np.linspace(0, full - 1, n).round().astype(int) for n, full in zip(grid, GRID_SHAPE)]
        base = base[np.ix_(*idx)]
        occupancy = occupancy[np.ix_(*idx)]
        source += f", nearest-subsampled to {'x'.join(map(str, grid))}"
    return np.ascontiguousarray(base), np.ascontiguousarray(occupancy), source


def load_model(name: str, weights: str | None, widen_from: str | None = None):
    """(float32 eval module, description) for a refiner config name or a checkpoint directory;
    ``widen_from``: a trained (narrower) refiner checkpoint widened to config ``name`` by
    :func:`models.refiner.widen.widen_denoiser` (same function, the full-size cost)."""
    if widen_from:
        from models.checkpoints import load_checkpoint
        from models.refiner.widen import widen_denoiser

        narrow, card = load_checkpoint(widen_from)
        digest = card.files.get("model_ema.safetensors") or next(iter(card.files.values()), "?")
        return widen_denoiser(narrow, name).eval(), (
            f"{name} widened from {card.name} ({widen_from}, sha256 {str(digest)[:16]}; Net2Net, "
            f"function-preserving: a stand-in with trained logits, not an independently trained {name})"
        )
    if weights:
        from models.checkpoints import load_checkpoint

        module, card = load_checkpoint(weights)
        digest = card.files.get("model_ema.safetensors") or next(iter(card.files.values()), "?")
        return module.eval(), f"{card.name} ({weights}, sha256 {str(digest)[:16]})"
    from models.refiner import S2D2Denoiser

    torch.manual_seed(0)
    return S2D2Denoiser(name).eval(), f"{name}, random-init weights (torch.manual_seed(0))"


def grid_divisor_of(name: str, weights: str | None) -> int:
    """What every grid axis must be divisible by for config ``name`` (or the checkpoint ``weights``)."""
    from models.refiner.config import resolve_config

    if weights:
        from models.checkpoints import ModelCard

        return resolve_config(ModelCard.read(Path(weights)).config).grid_divisor
    return resolve_config(name).grid_divisor


def weights_sha256_of(weights: str | None) -> str | None:
    """The sha256 of the weights file a checkpoint directory's card says ``load_checkpoint`` loads."""
    if not weights:
        return None
    from models.checkpoints import ModelCard
    from models.fidelity import card_weights_sha256

    return card_weights_sha256(ModelCard.read(Path(weights)))


def _model_dir(weights: str | None) -> Path | None:
    """The model directory of ``weights`` (where its gate record lives), None for a single file."""
    return Path(weights) if weights and Path(weights).is_dir() else None


# ---------------------------------------------------------------------------------------------------
# the run


def run_profile(
    model_name: str,
    grid,
    paths: list[str] | None = None,
    weights: str | None = None,
    repeats: int = 3,
    measure_peaks: bool = True,
    widen_from: str | None = None,
) -> dict:
    """Measure and return the profile dict (the ``--json`` content)."""
    from models.backends.paths import (
        EXECUTION_PATHS,
        REFERENCE_PATH,
        build_backend,
        compute_dtype_of,
        is_exact,
        native_bf16,
        paths_for,
        select_default_path,
    )
    from models.backends.peak import measure_peaks as _measure_peaks
    from models.fidelity import denoiser_inputs, load_gate_results

    model, model_desc = load_model(model_name, weights, widen_from)
    device = "cpu"
    reference = REFERENCE_PATH[device]
    candidates = paths or [p for p in paths_for(device) if EXECUTION_PATHS.get(p).available()[0]]
    names = [reference] + [p for p in candidates if p != reference]
    base, occupancy, source = profile_scene(grid)
    inputs = denoiser_inputs(base, occupancy, model.config.num_classes)
    flop = nominal_gflop(model, grid)
    log.info("profile %s at %s: %.1f GFLOP nominal per forward; paths %s", model_desc, grid, flop, names)

    peaks = _measure_peaks() if measure_peaks else None
    backends, warmup, first_call, errors, rss, outputs = {}, {}, {}, {}, {}, {}
    # the reference first, alone: its first call is timed before any other path exists
    for name in tqdm(names, desc="build + warm-up", leave=False):
        try:
            start = time.perf_counter()
            with PeakRSS() as mem:
                backends[name] = build_backend(name, model, device, grid=grid)
                called = time.perf_counter()
                outputs[name] = backends[name].first_step(inputs[2], inputs[1], inputs[3], inputs[4])
            first_call[name] = time.perf_counter() - called
            warmup[name] = time.perf_counter() - start
            rss[name] = mem.growth_mb
        except Exception as exc:
            log.warning("path %s unavailable: %s: %s", name, type(exc).__name__, exc)
            errors[name] = f"{type(exc).__name__}: {exc}"
            backends.pop(name, None)
    if reference not in backends:
        raise RuntimeError(f"the reference path {reference!r} failed: {errors.get(reference)}")

    times = {name: [] for name in backends}
    order = list(backends)
    for r in tqdm(range(repeats), desc="rounds", leave=False):
        # every path once per round (ABAB...), the starting path rotated so none always follows the same one
        for name in order[r % len(order) :] + order[: r % len(order)]:
            backend = backends[name]
            _, t, x_src, bev, lidar = (v.clone() for v in inputs)  # a new request each call: prepared afresh
            with PeakRSS() as mem:
                start = time.perf_counter()
                out = backend.first_step(x_src, t, bev, lidar)
                times[name].append(time.perf_counter() - start)
            rss[name] = max(rss[name], mem.growth_mb)
            del out, t, x_src, bev, lidar

    ref_seconds = statistics.median(times[reference])
    ref_best = min(times[reference])
    drift = reference_drift(first_call[reference], times[reference])
    if drift["flagged"]:
        log.warning(
            "the reference %s drifted %+.0f%% from its first call (%.3f s) to its timed rounds (median %.3f s): "
            "speed-ups against it are suspect",
            reference,
            100 * drift["drift"],
            drift["first_call_s"],
            drift["rounds_median_s"],
        )
    ref_labels = outputs[reference].argmax(1)
    rows = []
    for name in names:
        if name not in backends:
            rows.append({"name": name, "error": errors[name]})
            continue
        seconds = statistics.median(times[name])
        dtype = compute_dtype_of(name)
        gflops = flop / seconds
        peak = peaks.for_dtype(dtype) if peaks else None
        paired = paired_ratios(times[reference], times[name])
        rows.append(
            {
                "name": name,
                "seconds": seconds,
                "speedup": ref_seconds / seconds,
                "peak_rss_mb": rss[name],
                # the figure to quote: median of the per-round paired ratios, with their spread
                "paired_speedup": paired["median"],
                "paired_speedup_min": paired["min"],
                "paired_speedup_max": paired["max"],
                "paired_ratios": paired["ratios"],
                "first_call_seconds": first_call[name],
                # best of the rounds: on a shared machine, contention only ever adds time
                "best_seconds": min(times[name]),
                "best_speedup": ref_best / min(times[name]),
                "gflops": gflops,
                "peak_fraction": (gflops / peak) if peak else None,
                "compute_dtype": str(dtype).replace("torch.", ""),
                "warmup_seconds": warmup[name],
                "times": times[name],
                "agreement": float((outputs[name].argmax(1) == ref_labels).float().mean()),
                "max_abs_logit_diff": float((outputs[name] - outputs[reference]).abs().max()),
            }
        )
    sha256 = weights_sha256_of(weights) if weights and not widen_from else None
    gates = load_gate_results(model_name, weights_sha256=sha256, model_dir=_model_dir(weights) if sha256 else None)
    allowed = [
        r
        for r in rows
        if "error" not in r
        and (gates.get(r["name"], {}).get("passed", False) if r["name"] in gates else is_exact(r["name"]))
    ]
    return {
        "default": select_default_path(
            device, model=model_name, weights_sha256=sha256, model_dir=_model_dir(weights) if sha256 else None
        ),
        # what this run's times say the default should be (SPEED_ORDER is kept in line with it)
        "fastest_allowed": min(allowed, key=lambda r: r["seconds"])["name"] if allowed else None,
        "model": model_desc,
        "grid": list(grid),
        "voxels": int(np.prod(grid)),
        "scene": source,
        "reference": reference,
        "repeats": repeats,
        "nominal_gflop": flop,
        "reference_drift": drift,
        "peaks_gflops": peaks.to_dict() if peaks else None,
        "machine": {
            "cpu": platform.processor() or platform.machine(),
            "threads": torch.get_num_threads(),
            "torch": torch.__version__,
            "loadavg_1min": os.getloadavg()[0],
            "native_bf16": native_bf16()[1],
        },
        "command": None,  # the command line that ran it, filled in by its caller (gssc profile)
        "paths": rows,
    }


def run_fidelity_gate(
    model_name: str,
    grid,
    paths: list[str] | None,
    weights: str | None,
    stand_in_steps: int = 0,
    widen_from: str | None = None,
) -> dict:
    """Gate ``paths`` (default: every available non-reference CPU path) against eager float32 on the
    held-out scenes (:func:`models.fidelity.heldout_scenes`) and store the results for the model.
    ``stand_in_steps > 0``: gate a copy-trained stand-in (:func:`models.fidelity.train_copy_stand_in`,
    trained on the training-split frames 00/000000 and 00/000005) instead, stored under
    ``<model>-copy-trained``. Returns the stored JSON."""
    import hashlib

    from models.backends.paths import EXECUTION_PATHS, REFERENCE_PATH, build_backend, paths_for
    from models.fidelity import (
        GateScene,
        heldout_scenes,
        real_scene,
        run_gate,
        save_gate_results,
        train_copy_stand_in,
    )

    key = model_name
    if stand_in_steps > 0:
        root = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real" / "semantickitti_mini_v1.0"
        train = [GateScene(f"00/{f}", *real_scene(root, "00", f)) for f in ("000000", "000005")]
        model = train_copy_stand_in(model_name, train, steps=stand_in_steps)
        digest = hashlib.sha256(b"".join(v.detach().numpy().tobytes() for v in model.state_dict().values())).hexdigest()
        weights_id = f"copy-trained stand-in, {stand_in_steps} Adam steps on 00/000000+00/000005, sha256 {digest[:16]}"
        key = f"{model_name}-copy-trained"
    else:
        model, weights_id = load_model(model_name, weights, widen_from)
    sha256 = weights_sha256_of(weights) if weights and not widen_from else None
    reference = REFERENCE_PATH["cpu"]
    names = paths or [p for p in paths_for("cpu") if p != reference and EXECUTION_PATHS.get(p).available()[0]]
    scenes = heldout_scenes(grid=grid)
    backends = {}
    for name in names:
        try:
            backends[name] = build_backend(name, model, "cpu", grid=grid)
        except Exception as exc:
            log.warning("path %s unavailable for the gate: %s", name, exc)
    results = run_gate(backends, build_backend(reference, model, "cpu"), scenes)
    # beside the weights when they come from a model directory; a configuration's own record otherwise
    path = save_gate_results(
        key, results, weights_id, scenes, grid, weights_sha256=sha256, model_dir=_model_dir(weights) if sha256 else None
    )
    log.info("gate results for %s written to %s", key, path)
    return json.loads(path.read_text())


def format_table(result: dict) -> str:
    lines = [
        f"{result['model']} at {'x'.join(map(str, result['grid']))} ({result['scene']}); "
        f"{result['nominal_gflop']:.0f} GFLOP nominal; reference {result['reference']}; "
        f"median of {result['repeats']}; default: {result['default']}; fastest allowed in this run: "
        f"{result.get('fastest_allowed')}"
    ]
    if result.get("peaks_gflops"):
        p = result["peaks_gflops"]
        lines.append(
            f"machine peaks GFLOP/s: matmul fp32 {p['matmul_fp32']:.0f}, bf16 {p['matmul_bf16']:.0f}; "
            f"Conv3d fp32 {p['conv3d_fp32']:.0f}, bf16 {p['conv3d_bf16']:.0f}"
        )
    drift = result.get("reference_drift")
    if drift:
        lines.append(
            f"reference first call {drift['first_call_s']:.3f} s, timed rounds median {drift['rounds_median_s']:.3f} s "
            f"({100 * drift['drift']:+.0f}%)"
            + ("  ** DRIFT over the tolerance: ratios are suspect **" if drift["flagged"] else "")
        )
    lines.append(
        f"{'path':<20}{'seconds':>9}{'paired x':>9}{'spread':>14}{'best s':>9}{'peak MB':>9}{'GFLOP/s':>9}"
        f"{'of peak':>9}{'agree':>9}{'warm-up s':>11}"
    )
    for row in result["paths"]:
        if "error" in row:
            lines.append(f"{row['name']:<20}  unavailable: {row['error']}")
            continue
        frac = f"{100 * row['peak_fraction']:.0f}%" if row.get("peak_fraction") is not None else "-"
        spread = f"{row['paired_speedup_min']:.2f}-{row['paired_speedup_max']:.2f}x"
        lines.append(
            f"{row['name']:<20}{row['seconds']:>9.3f}{row['paired_speedup']:>8.2f}x{spread:>14}"
            f"{row['best_seconds']:>9.3f}{row['peak_rss_mb']:>9.0f}"
            f"{row['gflops']:>9.0f}{frac:>9}{100 * row['agreement']:>8.3f}%{row['warmup_seconds']:>11.1f}"
        )
    return "\n".join(lines)
