"""The numerical core stays pure: models/ imports only numpy, scipy, networkx, numba (compiled loops), pymetis,
the standard library and itself; the peer baselines (``PEERS``) may also import the libraries their published
method is built on (optional: ``procab[peers]``)."""

import ast
import sys
from pathlib import Path

MODELS = Path(__file__).resolve().parents[1] / "models"
ALLOWED = {"numpy", "scipy", "networkx", "numba", "pymetis", "models"} | set(sys.stdlib_module_names)
#: peer baselines and what else they may import: the ECML 2015 winner's MLP (PyTorch, scikit-learn's mean-shift)
PEERS = {"models/evaluation/ecml.py": {"torch", "sklearn"}}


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
    offenders = {}
    for path in files:
        name = str(path.relative_to(MODELS.parent))
        offenders[name] = sorted(imported_roots(path) - ALLOWED - PEERS.get(name, set()))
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


#: each package's layer: a module may import only from its own package or from a lower layer, so the tree reads
#: as the pipeline (the numerical core under the service; storage and inputs under the services that use them;
#: the HTTP API and the CLI on top)
LAYERS = {
    "models.errors": 0, "models.threads": 0, "models.kernels": 1, "models.network": 2, "models.matching": 3,
    "models.timing": 3, "models.maxent": 4, "models.evaluation": 5,
    "app.settings": 10, "app.threads": 10, "app.memory": 10, "app.web": 10,
    "app.db": 11, "app.io": 11, "app.matching": 12, "app.auth": 12, "app.catalog": 12,
    "app.services": 13, "app.jobs": 13, "app.evaluation": 14, "app.api": 15, "app.demo": 16, "app.cli": 17,
}  # fmt: skip


def package_of(module: str) -> str:
    parts = module.split(".")
    return "models.kernels" if parts == ["models"] else ".".join(parts[:2])


def upward_imports(root: Path) -> list[str]:
    """'importer → imported' for every import of a package at the importer's layer or above."""
    found = []
    for path in sorted(root.rglob("*.py")):
        parts = path.relative_to(root.parent).with_suffix("").parts
        source = package_of(".".join(p for p in parts if p != "__init__"))
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            names = []
            if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            elif isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            for name in names:
                if name.split(".")[0] not in ("app", "models"):
                    continue
                target = package_of(name)
                if target != source and LAYERS.get(target, 99) >= LAYERS.get(source, -1):
                    found.append(f"{path.relative_to(root.parent)}: {source} → {target}")
    return found


def test_imports_point_down_the_layers():
    for root in (MODELS, MODELS.parent / "app"):
        packages = {package_of(".".join(p.relative_to(root.parent).with_suffix("").parts)) for p in root.rglob("*.py")}
        unplaced = sorted(p for p in packages if p not in LAYERS and p not in ("app.__init__", "models.__init__"))
        assert not unplaced, f"give these packages a layer in LAYERS: {unplaced}"
        assert upward_imports(root) == []


def test_the_layer_check_catches_an_upward_import(tmp_path):
    network = tmp_path / "models" / "network"
    network.mkdir(parents=True)
    (network / "graph.py").write_text(
        "from models.maxent.partition import PartitionSolver\nfrom models import kernels\n"
    )
    assert upward_imports(tmp_path / "models") == ["models/network/graph.py: models.network → models.maxent"]


#: functions allowed past ``MAX_FUNCTION_LINES``, with why: one compiled search loop, whose state (heap, bounds,
#: sums) would otherwise pass through a call on every settled segment
LONG_KERNELS = {"models/kernels/trees.py:sums_to_targets"}
MAX_MODULE_LINES, MAX_FUNCTION_LINES = 800, 100


def oversized(root: Path) -> list[str]:
    """Modules over ``MAX_MODULE_LINES`` and functions over ``MAX_FUNCTION_LINES`` lines below ``root``."""
    found = []
    for path in sorted(root.rglob("*.py")):
        name = str(path.relative_to(root.parent))
        text = path.read_text()
        if len(text.splitlines()) > MAX_MODULE_LINES:
            found.append(f"{name}: {len(text.splitlines())} lines")
        for node in ast.walk(ast.parse(text, filename=name)):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                length = (node.end_lineno or node.lineno) - node.lineno + 1
                if length > MAX_FUNCTION_LINES and f"{name}:{node.name}" not in LONG_KERNELS:
                    found.append(f"{name}:{node.name}: {length} lines")
    return found


def test_no_room_is_too_big_to_know_what_you_may_touch():
    assert [*oversized(MODELS), *oversized(MODELS.parent / "app")] == []


def test_the_size_check_catches_a_long_function(tmp_path):
    package = tmp_path / "models"
    package.mkdir()
    (package / "long.py").write_text("def f():\n" + "    x = 1\n" * MAX_FUNCTION_LINES)
    assert oversized(package) == [f"models/long.py:f: {MAX_FUNCTION_LINES + 1} lines"]
