"""Every mission script in scripts/ runs against the embedded simulator and exits 0.

A script may name the arguments its test run uses in a ``# test-args: ...`` line (e.g. ``--quick``)."""

from __future__ import annotations

import shlex
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SCRIPTS = sorted((REPO / "scripts").glob("*.py"))


@pytest.mark.sitl
@pytest.mark.parametrize("script", SCRIPTS, ids=[s.name for s in SCRIPTS])
def test_script_runs(script: Path) -> None:
    # a script may name the arguments its test run uses in a line "# test-args: ..." (e.g. a shortened run)
    args: list[str] = []
    for line in script.read_text().splitlines():
        if line.startswith("# test-args:"):
            args = shlex.split(line.split(":", 1)[1])
    p = subprocess.run([sys.executable, str(script), *args], capture_output=True, text=True, timeout=180, cwd=REPO)
    assert p.returncode == 0, (p.stdout, p.stderr)
    assert "Traceback" not in p.stderr


def test_there_are_scripts() -> None:
    assert SCRIPTS, "scripts/ holds the example mission scripts"
