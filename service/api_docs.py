"""The API description without a CDN: ``GET /openapi.json`` always, and with ``api_docs`` on (the
default) ``GET /docs`` (Swagger UI) and ``GET /redoc`` (ReDoc), whose scripts and styles come from
the ``fastapi-offline`` package installed with the service (``/docs/assets/...``), never from the
internet; no Google fonts, no online validator badge. FastAPI's own /docs would load them from a CDN,
which an offline deployment cannot reach. Without the assets installed the two pages are off (a
warning in the log) and ``/openapi.json`` is still served.

Every route here is behind the page token check (``service.routes.deps.require_page_token``) when
``api_token`` is set: open ``/docs?token=<token>`` in a browser; the page keeps the token in a
cookie for its own requests (the OpenAPI document, the assets).
"""

from __future__ import annotations

import importlib.util
import logging
from pathlib import Path

from fastapi import APIRouter, Depends, FastAPI, Request
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.responses import FileResponse, JSONResponse, Response

from service.errors import NotFound
from service.routes.deps import remember_token, require_page_token

logger = logging.getLogger(__name__)

ASSETS_PACKAGE = "fastapi_offline"
ASSETS = {
    "swagger-ui-bundle.js": "text/javascript",
    "swagger-ui.css": "text/css",
    "redoc.standalone.js": "text/javascript",
    "favicon.png": "image/png",
}
OPENAPI_URL, ASSETS_URL = "/openapi.json", "/docs/assets"


def assets_dir() -> Path | None:
    """The folder holding the Swagger UI and ReDoc files, or None when the package is missing."""
    spec = importlib.util.find_spec(ASSETS_PACKAGE)
    if spec is None or not spec.submodule_search_locations:
        return None
    folder = Path(next(iter(spec.submodule_search_locations))) / "static"
    return folder if all((folder / name).is_file() for name in ASSETS) else None


def install_api_docs(app: FastAPI, enabled: bool) -> None:
    """Add ``/openapi.json`` and, when ``enabled`` and the assets are installed, ``/docs``, ``/redoc``."""
    router = APIRouter(include_in_schema=False, dependencies=[Depends(require_page_token)])

    @router.get(OPENAPI_URL)
    async def openapi(request: Request) -> JSONResponse:
        return remember_token(request, JSONResponse(app.openapi()))

    folder = assets_dir() if enabled else None
    if enabled and folder is None:
        logger.warning(
            "api_docs is on but the Swagger UI assets (package %s) are not installed: /docs and "
            "/redoc are off, %s is served",
            ASSETS_PACKAGE.replace("_", "-"),
            OPENAPI_URL,
        )
    if folder is not None:
        title = f"{app.title} API"

        @router.get("/docs")
        async def swagger_ui(request: Request) -> Response:
            page = get_swagger_ui_html(
                openapi_url=OPENAPI_URL,
                title=title,
                swagger_js_url=f"{ASSETS_URL}/swagger-ui-bundle.js",
                swagger_css_url=f"{ASSETS_URL}/swagger-ui.css",
                swagger_favicon_url=f"{ASSETS_URL}/favicon.png",
                swagger_ui_parameters={"validatorUrl": None},
            )
            return remember_token(request, page)

        @router.get("/redoc")
        async def redoc(request: Request) -> Response:
            page = get_redoc_html(
                openapi_url=OPENAPI_URL,
                title=title,
                redoc_js_url=f"{ASSETS_URL}/redoc.standalone.js",
                redoc_favicon_url=f"{ASSETS_URL}/favicon.png",
                with_google_fonts=False,
            )
            return remember_token(request, page)

        @router.get(ASSETS_URL + "/{name}")
        async def asset(name: str) -> FileResponse:
            if name not in ASSETS:
                raise NotFound(f"no docs asset {name!r}; known: {', '.join(ASSETS)}")
            return FileResponse(folder / name, media_type=ASSETS[name])

    app.include_router(router)
