"""GPU benchmark of the S2D2 refiner (run by deploy/gpu_bench.sh on a fresh GPU machine, no network).

Measures, in one run of under 10 minutes:
- the refiner, N = 1, at full resolution (256x256x32), for every GPU execution path available
  (``models.backends.paths``: cuda_fp32 reference, cuda_fp16_graph, cuda_bf16_graph, cuda_fast_bf16,
  ort_cuda, ort_tensorrt): median milliseconds over ``--repeats`` timed calls after warm-up, speedup over
  cuda_fp32 and label agreement with it;
- the end-to-end base + refiner rate (frames per second) through ``models.pipeline.RefinementPipeline``
  with the LMSCNet base and the fastest refiner path;
and prints the card's name first. Weights: ``--weights DIR`` (a model card directory), else random
initialisation (timing does not depend on the values; agreement with random weights is a lower bound,
see docs/performance.md).

``--dry-run`` runs the same script end to end on the CPU (the CPU execution paths, eager float32 as the
reference, a small grid by default) so that it is known to work before a GPU is lent; its numbers are
not GPU numbers and say so in the output.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import torch  # noqa: E402

from models.backends.paths import REFERENCE_PATH, paths_for  # noqa: E402

# every declared CUDA path, the float32 reference first
GPU_PATHS = [REFERENCE_PATH["cuda"]] + [p for p in paths_for("cuda") if p != REFERENCE_PATH["cuda"]]
DRY_RUN_PATHS = ["eager", "fast", "channels_last"]  # CPU stand-ins, eager float32 first (the reference)
DEVICE = "cuda"


def _sync():
    if DEVICE == "cuda":
        torch.cuda.synchronize()


def time_calls(fn, repeats: int, budget_s: float) -> list[float]:
    times, start = [], time.perf_counter()
    for _ in range(repeats):
        _sync()
        t0 = time.perf_counter()
        fn()
        _sync()
        times.append(time.perf_counter() - t0)
        if time.perf_counter() - start > budget_s:
            break
    return times


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--grid", default=None, help="XxYxZ (default 256x256x32; 32x32x16 with --dry-run)")
    parser.add_argument("--model", default="s2d2-full")
    parser.add_argument("--weights", default=None, help="refiner checkpoint directory (default: random init)")
    parser.add_argument("--base-weights", default=None, help="LMSCNet checkpoint directory (default: random init)")
    parser.add_argument(
        "--paths", default=None, help=f"default: {','.join(GPU_PATHS)} ({','.join(DRY_RUN_PATHS)} with --dry-run)"
    )
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--budget-s", type=float, default=480.0, help="stop starting new measurements after this")
    parser.add_argument("--json", default=None)
    parser.add_argument("--dry-run", action="store_true", help="run end to end on the CPU (not GPU numbers)")
    args = parser.parse_args(argv)
    global DEVICE
    DEVICE = "cpu" if args.dry_run else "cuda"
    args.grid = args.grid or ("32x32x16" if args.dry_run else "256x256x32")
    args.paths = args.paths or ",".join(DRY_RUN_PATHS if args.dry_run else GPU_PATHS)
    t_start = time.perf_counter()
    if args.dry_run:
        card = "DRY RUN on the CPU (not a GPU measurement)"
        print(f"card: {card}; torch {torch.__version__}", flush=True)
    else:
        if not torch.cuda.is_available():
            print("error: no CUDA device visible to torch (--dry-run runs on the CPU)", file=sys.stderr)
            return 2
        card = torch.cuda.get_device_name(0)
        print(
            f"card: {card}; torch {torch.__version__}, CUDA {torch.version.cuda}, cuDNN {torch.backends.cudnn.version()}",
            flush=True,
        )
    torch.backends.cudnn.benchmark = True
    torch.backends.cuda.matmul.allow_tf32 = False  # the fp32 reference stays IEEE fp32
    torch.backends.cudnn.allow_tf32 = False

    from models.backends.paths import EXECUTION_PATHS, REFERENCE_PATH, build_backend
    from models.fidelity import denoiser_inputs
    from models.profiling import load_model, nominal_gflop, parse_grid, profile_scene

    grid = parse_grid(args.grid)
    model, desc = load_model(args.model, args.weights)
    base_labels, occupancy, source = profile_scene(grid)
    inputs = [v.to(DEVICE) for v in denoiser_inputs(base_labels, occupancy, model.config.num_classes)]
    reference = REFERENCE_PATH[DEVICE]
    flop = nominal_gflop(model, grid)
    print(f"refiner {desc} at {args.grid} ({flop:.0f} GFLOP nominal), scene: {source}", flush=True)

    rows, reference_out, fastest = [], None, None
    for name in [p.strip() for p in args.paths.split(",") if p.strip()]:
        if time.perf_counter() - t_start > args.budget_s:
            rows.append({"name": name, "error": "skipped: time budget"})
            continue
        path = EXECUTION_PATHS.get(name)
        ok, why = path.available()
        if not ok:
            rows.append({"name": name, "error": why})
            print(f"{name:<18} unavailable: {why}", flush=True)
            continue
        try:
            t0 = time.perf_counter()
            backend = build_backend(name, model, DEVICE, grid=grid)
            _, t, x_src, bev, lidar = inputs
            out = backend.first_step(x_src, t, bev, lidar)
            out = backend.first_step(x_src, t, bev, lidar)  # second warm-up (graph capture, autotuning)
            _sync()
            warm = time.perf_counter() - t0
            times = time_calls(
                lambda b=backend, a=(x_src, t, bev, lidar): b.first_step(*[v.clone() for v in a]), args.repeats, 60.0
            )
        except Exception as exc:  # report and go on with the other paths
            rows.append({"name": name, "error": f"{type(exc).__name__}: {exc}"})
            print(f"{name:<18} failed: {type(exc).__name__}: {exc}", flush=True)
            continue
        out = out.float().to(DEVICE)
        if reference_out is None and name == reference:
            reference_out = out
        ms = 1e3 * statistics.median(times)
        row = {
            "name": name,
            "ms": ms,
            "warmup_s": warm,
            "gflops": flop / (ms / 1e3),
            "times_ms": [1e3 * t for t in times],
        }
        if reference_out is not None:
            row["agreement"] = float((out.argmax(1) == reference_out.argmax(1)).float().mean())
            row["max_abs_logit_diff"] = float((out - reference_out).abs().max())
        rows.append(row)
        if fastest is None or ms < fastest[1]:
            fastest = (name, ms, backend)
        print(
            f"{name:<18} {ms:8.2f} ms  {row['gflops']:8.0f} GFLOP/s  agreement "
            f"{100 * row.get('agreement', float('nan')):.3f} %  (warm-up {warm:.1f} s)",
            flush=True,
        )
    ref_ms = next((r["ms"] for r in rows if r["name"] == reference and "ms" in r), None)
    for r in rows:
        if ref_ms and "ms" in r:
            r["speedup"] = ref_ms / r["ms"]

    e2e = None
    if fastest is not None and time.perf_counter() - t_start < args.budget_s + 60:
        from models.bases import get_base
        from models.pipeline import RefinementPipeline

        if args.base_weights:
            from models.checkpoints import load_checkpoint

            base, _ = load_checkpoint(args.base_weights)
        else:
            torch.manual_seed(0)
            base = get_base("lmscnet", {"grid": list(grid)})
        # the refiner's card from --weights; random-init weights have none: a card with the default schedule
        model_card = None
        if not args.weights:
            from models.checkpoints import ModelCard

            model_card = ModelCard(name=args.model, kind="refiner", architecture="s2d2", schedule={})
        pipe = RefinementPipeline.from_pretrained(
            args.weights,
            card=model_card,
            backend=fastest[2],
            execution_path=fastest[0],
            base=base.to(DEVICE).eval(),
            device=DEVICE,
        )
        pipe(occupancy=occupancy, steps=1)  # warm-up
        _sync()
        times = time_calls(lambda: pipe(occupancy=occupancy, steps=1), max(5, args.repeats // 2), 60.0)
        e2e = {
            "refiner_path": fastest[0],
            "seconds_per_frame": statistics.median(times),
            "fps": 1.0 / statistics.median(times),
            "base": "lmscnet",
        }
        print(
            f"end to end (LMSCNet base + refiner N=1 via {fastest[0]}): "
            f"{1e3 * e2e['seconds_per_frame']:.1f} ms per frame = {e2e['fps']:.2f} FPS",
            flush=True,
        )

    result = {
        "card": card,
        "dry_run": args.dry_run,
        "device": DEVICE,
        "reference": reference,
        "torch": torch.__version__,
        "cuda": torch.version.cuda,
        "grid": list(grid),
        "model": desc,
        "nominal_gflop": flop,
        "paths": rows,
        "end_to_end": e2e,
        "wall_s": time.perf_counter() - t_start,
    }
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    print(f"done in {result['wall_s']:.0f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
