"""``gssc bench``: load a running gssc server over loopback and report what it sustains.

Two load shapes:
- closed loop (default): ``concurrency`` clients, each sending its next request as soon as the
  previous answer arrives, for ``requests`` requests in all or ``duration_s`` seconds;
- open loop (``rate``): requests start at fixed intervals ``1 / rate`` whatever the answers do, for
  ``requests`` requests or ``duration_s`` seconds; an overloaded server shows as its own 429/503/504.
  ``concurrency`` (when given) caps the requests in flight: one that finds no free slot is counted
  ``dropped_client_side`` and never sent.

Three protocols (``protocol``) send the same sweep: ``rest`` (``POST /v1/complete``), ``oip`` (the
Open Inference Protocol over HTTP, binary tensors) and ``grpc`` (the KServe v2 gRPC protocol,
:mod:`clients.grpc_client`, at ``grpc_url``). Every request is sent exactly once (no client
retries), so the number sent equals the increase of the server's ``gssc_requests_total`` for the
protocol's route (:data:`ROUTES`); the report checks it. ``model_s`` is the server-side model time
per answered request (base, BEV, refiner steps, TTA from ``/metrics``) and ``overhead_ratio`` the
mean client latency beyond it as a ratio to it: what the protocol, queueing and coding add. Figures: latency
p50/p95/p99 of the answered (200) requests, throughput, status counts, the per-stage mean latency
from the increase of ``gssc_stage_latency_seconds_{sum,count}`` over the run, and DW-VRU-IoU
(docs/method.md, "Metrics (DW-IoU)") from the refiner card's validated VRU IoUs at the measured throughput.
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import logging
import os
import time
from pathlib import Path

import numpy as np

from clients.client import AsyncGSSCClient, GSSCClient, GSSCError
from models.metrics import dw_vru_iou

log = logging.getLogger(__name__)

ROUTES = {
    "rest": "/v1/complete",
    "oip": "/v2/models/{name}/infer",
    "grpc": "/inference.GRPCInferenceService/ModelInfer",
}
"""The ``gssc_requests_total`` route of each protocol's inference requests."""
ROUTE = ROUTES["rest"]
MODEL_STAGES = ("base", "bev", "refiner_step", "tta")
OPEN_LOOP_MAX_IN_FLIGHT = 1024
DW_WINDOWS_S = (0.5, 1.0, 2.0, 2.5)


# ---------------------------------------------------------------------------------------------
# Prometheus


def scrape(metrics_text: str) -> dict:
    """The figures the bench needs from ``/metrics``: request counts per (route, status) and the
    stage-latency ``sum`` / ``count`` per stage (over every model)."""
    from prometheus_client.parser import text_string_to_metric_families

    requests: dict[tuple[str, str], float] = {}
    stage_sum: dict[str, float] = {}
    stage_count: dict[str, float] = {}
    for family in text_string_to_metric_families(metrics_text):
        for s in family.samples:
            if s.name == "gssc_requests_total":
                key = (s.labels.get("route", ""), s.labels.get("status", ""))
                requests[key] = requests.get(key, 0.0) + s.value
            elif s.name == "gssc_stage_latency_seconds_sum":  # summed over the served models
                stage_sum[s.labels["stage"]] = stage_sum.get(s.labels["stage"], 0.0) + s.value
            elif s.name == "gssc_stage_latency_seconds_count":
                stage_count[s.labels["stage"]] = stage_count.get(s.labels["stage"], 0.0) + s.value
    return {"requests": requests, "stage_sum": stage_sum, "stage_count": stage_count}


def scrape_delta(before: dict, after: dict, route_counted: str = ROUTE) -> dict:
    """Requests counted by the server on ``route_counted`` during the run (by status) and the mean
    seconds per stage."""
    by_status: dict[str, int] = {}
    for (route, status), value in after["requests"].items():
        if route == route_counted:
            delta = int(round(value - before["requests"].get((route, status), 0.0)))
            if delta:
                by_status[status] = delta
    stages = {}
    for stage, total in after["stage_sum"].items():
        count = after["stage_count"].get(stage, 0.0) - before["stage_count"].get(stage, 0.0)
        if count > 0:
            stages[stage] = {
                "mean_s": (total - before["stage_sum"].get(stage, 0.0)) / count,
                "observations": int(round(count)),
            }
    return {"requests_by_status": by_status, "requests": sum(by_status.values()), "stages": stages}


