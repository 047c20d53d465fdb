"""Soak test of one `gssc serve` process (not in CI): good REST / OIP / gRPC traffic at a fixed rate,
first alone ("quiet"), then mixed with hostile traffic at a fixed rate ("mixed"), all on loopback and
bounded (every hostile action ends within its own timeout). Reports, per phase, the good requests'
latency percentiles and answers, every hostile answer class, and the server's RSS and open file
descriptors sampled once a second; the verdict compares the mixed phase with the quiet one (good p99
within 1.5x, no 5xx, RSS and descriptors flat after warm-up).

    python deploy/soak.py --phase-s 600 --out deploy/soak/soak-20min.json          # the issue's 20 minutes
    python deploy/soak.py --phase-s 60 --out deploy/soak/soak-short.json           # a short run

``--repository tiny`` (the default) serves random-weight tiny models at 32 x 32 x 16 built with the
tests' helper (tests/support_service.py): a load shape, not model quality; ``--repository PATH`` any
model repository (``--grid`` must match it), ``--repository zoo`` the bundled models at the full grid.

Hostile kinds (one every ``1 / --hostile-rate`` s, in turn): a 128 KB escaped-quote JSON body, an
over-budget request (steps=100&tta=d4), a client that leaves while its request runs, a body that
stalls, a header block that trickles, a no-cors cross-origin POST, a POST without Content-Type, an
undecodable gRPC message, idle connections, an oversized header, a duplicate Host.
"""

from __future__ import annotations

import argparse
import collections
import concurrent.futures
import json
import os
import platform
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import grpc
import httpx
import numpy as np
import yaml

REPO_ROOT = Path(__file__).resolve().parents[1]
SMALL_GRID = (32, 32, 16)
FULL_GRID = (256, 256, 32)
OCTET_STREAM = {"Content-Type": "application/octet-stream"}
HOSTILE_TIMEOUT_S = 15.0
# the service's own limits, short enough that slow and idle clients are cut within a soak
SERVER_SETTINGS = {
    "warmup_runs": 1,
    "torch_threads": 1,
    "max_batch_size": 1,
    "queue_size": 16,
    "request_deadline_s": 60,
    "max_request_cost": 30,
    "body_read_timeout_s": 2,
    "header_timeout_s": 2,
    "keep_alive_timeout_s": 2,
    "execution_path": "eager",
    "log_level": "warning",
}


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def percentiles(values: list[float]) -> dict:
    if not values:
        return {"count": 0}
    q = np.percentile(np.asarray(values), [50, 90, 99])
    return {"count": len(values), "p50_s": q[0], "p90_s": q[1], "p99_s": q[2], "max_s": max(values)}


class Server:
    """One `gssc serve` process with gRPC, on free loopback ports."""

    def __init__(self, repository: str | None, grid: tuple[int, int, int], workdir: Path):
        self.port, self.grpc_port = free_port(), free_port()
        settings = {**SERVER_SETTINGS, "grid_shape": list(grid), "grpc_port": self.grpc_port}
        if repository is not None:
            settings["model_repository"] = repository
        config = workdir / "settings.yaml"
        config.write_text(yaml.safe_dump(settings))
        self.settings = settings
        self.log_path = workdir / "server.log"
        env = {k: v for k, v in os.environ.items() if not k.startswith("GSSC_")}
        env["PYTHONPATH"] = str(REPO_ROOT) + os.pathsep + env.get("PYTHONPATH", "")
        with open(self.log_path, "wb") as log:
            self.process = subprocess.Popen(
                [sys.executable, "-m", "clients.cli", "serve", "--config", str(config), "--port", str(self.port)],
                cwd=REPO_ROOT,
                env=env,
                stdout=log,
                stderr=subprocess.STDOUT,
            )
        self.url = f"http://127.0.0.1:{self.port}"

    def wait_ready(self, timeout_s: float = 900) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise RuntimeError(
                    f"the server exited with {self.process.returncode}: {self.log_path.read_text()[-3000:]}"
                )
            try:
                if httpx.get(f"{self.url}/v2/health/ready", timeout=2).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.5)
        raise TimeoutError("the server was not ready in time")

    def resources(self) -> tuple[float, int]:
        """(RSS MiB, open file descriptors) of the server process."""
        status = Path(f"/proc/{self.process.pid}/status").read_text()
        rss_kib = int(next(line for line in status.splitlines() if line.startswith("VmRSS")).split()[1])
        return rss_kib / 1024, len(os.listdir(f"/proc/{self.process.pid}/fd"))

    def stop(self) -> int:
        self.process.send_signal(signal.SIGTERM)
        try:
            return self.process.wait(60)
        except subprocess.TimeoutExpired:
            self.process.kill()
            return self.process.wait(10)


