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
    from clients.commands.heldout import SceneScorer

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
