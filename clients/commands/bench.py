"""`gssc bench`: closed- or open-loop load on a running server; latency percentiles, throughput,
per-stage breakdown from /metrics, DW-VRU-IoU at the measured rate; JSON + PNG."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import numpy as np

from clients.errors import UsageError
from models.tta import TTA_MODES

log = logging.getLogger(__name__)


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("bench", help="load-test a running server (latency, throughput, stages, DW-VRU-IoU)")
    p.add_argument(
        "--server", required=True, help="server URL or HOST:PORT, e.g. http://127.0.0.1:8000 or 127.0.0.1:8000"
    )
    p.add_argument(
        "--concurrency",
        type=int,
        default=None,
        help="closed loop: clients sending back to back (default 1); open loop: most requests in flight "
        "(default: no cap; capped requests are counted as dropped, never sent)",
    )
    amount = p.add_mutually_exclusive_group()
    amount.add_argument("--requests", type=int, default=None, help="requests to send in all (default 20)")
    amount.add_argument("--duration", type=float, default=None, help="seconds to run instead")
    p.add_argument("--rate", type=float, default=None, help="open loop: requests per second (default: closed loop)")
    p.add_argument("--model", default=None, help="refiner name (default: the server's)")
    p.add_argument("--steps", type=int, default=None, help="refiner steps N")
    p.add_argument("--tta", default=None, choices=TTA_MODES)
    p.add_argument("--sweep", type=Path, nargs="+", help="packed sweep file(s) voxels/NNNNNN.bin to send")
    p.add_argument("--dataset", type=Path, help="send the sweeps of this SemanticKITTI root instead (--split)")
    p.add_argument("--split", default="valid", help="split of --dataset (default valid)")
    p.add_argument(
        "--synthetic",
        type=float,
        default=None,
        metavar="DENSITY",
        help="send seeded random occupancy of this density at the server's grid (load only)",
    )
    p.add_argument("--token", default=None, help="bearer token")
    p.add_argument(
        "--protocol",
        default="rest",
        choices=("rest", "oip", "grpc"),
        help="rest: POST /v1/complete; oip: the Open Inference Protocol over HTTP; grpc: the KServe v2 "
        "gRPC protocol at --grpc (default rest)",
    )
    p.add_argument(
        "--grpc",
        default=None,
        metavar="grpc://HOST:PORT",
        help="the gRPC server for --protocol grpc (default: --server's host, port 8001)",
    )
    p.add_argument(
        "--out", type=Path, default=Path("bench"), help="folder for bench.json and bench.png (default ./bench)"
    )
    p.add_argument(
        "--reference",
        default=None,
        metavar="URL",
        help="compare --server with this server instead: the same requests one at a time, interleaved "
        "(--requests pairs); writes paired.json with the median latency ratio and the per-stage table",
    )
    p.set_defaults(func=run)


def _payloads(args, grid: tuple[int, int, int]) -> list[dict]:
    from models.semkitti import list_frames, read_bits

    if args.sweep:
        occs = [read_bits(p) for p in args.sweep]
    elif args.dataset:
        occs = [read_bits(f.occupancy_path) for f in list_frames(args.dataset, args.split)[:16]]
    else:
        density = 0.02 if args.synthetic is None else args.synthetic
        if args.synthetic is None:
            log.warning(
                "no --sweep/--dataset: sending seeded random occupancy (density %.3f) at grid %s", density, grid
            )
        rng = np.random.default_rng(0)
        occs = [rng.random(grid) < density for _ in range(4)]
    for occ in occs:
        if occ.shape != tuple(grid):
            raise ValueError(f"sweep grid {occ.shape} differs from the server's grid {tuple(grid)}")
    return [{"occupancy": o} for o in occs]


def _grpc_url(args) -> str | None:
    if args.protocol != "grpc":
        return None
    if args.grpc:
        return args.grpc
    from urllib.parse import urlsplit

    return f"grpc://{urlsplit(args.server).hostname or '127.0.0.1'}:8001"


def _server_failure(exc: Exception) -> int:
    """A server that refused the request's input (HTTP 4xx: a bad token, model or step count) is a usage
    error (exit 2); one that never became ready or failed (timeout, HTTP 5xx) failed the run (exit 1)."""
    from clients.client import GSSCError

    if isinstance(exc, GSSCError) and 400 <= exc.status < 500:
        raise UsageError(str(exc)) from None
    print(f"gssc bench: {exc}", file=sys.stderr)
    return 1


def run(args: argparse.Namespace) -> int:
    from clients.bench import BenchConfig, run_bench, summary_lines, write_report
    from clients.client import GSSCClient, GSSCError, server_url

    logging.getLogger("httpx").setLevel(logging.WARNING)  # one INFO line per request otherwise
    try:  # host:port as Triton's tools take it; an address no HTTP request can reach fails here, at once
        args.server = server_url(args.server)
        args.reference = server_url(args.reference) if args.reference else args.reference
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if args.requests is None and args.duration is None:
        args.requests = 20
    cfg = BenchConfig(
        server=args.server,
        concurrency=args.concurrency,
        requests=args.requests,
        duration_s=args.duration,
        rate=args.rate,
        steps=args.steps,
        tta=args.tta,
        model=args.model,
        token=args.token,
        protocol=args.protocol,
        grpc_url=_grpc_url(args),
    )
    if args.reference:
        return run_paired_command(args)
    try:
        cfg.validate()
        with GSSCClient(args.server, token=args.token) as c:
            c.wait_ready(timeout_s=120)
            grid = tuple(c.models()["grid"])
        report = run_bench(cfg, _payloads(args, grid))
    except (ValueError, FileNotFoundError) as exc:
        raise UsageError(str(exc)) from None
    except (GSSCError, TimeoutError) as exc:
        return _server_failure(exc)
    for line in summary_lines(report):
        print(line)
    json_path, png_path = write_report(report, args.out)
    print(json.dumps({"json": str(json_path), "plot": str(png_path)}))
    return 0 if report["server_count_matches"] else 1


def run_paired_command(args: argparse.Namespace) -> int:
    from clients.bench import paired_summary_lines, run_paired
    from clients.client import GSSCClient, GSSCError

    if args.protocol != "rest" or args.rate or args.duration or (args.concurrency or 1) != 1:
        raise UsageError(
            "--reference compares REST requests one at a time: no --protocol, --rate, --duration or --concurrency"
        )
    try:
        with GSSCClient(args.server, token=args.token) as c:
            c.wait_ready(timeout_s=600)
            grid = tuple(c.models()["grid"])
        report = run_paired(
            args.server,
            args.reference,
            _payloads(args, grid),
            args.requests,
            steps=args.steps,
            model=args.model,
            token=args.token,
        )
    except (ValueError, FileNotFoundError) as exc:
        raise UsageError(str(exc)) from None
    except (GSSCError, TimeoutError) as exc:
        return _server_failure(exc)
    for line in paired_summary_lines(report):
        print(line)
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "paired.json"
    path.write_text(json.dumps(report, indent=2))
    print(json.dumps({"json": str(path), "ratio_median": report["ratio_median"]}))
    return 0