# ---------------------------------------------------------------------------------------------
# Load


@dataclasses.dataclass
class Sample:
    start_s: float
    latency_s: float
    status: int
    error: str = ""


@dataclasses.dataclass
class BenchConfig:
    server: str
    concurrency: int | None = None  # closed loop: clients (default 1); open loop: in-flight cap (default none)
    requests: int | None = None
    duration_s: float | None = None
    rate: float | None = None
    steps: int | None = None
    tta: str | None = None
    model: str | None = None
    token: str | None = None
    timeout_s: float = 120.0
    protocol: str = "rest"  # rest | oip | grpc
    grpc_url: str | None = None  # grpc://HOST:PORT for protocol grpc

    def validate(self) -> None:
        if (self.requests is None) == (self.duration_s is None):
            raise ValueError("give exactly one of --requests N or --duration S")
        if self.requests is not None and self.requests < 1:
            raise ValueError(f"--requests must be >= 1, got {self.requests}")
        if self.duration_s is not None and self.duration_s <= 0:
            raise ValueError(f"--duration must be > 0, got {self.duration_s}")
        if self.concurrency is not None and self.concurrency < 1:
            raise ValueError(f"--concurrency must be >= 1, got {self.concurrency}")
        if self.rate is not None and self.rate <= 0:
            raise ValueError(f"--rate must be > 0, got {self.rate}")
        if self.protocol not in ROUTES:
            raise ValueError(f"--protocol must be one of {', '.join(ROUTES)}, got {self.protocol!r}")
        if self.protocol == "grpc" and not self.grpc_url:
            raise ValueError("--protocol grpc needs the gRPC server (--grpc grpc://HOST:PORT)")


async def _one(client, cfg: BenchConfig, payload: dict, t_origin: float, model: str | None) -> Sample:
    start = time.perf_counter()
    try:
        if cfg.protocol == "rest":
            await client.complete(**payload, model=cfg.model, steps=cfg.steps, tta=cfg.tta, outputs=("labels",))
        else:  # the inference protocol (HTTP or gRPC) names the model
            await client.complete_v2(model, **payload, steps=cfg.steps, tta=cfg.tta, outputs=("labels",))
        status, error = 200, ""
    except GSSCError as exc:
        status, error = exc.status, exc.message
    except Exception as exc:  # noqa: BLE001 - a transport failure is a result of the run, recorded
        status, error = 0, f"{type(exc).__name__}: {exc}"
    return Sample(start - t_origin, time.perf_counter() - start, status, error)


def _load_client(cfg: BenchConfig, in_flight_cap: int):
    if cfg.protocol == "grpc":
        from clients.grpc_client import AsyncGrpcClient

        return AsyncGrpcClient(cfg.grpc_url, token=cfg.token, timeout_s=cfg.timeout_s)
    return AsyncGSSCClient(
        cfg.server, token=cfg.token, timeout_s=cfg.timeout_s, max_retries=0, max_connections=in_flight_cap
    )


