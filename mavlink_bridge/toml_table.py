"""Reading TOML tables with unit-suffixed keys: the one reader of scenario files (the
simulator's) and mission files (the companion's).

A quantity is given once, with its unit in the key: ``radius_ft = 20`` or
``radius_m = 6.1``. The reader converts to SI where it reads, names the file and the
key in every error (``paper.toml: key 'obstacles[0].radius_ft': must be > 0``), points
out misspellings (``unknown key 'raduis_ft' (did you mean 'radius_ft'?)``) and, in
:meth:`TomlTable.finish`, rejects keys nobody asked for.

Each side subclasses :class:`TomlTable` to raise its own error type (``ScenarioError``,
``MissionError``), both ``ValueError``.
"""

from __future__ import annotations

import difflib
import math
from pathlib import Path
from typing import Any

import numpy as np

from mavlink_bridge.units import FT_TO_M

LENGTH_UNITS = {"m": 1.0, "ft": FT_TO_M}
SPEED_UNITS = {"m_s": 1.0, "ft_s": FT_TO_M}
ACCEL_UNITS = {"m_s2": 1.0, "ft_s2": FT_TO_M}

#: "no default: the key is required"
REQUIRED: Any = ...


class TomlTable:
    """A TOML table that remembers where it is (file and dotted key) and which keys were
    read. ``default=...`` (the default) makes a key required."""

    #: the exception raised for a bad table; a ValueError subclass of the caller's
    error: type[ValueError] = ValueError
    #: reject ``base_<unit>`` keys with a unit not in the table's units (``d_yd``)
    reject_unknown_units: bool = False

    def __init__(self, data: Any, where: str, source: Path):
        if not isinstance(data, dict):
            raise self.error(f"{source}: [{where}] must be a table")
        self.data, self.where, self.source = data, where, source
        self.used: set[str] = set()
        #: every key asked for, present or not (the valid names, for suggestions)
        self.asked: set[str] = set()

    def err(self, key: str, msg: str) -> ValueError:
        """The error to raise for ``key`` of this table (not raised here)."""
        path = f"{self.where}.{key}" if self.where else key
        return self.error(f"{self.source}: key '{path}': {msg}")

    def has(self, key: str) -> bool:
        self.asked.add(key)
        return key in self.data

    def _misspelt(self, wanted: list[str]) -> ValueError | None:
        """A missing key that an unknown key in the table is a misspelling of: the error
        naming the unknown key and the one meant, or None."""
        unknown = [k for k in self.data if k not in self.used and k not in self.asked]
        ratio = difflib.SequenceMatcher
        pairs = [(ratio(None, w, k).ratio(), k, w) for w in wanted for k in unknown]
        score, key, meant = max(pairs, default=(0.0, "", ""))
        return self.err(key, f"unknown key (did you mean '{meant}'?)") if score >= 0.6 else None

    def raw(self, key: str, default: Any = REQUIRED) -> Any:
        """The value as TOML gave it, or ``default`` if absent."""
        self.asked.add(key)
        if key not in self.data:
            if default is REQUIRED:
                raise self._misspelt([key]) or self.err(key, "missing")
            return default
        self.used.add(key)
        return self.data[key]

    def number(
        self, key: str, default: Any = REQUIRED, *, positive: bool = False, nonneg: bool = False
    ) -> float:
        """A finite number (int or float, not bool) as float."""
        v = self.raw(key, default)
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise self.err(key, f"must be a finite number, got {v!r}")
        if positive and v <= 0:
            raise self.err(key, f"must be > 0, got {v!r}")
        if nonneg and v < 0:
            raise self.err(key, f"must be >= 0, got {v!r}")
        return float(v)

    def boolean(self, key: str, default: Any = REQUIRED) -> bool:
        v = self.raw(key, default)
        if not isinstance(v, bool):
            raise self.err(key, f"must be true or false, got {v!r}")
        return v

    def string(self, key: str, default: Any = REQUIRED, choices: tuple[str, ...] = ()) -> str:
        """A string, one of ``choices`` if given."""
        v = self.raw(key, default)
        if not isinstance(v, str):
            raise self.err(key, f"must be a string, got {v!r}")
        if choices and v not in choices:
            raise self.err(key, f"must be one of {list(choices)}, got {v!r}")
        return v

    def numbers(self, key: str, n: int | None, default: Any = REQUIRED) -> list[float]:
        """A list of exactly ``n`` finite numbers (any non-empty length if n is None)."""
        v = self.raw(key, default)
        ok = (
            isinstance(v, list)
            and (len(v) == n if n else len(v) > 0)
            and all(
                isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)
                for x in v
            )
        )
        if not ok:
            what = f"a list of {n}" if n else "a non-empty list of"
            raise self.err(key, f"must be {what} finite numbers, got {v!r}")
        return [float(x) for x in v]

    def vector(self, key: str, default: Any = REQUIRED, n: int = 3) -> np.ndarray:
        """``n`` finite numbers -> (n,) float array."""
        return np.array(self.numbers(key, n, default), dtype=float)

    def unit_key(
        self, base: str, units: dict[str, float], required: bool = True
    ) -> tuple[str | None, float]:
        """Which of ``base_<unit>`` is given -> (that key, its factor to SI), or
        (None, 1.0) if none is and ``required`` is false. Two units given is an error."""
        keys = [f"{base}_{s}" for s in units]
        self.asked.update(keys)
        present = [k for k in keys if k in self.data]
        if self.reject_unknown_units and not present:
            bad = [k for k in self.data if k.startswith(base + "_") and k not in keys]
            if bad:
                raise self.err(bad[0], f"bad unit; use one of {keys}")
        if len(present) > 1:
            raise self.err(base, f"give one of {present}, not both")
        if not present:
            if required:
                raise self._misspelt(keys) or self.err(
                    keys[0], "missing (or " + " / ".join(keys) + ")"
                )
            return None, 1.0
        key = present[0]
        return key, units[key[len(base) + 1 :]]

    def quantity(
        self,
        base: str,
        units: dict[str, float],
        default: Any = REQUIRED,
        *,
        positive: bool = False,
        nonneg: bool = False,
    ) -> float:
        """A scalar ``base_<unit>`` in SI (``default`` as given, already SI, if absent)."""
        key, f = self.unit_key(base, units, default is REQUIRED)
        if key is None:
            return default
        return self.number(key, positive=positive, nonneg=nonneg) * f

    def quantity_vec(
        self, base: str, units: dict[str, float], default: Any = REQUIRED, n: int | None = 3
    ) -> np.ndarray:
        """A list ``base_<unit>`` of ``n`` numbers (any length if None) -> SI array
        (``default`` as an array if absent)."""
        key, f = self.unit_key(base, units, default is REQUIRED)
        if key is None:
            return np.array(default, dtype=float)
        return np.array(self.numbers(key, n), dtype=float) * f

    def length(self, base: str, default: Any = REQUIRED, *, positive: bool = False) -> float:
        """``base_m`` or ``base_ft`` -> m."""
        return self.quantity(base, LENGTH_UNITS, default, positive=positive)

    def length_vec(self, base: str, default: Any = REQUIRED) -> np.ndarray:
        """``base_m`` or ``base_ft``, three numbers -> (3,) m."""
        return self.quantity_vec(base, LENGTH_UNITS, default)

    def speed_vec(self, base: str, default: Any = REQUIRED) -> np.ndarray:
        """``base_m_s`` or ``base_ft_s``, three numbers -> (3,) m/s."""
        return self.quantity_vec(base, SPEED_UNITS, default)

    def sub(self, key: str, required: bool = True) -> TomlTable:
        """The sub-table ``key`` (empty if absent and not required), same class."""
        where = key if not self.where else f"{self.where}.{key}"
        if key not in self.data and not required:
            return type(self)({}, where, self.source)
        return type(self)(self.raw(key), where, self.source)

    def finish(self) -> None:
        """Raise for the first key of the table that nothing read."""
        extra = sorted(set(self.data) - self.used)
        if extra:
            close = difflib.get_close_matches(extra[0], sorted(self.asked), n=1)
            hint = f" (did you mean '{close[0]}'?)" if close else ""
            also = f" (also unknown: {', '.join(extra[1:])})" if len(extra) > 1 else ""
            raise self.err(extra[0], "unknown key" + hint + also)


__all__ = ["ACCEL_UNITS", "LENGTH_UNITS", "REQUIRED", "SPEED_UNITS", "TomlTable"]
