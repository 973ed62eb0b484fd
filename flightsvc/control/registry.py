"""The controller and safety-filter registries and the built-in controllers' declared parameters.

``make_controller("lqi:weights=paper", profile)`` builds one from a spec string (``firmware_profiles.specs``
syntax); keyword parameters go on top.  A third-party package adds a controller through the
``flightsvc.controllers`` entry-point group (a class taking ``(profile, **params)`` with ``PARAMS`` /
``SUMMARY``, or a :class:`~firmware_profiles.specs.PluginInfo`); see ``controller_template.py``.
"""

from __future__ import annotations

from typing import Any

from firmware_profiles.specs import Registry, RegistryView, UnknownPluginError

CONTROLLER_REGISTRY = Registry("controller", "flightsvc.controllers")
SAFETY_FILTER_REGISTRY = Registry("safety filter", "flightsvc.safety_filters")


class UnknownControllerError(UnknownPluginError):
    """Unknown controller name (the message lists the known ones)."""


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


def _takes_world(factory: Any) -> bool:
    import inspect

    try:
        return "world" in inspect.signature(factory).parameters
    except (TypeError, ValueError):
        return False


def make_controller(spec: str, profile: Any = None, *, world: Any = None, **params: Any) -> Any:
    """Build a controller from ``NAME[:key=value,...]``; ``params`` (keywords, typed or strings) override
    the spec's.  ``world`` (obstacles, ``firmware_profiles.world.World``) is passed to a controller whose
    factory takes a ``world`` keyword.  Raises :class:`UnknownControllerError` /
    :class:`~firmware_profiles.specs.SpecError`."""
    try:
        info, kw = CONTROLLER_REGISTRY.resolve(spec, params)
    except UnknownPluginError as e:
        raise UnknownControllerError(str(e)) from None
    if world is not None and _takes_world(info.factory):
        kw["world"] = world
    return info.factory(profile, **kw)


def make_safety_filter(spec: str, profile: Any = None, *, world: Any = None, **params: Any) -> Any:
    """Build a safety filter from ``NAME[:key=value,...]`` (e.g. ``altitude_band:max_alt_m=1.5``);
    ``world`` (obstacles) goes to a filter whose factory takes a ``world`` keyword (``cbf``)."""
    info, kw = SAFETY_FILTER_REGISTRY.resolve(spec, params)
    if world is not None and _takes_world(info.factory):
        kw["world"] = world
    return info.factory(profile, **kw)
