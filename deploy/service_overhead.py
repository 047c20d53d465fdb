"""Service overhead at full resolution: everything but the model, against the model time.

Starts ``gssc serve`` (a real uvicorn process on loopback) on a model repository (default: the bundled
``models/zoo`` with its ``deployment.json``), waits until ``/readyz`` answers 200, sends ``--requests``
full-resolution requests (a real sweep, 08/000000, 256x256x32) one at a time through the Python client
and reports, per request, the client's wall time, the server's own stage timings (queue, decode,
base, bev, refiner, tta, encode) and the overhead = wall time - (base + bev + refiner + tta), as a
fraction of the wall time. The server process is stopped at the end.

    .venv/bin/python deploy/service_overhead.py [--repository DIR] [--execution-path auto] [--requests 5]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "deploy"))

from local_server import LocalServer, ServerFailed  # noqa: E402

MODEL_STAGES = ("base", "bev", "refiner", "tta")


def temporary_repository(refiner_config: str, base: str) -> Path:
    """A repository in a temporary directory: the bundled ``base`` (copied) and a random-init refiner of
    ``refiner_config`` whose card says so; ``deployment.json`` names both."""
    import shutil
    import tempfile

    import torch

    from models.checkpoints import ModelCard, save_checkpoint
    from models.refiner import S2D2Denoiser
    from models.schedulers import DiffusionSchedule
    from models.semkitti import CLASS_NAMES

    root = Path(tempfile.mkdtemp(prefix="gssc-overhead-repo-"))
    shutil.copytree(REPO / "models" / "zoo" / base, root / base)
    torch.manual_seed(0)
    model = S2D2Denoiser(refiner_config)
    name = f"{refiner_config}-random-init"
    card = ModelCard(
        name=name,
        kind="refiner",
        architecture="s2d2",
        config={"preset": refiner_config},
        grid=(256, 256, 32),
        num_classes=20,
        class_names=list(CLASS_NAMES),
        schedule=DiffusionSchedule().to_dict(),
        notes="RANDOM-INIT weights (torch.manual_seed(0)), never trained: only for timing the service",
    )
    save_checkpoint(root / name, model, card)
    (root / "deployment.json").write_text(json.dumps({"base": base, "refiner": name}) + "\n")
    return root


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repository", default=None, help="model repository (default: bundled models/zoo)")
    parser.add_argument(
        "--refiner-config",
        default=None,
        help="build a temporary repository instead: the bundled "
        "base named by --base plus a RANDOM-INIT refiner of this config (for timing only)",
    )
    parser.add_argument("--base", default="lmscnet-ps3-v2", help="bundled base (models/zoo) for --refiner-config")
    parser.add_argument(
        "--execution-path", default=None, help="GSSC_EXECUTION_PATH for the server (default: its setting)"
    )
    parser.add_argument("--requests", type=int, default=5)
    parser.add_argument("--ready-timeout-s", type=float, default=900.0)
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)

    import httpx

    from clients.client import GSSCClient
    from models.fidelity import real_scene

    root = REPO.parent / "shared" / "data" / "real" / "semantickitti_mini_v1.0"
    _, occupancy = real_scene(root, "08", "000000")
    settings = {}
    if args.refiner_config:
        args.repository = str(temporary_repository(args.refiner_config, args.base))
    if args.repository:
        settings["GSSC_MODEL_REPOSITORY"] = str(Path(args.repository).resolve())
    if args.execution_path:
        settings["GSSC_EXECUTION_PATH"] = args.execution_path
    with LocalServer(settings, "overhead") as server:
        url = server.url
        try:
            ready_s = server.wait_ready(args.ready_timeout_s)  # load + warm-up (a compiling path compiles here)
        except ServerFailed as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 1
        described = httpx.get(f"{url}/v1/models", timeout=30).json()["models"]
        served_paths = {m["name"]: m.get("execution_path") for m in described if m.get("kind") == "refiner"}
        print(f"ready after {ready_s:.1f} s; refiner execution paths {served_paths}", flush=True)
        rows = []
        load_before = os.getloadavg()
        with GSSCClient(url, max_retries=0, timeout_s=900.0) as client:
            for i in range(args.requests):
                result = client.complete(occupancy=occupancy, steps=1)
                stages = {k: float(v) for k, v in (result.timings_s or {}).items()}
                model_s = sum(stages.get(k, 0.0) for k in MODEL_STAGES)
                overhead = result.latency_s - model_s
                rows.append(
                    {
                        "wall_s": result.latency_s,
                        "model_s": model_s,
                        "overhead_s": overhead,
                        "overhead_fraction": overhead / result.latency_s,
                        "stages_s": stages,
                        "model": result.model,
                        "base": result.base,
                    }
                )
                print(
                    f"request {i}: wall {result.latency_s:.3f} s, model {model_s:.3f} s, overhead "
                    f"{overhead:.3f} s ({100 * overhead / result.latency_s:.2f} %), stages {stages}",
                    flush=True,
                )
        load_after = os.getloadavg()
        summary = {
            k: statistics.median(r[k] for r in rows) for k in ("wall_s", "model_s", "overhead_s", "overhead_fraction")
        }
        summary["max_overhead_fraction"] = max(r["overhead_fraction"] for r in rows)
        summary["requests_above_5_percent"] = sum(r["overhead_fraction"] > 0.05 for r in rows)
        print(
            f"median over {len(rows)}: wall {summary['wall_s']:.3f} s, model {summary['model_s']:.3f} s, overhead "
            f"{summary['overhead_s']:.3f} s = {100 * summary['overhead_fraction']:.2f} % of the request (max "
            f"{100 * summary['max_overhead_fraction']:.2f} %, {summary['requests_above_5_percent']} above 5 %); "
            f"load average {load_before[0]:.2f} before, {load_after[0]:.2f} after"
        )
        if args.json:
            Path(args.json).parent.mkdir(parents=True, exist_ok=True)
            Path(args.json).write_text(
                json.dumps(
                    {
                        "summary": summary,
                        "requests": rows,
                        "grid": [256, 256, 32],
                        "execution_path_setting": args.execution_path or "(default)",
                        "served_execution_paths": served_paths,
                        "ready_s": ready_s,
                        "load_average_1min": {"before": load_before[0], "after": load_after[0]},
                        "cpu_count": os.cpu_count(),
                    },
                    indent=2,
                )
                + "\n"
            )
        return 0


if __name__ == "__main__":
    sys.exit(main())
