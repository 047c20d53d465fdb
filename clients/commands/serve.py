"""`gssc serve`: run the inference service (REST, Open Inference Protocol v2, /metrics) on uvicorn, and
the KServe v2 / Triton gRPC protocol on the same event loop: the app :func:`service.app.create_app`
builds, as ``uvicorn --factory service.app:create_app`` runs it. The gRPC port is a setting of its own
(``--grpc-port``, ``GSSC_GRPC_PORT``), not derived from ``--port``: unset, ``gssc serve`` listens on
8001 (Triton's default); 0 = off. A port already taken is one line and exit 2.

Settings come from ``GSSC_*`` environment variables and an optional settings file (``--config``,
YAML or JSON, keys as in ``service.settings.ServiceSettings``); ``--host``/``--port`` win over both.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

from clients.errors import UsageError

log = logging.getLogger(__name__)

DEFAULT_GRPC_PORT = 8001
"""The gRPC port of ``gssc serve`` when no flag, environment variable or settings file names one."""


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "serve",
        help="run the inference service on the bundled (or configured) models",
        description="Serve S2D2 scene completion over HTTP: POST /v1/complete, the Open Inference Protocol "
        "v2 under /v2, GET /metrics. Binds 127.0.0.1 unless told otherwise.",
    )
    p.add_argument(
        "--config", type=Path, default=None, help="settings file (YAML or JSON), e.g. model_repository, max_batch_size"
    )
    p.add_argument("--host", default=None, help="bind address (default 127.0.0.1, setting host)")
    p.add_argument("--port", type=int, default=None, help="HTTP TCP port (default 8000, setting port, GSSC_PORT)")
    p.add_argument(
        "--grpc-port",
        type=int,
        default=None,
        help=f"TCP port of the KServe v2 / Triton gRPC protocol on the same host, its own setting whatever "
        f"--port says (default {DEFAULT_GRPC_PORT}, setting grpc_port, GSSC_GRPC_PORT); 0 = no gRPC",
    )
    p.set_defaults(func=run)


def run(args) -> int:
    from service.app import create_app
    from service.errors import ListenError
    from service.server import serve
    from service.settings import CONFIG_FILE_ENV, ServiceSettings, read_settings_file

    try:
        if args.config is not None:
            read_settings_file(args.config)  # fail now, naming the file, on a missing file or unknown keys
            os.environ[CONFIG_FILE_ENV] = str(args.config.resolve())
        overrides = {
            k: v for k, v in (("host", args.host), ("port", args.port), ("grpc_port", args.grpc_port)) if v is not None
        }
        settings = ServiceSettings(**overrides)
        if settings.grpc_port is None:
            settings = settings.model_copy(update={"grpc_port": DEFAULT_GRPC_PORT})
    except (OSError, ValueError) as exc:  # pydantic's ValidationError is a ValueError
        raise UsageError(f"cannot start the service: {exc}") from None
    log.info(
        "serving on http://%s:%d (model repository: %s)",
        settings.host,
        settings.port,
        settings.model_repository or "bundled models/zoo",
    )
    if settings.grpc_port:
        log.info("gRPC on %s:%d", settings.host, settings.grpc_port)
    try:
        serve(create_app(settings), settings)  # drains on SIGTERM, then returns: exit 0
    except ListenError as exc:  # a port taken: one line naming the setting, exit 2
        raise UsageError(str(exc)) from None
    return 0
