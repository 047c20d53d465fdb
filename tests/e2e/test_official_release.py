"""The official release used as it ships (docs/bases.md, "Official checkpoints as they ship"), built in
the test from ../shared/reference/: the GSSC-S2D2 run directory (model_ema.safetensors + the trainer's
config.json), the v1.0.0 .pt and the LMSCNet, SCPNet and JS3C-Net checkpoints, through `gssc describe`,
`gssc profile`, `gssc import official`, `gssc refine`, `gssc heldout` and a real uvicorn serving them
from a model repository (labels equal to the in-process pipeline on a real sweep, or scan for the
scan-based bases). The full-size refiner and SCPNet at the full grid: slow on CPU (one forward per
check)."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import httpx
import numpy as np
import pytest
import torch

from models.semkitti import GRID_SHAPE, raw_to_train, read_bits, read_labels
from support_official import (
    OFFICIAL_REFINER_PARAMETERS,
    listing,
    refiner_state,
    write_js3c,
    write_lmscnet,
    write_run_directory,
    write_scpnet,
    write_v1_pt,
)
from support_service import OCTET_STREAM

pytestmark = pytest.mark.slow
REPO_ROOT = Path(__file__).resolve().parents[2]
TIMEOUT_S = 600


def gssc(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if not k.startswith("GSSC_")}
    env.update(PYTHONPATH=str(REPO_ROOT), OMP_NUM_THREADS="2")
    result = subprocess.run(
        [sys.executable, "-m", "clients.cli", *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
    )
    assert result.returncode == 0, (args, result.stderr[-3000:])
    return result


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def release(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("official")
    paths = {
        "run": root / "gssc_mf" / "gssc_31k_mf_step40000",
        "v1": root / "v1.0.0" / "checkpoint_best.pt",
        "lmscnet": root / "LMSCNet" / "LMSCNet_SemanticKITTI.pth",
        "scpnet": root / "SCPNet" / "model_save.pt",
        "js3c": root / "JS3C-Net" / "JS3C-Net-kitti.pth",
    }
    # the two forms hold the same network: the .pt's EMA view (what its loader must pick) is the run's
    # model_ema, so both give the labels of one in-process forward (`expected`)
    write_run_directory(paths["run"], write_v1_pt(paths["v1"], refiner_state(seed=1)))
    write_lmscnet(paths["lmscnet"])
    write_scpnet(paths["scpnet"])
    write_js3c(paths["js3c"])
    return paths


def test_the_listing_is_the_published_headline_layout():
    layout = listing("gssc_s2d2_state_dict.md")
    params = {k: s for k, s in layout.items() if not k.endswith(("running_mean", "running_var", "num_batches_tracked"))}
    assert len(layout) == 278 and len(params) == 233
    assert sum(int(np.prod(s)) for s in params.values()) == OFFICIAL_REFINER_PARAMETERS


@pytest.mark.parametrize("form", ["run", "run-file", "run-without-config", "v1"])
def test_describe_reports_the_official_parameter_count(release, form, tmp_path):
    target = {"run": release["run"], "run-file": release["run"] / "model_ema.safetensors", "v1": release["v1"]}.get(
        form
    )
    if form == "run-without-config":
        target = tmp_path / "bare"
        target.mkdir()
        shutil.copyfile(release["run"] / "model_ema.safetensors", target / "model_ema.safetensors")
    report = json.loads(gssc("describe", "--weights", str(target), "--json", "--no-flops", cwd=tmp_path).stdout)
    assert report["parameters"] == OFFICIAL_REFINER_PARAMETERS
    assert report["state_tensors"] == 278 and report["kind"] == "refiner"
    card = report["model_card"]
    assert card["provenance"]["layout"] == "official"
    weights = Path(card["provenance"]["weights"])
    assert card["provenance"]["source_files"][weights.name] == sha256(weights)


def test_profile_times_the_official_run_directory(release, tmp_path):
    out = tmp_path / "profile.json"
    gssc(
        "profile",
        "--weights",
        str(release["run"]),
        "--grid",
        "32x32x16",
        "--paths",
        "eager",
        "--repeats",
        "1",
        "--no-peaks",
        "--json",
        str(out),
        cwd=tmp_path,
    )
    report = json.loads(out.read_text())
    assert sha256(release["run"] / "model_ema.safetensors")[:16] in report["model"]
    (eager,) = report["paths"]
    assert eager["name"] == "eager" and eager["seconds"] > 0 and eager["agreement"] == 1.0


@pytest.mark.parametrize("name", ["lmscnet", "scpnet", "js3c"])
def test_describe_reads_each_official_base(release, name, tmp_path):
    from models.bases import BASES

    report = json.loads(gssc("describe", "--weights", str(release[name]), "--json", "--no-flops", cwd=tmp_path).stdout)
    assert report["architecture"] == name
    assert report["parameters"] == BASES.get(name).official_parameter_count
    assert report["model_card"]["kind"] == "base"
    assert report["model_card"]["provenance"]["source_files"][release[name].name] == sha256(release[name])


def test_import_official_records_the_sources_and_loads_the_same_weights(release, tmp_path):
    from models.checkpoints import load_checkpoint

    out = tmp_path / "repo" / "s2d2-official"
    printed = json.loads(gssc("import", "official", str(release["v1"]), "--out", str(out), cwd=tmp_path).stdout)
    assert printed["parameters"] == OFFICIAL_REFINER_PARAMETERS
    card = json.loads((out / "config.json").read_text())
    assert card["provenance"]["layout"] == "imported"
    assert card["provenance"]["source_files"] == {"checkpoint_best.pt": sha256(release["v1"])}
    blob = torch.load(release["v1"], weights_only=True)
    imported, _ = load_checkpoint(out)
    for key, value in imported.state_dict().items():
        expected = blob["ema_shadow"].get(key, blob["model_state_dict"][key])
        assert torch.equal(value, expected), key


@pytest.fixture(scope="module")
def sweep(mini_root) -> np.ndarray:
    return read_bits(mini_root / "sequences" / "08" / "voxels" / "000000.bin")


def in_process(refiner_dir: Path, base_path: Path | None, occupancy, base_labels=None):
    """The pipeline composed directly from the files (no command or service code)."""
    from models.backends import TorchBackend
    from models.checkpoints import load_checkpoint
    from models.pipeline import RefinementPipeline
    from models.schedulers import DiffusionSchedule

    refiner, card = load_checkpoint(refiner_dir)
    base = load_checkpoint(base_path)[0] if base_path is not None else None
    pipe = RefinementPipeline(TorchBackend(refiner), base, DiffusionSchedule.from_dict(card.schedule))
    return pipe(occupancy=occupancy, base_labels=base_labels, steps=1)


def small_official_run(run: Path) -> Path:
    """An official run directory (``model_ema.safetensors`` + the trainer's ``config.json``) of the
    smaller official configuration base_channels 8, read from that file: the full grid in seconds."""
    from safetensors.torch import save_file

    from models.refiner import RefinerConfig, S2D2Denoiser
    from support_official import OFFICIAL_TRAINER_CONFIG

    run.mkdir(parents=True)
    g = torch.Generator().manual_seed(3)
    module = S2D2Denoiser(RefinerConfig(base_channels=8))
    save_file(
        {
            k: (torch.randn(v.shape, generator=g) * 0.05 if v.is_floating_point() else v.clone())
            for k, v in module.state_dict().items()
        },
        str(run / "model_ema.safetensors"),
    )
    (run / "config.json").write_text(json.dumps({**OFFICIAL_TRAINER_CONFIG, "base_channels": 8}, indent=2))
    return run


@pytest.fixture(scope="module")
def expected(release, sweep):
    """The official LMSCNet and refiner composed in-process on the real sweep 08/000000, N = 1: the labels
    every form of the release must give (the full-size refiner at the full grid, computed once)."""
    torch.set_num_threads(2)
    return in_process(release["run"], release["lmscnet"], sweep)


@pytest.mark.release
def test_refine_with_the_official_release(release, mini_root, expected, sweep, tmp_path):
    """`gssc refine --model RUN_DIR` on the sweep, the official LMSCNet's labels as its base predictions:
    the refined labels are the in-process pipeline's."""
    from models.semkitti import train_to_raw
    from support_refine import make_dataset

    dataset, base = tmp_path / "kitti", tmp_path / "base"
    make_dataset(mini_root, dataset, {"08": 1})
    occupancy = read_bits(dataset / "sequences" / "08" / "voxels" / "000000.bin")
    np.testing.assert_array_equal(occupancy, sweep)  # the sweep of `expected`
    predictions = base / "sequences" / "08" / "predictions"
    predictions.mkdir(parents=True)
    raw = train_to_raw(np.asarray(expected.base_labels, dtype=np.uint8).reshape(-1)).astype(np.uint16)
    raw.tofile(predictions / "000000.label")
    gssc(
        "refine",
        "--dataset",
        str(dataset),
        "--base-predictions",
        str(base),
        "--output",
        str(tmp_path / "out"),
        "--sequences",
        "08",
        "--model",
        str(release["run"]),
        "--execution-path",
        "eager",
        "--threads",
        "2",
        cwd=tmp_path,
    )
    refined = read_labels(tmp_path / "out" / "sequences" / "08" / "predictions" / "000000.label")
    np.testing.assert_array_equal(raw_to_train(refined).reshape(GRID_SHAPE), expected.labels)


@pytest.mark.release
def test_a_real_server_serves_the_release_as_it_ships(release, start_service, sweep, expected, tmp_path_factory):
    repository = tmp_path_factory.mktemp("official-repository")
    shutil.copytree(release["run"], repository / "s2d2-official")
    (repository / "lmscnet-official").mkdir()
    shutil.copyfile(release["lmscnet"], repository / "lmscnet-official" / release["lmscnet"].name)
    (repository / "s2d2-v1").mkdir()  # the v1.0.0 .pt alone in its folder
    shutil.copyfile(release["v1"], repository / "s2d2-v1" / release["v1"].name)
    (repository / "deployment.json").write_text(json.dumps({"base": "lmscnet-official", "refiner": "s2d2-official"}))
    service = start_service(repository, execution_path="eager", warmup_runs=0, torch_threads=2)
    listed = {m["name"]: m for m in httpx.get(f"{service.url}/v1/models", timeout=60).json()["models"]}
    assert set(listed) == {"s2d2-official", "s2d2-v1", "lmscnet-official"}
    assert listed["s2d2-v1"]["provenance"]["source_files"] == {release["v1"].name: sha256(release["v1"])}
    assert listed["s2d2-v1"]["kind"] == "refiner" and listed["s2d2-official"]["default"]
    refiner = listed["s2d2-official"]
    assert refiner["provenance"]["layout"] == "official"
    assert refiner["provenance"]["source_files"] == {
        "model_ema.safetensors": sha256(release["run"] / "model_ema.safetensors"),
        "config.json": sha256(release["run"] / "config.json"),
    }
    assert listed["lmscnet-official"]["provenance"]["source_files"] == {
        release["lmscnet"].name: sha256(release["lmscnet"])
    }
    torch.set_num_threads(2)
    for refiner_name in ("s2d2-official", "s2d2-v1"):
        response = httpx.post(
            f"{service.url}/v1/complete",
            content=np.packbits(sweep.reshape(-1)).tobytes(),
            params={"outputs": "labels", "steps": 1, "model": refiner_name},
            timeout=TIMEOUT_S,
            headers=OCTET_STREAM,
        )
        assert response.status_code == 200, response.text
        assert response.headers["x-gssc-model"] == refiner_name
        labels = np.frombuffer(response.content, dtype=np.uint8).reshape(GRID_SHAPE)
        np.testing.assert_array_equal(labels, expected.labels, err_msg=refiner_name)


def test_a_real_server_serves_a_small_official_run_directory_over_http_and_grpc(
    release, start_service, sweep, tmp_path_factory
):
    """The release tier's served check at a size CI affords: an official run directory of the smaller
    official configuration (base_channels 8, from its config.json) and the official LMSCNet, each in
    its folder as they ship, answer the real sweep 08/000000 over HTTP and gRPC with the labels of the
    pipeline composed in-process from the same files."""
    import tritonclient.grpc as grpcclient

    repository = tmp_path_factory.mktemp("small-official-repository")
    run = small_official_run(repository / "s2d2-small-official")
    (repository / "lmscnet-official").mkdir()
    shutil.copyfile(release["lmscnet"], repository / "lmscnet-official" / release["lmscnet"].name)
    (repository / "deployment.json").write_text(json.dumps({"base": "lmscnet-official", "refiner": run.name}))
    service = start_service(repository, execution_path="eager", warmup_runs=0, torch_threads=2, grpc=True)
    listed = {m["name"]: m for m in httpx.get(f"{service.url}/v1/models", timeout=60).json()["models"]}
    assert listed[run.name]["provenance"]["layout"] == "official" and listed[run.name]["default"]
    assert listed[run.name]["provenance"]["source_files"] == {
        "model_ema.safetensors": sha256(run / "model_ema.safetensors"),
        "config.json": sha256(run / "config.json"),
    }
    torch.set_num_threads(2)
    expected = in_process(run, release["lmscnet"], sweep)
    packed = np.packbits(sweep.reshape(-1))
    response = httpx.post(
        f"{service.url}/v1/complete",
        content=packed.tobytes(),
        params={"outputs": "labels", "steps": 1},
        timeout=TIMEOUT_S,
        headers=OCTET_STREAM,
    )
    assert response.status_code == 200, response.text
    np.testing.assert_array_equal(np.frombuffer(response.content, dtype=np.uint8).reshape(GRID_SHAPE), expected.labels)
    client = grpcclient.InferenceServerClient(url=f"127.0.0.1:{service.settings['grpc_port']}")
    try:
        tensor = grpcclient.InferInput("occupancy", [1, packed.size], "UINT8")
        tensor.set_data_from_numpy(packed[None])
        result = client.infer(
            run.name,
            [tensor],
            outputs=[grpcclient.InferRequestedOutput("labels")],
            parameters={"steps": 1},
            client_timeout=TIMEOUT_S,
        )
    finally:
        client.close()
    np.testing.assert_array_equal(result.as_numpy("labels")[0], expected.labels)


@pytest.fixture(scope="module")
def scan_bases_repository(release, tmp_path_factory) -> Path:
    """SCPNet's and JS3C-Net's official checkpoints, each alone in its folder, beside the official run."""
    repository = tmp_path_factory.mktemp("official-scan-bases")
    shutil.copytree(release["run"], repository / "s2d2-official")
    for name in ("scpnet", "js3c"):
        (repository / f"{name}-official").mkdir()
        shutil.copyfile(release[name], repository / f"{name}-official" / release[name].name)
    (repository / "deployment.json").write_text(json.dumps({"base": "js3c-official", "refiner": "s2d2-official"}))
    return repository


@pytest.fixture(scope="module")
def scan(mini_root) -> np.ndarray:
    return np.fromfile(mini_root / "sequences" / "08" / "velodyne" / "000000.bin", dtype=np.float32).reshape(-1, 4)


@pytest.mark.release
def test_a_real_server_serves_the_official_scan_bases(release, scan_bases_repository, start_service, scan):
    """SCPNet and JS3C-Net as they ship, each answering the real scan 08/000000 (input=scan, steps=0: the
    base alone) with the labels of the official checkpoint loaded in-process. SCPNet's dense completion
    block (7x7x7 convolutions at 256x256x32) costs about 100 s a forward on this CPU."""
    from models.checkpoints import load_checkpoint

    service = start_service(scan_bases_repository, execution_path="eager", warmup_runs=0, torch_threads=2)
    listed = {m["name"]: m for m in httpx.get(f"{service.url}/v1/models", timeout=60).json()["models"]}
    assert set(listed) == {"s2d2-official", "scpnet-official", "js3c-official"}
    occupancy = torch.zeros(1, 1, *GRID_SHAPE)  # fixes batch and grid; these bases see the scan
    for name in ("js3c", "scpnet"):
        entry = listed[f"{name}-official"]
        assert entry["kind"] == "base" and entry["provenance"]["layout"] == "official"
        assert entry["provenance"]["source_files"] == {release[name].name: sha256(release[name])}
        response = httpx.post(
            f"{service.url}/v1/complete",
            content=scan.tobytes(),
            timeout=TIMEOUT_S,
            params={"input": "scan", "outputs": "labels", "steps": 0, "base": f"{name}-official"},
            headers=OCTET_STREAM,
        )
        assert response.status_code == 200, response.text
        assert response.headers["x-gssc-base"] == f"{name}-official"
        labels = np.frombuffer(response.content, dtype=np.uint8).reshape(GRID_SHAPE)
        module = load_checkpoint(release[name])[0]
        torch.set_num_threads(2)
        with torch.inference_mode():
            expected = module(occupancy, scans=[torch.from_numpy(scan)]).argmax(dim=1)[0].numpy()
        np.testing.assert_array_equal(labels, expected)
        assert len(np.unique(labels)) > 1  # random weights still vary over the grid


def test_heldout_with_an_official_run_directory_and_base_checkpoint(release, tmp_path):
    """`gssc heldout --refiner RUN_DIR --base LMSCNet.pth`: the official files as they ship, scored on one
    fresh scene; its refined score equals the pipeline composed here from the same files on the
    cached scene, scored with the official semantics. The run directory has the trainer's config.json
    with base_channels 8 (a smaller official configuration, read from that file), so the full-grid
    scene costs seconds, not minutes."""
    from models.metrics import SSCConfusion, SSCScores
    from models.semkitti import train_to_raw

    run = small_official_run(tmp_path / "gssc_small" / "step1000")
    out, cache = tmp_path / "heldout.json", tmp_path / "cache"
    gssc(
        "heldout",
        "--scenes",
        "1",
        "--seed",
        "31337",
        "--subset",
        "0",
        "--bootstrap",
        "20",
        "--refiner",
        str(run),
        "--base",
        str(release["lmscnet"]),
        "--cache",
        str(cache),
        "--json",
        str(out),
        cwd=tmp_path,
    )
    res = json.loads(out.read_text())
    assert res["refined_n1"]["frames"] == 1 and res["base"]["frames"] == 1
    (scene,) = sorted(cache.glob("seed31337_*.npz"))
    with np.load(scene) as z:
        shape = tuple(z["shape"])
        occupancy = np.unpackbits(z["occupancy"])[: np.prod(shape)].reshape(shape).astype(bool)
        invalid = np.unpackbits(z["invalid"])[: np.prod(shape)].reshape(shape).astype(bool)
        target = train_to_raw(z["labels"])
    expected = in_process(run, release["lmscnet"], occupancy)
    for variant, labels in (("base", expected.base_labels), ("refined_n1", expected.labels)):
        confusion = SSCConfusion()
        confusion.add_raw(train_to_raw(np.asarray(labels, dtype=np.uint8)), target, invalid)
        want = SSCScores.from_confusion(confusion.matrix).to_dict()
        assert res[variant]["miou"] == pytest.approx(want["miou"], abs=1e-9), variant
        assert res[variant]["completion_iou"] == pytest.approx(want["completion_iou"], abs=1e-9), variant
