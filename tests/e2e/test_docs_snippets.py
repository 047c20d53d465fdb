"""The Python API snippet of docs/clients.md runs as pasted, from the repository root, on the bundled pair: it
prints the output shapes, and its log names the execution paths chosen and says, before the first call, that
the call compiles (a first call that compiled for a minute without a word was an edge a new user hit)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]

pytestmark = [
    pytest.mark.slow,
    pytest.mark.xdist_group("bundled-zoo-compiled"),
]  # the service test reuses these kernels


def python_blocks(markdown: str) -> list[str]:
    return re.findall(r"^```python\n(.*?)^```", markdown, re.M | re.S)


def test_the_from_pretrained_snippet_runs_as_pasted():
    blocks = [b for b in python_blocks((REPO / "docs" / "clients.md").read_text()) if "from_pretrained" in b]
    assert len(blocks) == 1, "docs/clients.md holds one from_pretrained snippet"
    env = {**os.environ, "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "2")}
    done = subprocess.run(
        [sys.executable, "-c", blocks[0]], cwd=REPO, env=env, capture_output=True, text=True, timeout=900
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.strip().splitlines()[-1] == "(256, 256, 32) (256, 256) (256, 256, 32)", done.stdout
    log = done.stderr
    assert re.search(r"refiner \S+ runs on execution path \S+", log), log[-3000:]
    compiling = log.find("compiling ")
    assert compiling >= 0 and "the first call per shape compiles" in log, log[-3000:]
