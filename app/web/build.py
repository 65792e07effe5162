"""Copy the map page's front-end libraries from ``app/web/node_modules`` (``npm ci``) into
``app/web/static/vendor``: run by ``make install``, so the served page fetches nothing from elsewhere.

``python -m app.web.build`` — exits 2 with one line naming what is missing."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

from models.errors import ProcabError

WEB = Path(__file__).resolve().parent
VENDOR = WEB / "static" / "vendor"
#: (source under node_modules, destination under static/vendor)
FILES: tuple[tuple[str, str], ...] = (
    ("leaflet/dist/leaflet.js", "leaflet/leaflet.js"),
    ("leaflet/dist/leaflet.css", "leaflet/leaflet.css"),
    ("leaflet/dist/images", "leaflet/images"),
    ("leaflet/LICENSE", "leaflet/LICENSE"),
    ("swagger-ui-dist/swagger-ui-bundle.js", "swagger-ui/swagger-ui-bundle.js"),
    ("swagger-ui-dist/swagger-ui.css", "swagger-ui/swagger-ui.css"),
    ("swagger-ui-dist/oauth2-redirect.html", "swagger-ui/oauth2-redirect.html"),
    ("swagger-ui-dist/LICENSE", "swagger-ui/LICENSE"),
)


class AssetsMissingError(ProcabError):
    """The map page's front-end files are not built (``make install`` builds them)."""


def missing() -> list[str]:
    """The vendored files the page needs that are not in place (empty: the page is servable)."""
    return [destination for _, destination in FILES if not (VENDOR / destination).exists()]


def build(modules: Path = WEB / "node_modules") -> None:
    for source, destination in FILES:
        origin, target = modules / source, VENDOR / destination
        if not origin.exists():
            raise FileNotFoundError(f"{origin} is missing: run `npm ci --prefix app/web` first")
        target.parent.mkdir(parents=True, exist_ok=True)
        if origin.is_dir():
            shutil.copytree(origin, target, dirs_exist_ok=True)
        else:
            shutil.copy2(origin, target)


if __name__ == "__main__":
    try:
        build()
    except FileNotFoundError as error:
        print(f"error: {error}", file=sys.stderr)
        sys.exit(2)
    print(f"map page assets in {VENDOR}")
