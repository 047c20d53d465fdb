"""Demo scenes for the viewer: when ``GSSC_VIEWER_SAMPLES`` is not set, ``/viewer/samples`` offers
scenes 0, 1 and 2 of the held-out synthetic seed 9999 (``models.synthesis.generate_pair``) with their
ground truth, so the page opens on something to look at.

The scenes are generated once, in a background thread, into a cache root and reused on later starts:

- ``GSSC_VIEWER_DEMO_DIR`` if set, else ``$XDG_CACHE_HOME/gssc/viewer_demo/<GENERATOR_VERSION>``
  (``~/.cache`` without ``XDG_CACHE_HOME``), ``GENERATOR_VERSION`` being
  ``models.synthesis.pairs.GENERATOR_VERSION``: a changed generator never reuses stale scenes;
- the root is a SemanticKITTI layout (``sequences/08/voxels/00000{0,1,2}.{bin,label,...}`` written
  by ``models.synthesis.writer.write_pair``, each file renamed into place); the marker file
  ``DEMO_MARKER`` (generator version, seed, scene count) is written, atomically, only after all the
  scenes exist, and a root counts as finished only when its marker matches the current generator
  version, seed and count and every scene's files are there;
- one :class:`DemoScenes` per root (``demo_scenes_for``), a lock so that concurrent first requests
  start one generation, and an advisory file lock (``flock``) so that two server processes sharing a
  cache root do not write the same files at once;
- ``GSSC_VIEWER_DEMO=0`` (or ``false``, ``no``, ``off``) turns demo scenes off;
- after the synthetic scenes the same thread writes the real scene ``real/08/000000``
  (``service.demo_real``: frame 08/000000 of the real sample with its accumulated target and known
  region) under ``<root>/real`` with its own marker, so a root finished before it existed gains it
  without generating the synthetic scenes again; without the sample it is absent (logged), and a
  failure to build it is logged and leaves the synthetic scenes ready.

Nothing here is sent to clients but the status words and the sample keys: never a path.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import re
import threading
from pathlib import Path

from models.semkitti import Frame
from service import demo_real

logger = logging.getLogger("gssc.viewer")

DEMO_ENV = "GSSC_VIEWER_DEMO"
DEMO_DIR_ENV = "GSSC_VIEWER_DEMO_DIR"
DEMO_SEED = 9999  # the held-out seed (never used for training)
DEMO_SCENES = 3  # scenes 0, 1, 2
DEMO_SPLIT = "08"  # models.synthesis.writer.frame_for: scene i -> 08/00000i
DEMO_MARKER = "viewer_demo.json"
LOCK_FILE = ".viewer_demo.lock"
_OFF = {"0", "false", "no", "off"}

# states reported to clients
DISABLED, IDLE, GENERATING, READY, ERROR = "disabled", "idle", "generating", "ready", "error"


def demo_enabled() -> bool:
    return os.environ.get(DEMO_ENV, "1").strip().lower() not in _OFF


def generator_version() -> str:
    from models.synthesis.pairs import GENERATOR_VERSION

    return GENERATOR_VERSION


def _path_safe(name: str) -> str:
    """A generator version as one path component (no separators, no leading dots)."""
    return re.sub(r"[^A-Za-z0-9._+-]", "_", name).lstrip(".") or "_"


def default_demo_root(version: str | None = None) -> Path:
    """``$XDG_CACHE_HOME/gssc/viewer_demo/<version>`` (``~/.cache`` without ``XDG_CACHE_HOME``)."""
    cache = os.environ.get("XDG_CACHE_HOME") or ""
    base = Path(cache) if cache.strip() else Path.home() / ".cache"
    return base / "gssc" / "viewer_demo" / _path_safe(version or generator_version())


def demo_root() -> Path:
    """``GSSC_VIEWER_DEMO_DIR`` if set, else :func:`default_demo_root`."""
    value = os.environ.get(DEMO_DIR_ENV, "").strip()
    return Path(value).expanduser() if value else default_demo_root()


def demo_frame(root: Path, index: int) -> Frame:
    from models.synthesis.writer import frame_for

    return frame_for(root, DEMO_SPLIT, index)


def _frame_files_exist(frame: Frame) -> bool:
    from models.synthesis.writer import frame_complete

    return frame_complete(frame)


class DemoScenes:
    """The demo scenes of one cache root: ``status()`` reports what is ready, ``start()`` starts the
    generation in a daemon thread unless the root is finished or a generation runs already."""

    def __init__(
        self,
        root: Path,
        *,
        seed: int = DEMO_SEED,
        count: int = DEMO_SCENES,
        version: str | None = None,
        real_sample: Path | None = None,
    ):
        self.root = Path(root)
        self.seed = int(seed)
        self.count = int(count)
        self.version = version or generator_version()
        # the real sample's root (service.demo_real.real_sample_root() by default)
        self.real_sample = Path(real_sample) if real_sample is not None else demo_real.real_sample_root()
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._ready: list[int] = []
        self._real_ready = False
        self._state = IDLE
        self.error: str | None = None  # for the server log and tests; never sent to clients
        self.real_error: str | None = None  # why the real scene is absent (server log and tests)

    # ---- the finished-root marker ------------------------------------------------------------
    @property
    def marker_path(self) -> Path:
        return self.root / DEMO_MARKER

    def _marker(self) -> dict:
        return {"generator": self.version, "seed": self.seed, "scenes": self.count, "split": DEMO_SPLIT}

    def finished(self) -> bool:
        """The marker matches this generator version, seed and count, and every scene is on disk."""
        try:
            found = json.loads(self.marker_path.read_text())
        except (OSError, ValueError):
            return False
        if not isinstance(found, dict) or any(found.get(k) != v for k, v in self._marker().items()):
            return False
        return all(_frame_files_exist(demo_frame(self.root, i)) for i in range(self.count))

    def _write_marker(self) -> None:
        tmp = self.marker_path.with_name(self.marker_path.name + f".tmp{os.getpid()}")
        tmp.write_text(json.dumps(self._marker(), indent=2, sort_keys=True) + "\n")
        os.replace(tmp, self.marker_path)

    # ---- state ------------------------------------------------------------------------------
    def frame(self, index: int) -> Frame:
        return demo_frame(self.root, index)

    def ready_frames(self) -> list[Frame]:
        """The synthetic scenes ready so far."""
        with self._lock:
            return [self.frame(i) for i in self._ready]

    def real_frame(self) -> Frame | None:
        """The real scene's frame once it is on disk, else None."""
        with self._lock:
            return demo_real.real_frame(self.root) if self._real_ready else None

    def _real_wanted(self) -> bool:
        """The real scene is still to be written: the sample is there and the root lacks it."""
        if demo_real.finished(self.root):
            return False
        if not demo_real.sample_available(self.real_sample):
            if self.real_error is None:
                self.real_error = f"the real sample is not under {self.real_sample}"
                logger.info("viewer demo: %s (set %s): no real scene", self.real_error, demo_real.REAL_SAMPLE_ENV)
            return False
        return True

    def status(self) -> str:
        with self._lock:
            return self._state

    def start(self) -> str:
        """Start generating unless finished (then READY) or running; returns the state after."""
        with self._lock:
            if self._state in (READY, GENERATING, ERROR):
                return self._state
            if self.finished() and not self._real_wanted():
                self._ready = list(range(self.count))
                self._real_ready = demo_real.finished(self.root)
                self._state = READY
                return self._state
            self._state = GENERATING
            self._ready = []
            self._thread = threading.Thread(target=self._run, name="gssc-viewer-demo", daemon=True)
            self._thread.start()
            return self._state

    def join(self, timeout: float | None = None) -> None:
        thread = self._thread
        if thread is not None:
            thread.join(timeout)

    # ---- generation (the background thread) ---------------------------------------------------
    @contextlib.contextmanager
    def _process_lock(self):
        """An advisory lock on the root shared with other server processes (a no-op without fcntl)."""
        try:
            import fcntl
        except ImportError:  # pragma: no cover - not on Linux
            yield
            return
        with open(self.root / LOCK_FILE, "a+b") as handle:
            fcntl.flock(handle.fileno(), fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(handle.fileno(), fcntl.LOCK_UN)

    def _run(self) -> None:
        try:
            self.root.mkdir(parents=True, exist_ok=True)
            with self._process_lock():
                if not self.finished():  # another process may have finished it while we waited
                    self._generate()
                    self._write_marker()
                if not self.finished():
                    raise RuntimeError("the demo root is incomplete after generation")
                with self._lock:
                    self._ready = list(range(self.count))
                if self._real_wanted():
                    self._generate_real()
            with self._lock:
                self._real_ready = demo_real.finished(self.root)
                self._state = READY
            logger.info(
                "viewer demo scenes ready (%d held-out scenes of seed %d%s)",
                self.count,
                self.seed,
                ", and the real scene " + demo_real.REAL_KEY if self._real_ready else "",
            )
        except Exception as exc:  # the page reports "error"; the details go to the server log only
            with self._lock:
                self._state = ERROR
                self.error = f"{type(exc).__name__}: {exc}"
            logger.exception("generating the viewer demo scenes failed")

    def _generate(self) -> None:
        import models.synthesis as synthesis
        from models.synthesis.writer import write_pair

        # a root without a matching marker may hold scenes of another generator: write every scene
        # again (each file is renamed into place, so a reader never sees a half-written file)
        with contextlib.suppress(OSError):
            self.marker_path.unlink()
        for index in range(self.count):
            logger.info("generating viewer demo scene %d/%d (seed %d)", index + 1, self.count, self.seed)
            pair = synthesis.generate_pair(self.seed, index)
            write_pair(self.frame(index), pair)
            with self._lock:
                self._ready.append(index)

    def _generate_real(self) -> None:
        """The real scene; a failure is logged and leaves it absent (the synthetic scenes stay ready)."""
        logger.info("building the viewer's real demo scene %s (about 15 s)", demo_real.REAL_KEY)
        try:
            demo_real.write_real_scene(self.root, demo_real.load_real_scene(self.real_sample))
        except Exception as exc:
            self.real_error = f"{type(exc).__name__}: {exc}"
            logger.exception("building the viewer's real demo scene failed; it is not offered")


_registry: dict[tuple, DemoScenes] = {}
_registry_lock = threading.Lock()


def demo_scenes_for(root: Path | None = None) -> DemoScenes:
    """The one :class:`DemoScenes` of this process for ``root`` (default :func:`demo_root`) and the
    current generator version."""
    root = Path(root) if root is not None else demo_root()
    version = generator_version()
    real_sample = demo_real.real_sample_root()
    key = (str(root.absolute()), version, str(real_sample))
    with _registry_lock:
        scenes = _registry.get(key)
        if scenes is None:
            scenes = _registry[key] = DemoScenes(root, version=version, real_sample=real_sample)
        return scenes


def reset_registry() -> None:
    """Forget every :class:`DemoScenes` of this process (tests)."""
    with _registry_lock:
        _registry.clear()
