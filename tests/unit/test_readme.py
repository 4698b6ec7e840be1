"""The README's library example runs as printed and does what it says."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]


def _example() -> str:
    text = (ROOT / "README.md").read_text()
    section = text.split("## The avoider as a library", 1)[1]
    m = re.search(r"```python\n(.*?)```", section, re.S)
    assert m, "README: no python block under 'The avoider as a library'"
    return m.group(1)


def test_the_readme_avoider_example_flies_the_paper_clear(capsys):
    ns: dict = {}
    exec(compile(_example(), "README.md", "exec"), ns)
    closest = np.min(ns["closest"], axis=0)
    assert np.all(closest >= 100.0), f"closest approach {closest} ft, d = 100 ft"
    est = np.array([tr.obstacle_position_ned_m for tr in ns["step"].tracks])
    assert len(est) == 2 and np.allclose(est, ns["spheres"], atol=10 * 0.3048), est
    # the figures the README's comment states are the ones it prints
    printed = capsys.readouterr().out
    comment = re.search(r"# \[([\d. ]+)\]", _example()).group(1)
    assert f"[{comment}]" in printed, printed
