"""The API's documentation pages, ``/docs`` (Swagger UI) and ``/redoc`` (ReDoc), without a CDN.

FastAPI's own pages load Swagger UI and ReDoc from a CDN, so on a network without internet access
(a test bench, a closed cluster) they are blank. Here the pages load the same scripts, style sheet
and favicon from the files the ``fastapi-offline`` package installs, served under
:data:`ASSETS_URL`. Only the files are used, not its ``FastAPIOffline`` factory: the app is built
by :func:`app.main.create_app`, and :func:`install_docs_pages` replaces the two pages on it.
"""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.openapi.docs import (
    get_redoc_html,
    get_swagger_ui_html,
    get_swagger_ui_oauth2_redirect_html,
)
from fastapi.responses import HTMLResponse
from fastapi.staticfiles import StaticFiles

__all__ = ["ASSETS", "ASSETS_URL", "assets_dir", "install_docs_pages"]

ASSETS_URL = "/docs-assets"
"""Where the page assets are served (outside the API: no key, not in the OpenAPI document)."""

ASSETS = ("swagger-ui-bundle.js", "swagger-ui.css", "redoc.standalone.js", "favicon.png")
"""The files the pages need from the package."""


def assets_dir() -> Path:
    """The directory of Swagger UI's and ReDoc's files as installed with ``fastapi-offline``.

    Raises
    ------
    RuntimeError
        When a file is missing (a broken installation): the server should not start with docs
        pages that cannot render.
    """
    directory = Path(str(files("fastapi_offline") / "static"))
    missing = [name for name in ASSETS if not (directory / name).is_file()]
    if missing:
        raise RuntimeError(f"the docs pages' files {', '.join(missing)} are missing from "
                           f"{directory}; reinstall fastapi-offline")
    return directory


def install_docs_pages(app: FastAPI, *, docs_url: str = "/docs", redoc_url: str = "/redoc") -> None:
    """Serve ``docs_url`` and ``redoc_url`` from installed files instead of FastAPI's CDN pages."""
    oauth2_redirect = app.swagger_ui_oauth2_redirect_url or "/docs/oauth2-redirect"
    replaced = {app.docs_url, app.redoc_url, oauth2_redirect, docs_url, redoc_url}
    # FastAPI registered its CDN pages when the app was made; drop them so these answer instead.
    app.router.routes[:] = [r for r in app.router.routes if getattr(r, "path", None) not in replaced]
    app.docs_url, app.redoc_url = docs_url, redoc_url
    app.mount(ASSETS_URL, StaticFiles(directory=assets_dir()), name="docs-assets")

    def urls(request: Request) -> tuple[str, str]:
        root = request.scope.get("root_path", "")
        return f"{root}{ASSETS_URL}", f"{root}{app.openapi_url}"

    @app.get(docs_url, include_in_schema=False)
    async def swagger_ui(request: Request) -> HTMLResponse:
        assets, openapi = urls(request)
        return get_swagger_ui_html(
            openapi_url=openapi, title=f"{app.title} - Swagger UI",
            oauth2_redirect_url=oauth2_redirect,
            swagger_js_url=f"{assets}/swagger-ui-bundle.js",
            swagger_css_url=f"{assets}/swagger-ui.css",
            swagger_favicon_url=f"{assets}/favicon.png",
            swagger_ui_parameters=app.swagger_ui_parameters)

    @app.get(oauth2_redirect, include_in_schema=False)
    async def swagger_ui_redirect() -> HTMLResponse:
        return get_swagger_ui_oauth2_redirect_html()

    @app.get(redoc_url, include_in_schema=False)
    async def redoc(request: Request) -> HTMLResponse:
        assets, openapi = urls(request)
        # ReDoc's default fonts come from Google: without them it falls back to the system's
        return get_redoc_html(openapi_url=openapi, title=f"{app.title} - ReDoc",
                              redoc_js_url=f"{assets}/redoc.standalone.js",
                              redoc_favicon_url=f"{assets}/favicon.png", with_google_fonts=False)