# ---------------------------------------------------------------------------------------------
# good traffic


class Good:
    """Good requests in turn: REST binary, OIP JSON, gRPC ModelInfer (steps=1)."""

    def __init__(self, server: Server, model: str, packed: bytes):
        self.server, self.model, self.packed = server, model, packed
        from tritonclient.grpc import service_pb2 as pb
        from tritonclient.grpc import service_pb2_grpc as pb_grpc

        self.channel = grpc.insecure_channel(f"127.0.0.1:{server.grpc_port}")
        self.stub = pb_grpc.GRPCInferenceServiceStub(self.channel)
        request = pb.ModelInferRequest(model_name=model)
        request.inputs.add(name="occupancy", datatype="UINT8", shape=[1, len(packed)])
        request.raw_input_contents.append(packed)
        request.parameters["steps"].int64_param = 1
        self.grpc_request = request

    def send(self, index: int) -> tuple[str, str, float]:
        """(protocol, answer class, seconds) of the good request number ``index``."""
        kind = ("rest", "oip", "grpc")[index % 3]
        started = time.monotonic()
        try:
            if kind == "rest":
                answer = httpx.post(
                    f"{self.server.url}/v1/complete",
                    content=self.packed,
                    params={"steps": 1},
                    headers=OCTET_STREAM,
                    timeout=120,
                )
                status = str(answer.status_code)
            elif kind == "oip":
                body = {
                    "parameters": {"steps": 1},
                    "inputs": [
                        {
                            "name": "occupancy",
                            "shape": [1, len(self.packed)],
                            "datatype": "UINT8",
                            "data": list(self.packed),
                        }
                    ],
                    "outputs": [{"name": "labels", "parameters": {"binary_data": True}}],
                }
                answer = httpx.post(f"{self.server.url}/v2/models/{self.model}/infer", json=body, timeout=120)
                status = str(answer.status_code)
            else:
                self.stub.ModelInfer(self.grpc_request, timeout=120)
                status = "OK"
        except grpc.RpcError as exc:
            status = exc.code().name
        except httpx.HTTPError as exc:
            status = type(exc).__name__
        return kind, status, time.monotonic() - started


# ---------------------------------------------------------------------------------------------
# hostile traffic: each returns its answer class (a status, or what the connection did)


def _raw(server: Server, data: bytes, *, leave_after_s: float | None = None, trickle: list[bytes] | None = None) -> str:
    """Send ``data`` (then ``trickle`` one piece a second) on a raw socket: the status line's code, or
    'closed' / 'timeout'; ``leave_after_s``: close the connection that long after sending, before the
    answer (a client that leaves while its work runs)."""
    try:
        with socket.create_connection(("127.0.0.1", server.port), timeout=HOSTILE_TIMEOUT_S) as sock:
            sock.sendall(data)
            if leave_after_s is not None:
                time.sleep(leave_after_s)
                return "left"
            for piece in trickle or ():
                sock.settimeout(1.0)
                try:
                    answer = sock.recv(64)
                    return answer.split(b" ")[1].decode() if answer.startswith(b"HTTP/") else "closed"
                except socket.timeout:
                    sock.sendall(piece)
            sock.settimeout(HOSTILE_TIMEOUT_S)
            answer = sock.recv(64)
            return answer.split(b" ")[1].decode() if answer.startswith(b"HTTP/") else "closed"
    except socket.timeout:
        return "timeout"
    except OSError as exc:
        return type(exc).__name__


def _head(server: Server, method_path: str, headers: dict[str, str]) -> bytes:
    lines = [f"{method_path} HTTP/1.1", f"Host: 127.0.0.1:{server.port}", *(f"{k}: {v}" for k, v in headers.items())]
    return ("\r\n".join(lines) + "\r\n\r\n").encode()


