"""The batch-refinement job's bookkeeping (clients.refine) with a stand-in refiner: atomic writes,
resume verification, retries and failure reporting. The real pipeline runs in tests/e2e."""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest

from clients.refine import RefineError, RefineJob, run_refine
from models.semkitti import RAW_TO_TRAIN, MissingFilesError, read_labels
from support_refine import make_base_predictions, make_dataset


class ShiftRefiner:
    """A stand-in: labels = (base + 1) mod 20 where occupied, else the base. Counts its calls and
    fails on the frames named in ``fail`` (``times`` times each, None = always)."""

    identity = {"model": "shift-stand-in"}

    def __init__(self, fail: dict | None = None):
        self.calls, self.fail, self.lock = [], dict(fail or {}), threading.Lock()

    def __call__(self, occupancy, base_labels, *, steps, tta):
        key = int(base_labels.sum())  # frames differ in content; identify them by it
        with self.lock:
            self.calls.append(key)
            remaining = self.fail.get(key, 0)
            if remaining is None or remaining > 0:
                if remaining:
                    self.fail[key] = remaining - 1
                raise RuntimeError(f"injected failure for frame sum {key}")
        out = base_labels.copy()
        out[occupancy] = (out[occupancy] + 1) % 20
        return out


@pytest.fixture()
def dataset(tmp_path, mini_root):
    keys = make_dataset(mini_root, tmp_path / "kitti", {"11": 2, "12": 1})
    make_base_predictions(tmp_path / "kitti", tmp_path / "base", keys)
    return tmp_path, keys


def _job(tmp, **kw):
    return RefineJob(
        dataset=tmp / "kitti",
        base_predictions=tmp / "base",
        output=tmp / "out",
        split="test",
        sequences=["11", "12"],
        backoff_s=0.0,
        **kw,
    )


def _frame_sum(tmp, key):
    seq, fid = key.split("/")
    return int(RAW_TO_TRAIN[read_labels(tmp / "base" / "sequences" / seq / "predictions" / f"{fid}.label")].sum())


def test_writes_raw_ids_of_the_refined_labels(dataset):
    tmp, keys = dataset
    report = run_refine(_job(tmp), ShiftRefiner())
    assert report.ok and report.refined == 3 and report.resumed == 0
    seq, fid = keys[0].split("/")
    base_train = RAW_TO_TRAIN[read_labels(tmp / "base" / "sequences" / seq / "predictions" / f"{fid}.label")]
    out_raw = read_labels(tmp / "out" / "sequences" / seq / "predictions" / f"{fid}.label")
    occ = base_train > 0
    # raw ids per the inverse map (docs/method.md, "Label map"): train 9 (road) + 1 = 10 (parking) -> raw 44;
    # 13 + 1 -> 14 (fence) -> 51
    assert set(np.unique(out_raw[occ])) <= {11, 44, 51}
    assert (out_raw[~occ] == 0).all()  # the stand-in leaves voxels outside the sweep empty
    assert not list((tmp / "out").rglob("*.tmp"))


def test_resume_skips_verified_frames_and_redoes_a_tampered_one(dataset):
    tmp, keys = dataset
    run_refine(_job(tmp), ShiftRefiner())
    seq, fid = keys[1].split("/")
    tampered = tmp / "out" / "sequences" / seq / "predictions" / f"{fid}.label"
    good = tampered.read_bytes()
    tampered.write_bytes(bytes([good[0] ^ 0x0A]) + good[1:])  # right size, wrong content
    refiner = ShiftRefiner()
    report = run_refine(_job(tmp, resume=True), refiner)
    assert report.ok and report.resumed == 2 and report.refined == 1
    assert refiner.calls == [_frame_sum(tmp, keys[1])]
    assert tampered.read_bytes() == good


def test_resume_refuses_an_output_written_with_other_options(dataset):
    tmp, _ = dataset
    run_refine(_job(tmp), ShiftRefiner())
    with pytest.raises(RefineError, match="written by a different job"):
        run_refine(_job(tmp, resume=True, steps=4), ShiftRefiner())


def test_a_transient_failure_is_retried(dataset):
    tmp, keys = dataset
    refiner = ShiftRefiner(fail={_frame_sum(tmp, keys[0]): 1})
    report = run_refine(_job(tmp, retries=2), refiner)
    assert report.ok and report.refined == 3
    assert refiner.calls.count(_frame_sum(tmp, keys[0])) == 2


def test_a_persistent_failure_is_reported_and_blocks_the_zip(dataset):
    tmp, keys = dataset
    refiner = ShiftRefiner(fail={_frame_sum(tmp, keys[2]): None})
    report = run_refine(_job(tmp, retries=1, zip_path=tmp / "sub.zip"), refiner)
    assert not report.ok and list(report.failed) == [keys[2]]
    assert "injected failure" in report.failed[keys[2]]
    assert refiner.calls.count(_frame_sum(tmp, keys[2])) == 2
    assert report.refined == 2 and not (tmp / "sub.zip").exists()
    done = [
        json.loads(line)["frame"] for line in (tmp / "out" / ".gssc-refine" / "done.jsonl").read_text().splitlines()
    ]
    assert sorted(done) == sorted(keys[:2])


def test_missing_base_predictions_are_listed_before_any_work(dataset):
    tmp, keys = dataset
    seq, fid = keys[2].split("/")
    (tmp / "base" / "sequences" / seq / "predictions" / f"{fid}.label").unlink()
    refiner = ShiftRefiner()
    with pytest.raises(MissingFilesError, match=f"{seq}/predictions/{fid}.label"):
        run_refine(_job(tmp), refiner)
    assert refiner.calls == []


