"""Start the real Triton Inference Server on a repository written by ``gssc export triton --pipeline``,
on this machine, without NVIDIA's container: the ``tritonserver`` binary (2.51) and its Python backend
that the ``nvidia-pytriton`` wheel ships (``make install-test`` installs it with ``--no-deps``).

Three facts make that binary run a model of this package (docs/clients.md, "`gssc export triton`"):

- the Python backend needs the stub built for this CPython, copied from the wheel's
  ``python_backend_stubs/X.Y/`` into a backend directory of our own;
- the stub runs the first ``python3`` on ``PATH``: this environment's ``bin/`` goes first, so it finds
  this package and torch;
- the binary's own libraries lie in the wheel's ``nvidia_pytriton.libs`` (``LD_LIBRARY_PATH``).

Used by the end-to-end tests (tests/e2e/test_triton_server.py) and ``deploy/bench_vs_triton.py``.
"""

from __future__ import annotations

import os
import shutil
import sys
import sysconfig
from pathlib import Path


def triton_root() -> Path:
    """The wheel's ``pytriton/tritonserver`` folder, found by path (importing ``pytriton`` would need
    its own Python dependencies, which nothing here uses); :class:`FileNotFoundError` naming the
    install command when it is missing."""
    root = Path(sysconfig.get_paths()["purelib"]) / "pytriton" / "tritonserver"
    if not (root / "bin" / "tritonserver").is_file():
        raise FileNotFoundError(f"no tritonserver at {root}: run `make install-test` (nvidia-pytriton)")
    return root


def backend_directory(workdir: str | os.PathLike) -> Path:
    """``workdir/backends``: the wheel's Python backend with the stub for this CPython beside it."""
    root = triton_root()
    backends = Path(workdir) / "backends"
    if not (backends / "python").is_dir():
        shutil.copytree(root / "backends" / "python", backends / "python")
    stub = root / "python_backend_stubs" / f"{sys.version_info.major}.{sys.version_info.minor}"
    shutil.copy2(stub / "triton_python_backend_stub", backends / "python" / "triton_python_backend_stub")
    return backends


def environment(base: dict[str, str] | None = None) -> dict[str, str]:
    """``base`` (default: this process's environment) with this interpreter's ``bin/`` first on
    ``PATH`` and the wheel's libraries on ``LD_LIBRARY_PATH``."""
    env = dict(os.environ if base is None else base)
    env["PATH"] = str(Path(sys.executable).parent) + os.pathsep + env.get("PATH", "")
    libs = Path(sysconfig.get_paths()["purelib"]) / "nvidia_pytriton.libs"
    env["LD_LIBRARY_PATH"] = os.pathsep.join(p for p in (str(libs), env.get("LD_LIBRARY_PATH", "")) if p)
    return env


def command(
    model_repository: str | os.PathLike,
    backends: str | os.PathLike,
    *,
    http_port: int,
    grpc_port: int,
    metrics_port: int,
    address: str = "127.0.0.1",
) -> list[str]:
    """The ``tritonserver`` command line serving ``model_repository`` with the backends of
    :func:`backend_directory`, each listener on ``address``."""
    argv = [str(triton_root() / "bin" / "tritonserver"), "--model-repository", str(model_repository)]
    argv += ["--backend-directory", str(backends)]
    for listener, port in (("http", http_port), ("grpc", grpc_port), ("metrics", metrics_port)):
        argv += [f"--{listener}-address", address, f"--{listener}-port", str(port)]
    return argv
