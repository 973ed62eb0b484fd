"""Named layouts of simplant's packed float64 vectors (state, parameters, controller state, telemetry, ...).

A :class:`Layout` is an ordered list of :class:`Field` (name with unit and frame, size).  Offsets follow
from the order, so a module declares its vector once and derives the integer constants its numba kernels
index with (numba reads module-level ints as compile-time constants)::

    OUTER = Layout("outer", [Field("pos_ned_m", 3), Field("vel_ned_m_s", 3), ...])
    OB_POS = OUTER.offset("pos_ned_m")
    OB_N = OUTER.size()

A size is an int or a count symbol (``"n_rotors"``, ``"7*n_rotors"``) resolved when the vector is built
(``layout.size(n_rotors=4)``).  Fields before the first symbolic one have fixed offsets; those after it
need the counts (``layout.offset("arm_q_rad", n_rotors=4)``).  A model part (an arm, a payload) adds its
fields with :meth:`Layout.extend`: the existing fields keep their offsets, the new ones follow.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

__all__ = ["Field", "Layout", "LayoutError"]

_SYMBOLIC = re.compile(r"^(?:(\d+)\*)?([a-z_][a-z0-9_]*)$")


class LayoutError(ValueError):
    """A bad layout declaration or a lookup it cannot answer (one line, naming the layout and field)."""


@dataclass(frozen=True)
class Field:
    name: str
    """With unit and frame (``vel_ned_m_s``); unique in its layout."""
    size: int | str = 1
    """Number of float64 slots: an int >= 1, or ``"count"`` / ``"k*count"`` resolved per vector."""
    doc: str = ""

    def resolve(self, counts: Mapping[str, int], layout: str) -> int:
        if isinstance(self.size, int):
            return self.size
        m = _SYMBOLIC.match(self.size)
        assert m is not None  # checked by Layout
        k = int(m.group(1) or 1)
        sym = m.group(2)
        if sym not in counts:
            raise LayoutError(f"layout {layout}: field {self.name} has size {self.size!r}: pass {sym}=...")
        n = counts[sym]
        if not isinstance(n, int) or n < 0:
            raise LayoutError(f"layout {layout}: {sym} must be an int >= 0, got {n!r}")
        return k * n


class Layout:
    """Ordered named fields of one packed float64 vector (see the module docstring)."""

    def __init__(self, name: str, fields: Iterable[Field]) -> None:
        self.name = name
        self.fields: tuple[Field, ...] = tuple(fields)
        seen: set[str] = set()
        for f in self.fields:
            if f.name in seen:
                raise LayoutError(f"layout {name}: field {f.name} declared twice")
            seen.add(f.name)
            if isinstance(f.size, bool) or not isinstance(f.size, (int, str)):
                raise LayoutError(f"layout {name}: field {f.name} size must be an int or a count symbol, got {f.size!r}")
            if isinstance(f.size, int) and f.size < 1:
                raise LayoutError(f"layout {name}: field {f.name} size must be >= 1, got {f.size}")
            if isinstance(f.size, str) and not _SYMBOLIC.match(f.size):
                raise LayoutError(f"layout {name}: field {f.name} size {f.size!r} is not 'count' or 'k*count'")
        self._index = {f.name: i for i, f in enumerate(self.fields)}

    def __repr__(self) -> str:
        return f"Layout({self.name!r}, {[f.name for f in self.fields]})"

    def names(self) -> list[str]:
        return [f.name for f in self.fields]

    def extend(self, *fields: Field, name: str | None = None) -> Layout:
        """A new layout: these fields after the existing ones (whose offsets do not change)."""
        return Layout(name or self.name, (*self.fields, *fields))

    def _field(self, name: str) -> int:
        try:
            return self._index[name]
        except KeyError:
            raise LayoutError(f"layout {self.name}: no field {name!r} (fields: {', '.join(self.names())})") from None

    def offset(self, name: str, **counts: int) -> int:
        """First slot of ``name`` (fixed when no symbolic field precedes it, else it needs the counts)."""
        o = 0
        for f in self.fields[: self._field(name)]:
            o += f.resolve(counts, self.name)
        return o

    def width(self, name: str, **counts: int) -> int:
        return self.fields[self._field(name)].resolve(counts, self.name)

    def slice(self, name: str, **counts: int) -> slice:
        o = self.offset(name, **counts)
        return slice(o, o + self.width(name, **counts))

    def size(self, **counts: int) -> int:
        """Total length of the vector."""
        return sum(f.resolve(counts, self.name) for f in self.fields)

    def slices(self, **counts: int) -> dict[str, slice]:
        """Every field's slice (all counts must be given if any field is symbolic)."""
        out = {}
        o = 0
        for f in self.fields:
            w = f.resolve(counts, self.name)
            out[f.name] = slice(o, o + w)
            o += w
        return out
