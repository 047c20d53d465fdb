"""A persistent compile cache for the compiling execution paths (``torch.compile`` / inductor).

Inductor keeps its compiled kernels and FX-graph cache under ``TORCHINDUCTOR_CACHE_DIR``, by default a
directory under ``/tmp`` that a container or a reboot throws away, so every cold start recompiles
(minutes for the refiner at full resolution). :func:`use_compile_cache` points inductor at a directory
that persists:

- the given directory (the service setting ``compile_cache_dir`` / ``GSSC_COMPILE_CACHE_DIR``), else
- ``TORCHINDUCTOR_CACHE_DIR`` when the environment already sets it (an operator's choice wins), else
- ``$XDG_CACHE_HOME/gssc/inductor`` (``~/.cache/gssc/inductor`` without ``XDG_CACHE_HOME``).

Importing ``torch._inductor`` sets ``TORCHINDUCTOR_CACHE_DIR`` itself, to inductor's temporary default
(``/tmp/torchinductor_<user>``), so a process that touched inductor before (a path's availability check,
the caller's own ``torch.compile``) would otherwise read that as the operator's choice and compile into
``/tmp`` every time. That value counts as no choice.

Call it before the first compilation; inductor reads the variable when it compiles. A directory asked for
that cannot be used is an error; the default that cannot (a read-only home) falls back with a warning.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

log = logging.getLogger(__name__)

INDUCTOR_ENV = "TORCHINDUCTOR_CACHE_DIR"


def default_compile_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/gssc/inductor`` (``~/.cache`` without ``XDG_CACHE_HOME``)."""
    cache = os.environ.get("XDG_CACHE_HOME") or ""
    root = Path(cache) if cache else Path.home() / ".cache"
    return root / "gssc" / "inductor"


def _inductor_default() -> str:
    """The directory inductor writes into when nobody chose one (and sets the variable to on import)."""
    from torch._inductor.runtime.cache_dir_utils import default_cache_dir

    return os.path.abspath(default_cache_dir())


def _operator_choice() -> str | None:
    """``TORCHINDUCTOR_CACHE_DIR`` as the operator set it: None when unset or inductor's own default."""
    value = os.environ.get(INDUCTOR_ENV)
    if not value or os.path.abspath(value) == _inductor_default():
        return None
    return value


def _usable(path: Path) -> str | None:
    """Why ``path`` cannot serve as the cache (None: it can), creating it if needed."""
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        return f"compile cache directory {path} cannot be created: {exc.strerror or exc}"
    if not os.access(path, os.W_OK | os.X_OK):
        return f"compile cache directory {path} is not writable"
    return None


def use_compile_cache(directory: str | os.PathLike | None = None) -> Path | None:
    """Make ``directory`` (see the module docstring for the default) inductor's cache, creating it; returns
    the directory in use. A directory that was asked for (``directory`` or ``TORCHINDUCTOR_CACHE_DIR``) and
    cannot be created or written raises ``ValueError`` naming it. The user-cache default that cannot (a
    read-only home, as in a container with a read-only root filesystem) leaves inductor on its own
    temporary directory with a warning, and returns None."""
    if directory is not None:
        path = Path(directory).expanduser()
    elif chosen := _operator_choice():
        path = Path(chosen)
    else:
        path = default_compile_cache_dir()
        problem = _usable(path)
        if problem:
            log.warning(
                "%s; compiled kernels go to inductor's temporary directory and will not persist "
                "(set GSSC_COMPILE_CACHE_DIR to a writable volume)",
                problem,
            )
            return None
    problem = _usable(path)
    if problem:
        raise ValueError(problem)
    if os.environ.get(INDUCTOR_ENV) != str(path):
        os.environ[INDUCTOR_ENV] = str(path)
        log.info("compile cache: %s", path)
    return path
