from tests.app.api.conftest import world  # noqa: F401  (the served world, on both backends)
