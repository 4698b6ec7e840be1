"""The instruction-count benchmark: the same code and frames give the same count, where
wall time moved by up to 45% (two runs over 30 flight frames agreed to the instruction)."""

from __future__ import annotations

import shutil

import pytest

from visavoid.bench.detect import count_instructions


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("valgrind") is None, reason="needs valgrind")
def test_instruction_counts_repeat_and_scale_with_the_frames():
    args = ["--n", "6", "--seed", "3"]  # synthetic frames: sky/ground, 1-5 red disks each
    a = count_instructions(args, 3)
    b = count_instructions(args, 3)
    assert a is not None and b is not None
    for stage in ("imdecode", "decode", "detect"):
        # a 640x480 JPEG decode is millions of instructions; detection at least 100k
        assert a[stage] > 1e5, f"{stage}: {a[stage]:.0f} instructions per frame"
        assert abs(a[stage] - b[stage]) <= 1e-3 * a[stage], (
            f"{stage}: {a[stage]:.0f} then {b[stage]:.0f} instructions per frame"
        )
    # per frame means per frame: twice the frames, about twice the count
    c = count_instructions(args, 6)
    assert c is not None
    for stage in ("imdecode", "decode"):
        assert abs(c[stage] - a[stage]) <= 0.1 * a[stage], (
            f"{stage}: {a[stage]:.0f} per frame over 3 frames, {c[stage]:.0f} over 6"
        )
