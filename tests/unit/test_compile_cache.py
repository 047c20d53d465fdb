"""The persistent compile cache (models.backends.compile_cache): which directory wins, a clear error for
one that cannot be used, and a repository on a compiling path really writes its kernels there."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from models.backends.compile_cache import INDUCTOR_ENV, default_compile_cache_dir, use_compile_cache


@pytest.fixture
def clean_env(monkeypatch):
    # restored by monkeypatch after the test, whatever use_compile_cache set
    monkeypatch.setenv(INDUCTOR_ENV, os.environ.get(INDUCTOR_ENV, ""))
    monkeypatch.delenv(INDUCTOR_ENV)
    return monkeypatch


def test_the_setting_wins_then_the_environment_then_the_user_cache(clean_env, tmp_path):
    clean_env.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert default_compile_cache_dir() == tmp_path / "xdg" / "gssc" / "inductor"
    assert use_compile_cache() == tmp_path / "xdg" / "gssc" / "inductor"
    assert os.environ[INDUCTOR_ENV] == str(tmp_path / "xdg" / "gssc" / "inductor")
    clean_env.setenv(INDUCTOR_ENV, str(tmp_path / "operator"))
    assert use_compile_cache() == tmp_path / "operator" and (tmp_path / "operator").is_dir()
    assert use_compile_cache(tmp_path / "setting") == tmp_path / "setting"
    assert os.environ[INDUCTOR_ENV] == str(tmp_path / "setting")
    clean_env.delenv("XDG_CACHE_HOME")
    assert default_compile_cache_dir() == Path.home() / ".cache" / "gssc" / "inductor"


def test_inductor_setting_its_own_default_on_import_is_not_an_operator_choice(tmp_path):
    """Importing torch._inductor sets TORCHINDUCTOR_CACHE_DIR to inductor's temporary default, as any
    earlier compile or availability check does, as RefinementPipeline.from_pretrained's path check did:
    the user cache still wins over that, so a second process reuses the kernels (in a fresh process, so
    the import really happens first)."""
    env = {k: v for k, v in os.environ.items() if k != INDUCTOR_ENV}
    env["XDG_CACHE_HOME"] = str(tmp_path / "xdg")
    code = (
        "import os, torch._inductor\n"
        f"print(os.environ.get({INDUCTOR_ENV!r}))\n"
        "from models.backends.compile_cache import use_compile_cache\n"
        "print(use_compile_cache())\n"
    )
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    set_by_import, chosen = done.stdout.split()
    assert set_by_import != "None" and "torchinductor" in set_by_import  # the import's side effect is real
    assert chosen == str(tmp_path / "xdg" / "gssc" / "inductor")


def test_a_directory_that_cannot_be_made_is_named(clean_env, tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")
    with pytest.raises(ValueError, match=str(blocker / "cache")):
        use_compile_cache(blocker / "cache")
    clean_env.setenv(INDUCTOR_ENV, str(blocker / "env-cache"))  # the operator's variable: also an error
    with pytest.raises(ValueError, match="env-cache"):
        use_compile_cache()


def test_an_unusable_default_falls_back_with_a_warning(clean_env, tmp_path, caplog):
    """A read-only home (a container with a read-only root filesystem): no error, nothing set."""
    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")
    clean_env.setenv("XDG_CACHE_HOME", str(blocker))
    with caplog.at_level("WARNING", logger="models.backends.compile_cache"):
        assert use_compile_cache() is None
    assert INDUCTOR_ENV not in os.environ
    assert "GSSC_COMPILE_CACHE_DIR" in caplog.text and str(blocker) in caplog.text


def test_a_compiling_path_warms_up_every_batch_size_the_batcher_may_form(tmp_path, monkeypatch):
    """Static-shape compilation: each batch size is its own graph, so warm-up runs batches of 2 ..
    max_batch_size on a compiling path (and none on a path that does not compile)."""
    from models.pipeline import RefinementPipeline
    from service.repository import ModelRepository
    from support_service import SMALL_GRID, build_tiny_repository

    root = build_tiny_repository(tmp_path / "repo")
    sizes: list[int] = []
    real = RefinementPipeline.run_batch

    def recording(self, requests):
        requests = list(requests)
        sizes.append(len(requests))
        return real(self, requests)

    monkeypatch.setattr(RefinementPipeline, "run_batch", recording)
    repository = ModelRepository(root, grid_shape=SMALL_GRID, execution_path="eager")
    repository.load()
    repository.warm_up(1, max_batch_size=3)
    assert [s for s in sizes if s > 1] == []  # eager compiles nothing
    sizes.clear()
    monkeypatch.setattr(ModelRepository, "compiles", lambda self, refiner: True)
    repository.warm_up(1, max_batch_size=3)
    # the deployment base's pipeline: the single request(s), then one batch of 2 and of 3; the client
    # labels' pipeline shares the refiner's backend, whose graphs those compiled: its single request only
    assert sorted(s for s in sizes if s > 1) == [2, 3], sizes
    assert sizes[-1] == 1, sizes


@pytest.mark.slow
def test_a_compiling_repository_writes_its_kernels_into_the_setting_and_a_real_scene_compiles_nothing_new(
    clean_env, tmp_path
):
    """Warm-up on a compiling path writes inductor's kernels into the compile-cache setting. The
    reformulation takes each level's LiDAR conditioning sparse or dense by its share of active sites, a
    compiled graph each: warm-up compiles both, so a sparse scattered sweep (sparse at the
    finest level, dense once dilated at the coarser ones, unlike the warm-up's slab) compiles nothing
    while it is answered, with one correction step (the default request) or two. Those graphs compute
    eager float32's function (the refiner's norms and biases moved off their initial values, so a
    mistake in folding them shows)."""
    import torch
    import torch._dynamo.utils

    from models.checkpoints import load_checkpoint, save_checkpoint
    from models.fidelity import denoiser_inputs
    from service.repository import ModelRepository
    from support_service import REFINER_NAME, build_tiny_repository
    from support_weights import perturb_like_trained

    grid = (64, 64, 32)  # two levels of at least 16^3 voxels: the sparse form applies to both
    root = build_tiny_repository(tmp_path / "repo", grid=grid)
    refiner, card = load_checkpoint(root / REFINER_NAME)
    save_checkpoint(root / REFINER_NAME, perturb_like_trained(refiner), card)
    cache = tmp_path / "compile-cache"
    repository = ModelRepository(root, grid_shape=grid, execution_path="fast_compile", compile_cache_dir=cache)
    repository.load()
    repository.warm_up(1)
    assert os.environ[INDUCTOR_ENV] == str(cache)
    written = [p for p in cache.rglob("*") if p.is_file()]
    assert written, "inductor wrote nothing into the compile cache"
    assert any(p.suffix in (".so", ".py", ".cpp") for p in written), sorted(p.name for p in written)[:10]
    graphs = torch._dynamo.utils.counters["stats"]["unique_graphs"]
    rng = np.random.default_rng(0)
    occupancy = rng.random(grid) < 0.03
    labels = np.where(occupancy, rng.integers(1, 20, grid), 0).astype(np.uint8)
    for base in (repository.default_base, "client"):
        pipe = repository.pipeline(repository.default_refiner, base)
        for steps in (1, 2):  # the default request's one step (first and last at once), then two
            out = pipe(occupancy=occupancy, base_labels=labels if base == "client" else None, steps=steps)
            assert out.labels.shape == grid
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] == graphs

    # against eager float32, loaded afresh from the checkpoint: the one-hot base's first step (its
    # embeddings are table lookups), a later step on the same conditioning, and a base that is not
    # exactly one-hot (the embedding convolutions: graphs of their own, compiled here)
    reference = load_checkpoint(root / REFINER_NAME)[0].eval()
    backend = repository.pipeline(repository.default_refiner, repository.default_base).refiner
    base = np.where(rng.random(grid) < 0.2, rng.integers(1, 20, grid), 0).astype(np.uint8)
    base[:, :, 1] = 9  # a road floor
    _, t, x_src, bev, lidar = denoiser_inputs(base, occupancy)
    gen = torch.Generator().manual_seed(4)
    x_later, t_later = torch.softmax(torch.randn(x_src.shape, generator=gen), dim=1), torch.tensor([33])
    soft = torch.softmax(torch.randn(x_src.shape, generator=gen), dim=1)
    cond, soft_cond = backend.prepare(x_src, bev, lidar), backend.prepare(soft, bev, lidar)
    assert torch.equal(cond.labels, x_src.argmax(1)) and soft_cond.labels is None
    for out, args in (
        (backend.step(x_src, t, cond, first=True), (x_src, t, x_src)),
        (backend.step(x_later, t_later, cond, first=False), (x_later, t_later, x_src)),
        (backend.step(x_later, t_later, soft_cond, first=False), (x_later, t_later, soft)),
    ):
        with torch.inference_mode():
            expected = reference(*args, bev, lidar)
        assert out.dtype == torch.float32 and out.shape == expected.shape
        assert float((out - expected).abs().max()) <= 1e-5 * float(expected.abs().max())
