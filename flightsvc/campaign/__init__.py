"""Campaigns: Monte Carlo runs, sweeps and gain tuning over many lockstep flights (docs/campaigns.md).

``Campaign`` / ``load_campaign`` (the description, ``spec``), ``expand`` (its rows), ``run_row`` (one run:
the task function every engine calls, ``task``), ``run_campaign`` (local process pool or Dask,
``runner``), ``load_results`` (``store``).  Names are imported on first use (the CLI stays light).
"""

from __future__ import annotations

import importlib
from typing import Any

_WHERE = {
    "Campaign": "spec", "CampaignError": "spec", "Draw": "spec", "Fly": "spec", "Group": "spec", "Vary": "spec",
    "expand": "spec", "from_dict": "spec", "load_campaign": "spec", "load_plan": "store",
    "load_results": "store", "run_row": "task", "run_campaign": "runner",
}
__all__ = sorted(_WHERE)


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        return getattr(importlib.import_module(f"flightsvc.campaign.{_WHERE[name]}"), name)
    raise AttributeError(f"module 'flightsvc.campaign' has no attribute {name!r}")
