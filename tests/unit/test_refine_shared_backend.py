"""``gssc refine --workers N`` shares one refiner backend across its threads. The ``fast`` path
(``FastS2D2Denoiser``) caches a request's conditioning between correction steps; a thread must never
refine its frame with the conditioning another thread prepared.

The race is forced, not hoped for: a hook holds the first thread that has prepared its conditioning at
its next write to the module (the cache update), until another thread has prepared its own and
finished a forward. Under that interleaving two workers must write the same bytes as one. The same
hook against the caching the module had before (kept below, ``_old_caching_forward``) does produce a
wrong frame, so the test can fail."""

from __future__ import annotations

import threading

import pytest
import torch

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
    interleaving happened (the other thread finished while the first was held)."""

    def __init__(self, monkeypatch):
        self.lock = threading.Lock()
        self.first: int | None = None
        self.armed = False
        self.other_done = threading.Event()
        self.held = False
        prepare, forward, setattr_ = FastS2D2Denoiser.prepare, FastS2D2Denoiser.forward, FastS2D2Denoiser.__setattr__

        def hooked_prepare(module, *args):
            cond = prepare(module, *args)
            with self.lock:
                if self.first is None:
                    self.first, self.armed = threading.get_ident(), True
            return cond

        def hooked_setattr(module, name, value):
            setattr_(module, name, value)
            if self.armed and threading.get_ident() == self.first:
                self.armed = False
                self.held = self.other_done.wait(timeout=60)

        def hooked_forward(module, *args):
            out = forward(module, *args)
            if self.first is not None and threading.get_ident() != self.first:
                self.other_done.set()
            return out

        monkeypatch.setattr(FastS2D2Denoiser, "prepare", hooked_prepare)
        monkeypatch.setattr(FastS2D2Denoiser, "__setattr__", hooked_setattr)
        monkeypatch.setattr(FastS2D2Denoiser, "forward", hooked_forward)


@torch.no_grad()
def _old_caching_forward(self, x_t, t, x_src, bev, lidar):
    """The module's caching before the fix: the conditioning kept in an attribute and read back from
    it after preparing (another thread can replace it in between)."""
    self.reference._check_inputs(x_t, t, x_src, bev, lidar)
    inputs = (x_src, bev, lidar)
    versions = tuple(None if v.is_inference() else v._version for v in inputs)
    held = getattr(self, "_old_inputs", None)
    if held is None or any(a is not b for a, b in zip(held[0], inputs)) or held[1] != versions:
        self._old_cond = self._old_inputs = None
        self._old_cond = self.prepare(x_src, bev, lidar)
        self._old_inputs = (inputs, versions)
    return self.forward_prepared(x_t, t, self._old_cond)


def _refine(tmp, model_dir, workers: int, name: str) -> dict[str, bytes]:
    job = RefineJob(dataset=tmp / "kitti", base_predictions=tmp / "base", output=tmp / name, split="test",
                    sequences=["11"], workers=workers, backoff_s=0.0)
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
    monkeypatch.setattr(FastS2D2Denoiser, "forward", _old_caching_forward)
    one = _refine(tmp, model_dir, 1, "old-one")
    hook = HoldAfterPrepare(monkeypatch)
    two = _refine(tmp, model_dir, 2, "old-two")
    assert hook.held, "the interleaving was not forced"
    wrong = [name for name in one if two[name] != one[name]]
    assert len(wrong) == 1, wrong  # the held thread's frame, refined with the other frame's conditioning
