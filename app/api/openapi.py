"""Print the API's OpenAPI document (``make openapi`` writes it to openapi/openapi.json)."""

from __future__ import annotations

import json
from typing import Any


def document() -> dict[str, Any]:
    """The OpenAPI document of ``create_app()``; building it touches no database or files."""
    from app.api import create_app
    from app.settings import get_settings

    return create_app(get_settings(database_url="sqlite://", preload_networks=False)).openapi()


def render() -> str:
    return json.dumps(document(), indent=2, sort_keys=True) + "\n"


if __name__ == "__main__":
    print(render(), end="")
