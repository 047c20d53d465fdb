"""``gssc serve`` against the real Triton Inference Server serving the same export (``gssc export triton
--pipeline``: the deployment's base and refiner as one Python-backend model), on one machine, with the
same client code for both: the unchanged ``tritonclient.http`` (binary tensors) and ``tritonclient.grpc``.

Both servers run the exact float32 path (eager; the export's default) with torch's default threads,
and never compute at the same time except within one concurrency level of one server. Requests are
real sweeps of sequence 08 (the mini sample), base + one refiner step, the labels asked back.

1. Labels: each sweep through gssc serve (HTTP) and through Triton over HTTP and gRPC; the labels must
   be equal (``labels_equal``).
2. One at a time, interleaved: pair i sends to gssc serve first when i is even, to Triton first when
   odd. Per pair the latency ratio gssc / Triton; the median with its spread.
3. Each server alone at each concurrency, in ``--rounds`` alternating rounds (gssc first in even
   rounds): C clients send one request each at once. Throughput and latency percentiles per server,
   and the median of the per-round throughput ratios.
4. Overhead beyond the pipeline, from the one-at-a-time requests: the client latency minus the server's
   own compute time. gssc serve: its ``timing_total_s`` less its decode, queue and encode (the
   pipeline call as a whole, as Triton's execute is).
   Triton: the growth of the model's ``compute_infer`` statistic across the request (the Python
   backend's ``execute``, which holds the whole pipeline).

    bash deploy/bench_vs_triton.sh [OUT] [PAIRS]
    .venv/bin/python deploy/bench_vs_triton.py [--out DIR] [--pairs 9] [--concurrency 4 8] [--rounds 3]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

SWEEPS = [
    REPO.parent / "shared/data/real/semantickitti_mini_v1.0/sequences/08/voxels" / f"{f}.bin"
    for f in ("000000", "000005", "000010")
]
SERVER_STAGES = ("decode", "queue", "encode", "total")  # the server's own work and its sum, not the pipeline's
PARAMETERS = {"steps": 1}
READY_TIMEOUT_S = 600.0
REQUEST_TIMEOUT_S = 900.0


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_ready(url: str, process: subprocess.Popen, log: Path) -> float:
    import httpx

    start = time.monotonic()
    while time.monotonic() - start < READY_TIMEOUT_S:
        if process.poll() is not None:
            raise SystemExit(f"the server exited ({process.returncode}); see {log}")
        try:
            if httpx.get(f"{url}/v2/health/ready", timeout=5).status_code == 200:
                return time.monotonic() - start
        except httpx.HTTPError:
            pass
        time.sleep(0.5)
    raise SystemExit(f"not ready after {READY_TIMEOUT_S:.0f} s; see {log}")


def stop(process: subprocess.Popen) -> None:
    if process.poll() is None:
        process.terminate()
        try:
            process.wait(timeout=60)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


def packed(path: Path) -> np.ndarray:
    from models.semkitti import read_bits

    return np.packbits(read_bits(path).reshape(-1))[None]


def infer(module, client, model: str, sweep: np.ndarray):
    """One request (``module``: tritonclient.http or .grpc): (labels, response parameters, seconds)."""
    tensor = module.InferInput("occupancy", list(sweep.shape), "UINT8")
    tensor.set_data_from_numpy(sweep)
    outputs = [module.InferRequestedOutput("labels")]
    extra = {"client_timeout": REQUEST_TIMEOUT_S} if module.__name__.endswith("grpc") else {}
    start = time.perf_counter()
    result = client.infer(model, [tensor], outputs=outputs, parameters=PARAMETERS, **extra)
    seconds = time.perf_counter() - start
    labels = result.as_numpy("labels")
    response = result.get_response() if not extra else result.get_response(as_json=True)
    params = {
        k: (v.get("double_param", v.get("int64_param", v.get("string_param"))) if isinstance(v, dict) else v)
        for k, v in (response.get("parameters") or {}).items()
    }
    return labels, params, seconds


def compute_ns(client, model: str) -> int:
    """Triton's cumulative ``compute_infer`` time of ``model``, in ns."""
    stats = client.get_inference_statistics(model)["model_stats"][0]["inference_stats"]
    return int(stats["compute_infer"]["ns"])


