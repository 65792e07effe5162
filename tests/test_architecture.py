"""The numerical core stays pure: models/ imports only numpy, scipy, networkx, numba (compiled loops), pymetis,
the standard library and itself."""

import ast
import sys
from pathlib import Path

MODELS = Path(__file__).resolve().parents[1] / "models"
ALLOWED = {"numpy", "scipy", "networkx", "numba", "pymetis", "models"} | set(sys.stdlib_module_names)


def imported_roots(path: Path) -> set[str]:
    roots = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            roots |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            roots.add(node.module.split(".")[0])
    return roots


def test_models_imports_nothing_but_the_numerical_stack():
    files = sorted(MODELS.rglob("*.py"))
    assert files, "models/ has no modules"
    offenders = {str(path.relative_to(MODELS.parent)): sorted(imported_roots(path) - ALLOWED) for path in files}
    offenders = {path: names for path, names in offenders.items() if names}
    assert offenders == {}, f"models/ must not import these: {offenders}"


def test_the_check_catches_a_forbidden_import(tmp_path):
    sample = tmp_path / "sample.py"
    sample.write_text("import numpy\nfrom fastapi import FastAPI\nimport osmium.io\nfrom app.cli import main\n")
    assert imported_roots(sample) - ALLOWED == {"fastapi", "osmium", "app"}


def test_the_slowest_first_schedule_names_test_files_that_exist():
    from tests.conftest import REPO, SLOWEST_FIRST

    missing = [name for name in SLOWEST_FIRST if not (REPO / name).is_file()]
    assert not missing, f"tests/conftest.py's SLOWEST_FIRST names files that are gone: {missing}"
    assert len(set(SLOWEST_FIRST)) == len(SLOWEST_FIRST)
