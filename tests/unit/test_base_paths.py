"""The bases' execution paths and their gate (models.bases.paths, models.bases.gate): the float32 paths
compute eager's function, ``auto`` takes the fastest path a record for these very weights passed, the
gate fails a path that changes labels (agreement counted here by hand), and the service runs each base
on the path its gate record allows, eager when told or when the record is for other weights."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from models.bases import get_base
from models.bases.gate import BaseGateScene, load_base_gate, run_base_gate, save_base_gate, weights_sha256_of
from models.bases.paths import (
    NO_LABEL,
    BaseRunner,
    _Labels,
    build_base_runner,
    first_max_labels,
    paths_for,
    resolve_base_path,
    select_base_path,
)
from support_service import BASE_NAME, SMALL_GRID, build_tiny_repository

GRID = (32, 32, 32)  # LMSCNet: Z is its channel count, every size divisible by 8


@pytest.fixture(scope="module")
def lmscnet():
    torch.manual_seed(0)
    return get_base("lmscnet", {"grid": list(GRID)}).eval()


def scenes(count: int = 2) -> list[BaseGateScene]:
    rng = np.random.default_rng(7)
    out = []
    for i in range(count):
        occupancy = rng.random(GRID) < 0.1
        target = np.where(rng.random(GRID) < 0.5, rng.integers(0, 20, GRID), 255).astype(np.uint8)
        out.append(BaseGateScene(f"random {i}", occupancy, target, "random, for the test"))
    return out


def test_paths_that_apply_to_lmscnet_and_the_float32_ones_compute_eagers_function(lmscnet):
    assert set(paths_for(lmscnet)) == {
        "eager",
        "channels_last",
        "compile",
        "compile_freeze",
        "bf16_autocast",
        "compile_bf16",
    }
    occupancy = torch.from_numpy(scenes(1)[0].occupancy).float()[None, None]
    with torch.inference_mode():
        reference = lmscnet(occupancy)
        for name in ("eager", "channels_last"):
            runner = build_base_runner(name, lmscnet)
            assert runner.path == name and runner.num_classes == lmscnet.num_classes  # the module's attributes
            out = runner(occupancy)
            assert out.dtype == torch.float32
            torch.testing.assert_close(out, reference, rtol=1e-4, atol=1e-5)
        bf16 = build_base_runner("bf16_autocast", lmscnet)(occupancy)
    assert bf16.dtype == torch.float32 and not torch.equal(bf16, reference)  # it computed in bfloat16
    assert float((bf16 - reference).abs().max()) < 0.1


def test_the_frozen_compiled_base_computes_eagers_function_called_in_inference_mode(lmscnet):
    """compile_freeze folds BatchNorm into the convs and runs with autograd off outside inference mode:
    called from inside inference mode, as the pipeline calls a base, it computes eager's logits, gives a
    float32 tensor the pipeline can use, and leaves the module's own weights untouched."""
    occupancy = torch.from_numpy(scenes(1)[0].occupancy).float()[None, None]
    before = {k: v.clone() for k, v in lmscnet.state_dict().items()}
    runner = build_base_runner("compile_freeze", lmscnet)
    with torch.inference_mode():
        reference = lmscnet(occupancy)
        out = runner(occupancy)
        again = runner(occupancy)
        labels = out.argmax(dim=1)  # the pipeline's use of it, still in inference mode
    assert out.dtype == torch.float32 and out.shape == reference.shape
    torch.testing.assert_close(out, reference, rtol=1e-4, atol=1e-4)
    assert torch.equal(out, again)
    assert float((labels == reference.argmax(dim=1)).float().mean()) >= 0.999
    # its labels graph (the argmax inside the compiled graph), as the pipeline calls it
    with torch.inference_mode():
        graph_labels = runner.labels(occupancy)
    assert graph_labels.dtype == torch.uint8 and graph_labels.shape == labels.shape
    assert float((graph_labels.to(torch.int64) == reference.argmax(dim=1)).float().mean()) >= 0.999
    for k, v in lmscnet.state_dict().items():
        assert torch.equal(v, before[k]), k