def pipeline_seconds(params: dict) -> float:
    """gssc serve's pipeline time of one request, the counterpart of Triton's ``compute_infer`` (the
    Python backend's whole ``execute``): the server's total less its own decode, queue and encode.
    Without a total: the sum of the pipeline's stages (base, bev, refiner, tta), which leaves out the
    pipeline's work between them."""
    stages = {k[len("timing_") : -len("_s")]: float(v) for k, v in params.items() if k.startswith("timing_")}
    if not stages:
        raise SystemExit("gssc serve's response has no timing_*_s parameters")
    if "total" in stages:
        return stages["total"] - sum(stages.get(k, 0.0) for k in SERVER_STAGES if k != "total")
    return sum(v for k, v in stages.items() if k not in SERVER_STAGES)


def percentiles(values: list[float]) -> dict:
    a = np.asarray(values)
    return {f"p{q}": float(np.percentile(a, q)) for q in (50, 90, 99)} | {"mean": float(a.mean())}


def closed_loop(make_client, module, model: str, sweeps: list[np.ndarray], concurrency: int, requests: int) -> dict:
    """``requests`` requests from ``concurrency`` clients sending back to back."""
    lock = threading.Lock()
    issued = [0]
    latencies: list[float] = []
    errors: list[str] = []

    def worker():
        client = make_client()
        while True:
            with lock:
                if issued[0] >= requests:
                    return
                i = issued[0]
                issued[0] += 1
            try:
                _, _, seconds = infer(module, client, model, sweeps[i % len(sweeps)])
                with lock:
                    latencies.append(seconds)
            except Exception as exc:  # counted and reported: a failed request is a result here
                with lock:
                    errors.append(f"{type(exc).__name__}: {exc}"[:300])

    threads = [threading.Thread(target=worker) for _ in range(concurrency)]
    start = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - start
    return {
        "concurrency": concurrency,
        "requests": requests,
        "completed": len(latencies),
        "errors": errors,
        "wall_s": wall,
        "throughput_rps": len(latencies) / wall,
        "latency_s": percentiles(latencies) if latencies else None,
        "latencies": latencies,
    }


def summarize_pairs(pairs: list[dict], resamples: int = 10_000, seed: int = 0) -> dict:
    """The one-at-a-time summary: the median paired latency ratio with its IQR, range and a percentile
    bootstrap 95 % interval (pairs resampled with replacement), the ratio of the two median latencies,
    the median paired ratio of the compute times alone (gssc serve's :func:`pipeline_seconds` / Triton's
    ``compute_infer``: a gap there is the machine or the process, not the server around the pipeline),
    and each server's median latency, compute and overhead. gssc serve's compute and overhead are
    recomputed in ``pairs`` from its recorded stage times, so a report written before a change of
    :func:`pipeline_seconds` reads as a new one."""
    for r in pairs:
        if r["gssc"].get("timings_s"):
            r["gssc"]["compute_s"] = pipeline_seconds(r["gssc"]["timings_s"])
            r["gssc"]["overhead_s"] = r["gssc"]["latency_s"] - r["gssc"]["compute_s"]
    ratios = np.asarray([r["ratio"] for r in pairs])
    rng = np.random.default_rng(seed)
    medians = np.median(ratios[rng.integers(0, len(ratios), (resamples, len(ratios)))], axis=1)

    def side(name):
        lat = [r[name]["latency_s"] for r in pairs]
        over = [r[name]["overhead_s"] for r in pairs]
        return {
            "latency_median_s": statistics.median(lat),
            "compute_median_s": statistics.median(r[name]["compute_s"] for r in pairs),
            "overhead_median_s": statistics.median(over),
            "overhead_range_s": [min(over), max(over)],
        }

    out = {
        "pairs": pairs,
        "ratio_median": float(np.median(ratios)),
        "ratio_min": float(ratios.min()),
        "ratio_max": float(ratios.max()),
        "ratio_iqr": [float(np.percentile(ratios, 25)), float(np.percentile(ratios, 75))],
        "ratio_median_bootstrap_95": [float(np.percentile(medians, 2.5)), float(np.percentile(medians, 97.5))],
        "bootstrap": {"resamples": resamples, "seed": seed, "unit": "pair"},
        "gssc": side("gssc"),
        "triton": side("triton"),
    }
    out["median_latency_ratio"] = out["gssc"]["latency_median_s"] / out["triton"]["latency_median_s"]
    out["compute_ratio_median"] = float(np.median([r["gssc"]["compute_s"] / r["triton"]["compute_s"] for r in pairs]))
    return out


