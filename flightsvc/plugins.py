"""Every plug-in registry in one place: the CLI help and the docs' plug-in table come from here.

``python -m flightsvc.plugins`` prints the table; ``--write-docs`` puts it into docs/architecture.md
between its ``plugin-table`` markers (a test checks the two agree).
"""

from __future__ import annotations

import sys
from collections.abc import Mapping, Sequence
from pathlib import Path

from firmware_profiles.specs import Registry
from flightsvc.control import CONTROLLER_REGISTRY, SAFETY_FILTER_REGISTRY
from flightsvc.estimation import ESTIMATOR_REGISTRY
from flightsvc.trajectories import TRAJECTORY_REGISTRY, all_params
from simplant.physics.disturbances import DISTURBANCE_REGISTRY

REGISTRIES: Mapping[str, Registry] = {
    "controller": CONTROLLER_REGISTRY,
    "estimator": ESTIMATOR_REGISTRY,
    "trajectory": TRAJECTORY_REGISTRY,
    "disturbance": DISTURBANCE_REGISTRY,
    "safety filter": SAFETY_FILTER_REGISTRY,
}
"""kind -> registry (its entry-point group is ``registry.group``)."""

_OPTIONS = {"controller": "--controller", "estimator": "--estimator", "trajectory": "--trajectory",
            "disturbance": "--disturbance (companion only)", "safety filter": "--safety"}
DOC = Path(__file__).resolve().parents[1] / "docs" / "architecture.md"
BEGIN, END = "<!-- plugin-table:begin -->\n", "<!-- plugin-table:end -->"


def help_text() -> str:
    """Every listed plug-in, one line each, grouped by kind (``flightsvc fly --help``)."""
    parts = []
    for kind, reg in REGISTRIES.items():
        extra = "; every one also takes ramp_s, duration_s" if kind == "trajectory" else ""
        parts.append(f"{kind} plug-ins ({_OPTIONS[kind]}{extra}):\n" + "\n".join(f"  {x}" for x in reg.help_lines()))
    return "\n\n".join(parts)


def plugin_table() -> str:
    """The docs' markdown table: kind, name, summary, keys with defaults and units."""
    rows = ["| kind | name | what | keys (default, unit) |", "|---|---|---|---|"]
    for kind, reg in REGISTRIES.items():
        for info in reg.infos():
            params = all_params(info) if kind == "trajectory" else info.params
            keys = ", ".join(f"`{p.name}`={p.format(p.default)}" + (f" {p.unit}" if p.unit else "") for p in params)
            rows.append(f"| {kind} | `{info.name}` | {info.summary.replace('|', '/')} | {keys} |")
    return "\n".join(rows) + "\n"


def write_docs(path: Path = DOC) -> None:
    text = path.read_text()
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    path.write_text(head + BEGIN + plugin_table() + END + tail)


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if args == ["--write-docs"]:
        write_docs()
        print(f"written: {DOC}")
    else:
        print(plugin_table(), end="")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
