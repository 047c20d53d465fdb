"""`gssc serve`: run the inference service (REST, Open Inference Protocol v2, /metrics) on uvicorn, and
the KServe v2 / Triton gRPC protocol on the same event loop (``--grpc-port``, default 8001; 0 = off).

Settings come from ``GSSC_*`` environment variables and an optional settings file (``--config``,
YAML or JSON, keys as in ``service.settings.ServiceSettings``); ``--host``/``--port`` win over both.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

from clients.errors import UsageError

log = logging.getLogger(__name__)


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
    p.add_argument("--port", type=int, default=None, help="TCP port (default 8000, setting port)")
    p.add_argument(
        "--grpc-port",
        type=int,
        default=None,
        help="TCP port of the KServe v2 / Triton gRPC protocol on the same host (default 8001, setting "
        "grpc_port, GSSC_GRPC_PORT); 0 = no gRPC",
    )
    p.set_defaults(func=run)


def build_app(settings):
    """The service's app with the gRPC protocol beside it (``settings.grpc_port``; 0: HTTP only)."""
    from service.app import create_app
    from service.grpc_server import install_grpc

    app = create_app(settings)
    install_grpc(app)
    return app


def run(args) -> int:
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
    serve(build_app(settings), settings)  # drains on SIGTERM, then returns: exit 0
    return 0