def print_summary(report: dict) -> None:
    s = report["sequential"]
    if s is None:
        s = {"pairs": []}
    for lv in report["concurrency"]:
        print(
            f"concurrency {lv['concurrency']}: gssc {lv['gssc']['throughput_rps']:.3f} req/s, Triton "
            f"{lv['triton']['throughput_rps']:.3f} req/s (ratio {lv['throughput_ratio']:.3f}"
            + (f"; per round pair median {lv['round_ratio_median']:.3f})" if "round_ratio_median" in lv else ")")
        )
    if not s["pairs"]:
        return
    lo, hi = s["ratio_median_bootstrap_95"]
    print(
        f"one at a time, {len(s['pairs'])} pairs: gssc / Triton latency median {s['ratio_median']:.3f} "
        f"(bootstrap 95 % {lo:.3f}-{hi:.3f}; min {s['ratio_min']:.3f}, max {s['ratio_max']:.3f}); "
        f"ratio of the medians {s['median_latency_ratio']:.3f}; compute alone {s['compute_ratio_median']:.3f}"
    )
    for name in ("gssc", "triton"):
        print(
            f"  {name}: latency {s[name]['latency_median_s']:.3f} s, compute {s[name]['compute_median_s']:.3f} s, "
            f"overhead {1000 * s[name]['overhead_median_s']:.1f} ms"
        )


def concurrency_level(make_client, module, model: str, sweeps, concurrency: int, rounds: int) -> dict:
    """``rounds`` alternating rounds per server (gssc first in even rounds, Triton first in odd ones),
    each round ``concurrency`` clients sending one request each at once: a drift of the machine's speed
    then meets both servers alike. Per round pair the throughput ratio gssc / Triton; the level reports
    their median and range, and each server's throughput and latencies over all its rounds."""
    from tqdm import tqdm

    runs: dict[str, list[dict]] = {"gssc": [], "triton": []}
    for r in tqdm(range(rounds), desc=f"concurrency {concurrency}", unit="round pair"):
        for name in ("gssc", "triton") if r % 2 == 0 else ("triton", "gssc"):
            runs[name].append(
                closed_loop(lambda n=name: make_client(n), module, model, sweeps, concurrency, concurrency)
            )
    level: dict = {"concurrency": concurrency, "rounds": rounds}
    for name, done in runs.items():
        wall = sum(d["wall_s"] for d in done)
        completed = sum(d["completed"] for d in done)
        level[name] = {
            "requests": sum(d["requests"] for d in done),
            "completed": completed,
            "errors": [e for d in done for e in d["errors"]],
            "wall_s": wall,
            "throughput_rps": completed / wall,
            "round_throughput_rps": [d["throughput_rps"] for d in done],
            "latency_s": percentiles([x for d in done for x in d["latencies"]]) if completed else None,
        }
    paired = [g["throughput_rps"] / t["throughput_rps"] for g, t in zip(runs["gssc"], runs["triton"])]
    level["throughput_ratio"] = level["gssc"]["throughput_rps"] / level["triton"]["throughput_rps"]
    level["round_ratio_median"] = float(np.median(paired))
    level["round_ratios"] = paired
    return level