def hostile_kinds(server: Server, model: str, packed: bytes, grpc_stub_call):
    escaped = b'{"a":"' + b'\\"' * 64_000 + b"}"
    body_len = str(len(packed))

    def post(path: str, headers: dict[str, str], body: bytes) -> str:
        return _raw(server, _head(server, f"POST {path}", {**headers, "Content-Length": str(len(body))}) + body)

    return {
        "escaped_quotes_128k": lambda: post("/v1/complete", {"Content-Type": "application/json"}, escaped),
        "over_budget": lambda: post("/v1/complete?steps=100&tta=d4", OCTET_STREAM, packed),
        "client_leaves": lambda: _raw(
            server,
            _head(server, "POST /v1/complete?steps=20", {**OCTET_STREAM, "Content-Length": body_len}) + packed,
            leave_after_s=0.5,  # its 20 steps run for seconds: it leaves while they run
        ),
        "stalled_body": lambda: _raw(
            server,
            _head(server, "POST /v1/complete", {**OCTET_STREAM, "Content-Length": body_len}) + packed[:100],
        ),
        "trickled_headers": lambda: _raw(
            server,
            f"GET /livez HTTP/1.1\r\nHost: 127.0.0.1:{server.port}\r\n".encode(),
            trickle=[f"X-Slow-{i}: 1\r\n".encode() for i in range(10)],
        ),
        "no_cors_cross_origin": lambda: post("/v1/complete", {"Origin": "https://evil.example"}, packed),
        "no_content_type": lambda: post(f"/v2/models/{model}/infer", {}, b'{"inputs": []}'),
        "undecodable_grpc": grpc_stub_call,
        "idle_connection": lambda: _raw(server, b""),
        "oversized_header": lambda: _raw(server, _head(server, "GET /livez", {"X-Big": "a" * 65536})),
        "duplicate_host": lambda: _raw(
            server, _head(server, "GET /livez", {"Host": "evil.example", "Connection": "close"})
        ),
    }


# ---------------------------------------------------------------------------------------------
# the run


def run_phase(name: str, server: Server, good: Good, hostile: dict | None, args) -> dict:
    """One phase of ``args.phase_s`` seconds: good requests every 1 / good_rate s, hostile ones every
    1 / hostile_rate s (in turn), resources sampled every second."""
    answers: collections.Counter = collections.Counter()
    latencies: dict[str, list[float]] = collections.defaultdict(list)
    hostile_answers: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    samples: list[dict] = []
    lock = threading.Lock()
    started = time.monotonic()
    end = started + args.phase_s
    pool = concurrent.futures.ThreadPoolExecutor(max_workers=64)

    def good_one(index: int) -> None:
        kind, status, seconds = good.send(index)
        with lock:
            answers[f"{kind} {status}"] += 1
            if status in ("200", "OK"):
                latencies[kind].append(seconds)
                latencies["all"].append(seconds)

    def hostile_one(kind: str, action) -> None:
        answer = action()
        with lock:
            hostile_answers[kind][answer] += 1

    futures = []
    next_good, next_hostile, next_sample, index, h_index = started, started, started, 0, 0
    kinds = list(hostile.items()) if hostile else []
    while time.monotonic() < end:
        now = time.monotonic()
        if now >= next_good:
            futures.append(pool.submit(good_one, index))
            index += 1
            next_good += 1.0 / args.good_rate
        if kinds and now >= next_hostile:
            kind, action = kinds[h_index % len(kinds)]
            futures.append(pool.submit(hostile_one, kind, action))
            h_index += 1
            next_hostile += 1.0 / args.hostile_rate
        if now >= next_sample:
            rss_mib, fds = server.resources()
            samples.append({"t_s": round(now - started, 1), "rss_mib": round(rss_mib, 1), "open_fds": fds})
            next_sample += 1.0
        time.sleep(max(0.0, min(next_good, next_hostile if kinds else next_good, next_sample) - time.monotonic()))
    for future in futures:
        future.result()
    pool.shutdown()
    return {
        "phase": name,
        "seconds": round(time.monotonic() - started, 1),
        "good_answers": dict(answers),
        "good_latency": {k: percentiles(v) for k, v in latencies.items()},
        "hostile_answers": {k: dict(v) for k, v in hostile_answers.items()},
        "resources": samples,
    }


