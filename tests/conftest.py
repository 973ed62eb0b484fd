"""Generic pytest setup: the repository root on sys.path (so ``from tests.sitl import ...`` works) and
MAVLink 2 for pymavlink clients."""

from __future__ import annotations

import os
import sys
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")

_ROOT = str(Path(__file__).resolve().parents[1])
if _ROOT not in sys.path:
    sys.path.insert(0, _ROOT)
