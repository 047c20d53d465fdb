"""``gssc serve`` as a subprocess on a free loopback port, for the benchmarks in ``deploy/``.

    with LocalServer({"GSSC_MODEL_REPOSITORY": "..."}, "overhead") as server:
        ready_s = server.wait_ready(900.0)   # load + warm-up (a compiling path compiles here)
        httpx.get(f"{server.url}/v1/models")

The server's settings come from the environment (``GSSC_*``, the same names as ``gssc serve``
reads), its output goes to ``$TMPDIR/gssc-<name>-<port>.log``, and it is stopped (SIGTERM, then
SIGKILL after 30 s) when the block ends.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


class ServerFailed(RuntimeError):
    """The server exited, or was not ready in time (the message names its log)."""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class LocalServer:
    def __init__(self, settings: dict[str, str], name: str):
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.env = dict(os.environ, GSSC_PORT=str(self.port), GSSC_HOST="127.0.0.1", **settings)
        self.log_path = Path(os.environ.get("TMPDIR", "/tmp")) / f"gssc-{name}-{self.port}.log"
        self.process: subprocess.Popen | None = None

    def __enter__(self) -> "LocalServer":
        with open(self.log_path, "w") as log_file:
            self.process = subprocess.Popen(
                [sys.executable, "-m", "clients.cli", "serve"],
                cwd=REPO,
                env=self.env,
                stdout=log_file,
                stderr=subprocess.STDOUT,
            )
        self.started = time.monotonic()
        return self

    def wait_ready(self, timeout_s: float) -> float:
        """Seconds from the start until ``/readyz`` answered 200 (:class:`ServerFailed` otherwise)."""
        import httpx

        assert self.process is not None
        deadline = self.started + timeout_s
        while True:
            if self.process.poll() is not None:
                raise ServerFailed(f"the server exited with {self.process.returncode}; log: {self.log_path}")
            try:
                if httpx.get(f"{self.url}/readyz", timeout=2.0).status_code == 200:
                    return time.monotonic() - self.started
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                raise ServerFailed(f"not ready after {timeout_s:.0f} s; log: {self.log_path}")
            time.sleep(1.0)

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def __exit__(self, *exc) -> None:
        if self.process is None:
            return
        self.process.terminate()
        try:
            self.process.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.process.kill()
