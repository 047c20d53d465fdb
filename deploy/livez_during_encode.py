"""/livez latency while the service encodes a large JSON answer, before and after the off-loop encoding.

Before the off-loop encoding /livez took 1.3 s while a 44 MB JSON-output answer was encoded: the OIP JSON tensors
(``tolist()``) and the JSON serialisation ran on the event loop. This starts two real uvicorn
processes (``uvicorn --factory service.app:create_app``) on the same tiny full-grid repository (random weights, eager, one torch thread):

- *before*: the code of ``--before`` (a git revision, default the commit before the off-loop
  encoding), extracted with ``git archive`` into a temporary directory;
- *after*: this checkout.

Each round sends, to each server in turn (the order alternates between rounds, the other server
idle), one OIP request whose answer holds ``labels`` and ``confidence`` as JSON tensors at
256 x 256 x 32 (about 45 MB), while a thread polls ``/livez`` back to back. It records the slowest
and the median /livez answer during that request, then reports per round the paired ratio
before / after of the slowest, and over the rounds its median and spread (min, max). The answers of
both servers are checked to hold the same tensors. It is a benchmark, not a test: the numbers depend
on the machine and its load.

    .venv/bin/python deploy/livez_during_encode.py [--before REV] [--rounds 7] [--json docs/perf/livez_during_encode.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))

DEFAULT_BEFORE = "97b71cd"  # the last commit whose OIP / JSON answers were encoded on the event loop
OUTPUTS = ("labels", "confidence")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def extract(revision: str, into: Path) -> str:
    """The service's code at ``revision`` under ``into``; returns the full commit id."""
    commit = subprocess.run(
        ["git", "rev-parse", revision], cwd=REPO, capture_output=True, text=True, check=True
    ).stdout.strip()
    archive = subprocess.run(
        ["git", "archive", commit, "service", "clients", "models"], cwd=REPO, capture_output=True, check=True
    ).stdout
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive, check=True)
    return commit


class Server:
    def __init__(self, name: str, code_root: Path, repository: Path, log_dir: Path):
        self.name = name
        self.port = _free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        env = {k: v for k, v in os.environ.items() if not k.startswith("GSSC_")}
        env.update(
            {
                "PYTHONPATH": str(code_root),
                "OMP_NUM_THREADS": "1",
                "GSSC_MODEL_REPOSITORY": str(repository),
                "GSSC_EXECUTION_PATH": "eager",
                "GSSC_TORCH_THREADS": "1",
                "GSSC_WARMUP_RUNS": "1",
                "GSSC_VIEWER_DEMO": "0",
                "GSSC_GRPC_PORT": "0",
                "GSSC_PORT": str(self.port),
                "GSSC_LOG_LEVEL": "warning",
            }
        )
        self.log = open(log_dir / f"{name}.log", "wb")
        # plain uvicorn on the app factory, the same for both (the serve command at --before may not run alone)
        self.process = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "uvicorn",
                "--factory",
                "service.app:create_app",
                "--host",
                "127.0.0.1",
                "--port",
                str(self.port),
                "--log-level",
                "warning",
            ],
            cwd=code_root,
            env=env,
            stdout=self.log,
            stderr=subprocess.STDOUT,
        )

    def wait_ready(self, timeout_s: float = 600) -> None:
        from clients.client import GSSCClient

        with GSSCClient(self.url, max_retries=0) as client:
            client.wait_ready(timeout_s)

    def stop(self) -> None:
        self.process.terminate()
        try:
            self.process.wait(60)
        except subprocess.TimeoutExpired:
            self.process.kill()
        self.log.close()


def one_round(server: Server, request: dict, model: str) -> dict:
    """One large answer from ``server`` while /livez is polled back to back."""
    latencies: list[float] = []
    done = threading.Event()

    def poll() -> None:
        with httpx.Client(timeout=60) as client:
            while not done.is_set():
                sent = time.monotonic()
                client.get(f"{server.url}/livez").raise_for_status()
                latencies.append(time.monotonic() - sent)

    poller = threading.Thread(target=poll)
    poller.start()
    started = time.monotonic()
    response = httpx.post(f"{server.url}/v2/models/{model}/infer", json=request, timeout=300)
    wall_s = time.monotonic() - started
    done.set()
    poller.join(60)
    response.raise_for_status()
    timing = {
        p.split(";dur=")[0].strip(): float(p.split(";dur=")[1]) / 1000
        for p in response.headers["server-timing"].split(",")
    }
    return {
        "livez_max_s": max(latencies),
        "livez_median_s": statistics.median(latencies),
        "livez_polls": len(latencies),
        "request_wall_s": wall_s,
        "server_encode_s": timing.get("encode"),
        "answer_bytes": len(response.content),
        "_answer": response.content,
    }


