"""A campaign's progress: one bar on a terminal, plain lines otherwise.

On a terminal (stdout a tty) one tqdm bar shows the flights done of all, the running
pass rate and an ETA; a failed flight also gets a line above the bar. Otherwise one
plain line per flight (as ``visavoid-sim campaign`` always printed), ending in the
running pass rate and the ETA, so logs and CI read alike.
"""

from __future__ import annotations

import math
import sys
import time
from typing import TextIO


def _eta_text(s: float) -> str:
    if not math.isfinite(s):
        return "?"
    s = round(s)
    return f"{s // 3600}h{s // 60 % 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


class Progress:
    """Progress of ``total`` flights of which ``done`` were flown before (--resume) and
    ``passed`` of those passed (``judged``: flown to a verdict). ``stream``: stdout by
    default; ``tty``: force the bar on/off (default: whether the stream is a tty)."""

    def __init__(
        self,
        total: int,
        done: int = 0,
        passed: int = 0,
        judged: int = 0,
        stream: TextIO | None = None,
        tty: bool | None = None,
    ):
        self.stream = stream or sys.stdout
        self.total, self.done, self.passed, self.judged = total, done, passed, judged
        self.start_done = done
        self.t0 = time.monotonic()
        self.tty = self.stream.isatty() if tty is None else tty
        self.bar = None
        if self.tty:
            from tqdm import tqdm

            self.bar = tqdm(
                total=total, initial=done, file=self.stream, unit="flight",
                dynamic_ncols=True, smoothing=0.1, desc="campaign",
            )  # fmt: skip
            self.bar.set_postfix_str(self._rate_text())

    def _rate_text(self) -> str:
        if not self.judged:
            return "pass -"
        return f"pass {self.passed}/{self.judged} ({100 * self.passed / self.judged:.1f} %)"

    def eta_s(self) -> float:
        """Seconds left at the rate of this session's flights (inf before the first)."""
        n = self.done - self.start_done
        if n <= 0:
            return math.inf
        return (time.monotonic() - self.t0) / n * (self.total - self.done)

    def flight(self, passed: bool, judged: bool, line: str) -> None:
        """One flight done: ``passed`` its verdict, ``judged`` False for an
        infrastructure failure (no verdict); ``line`` describes it."""
        self.done += 1
        self.judged += bool(judged)
        self.passed += bool(passed)
        if self.bar is not None:
            if not passed:
                self.bar.write(line, file=self.stream)
            self.bar.set_postfix_str(self._rate_text(), refresh=False)
            self.bar.update(1)
        else:
            print(
                f"  [{self.done}/{self.total}] {line}  ({self._rate_text()}, "
                f"ETA {_eta_text(self.eta_s())})",
                file=self.stream,
                flush=True,
            )

    def close(self) -> None:
        """End the bar (a no-op for plain lines)."""
        if self.bar is not None:
            self.bar.close()
