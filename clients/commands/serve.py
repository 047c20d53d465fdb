"""`gssc serve`: run the inference service (REST, Open Inference Protocol v2, /metrics) on uvicorn.

Settings come from ``GSSC_*`` environment variables and an optional settings file (``--config``,
YAML or JSON, keys as in ``service.settings.ServiceSettings``); ``--host``/``--port`` win over both.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

log = logging.getLogger(__name__)


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "serve", help="run the inference service on the bundled (or configured) models",
        description="Serve S2D2 scene completion over HTTP: POST /v1/complete, the Open Inference Protocol "
        "v2 under /v2, GET /metrics. Binds 127.0.0.1 unless told otherwise.")
    p.add_argument("--config", type=Path, default=None, help="settings file (YAML or JSON), e.g. model_repository, max_batch_size")
    p.add_argument("--host", default=None, help="bind address (default 127.0.0.1, setting host)")
    p.add_argument("--port", type=int, default=None, help="TCP port (default 8000, setting port)")
    p.set_defaults(func=run)


def run(args) -> int:
    import uvicorn

    from service.app import create_app
    from service.settings import CONFIG_FILE_ENV, ServiceSettings, read_settings_file

    try:
        if args.config is not None:
            read_settings_file(args.config)  # fail now, naming the file, on a missing file or unknown keys
            os.environ[CONFIG_FILE_ENV] = str(args.config.resolve())
        overrides = {k: v for k, v in (("host", args.host), ("port", args.port)) if v is not None}
        settings = ServiceSettings(**overrides)
    except (OSError, ValueError) as exc:  # pydantic's ValidationError is a ValueError
        log.error("cannot start the service: %s", exc)
        return 2
    log.info("serving on http://%s:%d (model repository: %s)", settings.host, settings.port,
             settings.model_repository or "bundled models/zoo")
    uvicorn.run(create_app(settings), host=settings.host, port=settings.port, log_level=settings.log_level,
                timeout_graceful_shutdown=max(1, int(settings.drain_timeout_s)))
    return 0
