"""The deployment files, checked against the real service: the manifests parse (PyYAML), their probes,
ports and scrape paths point at routes of the FastAPI app object (answered in-process: liveness 200,
readiness 503 before the models load), the dashboard only queries metrics the service declares, the
Ray job's command parses with the real `gssc` parser, the Dockerfile runs unprivileged with a
health check on a real route, and the Triton config names the exported ONNX graph's real tensors."""

from __future__ import annotations

import json
import re
import shlex
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from fastapi.testclient import TestClient

REPO = Path(__file__).resolve().parents[2]
DEPLOY = REPO / "deploy"


@pytest.fixture(scope="module")
def app():
    from service.app import create_app
    from service.settings import ServiceSettings

    return create_app(ServiceSettings())


def _get_paths(routes, prefix: str = "") -> set[str]:
    """Every GET path of the app, including routers FastAPI keeps as included-router wrappers."""
    paths = set()
    for r in routes:
        if hasattr(r, "original_router"):  # FastAPI >= 0.16x keeps included routers lazily
            paths |= _get_paths(r.original_router.routes, prefix + r.include_context.prefix)
        elif "GET" in (getattr(r, "methods", None) or set()):
            paths.add(prefix + r.path)
    return paths


@pytest.fixture(scope="module")
def get_routes(app):
    paths = _get_paths(app.routes)
    assert "/metrics" in paths
    return paths


@pytest.fixture(scope="module")
def http(app):
    return TestClient(
        app, base_url="http://localhost"
    )  # no `with`: the lifespan (model loading) does not run, as before warm-up


def _docs(name):
    return [d for d in yaml.safe_load_all((DEPLOY / "k8s" / name).read_text()) if d]


def _container(deployment):
    (container,) = deployment["spec"]["template"]["spec"]["containers"]
    return container


@pytest.mark.parametrize("name", ["deployment.yaml", "deployment-gpu.yaml"])
def test_deployment_probes_and_ports_point_at_real_routes(name, get_routes, http):
    from service.settings import ServiceSettings

    (dep,) = _docs(name)
    assert dep["kind"] == "Deployment" and dep["apiVersion"] == "apps/v1"
    pod = dep["spec"]["template"]
    assert dep["spec"]["selector"]["matchLabels"].items() <= pod["metadata"]["labels"].items()
    c = _container(dep)
    ports = {p["name"]: p["containerPort"] for p in c["ports"]}
    env = {e["name"]: e["value"] for e in c["env"]}
    assert int(env["GSSC_PORT"]) == ports["http"] and env["GSSC_HOST"] == "0.0.0.0"
    assert int(env["GSSC_GRPC_PORT"]) == ports["grpc"]
    # the compile cache on a writable volume (the root filesystem is read-only)
    mounts = {m["name"]: m["mountPath"] for m in c["volumeMounts"]}
    assert c["securityContext"]["readOnlyRootFilesystem"] is True
    assert any(env["GSSC_COMPILE_CACHE_DIR"].startswith(path + "/") for path in mounts.values())
    assert {v["name"] for v in pod["spec"]["volumes"]} >= set(mounts)
    assert set(env) <= {f"GSSC_{f.upper()}" for f in ServiceSettings.model_fields}, (
        "env names a setting that does not exist"
    )
    for probe in ("startupProbe", "readinessProbe", "livenessProbe"):
        get = c[probe]["httpGet"]
        assert get["port"] in ports and get["path"] in get_routes, (probe, get)
    assert http.get(c["livenessProbe"]["httpGet"]["path"]).status_code == 200
    ready = http.get(c["readinessProbe"]["httpGet"]["path"])
    assert ready.status_code == 503 and "error" in ready.json()  # not ready before the models are loaded
    ann = pod["metadata"]["annotations"]
    assert ann["prometheus.io/path"] in get_routes and int(ann["prometheus.io/port"]) == ports["http"]
    assert http.get(ann["prometheus.io/path"]).status_code == 200
    assert c["resources"]["requests"]["cpu"] and c["resources"]["requests"]["memory"]
    sc = pod["spec"]["securityContext"]
    assert sc["runAsNonRoot"] is True and sc["runAsUser"] != 0
    assert c["securityContext"]["allowPrivilegeEscalation"] is False
    if "gpu" in name:
        assert c["resources"]["limits"]["nvidia.com/gpu"] == 1 and env["GSSC_DEVICE"] == "cuda"


