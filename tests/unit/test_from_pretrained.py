"""``RefinementPipeline.from_pretrained`` is the one place a pipeline is assembled.

Two checks, each able to fail: no module of the project calls the ``RefinementPipeline`` constructor
itself (read from the source with ``ast``, so a new hand assembly anywhere is caught), and the callers
(the service's model repository, ``gssc refine``'s local refiner, ``gssc heldout``'s scorer and
``deploy/gpu_bench.py``'s end-to-end run) each go through it when they run."""

from __future__ import annotations

import ast
import importlib.util
from pathlib import Path

import numpy as np
import pytest

from models.pipeline import RefinementPipeline
from support_service import BASE_NAME, FULL_GRID, MINIMAL_REFINER, REFINER_NAME, SMALL_GRID, build_tiny_repository

REPO = Path(__file__).resolve().parents[2]
SOURCES = ("models", "clients", "service", "deploy")


def constructor_calls(path: Path) -> list[int]:
    """Line numbers of ``RefinementPipeline(...)`` calls in ``path`` (by name or attribute)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    lines = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Call):
            func = node.func
            name = func.id if isinstance(func, ast.Name) else func.attr if isinstance(func, ast.Attribute) else None
            if name == "RefinementPipeline":
                lines.append(node.lineno)
    return lines


def test_no_module_assembles_a_pipeline_by_hand():
    found = {str(p.relative_to(REPO)): constructor_calls(p) for d in SOURCES for p in sorted((REPO / d).rglob("*.py"))}
    assert {p: lines for p, lines in found.items() if lines} == {}
    # the check sees a hand assembly where there is one
    sample = REPO / "tests" / "unit" / "test_pipeline.py"
    assert constructor_calls(sample), "the AST walk no longer recognises a constructor call"


@pytest.fixture
def spy(monkeypatch):
    calls: list[dict] = []
    real = RefinementPipeline.from_pretrained.__func__

    def recording(cls, *args, **kwargs):
        pipe = real(cls, *args, **kwargs)
        calls.append({"args": args, "kwargs": kwargs, "pipe": pipe})
        return pipe

    monkeypatch.setattr(RefinementPipeline, "from_pretrained", classmethod(recording))
    return calls


def test_the_service_repository_assembles_through_from_pretrained(tmp_path, spy):
    from service.repository import ModelRepository

    repository = ModelRepository(build_tiny_repository(tmp_path / "repo"), grid_shape=SMALL_GRID)
    repository.load()
    pipe = repository.pipeline(REFINER_NAME, BASE_NAME)
    assert len(spy) == 1 and spy[0]["pipe"] is pipe
    assert pipe.card.name == REFINER_NAME and pipe.execution_path == "eager" and pipe.base is not None
    assert repository.pipeline(REFINER_NAME, "client") is not pipe and len(spy) == 2
    assert repository.pipeline(REFINER_NAME, BASE_NAME) is pipe and len(spy) == 2  # cached per pair
    assert spy[1]["pipe"].refiner is pipe.refiner  # one backend shared by the refiner's pipelines


def test_gssc_refine_assembles_through_from_pretrained(tmp_path, spy):
    from clients.refine import LocalRefiner

    repo = build_tiny_repository(tmp_path / "repo", FULL_GRID, refiner_overrides=MINIMAL_REFINER)
    refiner = LocalRefiner(repo / REFINER_NAME, execution_path="fast")
    assert len(spy) == 1 and spy[0]["pipe"] is refiner.pipeline
    assert refiner.pipeline.execution_path == "fast" and refiner.pipeline.card.name == REFINER_NAME


def test_gssc_heldout_assembles_through_from_pretrained(tmp_path, spy):
    from models.heldout import SceneScorer

    repo = build_tiny_repository(tmp_path / "repo")
    scorer = SceneScorer.load(str(repo / BASE_NAME), str(repo / REFINER_NAME), None)
    assert len(spy) == 1 and spy[0]["pipe"] is scorer.pipe
    assert scorer.pipe.execution_path == "eager"  # the held-out numbers are the exact reference's


def test_gpu_bench_assembles_through_from_pretrained(tmp_path, spy):
    spec = importlib.util.spec_from_file_location("gpu_bench", REPO / "deploy" / "gpu_bench.py")
    gpu_bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gpu_bench)
    out = tmp_path / "gpu.json"
    assert (
        gpu_bench.main(["--dry-run", "--model", "s2d2-tiny", "--paths", "eager", "--repeats", "1", "--json", str(out)])
        == 0
    )
    assert len(spy) == 1 and spy[0]["kwargs"]["backend"] is not None


def test_from_pretrained_names_the_problem(tmp_path):
    repo = build_tiny_repository(tmp_path / "repo")
    with pytest.raises(ValueError, match="unknown model 'nope'.*known: "):
        RefinementPipeline.from_pretrained("nope", repository=repo)
    with pytest.raises(ValueError, match="is a 'base', not a refiner"):
        RefinementPipeline.from_pretrained(BASE_NAME, repository=repo)
    with pytest.raises(ValueError, match="unknown execution path 'warp'"):
        RefinementPipeline.from_pretrained(repository=repo, execution_path="warp")
    pipe = RefinementPipeline.from_pretrained(repository=repo, base="default", execution_path="eager")
    assert pipe.card.name == REFINER_NAME and pipe.model_dir == repo / REFINER_NAME and pipe.base is not None
    out = pipe(occupancy=np.zeros(SMALL_GRID, dtype=bool), steps=1)
    assert out.labels.shape == SMALL_GRID


def test_the_gate_record_travels_with_the_weights(tmp_path):
    """auto reads ``gate.json`` beside the refiner's weights: a repository that carries a record failing
    ``fast_compile`` gets the next exact path; the same weights without it get ``fast_compile``."""
    import shutil

    from models.checkpoints import ModelCard
    from models.fidelity import GATE_FILE, PathResult, card_weights_sha256, save_gate_results

    gated = build_tiny_repository(tmp_path / "gated")
    plain = tmp_path / "plain"
    shutil.copytree(gated, plain)
    card = ModelCard.read(gated / REFINER_NAME)
    path = save_gate_results(
        card.name,
        {"fast_compile": PathResult(passed=False, agreement=0.5)},
        "test weights",
        [],
        SMALL_GRID,
        weights_sha256=card_weights_sha256(card),
        model_dir=gated / REFINER_NAME,
    )
    assert path == gated / REFINER_NAME / GATE_FILE
    assert RefinementPipeline.from_pretrained(repository=gated).execution_path == "fast"
    assert RefinementPipeline.from_pretrained(repository=plain).execution_path == "fast_compile"


def _pass_channels_last_for_the_base(root: Path) -> None:
    """A base gate record for the very weights saved (``channels_last`` passed and faster than eager)."""
    import json

    from models.bases.gate import weights_sha256_of
    from models.checkpoints import ModelCard

    record = {
        "weights_sha256": weights_sha256_of(ModelCard.read(root / BASE_NAME)),
        "paths": {"eager": {"passed": True, "seconds": 2.0}, "channels_last": {"passed": True, "seconds": 1.5}},
    }
    (root / BASE_NAME / "gate.json").write_text(json.dumps(record))


@pytest.mark.parametrize(
    "setting, base_path",
    [("auto", "channels_last"), ("channels_last", "channels_last"), ("eager", "eager")],
)
def test_the_python_api_and_the_service_choose_the_same_paths(tmp_path, setting, base_path):
    """The same models and the same setting: ``from_pretrained(base="default")`` runs the refiner and the
    base on the paths the service's repository runs them on. The base's record passed ``channels_last``,
    so ``auto`` runs it there (not eager); ``eager`` makes every stage eager in both."""
    from service.repository import ModelRepository

    root = build_tiny_repository(tmp_path / "repo")
    _pass_channels_last_for_the_base(root)
    service = ModelRepository(root, grid_shape=SMALL_GRID, execution_path=setting)
    service.load()
    served = service.pipeline(service.default_refiner, service.default_base)
    pipe = RefinementPipeline.from_pretrained(repository=root, base="default", execution_path=setting)
    assert (pipe.execution_path, pipe.base_execution_path) == (
        service.execution_path_of(REFINER_NAME),
        service.execution_path_of(BASE_NAME),
    )
    assert pipe.base.path == served.base.path == base_path
    occupancy = np.zeros(SMALL_GRID, dtype=bool)
    occupancy[:, :, :2] = True
    assert np.array_equal(pipe(occupancy=occupancy, steps=0).labels, served(occupancy=occupancy, steps=0).labels)


def test_the_bundled_pair_runs_on_the_services_paths(monkeypatch):
    """The README's ``from_pretrained(base="default")`` on the bundled ``models/zoo`` runs on the paths the
    service serves the deployment on with its default settings, the refiner's and the base's (each from
    its own gate record)."""
    from models.deployment import ZOO_DIR, read_deployment
    from service.repository import ModelRepository
    from service.settings import ServiceSettings

    for name in (
        "GSSC_EXECUTION_PATH",
        "GSSC_BASE_EXECUTION_PATH",
        "GSSC_DTYPE",
        "GSSC_MODEL_REPOSITORY",
        "GSSC_CONFIG_FILE",
    ):
        monkeypatch.delenv(name, raising=False)
    settings = ServiceSettings()
    deployment = read_deployment(ZOO_DIR)
    service = ModelRepository(  # as service.app builds it from the settings
        settings.model_repository,
        grid_shape=settings.grid_shape,
        device=settings.device,
        dtype=settings.dtype,
        execution_path=settings.execution_path,
        base_execution_path=settings.base_execution_path,
    )
    service.load()
    service.pipeline(service.default_refiner, service.default_base)
    pipe = RefinementPipeline.from_pretrained(base="default")
    assert pipe.card.name == service.default_refiner and pipe.model_dir == ZOO_DIR / deployment["refiner"]
    assert pipe.execution_path == service.execution_path_of(service.default_refiner)
    assert pipe.base_execution_path == service.execution_path_of(service.default_base) == pipe.base.path


def test_auto_reads_the_gate_record_beside_the_weights_without_a_model_name(tmp_path):
    """``build_backend("auto", module, model_dir=...)``: the network's config names no model, so the record
    is found by its directory: a record failing ``fast_compile`` gives the next exact path."""
    from models.backends.paths import build_backend
    from models.checkpoints import ModelCard, load_checkpoint
    from models.fidelity import PathResult, card_weights_sha256, save_gate_results

    root = build_tiny_repository(tmp_path / "repo")
    module, card = load_checkpoint(root / REFINER_NAME)
    sha = card_weights_sha256(ModelCard.read(root / REFINER_NAME))
    assert build_backend("auto", module, model_dir=root / REFINER_NAME, weights_sha256=sha).name == "fast_compile"
    save_gate_results(
        card.name,
        {"fast_compile": PathResult(passed=False, agreement=0.5)},
        "test weights",
        [],
        SMALL_GRID,
        weights_sha256=sha,
        model_dir=root / REFINER_NAME,
    )
    assert build_backend("auto", module, model_dir=root / REFINER_NAME, weights_sha256=sha).name == "fast"
    assert build_backend("auto", module).name == "fast_compile"  # no model, no directory: no record speaks


def test_a_component_replaces_only_what_it_names(tmp_path):
    """``module=`` replaces the loaded network and keeps the directory's card; nothing is loaded twice."""
    from models.checkpoints import load_checkpoint

    root = build_tiny_repository(tmp_path / "repo")
    other = build_tiny_repository(tmp_path / "other", seed=1)
    module, _ = load_checkpoint(other / REFINER_NAME)
    pipe = RefinementPipeline.from_pretrained(root / REFINER_NAME, module=module, execution_path="eager")
    assert pipe.refiner.module is module and pipe.model_dir == root / REFINER_NAME
    assert pipe.card.files == load_checkpoint(root / REFINER_NAME)[1].files
