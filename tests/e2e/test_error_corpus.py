"""The hostile-input corpus (tests/support_corpus.py) against the REAL Triton Inference Server serving
``gssc export triton --pipeline`` and a REAL ``gssc serve``, on the same tiny random-weight models at
the small grid: every hand-made HTTP case, a fixed sample of the type-confusion fuzz and every gRPC
case, each sent to both (a case that kills Triton restarts it: one does, a shape of 2**40 elements).

- ``gssc serve`` never answers a server fault (5xx, a hang, a dropped connection, gRPC INTERNAL /
  UNKNOWN), above all not where Triton refuses the request as the client's fault;
- where Triton refuses and ``gssc serve`` answers 2xx / OK, the difference is a known one
  (:data:`support_corpus.KNOWN_DIFFERENCES` says why);
- ``gssc serve`` logs no traceback and still serves.

deploy/error_corpus.py runs the whole corpus and writes docs/results/error_corpus/.
"""

from __future__ import annotations

import httpx
import pytest

import support_corpus as corpus
from support_servers import export_pipeline, launch_service, start_triton
from support_service import SMALL_GRID, build_tiny_repository

pytestmark = pytest.mark.slow

FUZZ_SAMPLE = 150  # of about 670 type-confusion cases; every hand-made HTTP case (about 180) is sent
TIMEOUT_S = 10.0


@pytest.fixture(scope="module")
def servers(tmp_path_factory):
    """(Triton, gssc serve) on the same small-grid export, one torch thread each, started together."""
    repository = build_tiny_repository(tmp_path_factory.mktemp("models"), SMALL_GRID)
    export = tmp_path_factory.mktemp("triton-repo")
    export_pipeline(export, repository)
    gssc = launch_service(
        repository,
        tmp_path_factory.mktemp("gssc"),
        grid_shape=SMALL_GRID,
        warmup_runs=0,
        torch_threads=1,
        grpc=True,
    )
    tritons = []
    try:
        tritons.append(start_triton(export, tmp_path_factory.mktemp("triton"), threads=1))
        gssc.wait_ready()

        def restart():
            tritons.append(start_triton(export, tmp_path_factory.mktemp("triton"), threads=1))
            return tritons[-1]

        yield tritons[0], gssc, restart
    finally:
        gssc.stop(timeout_s=10)
        for triton in tritons:
            triton.stop()


@pytest.fixture(scope="module")
def rows(servers) -> list[corpus.Row]:
    triton, gssc, restart = servers
    cases = corpus.http_cases()
    hand_made = [c for c in cases if not c.name.startswith("fuzz ")]
    http = hand_made + corpus.sample([c for c in cases if c.name.startswith("fuzz ")], FUZZ_SAMPLE)
    return corpus.run(http, corpus.grpc_cases(), triton, gssc, timeout_s=TIMEOUT_S, restart_triton=restart)


def table(rows) -> str:
    return "\n".join(
        f"{r.protocol} {r.case}: Triton {r.triton.kind}, gssc {r.gssc.kind} ({r.gssc.detail})" for r in rows
    )


def test_the_sample_reaches_both_sides_of_both_servers(rows):
    assert len(rows) > 300
    for side in ("triton", "gssc"):
        kinds = {getattr(r, side).kind for r in rows}
        assert {"2xx", "400", "OK", "INVALID_ARGUMENT", "NOT_FOUND"} <= kinds, (side, kinds)


def test_gssc_serve_never_faults_where_triton_blames_the_request(rows):
    broken = [r for r in rows if corpus.is_client_error(r.triton.kind) and corpus.is_server_fault(r.gssc.kind)]
    assert not broken, table(broken)


def test_gssc_serve_never_faults_at_all(rows):
    broken = [r for r in rows if corpus.is_server_fault(r.gssc.kind)]
    assert not broken, table(broken)


def test_where_triton_refuses_and_gssc_serve_answers_the_difference_is_known(rows):
    lenient = [r for r in rows if corpus.is_client_error(r.triton.kind) and r.gssc.kind in ("2xx", "OK")]
    unexplained = [r for r in lenient if not r.why]
    assert not unexplained, table(unexplained)


def test_gssc_serve_logged_no_traceback_and_still_serves(rows, servers):
    _, gssc, _ = servers
    assert gssc.alive()
    log = gssc.log()
    assert "Traceback" not in log and "unhandled error" not in log, log[-4000:]
    good = next(c for c in corpus.http_cases() if c.name == "good binary occupancy")
    response = httpx.post(f"{gssc.url}{good.path}", headers=dict(good.headers), content=good.body, timeout=60)
    assert response.status_code == 200, response.text[:300]