def write_plot(report: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 4))
    if report["sequential"]:
        ratios = [p["ratio"] for p in report["sequential"]["pairs"]]
        left.plot(range(1, len(ratios) + 1), ratios, "o-")
        left.axhline(1.02, color="red", lw=0.8, ls="--", label="1.02")
        left.set_xlabel("pair")
        left.set_ylabel("latency gssc serve / Triton")
        left.set_title(f"one at a time: median {report['sequential']['ratio_median']:.3f}")
    else:  # the per-round throughput ratios of each concurrency level
        for lv in report["concurrency"]:
            left.plot(range(1, len(lv["round_ratios"]) + 1), lv["round_ratios"], "o-", label=f"c{lv['concurrency']}")
        left.set_xlabel("round pair")
        left.set_ylabel("throughput gssc serve / Triton")
        left.set_title("alternating rounds")
    left.axhline(1.0, color="grey", lw=0.8)
    left.legend()
    levels = report["concurrency"]
    x = np.arange(len(levels))
    for offset, server in ((-0.2, "gssc"), (0.2, "triton")):
        right.bar(x + offset, [lv[server]["throughput_rps"] for lv in levels], 0.4, label=server)
    right.set_xticks(x, [f"concurrency {lv['concurrency']}" for lv in levels])
    right.set_ylabel("requests / s")
    right.set_title("throughput")
    right.legend()
    fig.suptitle(f"{report['machine']['processor']}, {report['date']}")
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def main(argv: list[str] | None = None) -> int:
    import tritonclient.grpc as grpcclient
    import tritonclient.http as httpclient
    from tqdm import tqdm

    from clients.bench import client_machine
    from service import triton_launch

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=REPO / "docs/results/bench_vs_triton")
    p.add_argument("--pairs", type=int, default=9, help="one-at-a-time interleaved pairs (default 9)")
    p.add_argument("--concurrency", type=int, nargs="+", default=[4, 8])
    p.add_argument(
        "--rounds", type=int, default=3, help="alternating rounds per server at each concurrency (default 3)"
    )
    p.add_argument(
        "--summarize",
        type=Path,
        metavar="JSON",
        help="only recompute the one-at-a-time summary of a written report from its pairs (and its PNG)",
    )
    args = p.parse_args(argv)
    if args.summarize is not None:
        report = json.loads(args.summarize.read_text())
        if report["sequential"]:
            report["sequential"] = summarize_pairs(report["sequential"]["pairs"])
        args.summarize.write_text(json.dumps(report, indent=2) + "\n")
        write_plot(report, args.summarize.with_suffix(".png"))
        print_summary(report)
        return 0
    args.out.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="bench_vs_triton_"))
    repository = work / "repository"
    gssc = [sys.executable, "-m", "clients.cli"]
    env = {k: v for k, v in os.environ.items() if not k.startswith("GSSC_")}
    env["PYTHONPATH"] = str(REPO)
    exported = subprocess.run(
        [*gssc, "export", "triton", "--pipeline", "--out", str(repository)],
        env=env,
        cwd=REPO,
        capture_output=True,
        text=True,
        check=True,
    )
    model = Path(json.loads(exported.stdout.strip().splitlines()[-1])["model"]).name

    processes = []
    try:
        t_http, t_grpc, t_metrics = free_port(), free_port(), free_port()
        backends = triton_launch.backend_directory(work)
        triton_log = args.out / "tritonserver.log"
        with open(triton_log, "wb") as log:
            argv_t = triton_launch.command(
                repository, backends, http_port=t_http, grpc_port=t_grpc, metrics_port=t_metrics
            )
            processes.append(
                subprocess.Popen(argv_t, env=triton_launch.environment(env), stdout=log, stderr=subprocess.STDOUT)
            )
        g_http, g_grpc = free_port(), free_port()
        gssc_log = args.out / "serve.log"
        with open(gssc_log, "wb") as log:
            serve = [*gssc, "serve", "--host", "127.0.0.1", "--port", str(g_http), "--grpc-port", str(g_grpc)]
            processes.append(
                subprocess.Popen(
                    serve, env={**env, "GSSC_EXECUTION_PATH": "eager"}, cwd=REPO, stdout=log, stderr=subprocess.STDOUT
                )
            )
        ready = {
            "triton": wait_ready(f"http://127.0.0.1:{t_http}", processes[0], triton_log),
            "gssc": wait_ready(f"http://127.0.0.1:{g_http}", processes[1], gssc_log),
        }
        ports = {"gssc": (g_http, g_grpc), "triton": (t_http, t_grpc)}

        def http(name):
            return httpclient.InferenceServerClient(
                url=f"127.0.0.1:{ports[name][0]}", network_timeout=REQUEST_TIMEOUT_S, connection_timeout=60
            )

        def grpc(name):
            return grpcclient.InferenceServerClient(url=f"127.0.0.1:{ports[name][1]}")

        sweeps = [packed(s) for s in SWEEPS]
        clients = {"gssc": http("gssc"), "triton": http("triton")}

        # 1. labels (also the warm-up of both servers)
        labels_equal = []
        for path, sweep in tqdm(list(zip(SWEEPS, sweeps)), desc="labels", unit="sweep"):
            ours = infer(httpclient, clients["gssc"], model, sweep)[0]
            for protocol, module, client in (
                ("http", httpclient, clients["triton"]),
                ("grpc", grpcclient, grpc("triton")),
            ):
                theirs = infer(module, client, model, sweep)[0]
                labels_equal.append(
                    {"sweep": path.stem, "protocol": protocol, "equal": bool(np.array_equal(ours, theirs))}
                )

        # 2. one at a time, interleaved
        pairs = []
        for i in tqdm(range(args.pairs), desc="paired requests", unit="pair"):
            sweep = sweeps[i % len(sweeps)]
            row = {"sweep": SWEEPS[i % len(sweeps)].stem, "first": "gssc" if i % 2 == 0 else "triton"}
            for name in ("gssc", "triton") if i % 2 == 0 else ("triton", "gssc"):
                before = compute_ns(clients["triton"], model) if name == "triton" else None
                _, params, seconds = infer(httpclient, clients[name], model, sweep)
                if name == "triton":
                    compute = (compute_ns(clients["triton"], model) - before) / 1e9
                else:
                    compute = pipeline_seconds(params)
                row[name] = {"latency_s": seconds, "compute_s": compute, "overhead_s": seconds - compute}
                if name == "gssc":
                    row[name]["timings_s"] = {k: v for k, v in params.items() if k.startswith("timing_")}
            row["ratio"] = row["gssc"]["latency_s"] / row["triton"]["latency_s"]
            pairs.append(row)
        sequential = summarize_pairs(pairs) if pairs else None

        # 3. concurrency
        levels = []
        for c in args.concurrency:
            levels.append(concurrency_level(http, httpclient, model, sweeps, c, args.rounds))
    finally:
        for process in processes:
            stop(process)

    import torch

    report = {
        "date": datetime.now(timezone.utc).strftime("%Y-%m-%d"),
        "machine": client_machine() | {"torch_threads": torch.get_num_threads()},
        "command": "python deploy/bench_vs_triton.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "model": model,
        "request": {
            "input": "occupancy (packed UINT8, binary tensor)",
            "parameters": PARAMETERS,
            "outputs": ["labels"],
            "sweeps": [str(s.relative_to(REPO.parent)) for s in SWEEPS],
        },
        "execution_path": "eager (both)",
        "ready_s": ready,
        "labels_equal": labels_equal,
        "sequential": sequential,
        "concurrency": levels,
    }
    (args.out / "bench_vs_triton.json").write_text(json.dumps(report, indent=2) + "\n")
    write_plot(report, args.out / "bench_vs_triton.png")
    print(f"labels equal: {all(r['equal'] for r in labels_equal)} ({len(labels_equal)} comparisons)")
    print_summary(report)
    return 0 if all(r["equal"] for r in labels_equal) else 1


if __name__ == "__main__":
    sys.exit(main())