def tensors(answer: bytes) -> dict:
    return {o["name"]: o["data"] for o in json.loads(answer)["outputs"]}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--before", default=DEFAULT_BEFORE, help="git revision of the 'before' code")
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--json", type=Path, default=None, help="write the results here")
    args = parser.parse_args(argv)

    from support_service import FULL_GRID, MINIMAL_REFINER, REFINER_NAME, build_tiny_repository

    work = Path(tempfile.mkdtemp(prefix="gssc-livez-bench-"))
    repository = build_tiny_repository(work / "models", FULL_GRID, refiner_overrides=MINIMAL_REFINER)
    (work / "before").mkdir()
    before_commit = extract(args.before, work / "before")
    after_commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True).stdout.strip()
    servers = {
        "before": Server("before", work / "before", repository, work),
        "after": Server("after", REPO, repository, work),
    }
    occupancy = np.zeros(FULL_GRID, dtype=bool)
    occupancy[:64, :, :3] = True  # a ground slab
    packed = np.packbits(occupancy.reshape(-1))
    request = {
        "parameters": {"steps": 1},
        "inputs": [{"name": "occupancy", "datatype": "UINT8", "shape": [1, packed.size], "data": packed.tolist()}],
        "outputs": [{"name": n, "parameters": {"binary_data": False}} for n in OUTPUTS],
    }
    rounds = []
    try:
        for server in servers.values():
            server.wait_ready()
        for server in servers.values():  # one untimed answer each: first-call costs out of the way
            one_round(server, request, REFINER_NAME)
        for r in range(args.rounds):
            order = ("before", "after") if r % 2 == 0 else ("after", "before")
            result = {name: one_round(servers[name], request, REFINER_NAME) for name in order}
            if r == 0:
                same = tensors(result["before"]["_answer"]) == tensors(result["after"]["_answer"])
                if not same:
                    raise AssertionError("the two servers answered different tensors")
            for name in order:
                result[name].pop("_answer")
            result["order"] = list(order)
            result["ratio_livez_max"] = result["before"]["livez_max_s"] / result["after"]["livez_max_s"]
            rounds.append(result)
            print(
                f"round {r}: /livez max before {result['before']['livez_max_s'] * 1000:.0f} ms, after "
                f"{result['after']['livez_max_s'] * 1000:.0f} ms, ratio {result['ratio_livez_max']:.1f} "
                f"(answer {result['after']['answer_bytes'] / 1e6:.1f} MB)",
                flush=True,
            )
    finally:
        for server in servers.values():
            server.stop()

    ratios = [r["ratio_livez_max"] for r in rounds]
    summary = {
        "benchmark": "deploy/livez_during_encode.py",
        "what": "/livez latency (polled back to back) during one OIP answer with labels + confidence as JSON "
        "tensors at 256x256x32; before = the code at --before, after = this checkout; paired per round",
        "before_commit": before_commit,
        "after_commit": after_commit,
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "python": platform.python_version()},
        "server": {
            "execution_path": "eager",
            "torch_threads": 1,
            "model": "tiny random-weight S2D2 (MINIMAL_REFINER) + LMSCNet-SS, tests/support_service.py",
            "steps": 1,
            "outputs": list(OUTPUTS),
        },
        "rounds": rounds,
        "median_before_livez_max_s": statistics.median(r["before"]["livez_max_s"] for r in rounds),
        "median_after_livez_max_s": statistics.median(r["after"]["livez_max_s"] for r in rounds),
        "median_ratio_livez_max": statistics.median(ratios),
        "ratio_spread": {"min": min(ratios), "max": max(ratios)},
        "answer_bytes": rounds[0]["after"]["answer_bytes"],
    }
    print(json.dumps({k: v for k, v in summary.items() if k != "rounds"}, indent=2))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(summary, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
