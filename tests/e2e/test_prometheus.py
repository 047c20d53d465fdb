"""The shipped monitoring against a REAL Prometheus (Debian's build: ``make prometheus``) scraping a
REAL ``gssc serve`` process (32 x 32 x 16 grid, tiny random-weight models, gRPC on) on loopback:

- ``promtool check config`` accepts ``deploy/prometheus/prometheus.yml`` and ``promtool check rules``
  the shipped rule files;
- Prometheus runs the shipped scrape job and rule files (scrape and evaluation every 1 s, the target
  the test's service) and every rule loads and evaluates without an error;
- the service is scraped while it warms up (``warmup_delay_s``): the readiness probe answers 503,
  one REST and one gRPC inference request are rejected (503, UNAVAILABLE), twice, a scrape apart
  (a counter's first sample is not an increase to ``rate``); ``GsscNotReady``'s expression returns
  the instance meanwhile; then REST ``/v1/complete``, the Open Inference Protocol over HTTP
  (``tritonclient.http``) and gRPC (``tritonclient.grpc``) are answered, and each answers a bad
  request (4xx, INVALID_ARGUMENT);
- every PromQL expression of the Grafana dashboard and every rule expression, read from the shipped
  files, returns at least one series through ``/api/v1/query``; the request panel sees all three
  protocols, the rejections panel the rejections and none of the probes' 503s, the batch-size median
  of batches of one request reads 1.

Grafana's variables: ``$job`` and ``$model`` take their ``allValue`` from the dashboard (``All``), and
``$__rate_interval`` is ``2m``: Grafana makes it at least four scrape intervals (about 1 m for an hour's
view at the shipped 15 s); 2 m holds every sample of this test.

Alert expressions are ``measure <comparison> threshold``; a quiet alert returns no series by design.
So for each alert both sides are evaluated on their own (the measure, and the threshold where it is a
query: the latency objective) and must return series; the whole expression must then be quiet after
the traffic for every alert but the rejection ratio's: the target is up and ready, no request failed
on the server's side (the bad requests are the clients' errors, which the error ratio leaves out: it
reads 0), the queue is empty and the tiny models answer far under the objective. The rejection ratio
is the one the test drives: its rejections are a large share of its few requests (it reads above 0
and may well be pending). ``GsscNotReady`` is checked loud during the warm-up.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
import yaml

from support_service import OCTET_STREAM, REFINER_NAME, SMALL_GRID, free_port, sparse_occupancy

pytestmark = pytest.mark.slow
tritonclient_grpc = pytest.importorskip("tritonclient.grpc", reason="tritonclient[grpc] is a test extra")
tritonclient_http = pytest.importorskip("tritonclient.http", reason="tritonclient[http] is a test extra")
from tritonclient.utils import InferenceServerException  # noqa: E402

PROMETHEUS, PROMTOOL = shutil.which("prometheus"), shutil.which("promtool")
if not (PROMETHEUS and PROMTOOL):
    if os.environ.get("GSSC_REQUIRE_PROMETHEUS") == "1":  # set by `make test`, which installs them first
        raise RuntimeError("prometheus / promtool not on PATH although `make prometheus` ran")
    pytest.skip(
        "Debian's prometheus and promtool are not installed: `make prometheus` installs them (`make test` does)",
        allow_module_level=True,
    )

REPO = Path(__file__).resolve().parents[2]
PROMETHEUS_DIR = REPO / "deploy" / "prometheus"
DASHBOARD = REPO / "deploy" / "grafana" / "gssc-dashboard.json"
RATE_INTERVAL = "2m"
SCRAPE_S = 1.0
WARMUP_S = 20.0  # the rejections are sent within it (a few scrapes); the test fails if it ran out first
OBJECTIVE_S = 12.5
TIMEOUT_S = 60.0  # any one wait: Prometheus ready, a series showing up, the service ready
ROUNDS = 3  # answered requests per protocol, a scrape apart
METHOD = "/inference.GRPCInferenceService/"
INFER_ROUTES = {
    ("http", "/v1/complete"),
    ("http", "/v2/models/{name}/infer"),
    ("grpc", METHOD + "ModelInfer"),
}
PROBE_ROUTES = ("/livez", "/readyz", "/v2/health/live", "/v2/health/ready")
JOB = yaml.safe_load((PROMETHEUS_DIR / "prometheus.yml").read_text())["scrape_configs"][0]["job_name"]
QUIET_BY_TRAFFIC = "GsscHighRejectionRatio"  # the one alert this test's rejections may set off


# ---------------------------------------------------------------------------------------------
# The shipped files


def rule_files() -> list[Path]:
    """The rule files the shipped prometheus.yml loads (its ``rule_files`` globs)."""
    config = yaml.safe_load((PROMETHEUS_DIR / "prometheus.yml").read_text())
    return sorted(f for pattern in config["rule_files"] for f in PROMETHEUS_DIR.glob(pattern))


def rules() -> list[dict]:
    return [r for path in rule_files() for g in yaml.safe_load(path.read_text())["groups"] for r in g["rules"]]


def dashboard_targets() -> list[tuple[str, str]]:
    """(panel title, expression with Grafana's variables substituted) for every dashboard target."""
    dash = json.loads(DASHBOARD.read_text())
    values = {"__rate_interval": RATE_INTERVAL}
    for var in dash["templating"]["list"]:
        if var["type"] == "query":
            assert var.get("includeAll") and var.get("allValue"), var["name"]
            values[var["name"]] = var["allValue"]
    out = []
    for panel in dash["panels"]:
        for target in panel["targets"]:
            expr = re.sub(r"\$\{?(\w+)\}?", lambda m: values[m.group(1)], target["expr"])
            out.append((panel["title"], expr))
    return out


def panel_exprs(title_start: str) -> list[str]:
    found = [e for title, e in dashboard_targets() if title.startswith(title_start)]
    assert found, f"no dashboard panel titled {title_start!r}..."
    return found


def split_comparison(expr: str) -> tuple[str, str]:
    """An alert expression ``measure <op> [on/ignoring (...)] [group_left/right (...)] threshold`` ->
    (measure, threshold), at its one top-level comparison."""
    depth, quote, i = 0, None, 0
    while i < len(expr):
        c = expr[i]
        if quote:
            quote = None if c == quote and expr[i - 1] != "\\" else quote
        elif c in "\"'`":
            quote = c
        elif c in "([{":
            depth += 1
        elif c in ")]}":
            depth -= 1
        elif depth == 0:
            op = re.match(r"==|!=|>=|<=|>|<", expr[i:])
            if op:
                right = expr[i + len(op.group()) :]
                right = re.sub(
                    r"^\s*(bool\s*)?((on|ignoring)\s*\([^)]*\)\s*)?((group_left|group_right)\s*(\([^)]*\))?)?",
                    "",
                    right,
                )
                return expr[:i].strip(), right.strip()
        i += 1
    raise AssertionError(f"no comparison in the alert expression {expr!r}")


# ---------------------------------------------------------------------------------------------
# Prometheus


class Prometheus:
    def __init__(self, url: str, process: subprocess.Popen, log_path: Path):
        self.url, self.process, self.log_path = url, process, log_path

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")[-4000:]

    def query(self, expr: str) -> list[dict]:
        response = httpx.get(f"{self.url}/api/v1/query", params={"query": expr}, timeout=10)
        body = response.json()
        assert response.status_code == 200 and body["status"] == "success", (expr, body)
        return body["data"]["result"]

    def wait_for(self, expr: str, what: str) -> list[dict]:
        """Poll ``expr`` until it returns a series (``TIMEOUT_S``)."""
        deadline = time.monotonic() + TIMEOUT_S
        while time.monotonic() < deadline:
            result = self.query(expr)
            if result:
                return result
            time.sleep(SCRAPE_S / 4)
        raise TimeoutError(f"Prometheus did not see {what} within {TIMEOUT_S:.0f} s ({expr}):\n{self.log()}")


def values(result: list[dict]) -> dict[tuple, float]:
    return {tuple(sorted(s["metric"].items())): float(s["value"][1]) for s in result}


def by(result: list[dict], *labels: str) -> dict[tuple, float]:
    return {tuple(s["metric"].get(k, "") for k in labels): float(s["value"][1]) for s in result}


def start_prometheus(workdir: Path, target: str) -> Prometheus:
    """A Prometheus on ``workdir`` running the shipped scrape job against ``target`` and the shipped
    rule files, scraping and evaluating every second; ready (``/-/ready``)."""
    shipped = yaml.safe_load((PROMETHEUS_DIR / "prometheus.yml").read_text())
    (job,) = shipped["scrape_configs"]
    job["static_configs"] = [{"targets": [target]}]
    config = {
        "global": {"scrape_interval": f"{SCRAPE_S:g}s", "evaluation_interval": f"{SCRAPE_S:g}s"},
        "rule_files": [str(PROMETHEUS_DIR / pattern) for pattern in shipped["rule_files"]],
        "scrape_configs": [job],
    }
    (workdir / "prometheus.yml").write_text(yaml.safe_dump(config))
    url = f"http://127.0.0.1:{free_port()}"
    log_path = workdir / "prometheus.log"
    with open(log_path, "wb") as log:
        process = subprocess.Popen(
            [
                PROMETHEUS,
                f"--config.file={workdir / 'prometheus.yml'}",
                f"--storage.tsdb.path={workdir / 'data'}",
                f"--web.listen-address={url.removeprefix('http://')}",
                "--log.level=warn",
            ],
            stdout=log,
            stderr=subprocess.STDOUT,
        )
    prometheus = Prometheus(url, process, log_path)
    deadline = time.monotonic() + TIMEOUT_S
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise RuntimeError(f"prometheus exited with {process.returncode}:\n{prometheus.log()}")
        try:
            if httpx.get(f"{url}/-/ready", timeout=2).status_code == 200:
                return prometheus
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    stop(process)
    raise TimeoutError(f"prometheus was not ready within {TIMEOUT_S:.0f} s:\n{prometheus.log()}")


def stop(process: subprocess.Popen) -> None:
    if process.poll() is None:
        process.send_signal(signal.SIGTERM)
        try:
            process.wait(15)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(10)


# ---------------------------------------------------------------------------------------------
# The service and its traffic


@pytest.fixture(scope="module")
def service(start_service, tiny_repository_small_grid):
    return start_service(
        tiny_repository_small_grid,
        wait_ready=False,  # back as soon as the port answers: Prometheus scrapes the warm-up too
        grid_shape=SMALL_GRID,
        warmup_runs=0,
        warmup_delay_s=WARMUP_S,
        torch_threads=1,
        max_batch_size=4,
        latency_objective_s=OBJECTIVE_S,
        grpc=True,
    )


@pytest.fixture(scope="module")
def prometheus(service, tmp_path_factory):
    prometheus = start_prometheus(tmp_path_factory.mktemp("prometheus"), f"127.0.0.1:{service.port}")
    yield prometheus
    stop(prometheus.process)


def packed_occupancy(seed: int) -> np.ndarray:
    return np.packbits(sparse_occupancy(SMALL_GRID, seed=seed).reshape(-1))


def rest(service, body: bytes) -> int:
    response = httpx.post(
        f"{service.url}/v1/complete", content=body, params={"steps": 1}, headers=OCTET_STREAM, timeout=60
    )
    return response.status_code


def oip(client, packed: np.ndarray) -> None:
    occupancy = tritonclient_http.InferInput("occupancy", [1, packed.size], "UINT8")
    occupancy.set_data_from_numpy(packed[None], binary_data=True)
    result = client.infer(
        REFINER_NAME,
        [occupancy],
        outputs=[tritonclient_http.InferRequestedOutput("labels", binary_data=True)],
        parameters={"steps": 1},
    )
    assert result.as_numpy("labels").shape == (1, *SMALL_GRID)


def grpc_status(client, packed: np.ndarray, name: str = "occupancy") -> str:
    tensor = tritonclient_grpc.InferInput(name, [1, packed.size], "UINT8")
    tensor.set_data_from_numpy(packed[None])
    try:
        client.infer(REFINER_NAME, [tensor], outputs=[tritonclient_grpc.InferRequestedOutput("labels")])
    except InferenceServerException as exc:
        return str(exc.status()).removeprefix("StatusCode.")
    return "OK"


@pytest.fixture(scope="module")
def traffic(service, prometheus) -> dict:
    """Rejections during the warm-up, then answered and bad requests of all three protocols, all
    scraped; what the test saw on the way."""
    seen: dict = {}
    packed = packed_occupancy(seed=5)
    grpc_client = tritonclient_grpc.InferenceServerClient(url=f"127.0.0.1:{service.settings['grpc_port']}")
    http_client = tritonclient_http.InferenceServerClient(url=f"127.0.0.1:{service.port}")
    try:
        prometheus.wait_for(f'gssc_ready{{job="{JOB}"}} == 0', "the warming service scraped")
        (not_ready,) = [r for r in rules() if r.get("alert") == "GsscNotReady"]
        for attempt in range(2):  # a scrape apart: the second rejections are increases of the first series
            assert httpx.get(f"{service.url}/readyz", timeout=10).status_code == 503
            assert rest(service, packed.tobytes()) == 503, "warm-up ended early: raise WARMUP_S"
            assert grpc_status(grpc_client, packed) == "UNAVAILABLE"
            if attempt == 0:
                prometheus.wait_for(
                    f'gssc_requests_total{{route="{METHOD}ModelInfer", status="UNAVAILABLE"}}', "the first rejections"
                )
        seen["not_ready_alert"] = prometheus.query(not_ready["expr"])
        assert httpx.get(f"{service.url}/readyz", timeout=10).status_code == 503, "warm-up ended early"
        service.wait_ready(timeout_s=WARMUP_S + TIMEOUT_S)
        answered = 0
        for round_ in range(ROUNDS):
            assert rest(service, packed_occupancy(seed=round_).tobytes()) == 200
            oip(http_client, packed_occupancy(seed=10 + round_))
            assert grpc_status(grpc_client, packed_occupancy(seed=20 + round_)) == "OK"
            answered += 3
            if round_ < 2:  # the clients' errors, in two scrapes
                assert rest(service, b"\x00" * 3) == 400
                bad = httpx.post(f"{service.url}/v2/models/{REFINER_NAME}/infer", json={"inputs": []}, timeout=30)
                assert 400 <= bad.status_code < 500, bad.text
                assert grpc_status(grpc_client, packed, name="no-such-input") == "INVALID_ARGUMENT"
            time.sleep(SCRAPE_S * 1.2)
        # the last answers scraped, and the recording rules evaluated on them
        prometheus.wait_for(
            f'sum(gssc_stage_latency_seconds_count{{stage="total"}}) == {answered}', "every answered request"
        )
        time.sleep(SCRAPE_S * 1.5)
        prometheus.wait_for(
            f'gssc:inference_requests:rate5m{{route="{METHOD}ModelInfer", status="OK"}} > 0', "the recorded rates"
        )
    finally:
        grpc_client.close()
        http_client.close()
    seen["answered"] = answered
    return seen


# ---------------------------------------------------------------------------------------------
# Tests


def test_promtool_accepts_the_shipped_config_and_rules():
    config = subprocess.run(
        [PROMTOOL, "check", "config", str(PROMETHEUS_DIR / "prometheus.yml")], capture_output=True, text=True
    )
    assert config.returncode == 0, config.stdout + config.stderr
    files = rule_files()
    assert files == sorted((PROMETHEUS_DIR / "rules").glob("*.yml")) and files
    checked = subprocess.run([PROMTOOL, "check", "rules", *map(str, files)], capture_output=True, text=True)
    assert checked.returncode == 0, checked.stdout + checked.stderr
    assert checked.stdout.count("SUCCESS") == len(files)


def test_every_shipped_rule_loads_and_evaluates_without_error(prometheus, traffic):
    body = httpx.get(f"{prometheus.url}/api/v1/rules", timeout=10).json()
    loaded = {r["name"]: r for g in body["data"]["groups"] for r in g["rules"]}
    assert set(loaded) == {r.get("record") or r["alert"] for r in rules()}
    for name, rule in loaded.items():
        assert rule["health"] == "ok", (name, rule.get("lastError"))


def test_every_dashboard_expression_returns_data(prometheus, traffic):
    targets = dashboard_targets()
    assert len(targets) >= 12
    for title, expr in targets:
        assert "$" not in expr, expr
        assert prometheus.query(expr), f"panel {title!r}: no series for {expr}"


def test_every_recording_rule_returns_data(prometheus, traffic):
    recording = [r for r in rules() if "record" in r]
    assert recording
    for rule in recording:
        assert prometheus.query(rule["expr"]), f"{rule['record']}: no series for {rule['expr']}"
        assert prometheus.query(rule["record"]), f"{rule['record']} was not recorded"


def test_every_alert_measures_data_and_is_quiet_but_the_one_the_test_drives(prometheus, traffic):
    alerts = [r for r in rules() if "alert" in r]
    assert {a["alert"] for a in alerts} >= {
        "GsscNotReady",
        "GsscHighErrorRatio",
        "GsscHighRejectionRatio",
        "GsscQueueSaturated",
        "GsscLatencyOverObjective",
    }
    for alert in alerts:
        measure, threshold = split_comparison(alert["expr"])
        assert prometheus.query(measure), f"{alert['alert']}: no series for its measure {measure}"
        if not re.fullmatch(r"[-+]?[\d.eE]+", threshold):
            assert prometheus.query(threshold), f"{alert['alert']}: no series for its threshold {threshold}"
        if alert["alert"] != QUIET_BY_TRAFFIC:
            assert not prometheus.query(alert["expr"]), f"{alert['alert']} is not quiet: {alert['expr']}"
    # the clients' bad requests are not the service's errors; the rejections are counted
    assert list(values(prometheus.query("gssc:inference_error_ratio:rate5m")).values()) == [0.0]
    (rejected,) = values(prometheus.query("gssc:inference_rejection_ratio:rate5m")).values()
    assert 0 < rejected < 1


def test_the_not_ready_alert_returns_the_warming_instance(traffic):
    (series,) = traffic["not_ready_alert"]
    assert series["metric"]["job"] == JOB and float(series["value"][1]) == 0


def test_the_request_panel_sees_rest_oip_and_grpc(prometheus, traffic):
    (expr,) = panel_exprs("Inference requests per second")
    rates = by(prometheus.query(expr), "protocol", "route", "status")
    answered = {(p, r) for (p, r, s), v in rates.items() if s in ("200", "OK") and v > 0}
    assert answered == INFER_ROUTES, rates
    assert {(p, r) for p, r, _ in rates} == INFER_ROUTES  # no probe, metadata or /metrics route
    assert {s for _, _, s in rates} >= {"200", "400", "503", "OK", "INVALID_ARGUMENT", "UNAVAILABLE"}


def test_the_rejections_panel_counts_rejections_and_none_of_the_probes(prometheus, traffic):
    (expr,) = panel_exprs("Rejected / late requests")
    per_route = re.sub(r"^sum by \(([^)]*)\)", lambda m: f"sum by ({m.group(1)}, route)", expr)
    assert per_route != expr
    rates = by(prometheus.query(per_route), "protocol", "route", "status")
    assert rates[("http", "/v1/complete", "503")] > 0 and rates[("grpc", METHOD + "ModelInfer", "UNAVAILABLE")] > 0
    assert not {r for _, r, _ in rates} & set(PROBE_ROUTES), rates
    # the probes did answer 503 while the rates were taken: the panel leaves them out
    probes = by(
        prometheus.query(f'sum by (route) (increase(gssc_requests_total{{status="503"}}[{RATE_INTERVAL}]))'), "route"
    )
    assert probes.get(("/readyz",), 0) > 0 and probes.get(("/v2/health/ready",), 0) > 0, probes


def test_the_batch_size_median_of_single_request_batches_reads_one(prometheus, traffic):
    p50, p95 = panel_exprs("Batch size")
    assert list(values(prometheus.query(p50)).values()) == [1.0]
    (p95_value,) = values(prometheus.query(p95)).values()
    assert 1.0 <= p95_value < 1.5  # inside the bucket (0.5, 1.5] of size 1


def test_the_latency_panel_shows_the_refiner_and_the_configured_objective(prometheus, traffic):
    *quantiles, objective = panel_exprs("End-to-end latency")
    for expr in quantiles:
        (model,) = by(prometheus.query(expr), "model")
        assert model == (REFINER_NAME,)
    assert list(values(prometheus.query(objective)).values()) == [OBJECTIVE_S]
    counted = prometheus.query(f'gssc_stage_latency_seconds_count{{stage="total", model="{REFINER_NAME}"}}')
    assert [float(s["value"][1]) for s in counted] == [traffic["answered"]]