class FixedLogits(torch.nn.Module):
    needs_scan = False

    def __init__(self, logits: torch.Tensor):
        super().__init__()
        self.logits = logits

    def forward(self, occupancy, scans=None):
        return self.logits


def test_labels_in_the_graph_are_the_first_maximal_class_and_nan_falls_back():
    g = torch.Generator().manual_seed(0)
    tied = torch.randint(0, 3, (2, 20, 4, 5, 6), generator=g).float()  # ties almost everywhere
    for logits in (tied, tied.to(memory_format=torch.channels_last_3d), torch.randn(1, 20, 3, 3, 3, generator=g)):
        labels = first_max_labels(logits)
        assert labels.dtype == torch.uint8 and torch.equal(labels.to(torch.int64), logits.argmax(dim=1))
    runner = BaseRunner(FixedLogits(tied), "test", labels_call=_Labels(FixedLogits(tied)))
    assert torch.equal(runner.labels(torch.zeros(1)).to(torch.int64), tied.argmax(dim=1))
    with_nan = tied.clone()
    with_nan[1, 7, 0, 0, 0] = float("nan")
    assert int(first_max_labels(with_nan)[1, 0, 0, 0]) == NO_LABEL
    assert BaseRunner(FixedLogits(with_nan), "test", labels_call=_Labels(FixedLogits(with_nan))).labels(None) is None
    assert BaseRunner(FixedLogits(tied), "eager").labels(None) is None  # no graph: the pipeline takes the logits
    many = torch.randn(1, 300, 2, 2, 2, generator=g)
    assert torch.equal(_Labels(FixedLogits(many))(None), many.argmax(dim=1))  # classes beyond uint8


def test_auto_takes_the_fastest_passed_path_of_the_record_and_eager_without_one(lmscnet):
    record = {
        "eager": {"passed": True, "seconds": 3.0},
        "compile": {"passed": True, "seconds": 2.5},
        "bf16_autocast": {"passed": False, "seconds": 0.9},
        "channels_last": {"passed": True, "seconds": 2.9},
    }
    available = paths_for(lmscnet)
    assert select_base_path(record, available) == "compile"  # bf16 was faster but failed
    assert select_base_path(record, ["eager", "channels_last"]) == "channels_last"
    assert select_base_path({}, available) == "eager"
    assert resolve_base_path("auto", lmscnet, record) == "compile"
    assert resolve_base_path("eager", lmscnet, record) == "eager"
    assert resolve_base_path("auto", lmscnet, record, device="cuda") == "eager"
    with pytest.raises(ValueError, match="unknown base execution path 'fastest'"):
        resolve_base_path("fastest", lmscnet, record)
    # a bfloat16 path that passed and was fastest where it was gated: only on a CPU with native bfloat16
    passed_bf16 = dict(record, compile_bf16={"passed": True, "seconds": 0.6})
    assert select_base_path(passed_bf16, available, native_bf16=True) == "compile_bf16"
    assert select_base_path(passed_bf16, available, native_bf16=False) == "compile"


def test_the_gate_passes_eagers_function_and_fails_a_path_that_changes_labels(lmscnet, monkeypatch):
    import models.bases.gate as gate

    real_build = gate.build_base_runner

    def build(name, module):
        if name != "bf16_autocast":
            return real_build(name, module)
        runner = real_build("eager", module)  # eager's logits, then the shift: a known set of changes

        class Shifted:  # every 50th voxel along x gets another class: 2 % of the labels change
            path = name

            def __call__(self, occupancy, scans=None):
                logits = runner(occupancy).clone()
                logits[:, 3, ::50] += 1e3
                return logits

        return Shifted()

    monkeypatch.setattr(gate, "build_base_runner", build)
    chosen = scenes(2)
    results = run_base_gate(lmscnet, ["channels_last", "bf16_autocast"], chosen)
    assert list(results) == ["eager", "channels_last", "bf16_autocast"]
    assert results["eager"].passed and results["eager"].agreement == 1.0
    assert results["channels_last"].passed and results["channels_last"].agreement >= 0.999
    shifted = results["bf16_autocast"]
    with torch.inference_mode():  # by hand: the voxels whose eager label is not already class 3
        eager = [lmscnet(torch.from_numpy(s.occupancy).float()[None, None]).argmax(1)[0].numpy() for s in chosen]
    changed = sum(int((e[::50] != 3).sum()) for e in eager)
    assert shifted.disagreeing_voxels == changed and not shifted.passed
    assert all(r.seconds > 0 for r in results.values())