@pytest.mark.parametrize("name", ["deployment.yaml", "deployment-gpu.yaml"])
def test_termination_grace_covers_the_prestop_sleep_the_drain_and_uvicorns_margin(name):
    """SIGTERM comes after the preStop hook; the process then drains (GSSC_DRAIN_TIMEOUT_S) and
    uvicorn finishes within its margin: the grace period must hold all three plus the process's end
    (a batch still running at the drain timeout is answered and left behind, so no batch length
    adds to it), or the kubelet's SIGKILL cuts the promised answers."""
    from service.server import SHUTDOWN_MARGIN_S, graceful_timeout_s
    from service.settings import ServiceSettings

    (dep,) = _docs(name)
    pod = dep["spec"]["template"]["spec"]
    c = _container(dep)
    env = {e["name"]: e["value"] for e in c["env"]}
    drain_s = float(env["GSSC_DRAIN_TIMEOUT_S"])
    command = c["lifecycle"]["preStop"]["exec"]["command"]
    assert command[0] == "sleep" and len(command) == 2
    pre_stop_s = float(command[1])
    assert pre_stop_s >= 1  # the endpoint removal must reach the proxies before the drain begins
    settings = ServiceSettings(drain_timeout_s=drain_s)
    assert graceful_timeout_s(settings) > drain_s
    grace = pod["terminationGracePeriodSeconds"]
    assert grace >= pre_stop_s + drain_s + SHUTDOWN_MARGIN_S + 2, (grace, pre_stop_s, drain_s)
    # probes fit inside it: readiness stops traffic before the grace runs out
    probe = c["readinessProbe"]
    assert probe["periodSeconds"] * probe["failureThreshold"] < grace


def test_service_hpa_and_kustomization_fit_the_deployment():
    (dep,) = _docs("deployment.yaml")
    (gpu,) = _docs("deployment-gpu.yaml")
    (svc,) = _docs("service.yaml")
    (hpa,) = _docs("hpa.yaml")
    (kust,) = _docs("kustomization.yaml")
    for d in (dep, gpu):
        assert svc["spec"]["selector"].items() <= d["spec"]["template"]["metadata"]["labels"].items()
    assert {p["targetPort"] for p in svc["spec"]["ports"]} == {"http", "grpc"}
    for d in (dep, gpu):  # every Service port names a port of both pods
        assert {p["targetPort"] for p in svc["spec"]["ports"]} <= {p["name"] for p in _container(d)["ports"]}
    assert hpa["kind"] == "HorizontalPodAutoscaler" and hpa["apiVersion"] == "autoscaling/v2"
    assert hpa["spec"]["scaleTargetRef"] == {
        "apiVersion": "apps/v1",
        "kind": "Deployment",
        "name": dep["metadata"]["name"],
    }
    assert 1 <= hpa["spec"]["minReplicas"] <= hpa["spec"]["maxReplicas"]
    assert all((DEPLOY / "k8s" / r).is_file() for r in kust["resources"])


def _prometheus_config(name: str) -> dict:
    return yaml.safe_load((DEPLOY / "prometheus" / name).read_text())


@pytest.mark.parametrize("name", ["prometheus.yml", "kubernetes.yml"])
def test_prometheus_scrapes_the_metrics_route_and_loads_the_shipped_rules(name, get_routes):
    config = _prometheus_config(name)
    assert all(j["metrics_path"] in get_routes for j in config["scrape_configs"])
    rule_files = sorted(f for pattern in config["rule_files"] for f in (DEPLOY / "prometheus").glob(pattern))
    assert rule_files == sorted((DEPLOY / "prometheus" / "rules").glob("*.yml")) and rule_files