def test_workers_give_the_same_files_as_one_worker(dataset):
    tmp, keys = dataset
    run_refine(_job(tmp), ShiftRefiner())
    one = {p.name: p.read_bytes() for p in (tmp / "out").rglob("*.label")}
    run_refine(_job(tmp, workers=3), ShiftRefiner())
    assert {p.name: p.read_bytes() for p in (tmp / "out").rglob("*.label")} == one


def test_model_resolution_by_path_name_and_deployment(tmp_path):
    from clients.refine import resolve_model_dir

    repo = tmp_path / "repo"
    for name in ("s2d2-a", "s2d2-b"):
        (repo / name).mkdir(parents=True)
        (repo / name / "config.json").write_text("{}")
    assert resolve_model_dir(str(repo / "s2d2-a"), repo) == repo / "s2d2-a"
    assert resolve_model_dir("s2d2-b", repo) == repo / "s2d2-b"
    with pytest.raises(RefineError, match="no --model given and no .*deployment.json"):
        resolve_model_dir(None, repo)
    (repo / "deployment.json").write_text(json.dumps({"base": "lmscnet-x", "refiner": "s2d2-b"}))
    assert resolve_model_dir(None, repo) == repo / "s2d2-b"
    with pytest.raises(RefineError, match="unknown model 'nope'.*known: s2d2-a, s2d2-b"):
        resolve_model_dir("nope", repo)


def test_a_root_holding_both_layouts_needs_base_layout(dataset):
    """`gssc dump-base` writes both layouts into one root: the job refuses to guess and names the
    option, and with base_layout it reads the chosen one."""
    tmp, keys = dataset
    for key in keys:  # add the official refiner's layout beside the SemanticKITTI one
        seq, fid = key.split("/")
        raw = read_labels(tmp / "base" / "sequences" / seq / "predictions" / f"{fid}.label")
        (tmp / "base" / seq).mkdir(exist_ok=True)
        np.save(tmp / "base" / seq / f"{fid}_pred.npy", RAW_TO_TRAIN[raw])
    with pytest.raises(ValueError, match="--base-layout"):
        _job(tmp).frames()
    for layout in ("semantickitti", "refiner"):
        job = _job(tmp, base_layout=layout)
        assert job.base_folder().layout == layout
        report = run_refine(job, ShiftRefiner())
        assert report.ok and report.refined + report.resumed == 3


def test_execution_path_resolution_follows_the_stored_gate(monkeypatch):
    """`--execution-path auto` resolves per refiner: the bundled refiner gets a path its stored gate
    file (read here directly) says passed; a refiner with no gate result gets an exact float32 path;
    an unknown name is refused with the known ones; the environment setting is the default."""
    from types import SimpleNamespace

    import torch

    import models.backends.paths as paths
    from clients.refine import default_execution_path, refiner_identity, resolve_execution_path
    from models.backends.paths import EXECUTION_PATHS
    from models.checkpoints import ModelCard
    from models.deployment import LEGACY_DIR

    model_dir = LEGACY_DIR / "s2d2-tiny-ps3-demo"
    gate = json.loads((model_dir / "gate.json").read_text())["paths"]  # the record beside the weights
    card = ModelCard.read(model_dir)
    # as on a CPU with native bfloat16, where the gated bf16 paths are the fastest
    monkeypatch.setattr(paths, "native_bf16", lambda: (True, "native bfloat16 (test)"))
    chosen = resolve_execution_path("auto", card, "cpu", model_dir)
    assert chosen != "eager" and gate[chosen]["passed"] and EXECUTION_PATHS.get(chosen).compute_dtype == torch.bfloat16
    # the same weights elsewhere, without their record: no gate speaks for them
    assert EXECUTION_PATHS.get(resolve_execution_path("auto", card, "cpu")).compute_dtype == torch.float32
    # the same name with other weights (say, retrained): the stored gate does not speak for them
    retrained = SimpleNamespace(name=card.name, files={k: "0" * 64 for k in card.files})
    assert resolve_execution_path("auto", retrained, "cpu", model_dir) != chosen
    # a CPU that emulates bfloat16: an exact float32 path, gate or not
    monkeypatch.setattr(paths, "native_bf16", lambda: (False, "no native bfloat16 (test)"))
    assert EXECUTION_PATHS.get(resolve_execution_path("auto", card, "cpu", model_dir)).compute_dtype == torch.float32

    ungated = resolve_execution_path("auto", SimpleNamespace(name="no-gate-stored-for-this"), "cpu")
    # never a reduced-precision path without a gate result
    assert EXECUTION_PATHS.get(ungated).compute_dtype == torch.float32, ungated
    assert resolve_execution_path("eager", SimpleNamespace(name="x"), "cpu") == "eager"
    with pytest.raises(RefineError, match="unknown execution path 'nope'.*eager"):
        resolve_execution_path("nope", SimpleNamespace(name="x"), "cpu")
    monkeypatch.setenv("GSSC_EXECUTION_PATH", "channels_last")
    assert default_execution_path() == "channels_last"
    assert resolve_execution_path(None, SimpleNamespace(name="x"), "cpu") == "channels_last"
    monkeypatch.delenv("GSSC_EXECUTION_PATH")
    assert default_execution_path() == "auto"
    # the path is part of what a resume must match
    card = SimpleNamespace(name="m", files={"model.safetensors": "ab"})
    assert refiner_identity(card, "cpu", 2, "eager") != refiner_identity(card, "cpu", 2, "compile_bf16")