async def _run_load(
    cfg: BenchConfig, payloads: list[dict], model: str | None = None
) -> tuple[list[Sample], int, float]:
    """Returns (samples, dropped, wall seconds)."""
    samples: list[Sample] = []
    dropped = 0
    in_flight_cap = cfg.concurrency or (1 if cfg.rate is None else OPEN_LOOP_MAX_IN_FLIGHT)
    async with _load_client(cfg, in_flight_cap) as client:
        t0 = time.perf_counter()
        deadline = t0 + cfg.duration_s if cfg.duration_s else None
        counter = iter(range(10**12))

        def next_index() -> int | None:
            if deadline is not None and time.perf_counter() >= deadline:
                return None
            i = next(counter)
            return i if cfg.requests is None or i < cfg.requests else None

        if cfg.rate is None:  # closed loop

            async def worker():
                while (i := next_index()) is not None:
                    samples.append(await _one(client, cfg, payloads[i % len(payloads)], t0, model))

            await asyncio.gather(*(worker() for _ in range(in_flight_cap)))
        else:  # open loop
            slots = asyncio.Semaphore(in_flight_cap)
            tasks = []

            async def fire(i):
                try:
                    samples.append(await _one(client, cfg, payloads[i % len(payloads)], t0, model))
                finally:
                    slots.release()

            while (i := next_index()) is not None:
                due = t0 + i / cfg.rate
                if (wait := due - time.perf_counter()) > 0:
                    await asyncio.sleep(wait)
                if deadline is not None and time.perf_counter() >= deadline:
                    break
                if slots.locked():
                    dropped += 1
                    continue
                await slots.acquire()
                tasks.append(asyncio.create_task(fire(i)))
            await asyncio.gather(*tasks)
        wall = time.perf_counter() - t0
    return samples, dropped, wall


# ---------------------------------------------------------------------------------------------
# The run


def _percentiles(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"p50": None, "p95": None, "p99": None, "mean": None, "max": None}
    arr = np.asarray(values)
    return {
        "p50": float(np.percentile(arr, 50)),
        "p95": float(np.percentile(arr, 95)),
        "p99": float(np.percentile(arr, 99)),
        "mean": float(arr.mean()),
        "max": float(arr.max()),
    }


def _validated_vru(models: dict, refiner: str | None) -> tuple[str | None, list[float] | None]:
    name = refiner or models.get("default_refiner")
    for m in models.get("models", []):
        if m.get("name") == name:
            return name, m.get("validated_vru_iou")
    return name, None


def run_bench(cfg: BenchConfig, payloads: list[dict]) -> dict:
    """Run the load and return the report (see the module docstring). ``payloads``: keyword
    arguments of :meth:`GSSCClient.complete` (``occupancy`` / ``base_labels``), cycled through."""
    cfg.validate()
    if not payloads:
        raise ValueError("no request payloads")
    with GSSCClient(cfg.server, token=cfg.token, timeout_s=cfg.timeout_s) as sync:
        sync.wait_ready(timeout_s=cfg.timeout_s)
        models = sync.models()
        refiner, vru = _validated_vru(models, cfg.model)
        before = scrape(sync.metrics())
        samples, dropped, wall = asyncio.run(_run_load(cfg, payloads, refiner))
        after = scrape(sync.metrics())
    server = scrape_delta(before, after, ROUTES[cfg.protocol])
    ok = [s.latency_s for s in samples if s.status == 200]
    statuses: dict[str, int] = {}
    for s in samples:
        statuses[str(s.status)] = statuses.get(str(s.status), 0) + 1
    throughput = len(ok) / wall if wall > 0 else 0.0
    model_s = (
        sum(
            server["stages"][s]["mean_s"] * server["stages"][s]["observations"]
            for s in MODEL_STAGES
            if s in server["stages"]
        )
        / len(ok)
        if ok
        else None
    )
    dw = None
    if vru is not None and throughput > 0:
        dw = {f"{w:g}": dw_vru_iou(vru, throughput, w) for w in DW_WINDOWS_S}
    errors = sorted({s.error for s in samples if s.error})[:10]
    return {
        "config": dataclasses.asdict(cfg) | {"token": None, "mode": "open-loop" if cfg.rate else "closed-loop"},
        "refiner": refiner,
        "sent": len(samples),
        "dropped_client_side": dropped,
        "status_counts": statuses,
        "wall_s": wall,
        "throughput_fps": throughput,
        "latency_s": _percentiles(ok),
        "protocol": cfg.protocol,
        "model_s": model_s,
        "overhead_ratio": (float(np.mean(ok)) - model_s) / model_s if model_s else None,
        "server": server,
        "server_count_matches": server["requests"] == len(samples),
        "validated_vru_iou": vru,
        "dw_vru_iou": dw,
        "errors": errors,
        "latencies_s": ok,
    }


