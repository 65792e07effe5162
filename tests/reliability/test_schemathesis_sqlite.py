"""schemathesis over every operation, on SQLite (``tests/reliability/operations.py``; a file per backend, so
the two run on separate pytest-xdist workers)."""

import pytest

from tests.reliability.operations import every_operation_answers_as_documented


@pytest.mark.parametrize("world", ["sqlite"], indirect=True)
def test_every_operation_answers_as_documented(world):
    every_operation_answers_as_documented(world)
