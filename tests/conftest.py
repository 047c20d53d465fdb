"""Shared test fixtures. Real SemanticKITTI files come from ../shared/data/real beside the checkout."""

from __future__ import annotations

import collections
import os
from pathlib import Path

import pytest

# In-process services (ServiceSettings read in the test process) run the eager reference unless a test
# names a path: the default `auto` compiles at warm-up, a cost these random-weight test repositories
# would pay in every test for nothing. The e2e servers pin it in their settings file (e2e/conftest.py);
# tests of the default itself pass execution_path explicitly or clear this.
os.environ.setdefault("GSSC_EXECUTION_PATH", "eager")
# in-process apps offer no viewer demo scenes unless a test turns them on (generating them takes ~20 s)
os.environ.setdefault("GSSC_VIEWER_DEMO", "0")

REPO_ROOT = Path(__file__).resolve().parents[1]
REAL_DATA = Path(os.environ.get("GSSC_REAL_DATA", REPO_ROOT.parent / "shared" / "data" / "real"))
MINI_ROOT = REAL_DATA / "semantickitti_mini_v1.0"
SCOPED_DISTRIBUTIONS = ("loadscope", "loadfile", "loadgroup")  # pytest-xdist modes that key work by node id


def pytest_collection_modifyitems(config, items):
    """Under pytest-xdist's ``--dist loadgroup`` (``make test``), a module's tests run on one worker, in
    order, so its module-scoped servers start once: each test joins its module's group unless it names
    one (``pytest.mark.xdist_group``; modules that share a compile cache name the same group so the
    second one finds the first's kernels)."""
    for item in items:
        if item.get_closest_marker("xdist_group") is None:
            item.add_marker(pytest.mark.xdist_group(item.nodeid.split("::", 1)[0]))


@pytest.hookimpl(optionalhook=True)
def pytest_xdist_node_collection_finished(node, ids):
    """pytest-xdist's controller, scheduling by module or group, keys its work by node id: tests that
    share one (the schemathesis operations of one test do) would run once, silently. Stop the run with
    their names instead; such a module belongs in the single-process run (``serial``)."""
    dist = node.config.option.dist
    shared = sorted(nodeid for nodeid, n in collections.Counter(ids).items() if n > 1)
    if dist in SCOPED_DISTRIBUTIONS and shared:
        pytest.exit(
            f"{len(shared)} node id(s) name several tests, so --dist {dist} would run only one of each: "
            f"{', '.join(shared[:3])}; mark their module serial (the single-process run)",
            returncode=pytest.ExitCode.USAGE_ERROR,
        )


@pytest.fixture(scope="session")
def real_data() -> Path:
    if not REAL_DATA.is_dir():
        raise RuntimeError(f"real SemanticKITTI test data not found at {REAL_DATA} (../shared beside the checkout)")
    return REAL_DATA


@pytest.fixture(scope="session")
def mini_root(real_data) -> Path:
    return MINI_ROOT
