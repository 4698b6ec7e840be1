"""The architecture's one rule, over every module: the product (``visavoid``) and the
test world (``sim``, ``aircraft``) meet only through ``mavlink_bridge`` and the wire.

- ``visavoid`` never imports ``sim`` or ``aircraft``, and never runs them (``-m sim...``);
- ``sim`` and ``aircraft`` never import ``visavoid`` (a flight starts the companion as
  its own process, ``python -m visavoid.cli run``, and joins the two sides from their
  logs and over UDP);
- ``mavlink_bridge`` imports none of the three.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

#: package -> the packages it may not import
FORBIDDEN = {
    "visavoid": {"sim", "aircraft"},
    "sim": {"visavoid"},
    "aircraft": {"visavoid", "sim"},
    "mavlink_bridge": {"visavoid", "sim", "aircraft"},
}
#: package -> the packages it may not run as a process (``-m``): the product never
#: shells out to the test world; the simulator may start the companion
NOT_RUN = {"visavoid": {"sim", "aircraft"}, "mavlink_bridge": {"visavoid", "sim"}}


def imported_packages(path: Path, package: str) -> dict[tuple[str, str], int]:
    """(kind, top-level package) -> first line, for what ``path`` imports (kind
    "import": at any depth, in a function or ``try``, or by ``importlib.import_module``)
    or runs (kind "run": ``-m pkg`` in a string or an argv list). Relative imports count
    as ``package``."""
    tree = ast.parse(path.read_text(), filename=str(path))
    found: dict[tuple[str, str], int] = {}
    for node in ast.walk(tree):
        names: list[str] = []
        kind = "import"
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            names = [package] if node.level else [node.module or ""]
        elif isinstance(node, ast.Constant) and isinstance(node.value, str):
            # "python -m sim.cli fly ..."
            words = node.value.split()
            names = [w for i, w in enumerate(words) if i and words[i - 1] == "-m"]
            kind = "run"
        elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant):
            # importlib.import_module("sim.flights.fly"), __import__("sim")
            func = node.func
            fname = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", "")
            if fname in ("import_module", "__import__"):
                names = [str(node.args[0].value)]
        elif isinstance(node, ast.List | ast.Tuple):
            # ["python", "-m", "sim.cli", ...]
            vals = [e.value for e in node.elts if isinstance(e, ast.Constant)]
            names = [v for i, v in enumerate(vals) if i and vals[i - 1] == "-m"]
            kind = "run"
        for n in names:
            if isinstance(n, str) and n:
                found.setdefault((kind, n.split(".")[0]), getattr(node, "lineno", 0))
    return found


def violations(root: Path) -> list[str]:
    """Every forbidden import under ``root``'s four packages, as 'file:line: a -> b'."""
    out = []
    for package, banned in FORBIDDEN.items():
        for path in sorted((root / package).rglob("*.py")):
            for (kind, dep), line in imported_packages(path, package).items():
                if dep in (banned if kind == "import" else NOT_RUN.get(package, set())):
                    out.append(f"{path.relative_to(root)}:{line}: {package} {kind}s {dep}")
    return out


def test_no_module_crosses_the_boundary():
    """Every module of the four packages, not a chosen few."""
    n = sum(len(list((ROOT / p).rglob("*.py"))) for p in FORBIDDEN)
    assert n > 50, f"only {n} modules found: is ROOT right?"
    assert violations(ROOT) == []


@pytest.mark.parametrize(
    ("package", "source"),
    [
        ("visavoid", "from sim.scenarios.scenario import load_scenario\n"),
        ("visavoid", "def f():\n    import aircraft\n"),
        ("visavoid", "import subprocess\nsubprocess.run(['python', '-m', 'sim.cli', 'fly'])\n"),
        ("visavoid", "cmd = 'python -m sim.cli fly paper'\n"),
        ("visavoid", "import importlib\nimportlib.import_module('sim.flights.fly')\n"),
        ("sim", "try:\n    from visavoid.core import avoider\nexcept ImportError:\n    pass\n"),
        ("mavlink_bridge", "import visavoid.core.types as t\n"),
        ("aircraft", "from . import x\nimport sim\n"),
    ],
)
def test_the_check_sees_a_crossing(tmp_path, package, source):
    """The checker itself: each way of crossing is caught (or the test above proves
    nothing)."""
    for p in FORBIDDEN:
        (tmp_path / p).mkdir()
    (tmp_path / package / "bad.py").write_text(source)
    found = violations(tmp_path)
    assert len(found) == 1 and found[0].startswith(f"{package}/bad.py:"), found


def test_the_simulator_may_start_the_companion(tmp_path):
    """Running the companion as a process is the wire, not an import."""
    for p in FORBIDDEN:
        (tmp_path / p).mkdir()
    (tmp_path / "sim" / "ok.py").write_text("argv = ['python', '-m', 'visavoid.cli', 'run']\n")
    assert violations(tmp_path) == []