def test_the_default_prometheus_config_needs_no_kubernetes_discovery():
    """Debian's Prometheus has no Kubernetes service discovery: the default file scrapes loopback,
    the Kubernetes discovery lives in kubernetes.yml (upstream builds)."""
    from service.settings import ServiceSettings

    local = _prometheus_config("prometheus.yml")
    assert "kubernetes_sd_configs" not in json.dumps(local)
    (job,) = local["scrape_configs"]
    (target,) = job["static_configs"][0]["targets"]
    assert target == f"{ServiceSettings().host}:{ServiceSettings().port}"
    (pods,) = _prometheus_config("kubernetes.yml")["scrape_configs"]
    assert pods["kubernetes_sd_configs"] == [{"role": "pod"}]


def _declared_metrics() -> set[str]:
    from service.telemetry import Telemetry

    telemetry = Telemetry()
    telemetry.expose_model("m")  # the stage-latency series exist once a model is served
    declared = set()
    for family in telemetry.registry.collect():
        declared |= {s.name for s in family.samples} | {family.name}
        if family.type == "counter":
            declared.add(family.name + "_total")
    return declared


def _rule_exprs() -> tuple[list[str], set[str]]:
    """Every rule's expression in the shipped rule files, and the names the recording rules record."""
    exprs, recorded = [], set()
    for path in sorted((DEPLOY / "prometheus" / "rules").glob("*.yml")):
        for group in yaml.safe_load(path.read_text())["groups"]:
            for rule in group["rules"]:
                exprs.append(rule["expr"])
                recorded |= {rule["record"]} if "record" in rule else set()
    return exprs, recorded


def test_dashboard_and_rules_query_only_metrics_the_service_declares():
    from service.telemetry import STAGES

    declared = _declared_metrics()
    dash = json.loads((DEPLOY / "grafana" / "gssc-dashboard.json").read_text())
    rules, recorded = _rule_exprs()
    exprs = [t["expr"] for p in dash["panels"] for t in p["targets"]] + rules
    assert exprs and rules
    used = {m for e in exprs for m in re.findall(r"\b(gssc_[a-z_]+)", e)}
    assert used and used <= declared, used - declared
    used_recorded = {m for e in rules for m in re.findall(r"\b(gssc:[a-z0-9_:]+)", e)}
    assert used_recorded <= recorded, used_recorded - recorded
    for stage in {m for e in exprs for m in re.findall(r'stage="([a-z_]+)"', e)}:
        assert stage in STAGES


def test_ray_job_runs_a_command_the_cli_accepts():
    from clients.cli import build_parser

    job = yaml.safe_load((DEPLOY / "ray" / "rayjob.yaml").read_text())
    assert job["kind"] == "RayJob"
    argv = shlex.split(job["spec"]["entrypoint"])
    assert argv[0] == "gssc"
    args = build_parser().parse_args(argv[1:])
    assert args.command == "refine" and args.ray == "auto" and args.resume and args.split == "test"
    cluster = yaml.safe_load((DEPLOY / "ray" / "cluster.yaml").read_text())
    assert cluster["cluster_name"] and cluster["head_start_ray_commands"]


def test_dockerfile_runs_unprivileged_with_a_health_check_on_a_real_route(get_routes):
    from clients.cli import COMMAND_MODULES
    from clients.commands.serve import DEFAULT_GRPC_PORT  # what `gssc serve` binds when no setting names one
    from service.settings import ServiceSettings

    text = (REPO / "Dockerfile").read_text()
    assert re.search(r"^ARG VARIANT=cpu$", text, re.M) and "cuda)" in text
    users = re.findall(r"^USER (\S+)$", text, re.M)
    assert users and all(not u.startswith(("0", "root")) for u in users)
    (health,) = re.findall(r"^HEALTHCHECK .*?CMD (.+?)$", text, re.M | re.S)
    paths = re.findall(r"(/v2/health/\w+|/\w+z)", health)
    assert paths and all(p in get_routes for p in paths)
    exposed = {int(p) for p in re.findall(r"^EXPOSE (\d+)$", text, re.M)}
    assert exposed == {ServiceSettings().port, DEFAULT_GRPC_PORT}  # HTTP and gRPC
    env = dict(re.findall(r"^\s+(GSSC_\w+)=(\S+)", text, re.M))
    assert int(env["GSSC_PORT"]) == ServiceSettings().port and int(env["GSSC_GRPC_PORT"]) == DEFAULT_GRPC_PORT
    (volume,) = re.findall(r"^VOLUME \[\"(.+)\"\]$", text, re.M)
    assert env["GSSC_COMPILE_CACHE_DIR"].startswith(volume + "/")  # the compile cache lies on the volume
    (entry,) = re.findall(r"^ENTRYPOINT (\[.*\])$", text, re.M)
    assert json.loads(entry) == ["gssc", "serve"] and "serve" in COMMAND_MODULES
    assert re.search(r"GSSC_DEVICE=\$\{VARIANT\}", text)  # cpu / cuda: both torch device names


