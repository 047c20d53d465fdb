"""``gssc refine --workers N`` shares one refiner backend across its threads. The ``fast`` path
(``FastS2D2Denoiser``) prepares a request's conditioning once and reuses it across the correction
steps; a thread must never refine its frame with the conditioning another thread prepared.

The race is forced, not hoped for: a hook holds the first thread that has prepared its conditioning
between preparing and using it, until another thread has prepared its own and finished a step. Under
that interleaving two workers must write the same bytes as one. The same hook against the caching the
module once had (the conditioning kept on the module and read back from it, kept below as
``OldCaching``) does produce a wrong frame, so the test can fail."""

from __future__ import annotations

import threading

import pytest

from clients.refine import LocalRefiner, RefineJob, run_refine
from models.backends.fast_denoiser import FastS2D2Denoiser
from support_refine import make_base_predictions, make_dataset
from support_service import FULL_GRID, MINIMAL_REFINER, REFINER_NAME, build_tiny_repository


@pytest.fixture(scope="module")
def setup(tmp_path_factory, mini_root):
    tmp = tmp_path_factory.mktemp("shared-backend")
    keys = make_dataset(mini_root, tmp / "kitti", {"11": 3})
    make_base_predictions(tmp / "kitti", tmp / "base", keys)
    repo = build_tiny_repository(tmp / "repo", FULL_GRID, refiner_overrides=MINIMAL_REFINER)
    return tmp, repo / REFINER_NAME


class HoldAfterPrepare:
    """Installed on FastS2D2Denoiser: see the module docstring. ``held`` says whether the forced
    interleaving happened (the other thread finished a step while the first was held)."""

    def __init__(self, monkeypatch):
        self.lock = threading.Lock()
        self.first: int | None = None
        self.other_done = threading.Event()
        self.held = False
        prepare = FastS2D2Denoiser.prepare

        def hooked_prepare(module, *args):
            cond = prepare(module, *args)
            with self.lock:
                hold = self.first is None
                if hold:
                    self.first = threading.get_ident()
            if hold:
                self.held = self.other_done.wait(timeout=60)
            return cond

        def hooked(step):
            def hooked_step(module, *args, **kwargs):
                out = step(module, *args, **kwargs)
                if self.first is not None and threading.get_ident() != self.first:
                    self.other_done.set()
                return out

            return hooked_step

        monkeypatch.setattr(FastS2D2Denoiser, "prepare", hooked_prepare)
        # a step is either kind: ``step`` (logits) or ``final_labels`` (a last step straight to labels)
        for name in ("step", "final_labels"):
            monkeypatch.setattr(FastS2D2Denoiser, name, hooked(getattr(FastS2D2Denoiser, name)))


class OldCaching:
    """The caching the module had before its step became stateless: ``prepare`` kept the conditioning
    on the module and each step read it back from there (another thread can replace it in between)."""

    def __init__(self, monkeypatch):
        prepare = FastS2D2Denoiser.prepare

        def old_prepare(module, *args):
            module.__dict__["_old_cond"] = prepare(module, *args)
            return None

        def old(step):
            def old_step(module, x_t, t, cond, first=False):
                held = module.__dict__["_old_cond"]
                return step(module, held.x_src if first else x_t, t, held, first)

            return old_step

        monkeypatch.setattr(FastS2D2Denoiser, "prepare", old_prepare)
        for name in ("step", "final_labels"):
            monkeypatch.setattr(FastS2D2Denoiser, name, old(getattr(FastS2D2Denoiser, name)))


def _refine(tmp, model_dir, workers: int, name: str) -> dict[str, bytes]:
    job = RefineJob(
        dataset=tmp / "kitti",
        base_predictions=tmp / "base",
        output=tmp / name,
        split="test",
        sequences=["11"],
        workers=workers,
        backoff_s=0.0,
    )
    report = run_refine(job, LocalRefiner(model_dir, threads=1, execution_path="fast"))
    assert report.ok and report.refined == 3
    return {p.name: p.read_bytes() for p in (tmp / name).rglob("*.label")}


def test_two_workers_on_the_fast_path_match_one_under_a_forced_interleaving(setup, monkeypatch):
    tmp, model_dir = setup
    one = _refine(tmp, model_dir, 1, "one")
    hook = HoldAfterPrepare(monkeypatch)
    two = _refine(tmp, model_dir, 2, "two")
    assert hook.held, "the interleaving was not forced"
    assert two == one


def test_the_forced_interleaving_breaks_the_old_caching(setup, monkeypatch):
    tmp, model_dir = setup
    OldCaching(monkeypatch)
    one = _refine(tmp, model_dir, 1, "old-one")
    hook = HoldAfterPrepare(monkeypatch)
    two = _refine(tmp, model_dir, 2, "old-two")
    assert hook.held, "the interleaving was not forced"
    wrong = [name for name in one if two[name] != one[name]]
    assert len(wrong) == 1, wrong  # the held thread's frame, refined with the other frame's conditioning