def write_plot(report: dict, path: str | os.PathLike) -> Path:
    """PNG: the latency CDF of answered requests and the per-stage mean latency bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    lat = np.sort(np.asarray(report["latencies_s"]))
    if lat.size:
        ax1.step(lat * 1000, np.arange(1, lat.size + 1) / lat.size, where="post")
        for q in ("p50", "p95", "p99"):
            ax1.axvline(report["latency_s"][q] * 1000, ls=":", c="grey")
    ax1.set(
        xlabel="latency (ms)",
        ylabel="fraction of requests",
        ylim=(0, 1.02),
        title=f"latency CDF ({report['config']['mode']}, {report['throughput_fps']:.2f} frames/s)",
    )
    stages = report["server"]["stages"]
    names = [s for s in ("queue", "decode", "base", "bev", "refiner_step", "tta", "encode", "total") if s in stages]
    ax2.bar(names, [stages[s]["mean_s"] * 1000 for s in names])
    ax2.set(ylabel="mean latency (ms)", title="per stage (server /metrics)")
    ax2.tick_params(axis="x", rotation=30)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def summary_lines(report: dict) -> list[str]:
    lat = report["latency_s"]

    def ms(v):
        return f"{v * 1000:.1f} ms" if v is not None else "n/a"

    lines = [
        f"{report['config']['mode']}: sent {report['sent']} requests in {report['wall_s']:.2f} s "
        f"(concurrency {report['config']['concurrency'] or '-'}"
        + (f", rate {report['config']['rate']}/s" if report['config']['rate'] else "")
        + f"), dropped client-side {report['dropped_client_side']}",
        f"status: {report['status_counts']}; server counted {report['server']['requests']} "
        f"({'matches' if report['server_count_matches'] else 'DOES NOT MATCH'})",
        f"latency p50 {ms(lat['p50'])}  p95 {ms(lat['p95'])}  p99 {ms(lat['p99'])}  throughput {report['throughput_fps']:.3f} frames/s",
        "stages (server mean): "
        + ", ".join(f"{k} {v['mean_s'] * 1000:.1f} ms" for k, v in report["server"]["stages"].items()),
        f"protocol {report['protocol']}: model {ms(report['model_s'])} a request, overhead "
        + (f"{report['overhead_ratio']:.3f} x the model time" if report["overhead_ratio"] is not None else "n/a"),
    ]
    if report["dw_vru_iou"]:
        lines.append(
            f"DW-VRU-IoU of {report['refiner']} at {report['throughput_fps']:.3f} frames/s: "
            + ", ".join(f"T_w={w} s: {100 * v:.1f}" for w, v in report["dw_vru_iou"].items())
        )
    else:
        lines.append(f"DW-VRU-IoU: n/a (the card of {report['refiner']} holds no validated VRU IoUs)")
    if report["errors"]:
        lines.append("errors: " + "; ".join(report["errors"]))
    return lines


def write_report(report: dict, out_dir: str | os.PathLike) -> tuple[Path, Path]:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    json_path = out_dir / "bench.json"
    json_path.write_text(json.dumps(report, indent=2))
    return json_path, write_plot(report, out_dir / "bench.png")


def run_paired(
    candidate: str,
    reference: str,
    payloads: list[dict],
    pairs: int,
    *,
    steps: int | None = None,
    model: str | None = None,
    token: str | None = None,
    timeout_s: float = 600.0,
    progress: bool = True,
) -> dict:
    """The same request on two servers, one at a time and interleaved (pair i sends to the candidate
    first when i is even, to the reference first when odd, so neither always runs on a machine the other
    just warmed or left busy). Per pair the ratio of the client-side latencies (candidate / reference);
    the report gives their median and spread and each server's mean per stage (``Server-Timing``)."""
    from tqdm import tqdm

    if pairs < 1:
        raise ValueError("pairs must be >= 1")
    if not payloads:
        raise ValueError("no request payloads")
    clients = {
        "candidate": GSSCClient(candidate, token=token, timeout_s=timeout_s),
        "reference": GSSCClient(reference, token=token, timeout_s=timeout_s),
    }
    described = {}
    rows = []
    try:
        for name, client in clients.items():
            client.wait_ready(timeout_s=timeout_s)
            described[name] = client.models()
        for i in tqdm(range(pairs), desc="paired requests", unit="pair", disable=not progress):
            payload = payloads[i % len(payloads)]
            order = ("candidate", "reference") if i % 2 == 0 else ("reference", "candidate")
            row = {"pair": i, "first": order[0]}
            for name in order:
                result = clients[name].complete(**payload, steps=steps, model=model, outputs=("labels",))
                row[name] = {"latency_s": result.latency_s, "stages_s": result.timings_s}
            row["ratio"] = row["candidate"]["latency_s"] / row["reference"]["latency_s"]
            rows.append(row)
    finally:
        for client in clients.values():
            client.close()
    ratios = np.array([r["ratio"] for r in rows])

    def stage_means(name: str) -> dict[str, float]:
        keys = sorted({k for r in rows for k in r[name]["stages_s"]})
        return {k: float(np.mean([r[name]["stages_s"].get(k, 0.0) for r in rows])) for k in keys}

    def paths(name: str) -> dict[str, str | None]:
        return {m["name"]: m.get("execution_path") for m in described[name]["models"]}

    return {
        "candidate": {
            "server": candidate,
            "execution_paths": paths("candidate"),
            "stages_mean_s": stage_means("candidate"),
            "latency_median_s": float(np.median([r["candidate"]["latency_s"] for r in rows])),
        },
        "reference": {
            "server": reference,
            "execution_paths": paths("reference"),
            "stages_mean_s": stage_means("reference"),
            "latency_median_s": float(np.median([r["reference"]["latency_s"] for r in rows])),
        },
        "pairs": len(rows),
        "steps": steps,
        "ratio_median": float(np.median(ratios)),
        "ratio_min": float(ratios.min()),
        "ratio_max": float(ratios.max()),
        "ratio_iqr": [float(np.percentile(ratios, 25)), float(np.percentile(ratios, 75))],
        "client_machine": client_machine(),
        "rows": rows,
    }