def _pbtxt_tensors(text: str, section: str) -> list[dict]:
    """The tensors of a config.pbtxt section (input / output), read with regular expressions."""
    body = re.search(rf"^{section} \[(.*?)^\]", text, re.M | re.S).group(1)
    out = []
    for block in re.findall(r"\{(.*?)\n  \}", body, re.S):
        dims = [int(d) for d in re.search(r"dims: \[([^\]]*)\]", block).group(1).split(",") if d.strip()]
        out.append(
            {
                "name": re.search(r'name: "([^"]+)"', block).group(1),
                "data_type": re.search(r"data_type: (\w+)", block).group(1),
                "dims": dims,
                "reshape": "reshape" in block,
            }
        )
    return out


@pytest.mark.slow
def test_triton_config_names_the_exported_graph_tensors(tmp_path):
    import onnx
    import onnxruntime as ort

    sys.path.insert(0, str(REPO / "tests"))
    from support_service import SMALL_GRID, build_tiny_repository

    repo = build_tiny_repository(tmp_path / "models", SMALL_GRID)
    from clients.cli import main

    assert main(["export", "triton", "--model", str(repo / "s2d2-test"), "--out", str(tmp_path / "triton")]) == 0
    folder = tmp_path / "triton" / "s2d2-test"
    text = (folder / "config.pbtxt").read_text()
    graph = onnx.load(str(folder / "1" / "model.onnx")).graph
    init = {i.name for i in graph.initializer}
    elem = {1: "TYPE_FP32", 7: "TYPE_INT64"}

    def expected(values):
        rows = []
        for v in values:
            if v.name in init:
                continue
            dims = [d.dim_value if d.HasField("dim_value") else -1 for d in v.type.tensor_type.shape.dim]
            rows.append((v.name, elem[v.type.tensor_type.elem_type], dims[1:] or [1]))
        return rows

    assert [(t["name"], t["data_type"], t["dims"]) for t in _pbtxt_tensors(text, "input")] == expected(graph.input)
    assert [(t["name"], t["data_type"], t["dims"]) for t in _pbtxt_tensors(text, "output")] == expected(graph.output)
    assert [t["name"] for t in _pbtxt_tensors(text, "input")] == ["x_t", "t", "x_src", "bev", "lidar"]
    assert re.search(r"^dynamic_batching \{", text, re.M) and re.search(r"^max_batch_size: [1-9]", text, re.M)
    assert re.search(r'^backend: "onnxruntime"$', text, re.M)
    # the graph really takes a batch of 2 (Triton's dynamic batcher stacks requests on axis 0)
    sess = ort.InferenceSession(str(folder / "1" / "model.onnx"), providers=["CPUExecutionProvider"])
    x, y, z = SMALL_GRID
    one_hot = np.zeros((2, 20, x, y, z), np.float32)
    one_hot[:, 0] = 1
    bev = np.zeros((2, 20, x, y), np.float32)
    bev[:, 0] = 1
    lidar = np.zeros((2, 1, x, y, z), np.float32)
    lidar[:, 0, :4, :4, :2] = 1
    (logits,) = sess.run(
        None, {"x_t": one_hot, "t": np.array([99, 99], np.int64), "x_src": one_hot, "bev": bev, "lidar": lidar}
    )
    assert logits.shape == (2, 20, x, y, z)
