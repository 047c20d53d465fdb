"""The hostile-input corpus (tests/support_corpus.py) against the real Triton Inference Server serving
``gssc export triton --pipeline`` and against ``gssc serve``, on the same tiny random-weight models
(tests/support_service.py) and the small 32 x 32 x 16 grid, both on loopback: every case sent to
both, each answer classified (HTTP 2xx / the 4xx code / 5xx / hang / connection error; gRPC the
status code's name), side by side with the known reasons for the differences.

    python deploy/error_corpus.py [--out docs/results/error_corpus] [--timeout-s 10] [--random 200]

Writes OUT/error_corpus.json (every case: both classes, both messages, seconds) and
OUT/error_corpus.md (the table), with the date and the machine (clients.bench.client_machine()).
Exits 1 when a case Triton refuses as the client's fault gets a server fault (5xx, hang, dropped
connection, INTERNAL/UNKNOWN) from ``gssc serve``, or when ``gssc serve`` answers any server fault.
"""

from __future__ import annotations

import argparse
import collections
import datetime
import json
import logging
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))

log = logging.getLogger("error_corpus")


def start_servers(workdir: Path, threads: int):
    """(Triton, gssc serve) on the same tiny small-grid models; both started, both ready."""
    from support_servers import export_pipeline, launch_service, start_triton
    from support_service import SMALL_GRID, build_tiny_repository

    repository = build_tiny_repository(workdir / "models", SMALL_GRID)
    export_pipeline(workdir / "triton-repo", repository)
    (workdir / "gssc").mkdir()
    (workdir / "triton").mkdir()
    gssc = launch_service(
        repository, workdir / "gssc", grid_shape=SMALL_GRID, warmup_runs=0, torch_threads=threads, grpc=True
    )
    try:
        triton = start_triton(workdir / "triton-repo", workdir / "triton", threads=threads)
    except BaseException:
        gssc.stop()
        raise
    try:
        gssc.wait_ready()
    except BaseException:
        gssc.stop()
        triton.stop()
        raise
    return triton, gssc


def summary(rows) -> dict:
    """Counts: cases, agreement, what the differences are, and each pair of classes that differ."""
    from support_corpus import is_client_error, is_server_fault

    def ok(kind: str) -> bool:
        return kind in ("2xx", "OK")

    pairs = collections.Counter((r.protocol, r.triton.kind, r.gssc.kind) for r in rows if r.agreement != "same")
    notes = {}
    for r in rows:
        if r.agreement != "same":
            notes.setdefault((r.protocol, r.triton.kind, r.gssc.kind), set()).add(r.why)
    differ = [r for r in rows if r.agreement == "differ"]
    return {
        "cases": len(rows),
        "http_cases": sum(r.protocol == "http" for r in rows),
        "grpc_cases": sum(r.protocol == "grpc" for r in rows),
        "agreement": dict(collections.Counter(r.agreement for r in rows)),
        "triton_server_faults": sum(is_server_fault(r.triton.kind) for r in differ),
        "gssc_stricter": sum(ok(r.triton.kind) and is_client_error(r.gssc.kind) for r in differ),
        "gssc_more_lenient": sum(is_client_error(r.triton.kind) and ok(r.gssc.kind) for r in differ),
        "unexplained": sum(not r.why for r in rows if r.agreement != "same"),
        "differences": [
            {
                "protocol": p,
                "triton": t,
                "gssc": g,
                "agreement": next(r.agreement for r in rows if (r.protocol, r.triton.kind, r.gssc.kind) == (p, t, g)),
                "cases": n,
                "why": sorted(notes[(p, t, g)]),
            }
            for (p, t, g), n in sorted(pairs.items())
        ],
    }


def violations(rows) -> list:
    """The rows that break the rule: gssc never faults, above all not where Triton blames the client."""
    from support_corpus import is_server_fault

    return [r for r in rows if is_server_fault(r.gssc.kind)]