CPU_FLAGS = ("avx2", "avx512f", "avx512_bf16", "amx_bf16")  # what decides the CPU paths' speed


def client_machine() -> dict:
    """The machine the bench ran on (the servers' too when they run beside it, as in
    deploy/bench_vs_eager.sh): processor, core count and the CPU flags of :data:`CPU_FLAGS` it has."""
    import platform

    flags: set[str] = set()
    model = None
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key.strip() == "model name" and model is None:
                    model = value.strip()
                elif key.strip() == "flags":
                    flags = set(value.split())
                    break
    except OSError:  # not Linux: no model name or flags recorded
        pass
    return {
        "processor": model or platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "cpu_flags": [flag for flag in CPU_FLAGS if flag in flags],
    }


def paired_summary_lines(report: dict) -> list[str]:
    lines = [
        f"{report['pairs']} interleaved pairs: candidate / reference latency, median {report['ratio_median']:.3f} "
        f"(min {report['ratio_min']:.3f}, max {report['ratio_max']:.3f}, IQR {report['ratio_iqr'][0]:.3f}-"
        f"{report['ratio_iqr'][1]:.3f})"
    ]
    stages = sorted(set(report["candidate"]["stages_mean_s"]) | set(report["reference"]["stages_mean_s"]))
    lines.append(f"{'stage':10s} {'candidate ms':>13s} {'share':>6s} {'reference ms':>13s} {'share':>6s}")
    sides = ("candidate", "reference")
    total = {
        side: report[side]["stages_mean_s"].get("total") or sum(report[side]["stages_mean_s"].values())
        for side in sides
    }
    for stage in stages:
        if stage == "total":
            continue
        cells = []
        for side in sides:
            value = report[side]["stages_mean_s"].get(stage, 0.0)
            cells.append(f"{1000 * value:13.1f} {100 * value / total[side]:5.1f}%")
        lines.append(f"{stage:10s} " + " ".join(cells))
    lines.append(f"{'total':10s} {1000 * total['candidate']:13.1f} {'':6s} {1000 * total['reference']:13.1f}")
    for side in ("candidate", "reference"):
        lines.append(
            f"{side} execution paths: " + ", ".join(f"{k} {v}" for k, v in report[side]["execution_paths"].items())
        )
    return lines
