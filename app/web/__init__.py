"""The map page (``/map``) and the API docs (``/docs``), served from files bundled at build time."""
