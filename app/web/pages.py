"""Routes of the map page and the docs: ``/`` → ``/map``, ``/map``, ``/static/…`` and ``/docs`` (Swagger UI
from the vendored assets: nothing is fetched from a CDN, so both work on a machine without internet).

The page itself needs no key; what it shows comes from the API with the key the user gives it (kept in the
browser; ``/map#key=KEY`` fills it in without sending it to the server in the address)."""

from __future__ import annotations

from fastapi import FastAPI
from fastapi.openapi.docs import get_swagger_ui_html, get_swagger_ui_oauth2_redirect_html
from fastapi.responses import FileResponse, HTMLResponse, RedirectResponse, Response
from fastapi.staticfiles import StaticFiles

from app.web.build import WEB, AssetsMissingError, missing

STATIC = WEB / "static"


def _assets_ready() -> None:
    absent = missing()
    if absent:
        raise AssetsMissingError(
            f"the page's front-end files are not built ({absent[0]} is missing): run `make install`"
        )


def install(app: FastAPI) -> None:
    """Add the page, its static files and the docs to ``app`` (created with ``docs_url=None``)."""
    app.mount("/static", StaticFiles(directory=STATIC, check_dir=False), name="static")

    @app.get("/", include_in_schema=False)
    def home() -> Response:
        return RedirectResponse("/map")

    @app.get("/map", include_in_schema=False)
    def map_page() -> Response:
        _assets_ready()
        return FileResponse(STATIC / "map.html", media_type="text/html", headers={"Cache-Control": "no-cache"})

    @app.get("/docs", include_in_schema=False)
    def docs() -> HTMLResponse:
        _assets_ready()
        return get_swagger_ui_html(
            openapi_url=app.openapi_url or "/openapi.json",
            title=f"{app.title} — API",
            swagger_js_url="/static/vendor/swagger-ui/swagger-ui-bundle.js",
            swagger_css_url="/static/vendor/swagger-ui/swagger-ui.css",
            swagger_favicon_url="/static/favicon.svg",
            oauth2_redirect_url="/docs/oauth2-redirect",
        )

    @app.get("/docs/oauth2-redirect", include_in_schema=False)
    def oauth2_redirect() -> HTMLResponse:
        return get_swagger_ui_oauth2_redirect_html()