def markdown(report: dict, rows) -> str:
    def cell(text: str) -> str:
        return text.replace("|", "\\|").replace("\n", " ")

    s = report["summary"]
    machine = report["machine"]
    lines = [
        "# The error corpus: Triton and gssc serve side by side",
        "",
        f"Measured {report['date']} on {machine['processor']} ({machine['cpu_count']} cores), "
        f"Triton Inference Server {report['triton_version']} (the `nvidia-pytriton` wheel) serving "
        "`gssc export triton --pipeline` and `gssc serve`, on the same tiny random-weight models at the "
        "32 x 32 x 16 grid, both on loopback; per-request timeout "
        f"{report['timeout_s']:g} s. Cases: tests/support_corpus.py; run: `python deploy/error_corpus.py`.",
        "",
        f"{s['cases']} cases ({s['http_cases']} HTTP, {s['grpc_cases']} gRPC): "
        + ", ".join(f"{n} {k}" for k, n in sorted(s["agreement"].items()))
        + f". Of those that differ, {s['triton_server_faults']} are Triton's server faults (5xx, a crash, "
        f"INTERNAL) where gssc serve refuses or answers the request, {s['gssc_stricter']} gssc serve refusing "
        f"what Triton accepts, {s['gssc_more_lenient']} gssc serve accepting what Triton refuses. gssc serve "
        f"server faults (5xx, hang, connection error, crash, INTERNAL / UNKNOWN): {report['gssc_server_faults']}; "
        f"differences without a known reason: {s['unexplained']}; Triton restarted after a crash: "
        f"{report['triton_restarts']}.",
        "",
        "Classes: HTTP `2xx`, the 4xx code, `5xx:<code>`, `hang` (no answer within the timeout), `connection "
        "error`, `crash` (the process died on the case); gRPC the status code, `hang`, `crash`. Agreement: "
        "`same` class, `both refuse` (both blame the request, with different codes), `differ`.",
        "",
        "## Differences by class",
        "",
        "| protocol | Triton | gssc serve | agreement | cases | why |",
        "|---|---|---|---|---|---|",
        *(
            f"| {d['protocol']} | {d['triton']} | {d['gssc']} | {d['agreement']} | {d['cases']} | "
            + cell("<br>".join(w for w in d["why"] if w) or "-")
            + " |"
            for d in s["differences"]
        ),
        "",
        "## Every case",
        "",
        "| protocol | case | Triton | gssc serve | agreement | why |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r.protocol} | {cell(r.case[:160])} | {r.triton.kind} | {r.gssc.kind} | {r.agreement} | {cell(r.why)} |"
        )
    return "\n".join(lines) + "\n"


def triton_version(triton) -> str:
    import httpx

    return httpx.get(f"{triton.url}/v2", timeout=10).json().get("version", "?")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=REPO / "docs" / "results" / "error_corpus")
    parser.add_argument("--timeout-s", type=float, default=10.0, help="per request; no answer is class 'hang'")
    parser.add_argument("--random", type=int, default=200, help="random multi-field fuzz mutations (seeded)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads of each server")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    logging.getLogger("httpx").setLevel(logging.WARNING)
    log.info("error corpus: %s", vars(args))
    from tqdm import tqdm

    import support_corpus as corpus
    from clients.bench import client_machine

    http, grpc_ = corpus.http_cases(random_count=args.random), corpus.grpc_cases()
    workdir = Path(tempfile.mkdtemp(prefix="gssc-error-corpus-"))
    triton, gssc = start_servers(workdir, args.threads)
    tritons = [triton]

    def restart():
        """A new Triton on the same export, after one died on a case."""
        from support_servers import start_triton

        folder = workdir / f"triton-{len(tritons)}"
        folder.mkdir()
        log.warning("Triton died; restarting it (%d so far)", len(tritons))
        tritons.append(start_triton(workdir / "triton-repo", folder, threads=args.threads))
        return tritons[-1]

    try:
        version = triton_version(triton)
        with tqdm(total=len(http) + len(grpc_), unit="case") as bar:
            rows = corpus.run(
                http,
                grpc_,
                triton,
                gssc,
                timeout_s=args.timeout_s,
                restart_triton=restart,
                progress=lambda _: bar.update(),
            )
    finally:
        gssc.stop()
        for server in tritons:
            server.stop()
    bad = violations(rows)
    report = {
        "date": datetime.date.today().isoformat(),
        "machine": client_machine(),
        "triton_version": version,
        "timeout_s": args.timeout_s,
        "random_mutations": args.random,
        "summary": summary(rows),
        "gssc_server_faults": len(bad),
        "triton_restarts": len(tritons) - 1,
        "rows": [
            {
                "protocol": r.protocol,
                "case": r.case,
                "triton": r.triton.kind,
                "gssc": r.gssc.kind,
                "agreement": r.agreement,
                "why": r.why,
                "triton_detail": r.triton.detail[:160],
                "gssc_detail": r.gssc.detail[:160],
                "triton_s": round(r.triton.seconds, 4),
                "gssc_s": round(r.gssc.seconds, 4),
            }
            for r in rows
        ],
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "error_corpus.json").write_text(json.dumps(report, indent=1, ensure_ascii=True) + "\n")
    (args.out / "error_corpus.md").write_text(markdown(report, rows))
    log.info("summary: %s", json.dumps(report["summary"]))
    for r in bad:
        log.error(
            "gssc serve fault: %s %s: %s (%s); Triton %s", r.protocol, r.case, r.gssc.kind, r.gssc.detail, r.triton.kind
        )
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