def flat(samples: list[dict], key: str, warm_s: float) -> dict:
    after = [s[key] for s in samples if s["t_s"] >= warm_s]
    if not after:
        return {}
    third = max(1, len(after) // 3)
    return {
        "after_warm_up_min": min(after),
        "after_warm_up_max": max(after),
        "first_third_mean": float(np.mean(after[:third])),
        "last_third_mean": float(np.mean(after[-third:])),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--phase-s", type=float, default=600.0, help="seconds of each phase (quiet, mixed)")
    parser.add_argument("--good-rate", type=float, default=0.5, help="good requests a second")
    parser.add_argument("--hostile-rate", type=float, default=2.0, help="hostile actions a second (mixed phase)")
    parser.add_argument("--warm-s", type=float, default=10.0, help="seconds of each phase before flatness is read")
    parser.add_argument("--repository", default="tiny", help="tiny (random-weight tiny models), zoo, or a path")
    parser.add_argument("--out", type=Path, required=True, help="the JSON report")
    args = parser.parse_args(argv)
    print(f"soak: {vars(args)}", flush=True)
    workdir = Path(tempfile.mkdtemp(prefix="gssc-soak-"))
    grid, model = SMALL_GRID, None
    if args.repository == "tiny":
        sys.path.insert(0, str(REPO_ROOT / "tests"))
        from support_service import REFINER_NAME, build_tiny_repository

        repository, model = str(build_tiny_repository(workdir / "repo", SMALL_GRID)), REFINER_NAME
    elif args.repository == "zoo":
        repository, grid = None, FULL_GRID
    else:
        repository = args.repository
    server = Server(repository, grid, workdir)
    try:
        server.wait_ready()
        model = model or httpx.get(f"{server.url}/v1/models", timeout=10).json()["default_refiner"]
        rng = np.random.default_rng(0)
        packed = np.packbits(rng.random(grid) < 0.02).tobytes()
        good = Good(server, model, packed)
        raw_infer = good.channel.unary_unary("/inference.GRPCInferenceService/ModelInfer")

        def undecodable() -> str:
            try:
                raw_infer(b"\x0a\xff", timeout=HOSTILE_TIMEOUT_S)
                return "OK"
            except grpc.RpcError as exc:
                return exc.code().name

        hostile = hostile_kinds(server, model, packed, undecodable)
        phases = [run_phase("quiet", server, good, None, args), run_phase("mixed", server, good, hostile, args)]
        metrics_text = httpx.get(f"{server.url}/metrics", timeout=10).text
    finally:
        code = server.stop()
    quiet, mixed = phases
    quiet_p99 = quiet["good_latency"].get("all", {}).get("p99_s")
    mixed_p99 = mixed["good_latency"].get("all", {}).get("p99_s")
    five_xx = sum(
        n for p in phases for answer, n in p["good_answers"].items() if answer.split()[1].startswith("5")
    ) + sum(
        n for classes in mixed["hostile_answers"].values() for answer, n in classes.items() if answer.startswith("5")
    )
    log = server.log_path.read_text(errors="replace")
    report = {
        "args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
        "machine": {"processor": platform.processor() or platform.machine(), "cpus": os.cpu_count()},
        "server_settings": server.settings,
        "phases": phases,
        "verdict": {
            "good_p99_quiet_s": quiet_p99,
            "good_p99_mixed_s": mixed_p99,
            "p99_ratio": None if not quiet_p99 else mixed_p99 / quiet_p99,
            "five_xx": five_xx,
            "rss_mib": {p["phase"]: flat(p["resources"], "rss_mib", args.warm_s) for p in phases},
            "open_fds": {p["phase"]: flat(p["resources"], "open_fds", args.warm_s) for p in phases},
            "server_exit_code": code,
            "tracebacks_in_server_log": log.count("Traceback"),
        },
        "server_request_counts": [
            line
            for line in metrics_text.splitlines()
            if line.startswith(("gssc_requests_total", "gssc_work_cancelled_total"))
        ],
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1, default=float) + "\n")
    print(json.dumps(report["verdict"], indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
