"""The controller and safety-filter registries and the built-in controllers' declared parameters.

``make_controller("lqi:weights=paper", profile)`` builds one from a spec string (``firmware_profiles.specs``
syntax); keyword parameters go on top.  A third-party package adds a controller through the
``flightsvc.controllers`` entry-point group (a class taking ``(profile, **params)`` with ``PARAMS`` /
``SUMMARY``, or a :class:`~firmware_profiles.specs.PluginInfo`); see ``controller_template.py``.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from firmware_profiles.specs import Param, Registry, RegistryView, UnknownPluginError

from .lqr import WEIGHT_SETS, Lqi, Lqr
from .pid import CascadedPid, PidGains
from .px4 import Px4Baseline

CONTROLLER_REGISTRY = Registry("controller", "flightsvc.controllers")
SAFETY_FILTER_REGISTRY = Registry("safety filter", "flightsvc.safety_filters")


class UnknownControllerError(UnknownPluginError):
    """Unknown controller name (the message lists the known ones)."""


def _lq_params(name: str) -> tuple[Param, ...]:
    n = 15 if name == "lqi" else 12
    return (
        Param("weights", str, "retuned", "", "weight set", choices=tuple(WEIGHT_SETS[name])),
        Param("q_diag", tuple, None, "", f"Q diagonal override ({n} numbers a/b/...)", optional=True),
        Param("r_diag", tuple, None, "", "R diagonal override (4 numbers)", optional=True),
        Param("acc_ff", bool, True, "", "reference acceleration feed-forward"),
        Param("integral_limit", float, 5.0, "m s", "integrator clamp", low=0.0, low_inclusive=True),
        Param("scale_to_vehicle", bool, True, "", "rescale R from the paper's vehicle to the profile's"),
    )


CONTROLLER_REGISTRY.register(
    "px4", Px4Baseline, summary="PX4 baseline: streams the reference as a position target (onboard cascade)",
    params=(Param("velocity_ff", bool, True, "", "send the reference velocity"),
            Param("acceleration_ff", bool, True, "", "send the reference acceleration"),
            Param("yaw_rate_ff", bool, True, "", "send the reference yaw rate")))
CONTROLLER_REGISTRY.register(
    "pid", CascadedPid, summary="cascaded PID (comparison paper), thrust + torques",
    params=(Param("gains", str, "retuned", "", "gain set", choices=("paper", "retuned")),
            Param("z_acc_ff", bool, False, "", "add the reference's vertical acceleration to U1"),
            Param("max_tilt_rad", float, math.radians(35.0), "rad", "tilt limit", low=0.0),
            Param("min_cos_tilt", float, 0.5, "", "thrust tilt compensation floor", low=0.0),
            Param("integral_limit", float, 2.0, "", "integrator clamp", low=0.0, low_inclusive=True),
            Param("scale_to_vehicle", bool, True, "", "rescale gains from the paper's vehicle"),
            *(Param(f.name, float, None, "", "single gain override", optional=True)
              for f in dataclasses.fields(PidGains))))
CONTROLLER_REGISTRY.register("lqr", Lqr, summary="LQR on the hover linearization (comparison paper), thrust + torques",
                             params=_lq_params("lqr"))
CONTROLLER_REGISTRY.register("lqi", Lqi, summary="LQR + position integral (comparison paper), thrust + torques",
                             params=_lq_params("lqi"))

def _discover() -> None:
    """Register the ``PLUGINS`` of every module of this package (one file = one plug-in)."""
    import importlib
    import pkgutil

    from . import __path__ as package_path

    registries = {r.kind: r for r in (CONTROLLER_REGISTRY, SAFETY_FILTER_REGISTRY)}
    for mod in sorted(m.name for m in pkgutil.iter_modules(package_path)):
        if mod.startswith("_") or mod == "registry":
            continue
        for info in getattr(importlib.import_module(f"{__package__}.{mod}"), "PLUGINS", ()):
            registries[info.kind].add(info)


CONTROLLER_REGISTRY.discover = _discover
SAFETY_FILTER_REGISTRY.discover = _discover

CONTROLLERS = RegistryView(CONTROLLER_REGISTRY, lambda info: info.factory)
"""name -> class (factory) of every listed controller, built-in and entry points."""


def make_controller(spec: str, profile: Any = None, **params: Any) -> Any:
    """Build a controller from ``NAME[:key=value,...]``; ``params`` (keywords, typed or strings) override
    the spec's.  Raises :class:`UnknownControllerError` / :class:`~firmware_profiles.specs.SpecError`."""
    try:
        info, kw = CONTROLLER_REGISTRY.resolve(spec, params)
    except UnknownPluginError as e:
        raise UnknownControllerError(str(e)) from None
    return info.factory(profile, **kw)


def make_safety_filter(spec: str, profile: Any = None, **params: Any) -> Any:
    """Build a safety filter from ``NAME[:key=value,...]`` (e.g. ``altitude_band:max_alt_m=1.5``)."""
    info, kw = SAFETY_FILTER_REGISTRY.resolve(spec, params)
    return info.factory(profile, **kw)
