"""The uvicorn server ``gssc serve`` runs: uvicorn's own, with a drain that keeps its promise.

On SIGTERM (or SIGINT):

1. readiness answers 503 at once (the signal handler marks the service as draining);
2. the listener stays open while the batcher drains: new inference requests get a JSON 503 with
   ``Retry-After``, running batches finish, queued requests that cannot be served within
   ``drain_timeout_s`` get a JSON 503 (:meth:`service.batching.Batcher.close`); a request still
   uploading its body gets a JSON 503 at once (:func:`service.routes.deps.read_body`); a batch
   still running at the drain timeout (longer than the whole timeout) is answered with a JSON 503
   and left behind;
3. then uvicorn's graceful shutdown closes the listener and waits for the answers being written,
   bounded by its own timeout (:func:`graceful_timeout_s`, above the drain timeout), so it never
   cancels a request the batcher is still answering;
4. the process exits 0: a drained shutdown is a normal end (uvicorn would re-raise the signal and
   end with 143 under Kubernetes). A pipeline thread left behind (an abandoned batch, a warm-up
   still compiling) cannot be interrupted and would hold the interpreter's exit until it ends, so
   then the process ends with ``os._exit(0)`` once the logs are flushed.
"""

from __future__ import annotations

import logging
import math
import os
import signal
import socket
import sys
import threading

import uvicorn

from service.connections import CONNECTION_ROUTE, bounded_protocol
from service.errors import ListenError
from service.grpc_server import grpc_listen_error
from service.settings import ServiceSettings

logger = logging.getLogger(__name__)

SHUTDOWN_MARGIN_S = 5
"""Seconds uvicorn's graceful shutdown may take beyond the drain timeout (answers still being
written, a request still reading its body); the Kubernetes grace period adds it too."""


def graceful_timeout_s(settings: ServiceSettings) -> int:
    """uvicorn's ``timeout_graceful_shutdown``: above the drain timeout, so uvicorn never cancels a
    request task (a plain-text 500) while the batcher still answers it."""
    return math.ceil(settings.drain_timeout_s) + SHUTDOWN_MARGIN_S


class DrainingServer(uvicorn.Server):
    """uvicorn's server with the service's drain before uvicorn's own shutdown, and exit 0."""

    def __init__(self, config: uvicorn.Config, app):
        super().__init__(config)
        self.service = app.state.service

    def handle_exit(self, sig: int, frame) -> None:
        # not recorded in _captured_signals: uvicorn would re-raise it after shutdown (exit 143)
        if self.should_exit and sig == signal.SIGINT:
            self.force_exit = True
            return
        if not self.should_exit:
            logger.info(
                "signal %s: draining for up to %.1f s", signal.Signals(sig).name, self.service.settings.drain_timeout_s
            )
        self.service.draining = True  # readiness and new requests answer 503 from now on
        self.should_exit = True

    async def shutdown(self, sockets=None) -> None:
        await self.service.drain()  # the listener is still open: new requests get a JSON 503
        await super().shutdown(sockets)


HTTP_PORT_SETTING = "setting port (GSSC_PORT, gssc serve --port)"


def _bound_socket(host: str, port: int) -> socket.socket:
    """A TCP socket bound to ``host:port`` as uvicorn binds one (address reuse, no port sharing)."""
    sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError:
        sock.close()
        raise
    return sock


def _address(host: str, port: int) -> str:
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


def bind_listeners(settings: ServiceSettings) -> socket.socket:
    """The HTTP socket, bound before anything starts, and the gRPC port checked free: a port clash is
    :class:`~service.errors.ListenError` naming the setting, not a traceback from inside the server."""
    try:
        sock = _bound_socket(settings.host, settings.port)
    except OSError as exc:
        raise ListenError(
            f"cannot listen for HTTP on {_address(settings.host, settings.port)}: {exc.strerror or exc}; "
            f"choose another port: {HTTP_PORT_SETTING}"
        ) from None
    if settings.grpc_port:
        try:
            _bound_socket(settings.host, settings.grpc_port).close()
        except OSError as exc:
            sock.close()
            raise ListenError(
                grpc_listen_error(_address(settings.host, settings.grpc_port), exc.strerror or str(exc))
            ) from None
    return sock


def serve(app, settings: ServiceSettings) -> None:
    """Run ``app`` (from :func:`service.app.create_app`) until SIGTERM/SIGINT, then drain and return;
    :class:`~service.errors.ListenError` when a port is taken."""
    sock = bind_listeners(settings)
    telemetry = app.state.service.telemetry
    config = uvicorn.Config(
        app,
        host=settings.host,
        port=settings.port,
        log_level=settings.log_level,
        timeout_graceful_shutdown=graceful_timeout_s(settings),
        # the connection limits (service.connections): idle and header timeouts, header size and count,
        # open connections
        http=bounded_protocol(settings, lambda status: telemetry.count_request(CONNECTION_ROUTE, "", status)),
        timeout_keep_alive=settings.keep_alive_timeout_s,
    )
    DrainingServer(config, app).run(sockets=[sock])
    left = [t.name for t in threading.enumerate() if t is not threading.main_thread() and t.is_alive() and not t.daemon]
    if left:  # an abandoned batch or a warm-up still in a forward pass: do not wait for it
        logger.info(
            "exiting without waiting for %d worker thread(s) still in a forward pass: %s",
            len(left),
            ", ".join(sorted(left)),
        )
        logging.shutdown()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(0)
