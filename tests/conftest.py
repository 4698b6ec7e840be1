"""Shared fixtures and the suite's tiers.

Every test is marked with its tier from the folder it lives in, so a tier runs alone:

- ``unit``: in-process, no sockets (``pytest -m unit``, about a minute);
- ``integration``: real UDP on 127.0.0.1, pymavlink, MAVSDK, MAVProxy;
- ``flights``: whole flights of the simulator and the companion as processes.

``slow`` (campaigns, long flights) is deselected by default (``-m slow`` runs them).
"""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TIERS = ("unit", "integration", "flights")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Mark each test with the tier of its folder (tests/<tier>/...)."""
    for item in items:
        rel = Path(str(item.fspath)).resolve().relative_to(ROOT / "tests")
        if rel.parts and rel.parts[0] in TIERS:
            item.add_marker(getattr(pytest.mark, rel.parts[0]))


@pytest.fixture(scope="session")
def repo_root() -> Path:
    """The checkout's root (where pyproject.toml is)."""
    return ROOT


@pytest.fixture
def run_cli() -> Callable[..., subprocess.CompletedProcess]:
    """Run a console script as its own process: ``run_cli("visavoid-sim", "fly", ...)``
    (``visavoid`` or ``visavoid-sim``; by ``python -m``, so the checkout's code runs),
    text output captured, from the repository root. ``timeout_s`` bounds it (default
    600 s: a deadline, not a wait)."""

    modules = {"visavoid": "visavoid.cli", "visavoid-sim": "sim.cli"}

    def run(script: str, *args: str, timeout_s: float = 600.0, cwd: Path | None = None):
        cmd = [sys.executable, "-m", modules[script], *map(str, args)]
        return subprocess.run(
            cmd, cwd=cwd or ROOT, capture_output=True, text=True, timeout=timeout_s
        )

    return run