def test_a_record_speaks_only_for_the_weights_it_measured(tmp_path):
    from models.fidelity import PathResult

    results = {"eager": PathResult(True, 1.0, seconds=2.0), "compile": PathResult(True, 1.0, seconds=1.0)}
    save_base_gate(tmp_path / "gate.json", "m", "a" * 64, results, scenes(1))
    assert set(load_base_gate(tmp_path, "a" * 64)) == {"eager", "compile"}
    assert load_base_gate(tmp_path, "b" * 64) == {}
    assert load_base_gate(tmp_path, None) == {}
    (tmp_path / "gate.json").write_text("{not json")
    assert load_base_gate(tmp_path, "a" * 64) == {}


@pytest.mark.parametrize(
    "setting, sha_matches, expected",
    [("auto", True, "channels_last"), ("auto", False, "eager"), ("eager", True, "eager")],
)
def test_the_repository_runs_each_base_on_the_path_its_record_allows(tmp_path, setting, sha_matches, expected):
    from models.checkpoints import ModelCard
    from service.repository import CLIENT_BASE, ModelRepository

    root = build_tiny_repository(tmp_path / "repo", SMALL_GRID)
    card = ModelCard.read(root / BASE_NAME)
    sha = weights_sha256_of(card) if sha_matches else "0" * 64
    record = {
        "weights_sha256": sha,
        "paths": {
            "eager": {"passed": True, "seconds": 2.0},
            "channels_last": {"passed": True, "seconds": 1.5},
            "bf16_autocast": {"passed": False, "seconds": 0.5},
        },
    }
    (root / BASE_NAME / "gate.json").write_text(json.dumps(record))
    repository = ModelRepository(root, grid_shape=SMALL_GRID, execution_path=setting)
    repository.load()
    pipe = repository.pipeline(repository.default_refiner, BASE_NAME)
    assert repository.execution_path_of(BASE_NAME) == expected == pipe.base.path
    occupancy = np.zeros(SMALL_GRID, dtype=bool)
    occupancy[:, :, :2] = True
    assert pipe(occupancy=occupancy, steps=0).labels.shape == SMALL_GRID
    assert repository.pipeline(repository.default_refiner, CLIENT_BASE).base is None


def test_gssc_gate_base_writes_the_record_beside_the_weights(tmp_path, capsys):
    from clients.cli import main
    from models.checkpoints import ModelCard

    root = build_tiny_repository(tmp_path / "repo", SMALL_GRID)
    assert (
        main(
            [
                "gate-base",
                "--weights",
                str(root / BASE_NAME),
                "--paths",
                "channels_last",
                "--synthetic",
                "1",
                "--threads",
                "1",
            ]
        )
        == 0
    )
    record = json.loads((root / BASE_NAME / "gate.json").read_text())
    assert record["weights_sha256"] == weights_sha256_of(ModelCard.read(root / BASE_NAME))
    assert set(record["paths"]) == {"eager", "channels_last"}
    assert record["paths"]["channels_last"]["passed"] and record["paths"]["eager"]["agreement"] == 1.0
    names = [s["name"] for s in record["scenes"]]
    assert "synthetic 3000/0" in names and any(n.startswith("08/") for n in names)
    assert main(["gate-base", "--weights", str(root / BASE_NAME), "--paths", "warp"]) == 2
    assert "unknown or do not apply" in capsys.readouterr().err
