"""Plug-in spec strings, parameter declarations and registries, shared by flightsvc and simplant.

Every plug-in kind (controller, estimator, trajectory, disturbance, safety filter) is chosen by one spec
string syntax, the same on the command line, in the Python API and in campaign files::

    NAME                      e.g.  lqi
    NAME:key=value,key=value        lqi:weights=paper   helix:radius_m=1,laps=3   paper_wind:seed=3

Whitespace around names, keys and values is ignored; a key given twice keeps the last value; empty items
(``a=1,,b=2``) are skipped.  A value is parsed to the type its :class:`Param` declares (``float``, ``int``,
``bool``, ``str`` or ``tuple`` -- numbers separated by ``/``, e.g. ``q_diag=1/1/10``); an optional
parameter takes ``none``.  An unknown name, an unknown key or a bad value raises :class:`SpecError` with a
one-line message naming the kind, the plug-in and the key, and listing what is valid.

A :class:`Registry` holds one kind.  Built-in plug-ins are added with :meth:`Registry.register`; third-party
packages add theirs through the registry's entry-point group (e.g. ``flightsvc.controllers``), whose
entries are looked up lazily (on the first name lookup) and loaded when first used.  An entry point may name
a :class:`PluginInfo` or a class/factory; a class declares its parameters in ``PARAMS`` (a tuple of
:class:`Param`) and its one-line summary in ``SUMMARY`` (default: the first line of its docstring).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from importlib import metadata
from typing import Any

__all__ = ["Param", "PluginInfo", "Registry", "RegistryView", "SpecError", "UnknownPluginError", "format_spec",
           "params_from_signature", "parse_spec", "unit_of"]

_TRUE = ("1", "true", "yes", "on")
_FALSE = ("0", "false", "no", "off")
_TYPES = (float, int, bool, str, tuple)


class SpecError(ValueError):
    """A bad plug-in spec: unknown name or key, or a value that does not parse (one line, says which)."""


class UnknownPluginError(SpecError):
    """No plug-in of that name (the message lists the known ones)."""


def parse_spec(spec: str, kind: str = "plug-in") -> tuple[str, dict[str, str]]:
    """``"NAME:k=v,..."`` -> ``(NAME, {k: raw value string})`` (syntax only, no types)."""
    if not isinstance(spec, str) or not spec.strip():
        raise SpecError(f"empty {kind} spec {spec!r}")
    name, _, rest = spec.strip().partition(":")
    name = name.strip()
    if not name:
        raise SpecError(f"{kind} spec {spec!r} has no name before ':'")
    out: dict[str, str] = {}
    for item in rest.split(","):
        if not item.strip():
            continue
        key, eq, raw = item.partition("=")
        key = key.strip()
        if not eq or not key:
            raise SpecError(f"{kind} {name!r}: {item.strip()!r} is not key=value")
        out[key] = raw.strip()
    return name, out


@dataclass(frozen=True)
class Param:
    """One declared plug-in parameter: name (units in the name), type, default, unit and help text."""

    name: str
    type: type = float
    default: Any = None
    unit: str = ""
    help: str = ""
    choices: tuple[str, ...] | None = None
    """Allowed values of a ``str`` parameter (None: any string)."""
    optional: bool = False
    """``none`` (or an empty value) gives None."""
    low: float | None = None
    """Lower bound of a number (``> low``, or ``>= low`` with ``low_inclusive``)."""
    low_inclusive: bool = False

    def __post_init__(self) -> None:
        if self.type not in _TYPES:
            raise TypeError(f"Param {self.name!r}: type must be one of float, int, bool, str, tuple")

    def parse(self, raw: str, where: str) -> Any:
        """The typed value of ``raw``; ``where`` names the plug-in in the error (``"controller 'lqi'"``)."""
        text = raw.strip()
        if self.optional and text.lower() in ("none", ""):
            return None
        bad = f"{where}: {self.name}={raw!r}"
        if self.type is bool:
            low = text.lower()
            if low in _TRUE:
                return True
            if low in _FALSE:
                return False
            raise SpecError(f"{bad} is not a boolean (true/false)")
        if self.type is str:
            if self.choices is not None and text not in self.choices:
                raise SpecError(f"{bad} is not one of {', '.join(self.choices)}")
            return text
        if self.type is tuple:
            try:
                vals = tuple(float(s) for s in text.split("/"))
            except ValueError:
                raise SpecError(f"{bad} is not numbers separated by '/'") from None
            if not all(math.isfinite(v) for v in vals):
                raise SpecError(f"{bad} must be finite")
            return vals
        try:
            v = float(text)
        except ValueError:
            raise SpecError(f"{bad} is not {'an integer' if self.type is int else 'a number'}") from None
        if not math.isfinite(v):
            raise SpecError(f"{bad} must be finite")
        if self.type is int:
            if v != int(v):
                raise SpecError(f"{bad} must be {'a positive integer' if self.low == 0 else 'an integer'}")
            v = int(v)
        self.check(v, where)
        return v

    def check(self, value: Any, where: str) -> None:
        """Raise :class:`SpecError` if a number is below the declared bound."""
        if self.low is None or isinstance(value, bool) or not isinstance(value, int | float):
            return
        ok = value >= self.low if self.low_inclusive else value > self.low
        if not ok:
            op = ">=" if self.low_inclusive else ">"
            what = "a positive integer" if self.type is int and self.low == 0 else f"{op} {self.low:g}"
            raise SpecError(f"{where}: {self.name}={value!r} must be {what}")

    def coerce(self, value: Any, where: str) -> Any:
        """A keyword value: strings are parsed like a spec's, anything else is passed on unchanged."""
        if isinstance(value, str) and self.type is not str:
            return self.parse(value, where)
        self.check(value, where)
        return value

    def format(self, value: Any) -> str:
        """The spec-string text of ``value`` (``parse(format(v)) == v``)."""
        if value is None:
            return "none"
        if self.type is bool:
            return "true" if value else "false"
        if self.type is tuple:
            return "/".join(repr(float(x)) for x in value)
        if self.type is float:
            return repr(float(value))
        return str(value)

    def describe(self) -> str:
        """``name=default [unit] help`` for help texts and docs."""
        unit = f" [{self.unit}]" if self.unit else ""
        text = f" {self.help}" if self.help else ""
        choices = f" ({'|'.join(self.choices)})" if self.choices else ""
        return f"{self.name}={self.format(self.default)}{unit}{choices}{text}"


def format_spec(name: str, values: Mapping[str, Any], params: tuple[Param, ...] | Mapping[str, Param]) -> str:
    """``NAME:key=value,...`` for ``values`` (declared in ``params``); the inverse of parsing."""
    by_name = params if isinstance(params, Mapping) else {p.name: p for p in params}
    if not values:
        return name
    return f"{name}:" + ",".join(f"{k}={by_name[k].format(v)}" for k, v in values.items())


@dataclass(frozen=True)
class PluginInfo:
    """A registered plug-in: its kind, name, factory, declared parameters and one-line summary.

    ``factory(*context, **params)`` builds it (the context -- a vehicle profile, a start pose -- is the
    kind's business).  ``hidden`` plug-ins (templates) resolve by name but are not listed.  ``extra`` holds
    kind-specific declarations (e.g. a controller's command kind)."""

    kind: str
    name: str
    factory: Callable[..., Any]
    params: tuple[Param, ...] = ()
    summary: str = ""
    hidden: bool = False
    source: str = "built-in"
    extra: Mapping[str, Any] = field(default_factory=dict)

    @property
    def where(self) -> str:
        return f"{self.kind} {self.name!r}"

    def param_map(self) -> dict[str, Param]:
        return {p.name: p for p in self.params}

    def defaults(self) -> dict[str, Any]:
        return {p.name: p.default for p in self.params}

    def parse_params(self, raw: Mapping[str, str]) -> dict[str, Any]:
        """Typed values of a spec's ``key=value`` items; unknown keys raise :class:`SpecError`."""
        pm = self.param_map()
        out: dict[str, Any] = {}
        for key, text in raw.items():
            p = pm.get(key)
            if p is None:
                raise SpecError(f"{self.where}: unknown key {key!r} (known: {', '.join(pm) or 'none'})")
            out[key] = p.parse(text, self.where)
        return out

    def coerce_params(self, values: Mapping[str, Any]) -> dict[str, Any]:
        """Keyword values: declared ones parsed from strings, undeclared ones passed on (the factory
        checks them: a Python API caller may pass objects no spec string can carry)."""
        pm = self.param_map()
        extra = [k for k in values if k not in pm]
        if extra and not self._takes_any_keyword(extra):
            raise SpecError(f"{self.where}: unknown key(s) {extra} (known: {', '.join(pm) or 'none'})")
        return {k: (pm[k].coerce(v, self.where) if k in pm else v) for k, v in values.items()}

    def _takes_any_keyword(self, keys: list[str]) -> bool:
        import inspect

        try:
            ps = inspect.signature(self.factory).parameters
        except (TypeError, ValueError):
            return True
        return any(p.kind is p.VAR_KEYWORD for p in ps.values()) or all(k in ps for k in keys)

    def help_line(self) -> str:
        keys = ", ".join(p.name for p in self.params)
        return f"{self.summary}" + (f" (keys: {keys})" if keys else "")


def plugin_info_from(obj: Any, kind: str, name: str, source: str) -> PluginInfo:
    """A :class:`PluginInfo` from what an entry point names: a PluginInfo, or a class/factory with
    optional ``PARAMS`` / ``SUMMARY`` attributes."""
    if isinstance(obj, PluginInfo):
        if obj.kind != kind:
            raise SpecError(f"{kind} plug-in {name!r} ({source}) is a {obj.kind} plug-in")
        return obj if obj.name == name and obj.source == source else PluginInfo(
            kind, name, obj.factory, obj.params, obj.summary, obj.hidden, source, obj.extra)
    if not callable(obj):
        raise SpecError(f"{kind} plug-in {name!r} ({source}) is neither a PluginInfo nor callable")
    params = tuple(getattr(obj, "PARAMS", ()))
    if not all(isinstance(p, Param) for p in params):
        raise SpecError(f"{kind} plug-in {name!r} ({source}): PARAMS must be a tuple of Param")
    doc = (getattr(obj, "__doc__", None) or "").strip().splitlines()
    summary = getattr(obj, "SUMMARY", None) or (doc[0].strip() if doc else "")
    return PluginInfo(kind, name, obj, params, summary, False, source)


@functools.lru_cache(maxsize=1)
def _entry_points() -> Any:
    """Every installed entry point, read once (one scan of the installed distributions for all kinds)."""
    return metadata.entry_points()


class Registry:
    """The plug-ins of one kind: built-ins registered in code, third-party ones by entry point."""

    def __init__(self, kind: str, group: str) -> None:
        self.kind = kind
        self.group = group
        self._infos: dict[str, PluginInfo] = {}
        self._entry_points: dict[str, Any] | None = None  # name -> EntryPoint, found on first lookup
        self._failed: dict[str, str] = {}
        self.discover: Callable[[], None] | None = None
        """Called once before the first lookup (registers built-ins that live in their own modules)."""
        self._discovered = False

    # -- registration -----------------------------------------------------------------------------
    def register(self, name: str, factory: Callable[..., Any], *, params: tuple[Param, ...] = (),
                 summary: str = "", hidden: bool = False, **extra: Any) -> PluginInfo:
        if name in self._infos:
            raise ValueError(f"{self.kind} {name!r} is already registered")
        info = PluginInfo(self.kind, name, factory, tuple(params), summary, hidden, "built-in", dict(extra))
        self._infos[name] = info
        return info

    def add(self, info: PluginInfo) -> PluginInfo:
        """Register a ready :class:`PluginInfo` (tests register templates this way)."""
        if info.kind != self.kind:
            raise ValueError(f"a {info.kind} plug-in cannot go into the {self.kind} registry")
        self._infos[info.name] = info
        return info

    def remove(self, name: str) -> None:
        self._infos.pop(name, None)

    def refresh(self) -> None:
        """Forget the entry points found so far (after ``sys.path`` changed)."""
        _entry_points.cache_clear()
        self._entry_points = None
        self._failed.clear()
        for n in [n for n, i in self._infos.items() if i.source != "built-in"]:
            del self._infos[n]

    # -- lookup -----------------------------------------------------------------------------------
    def _eps(self) -> dict[str, Any]:
        if not self._discovered and self.discover is not None:
            self._discovered = True
            self.discover()
        if self._entry_points is None:
            found: dict[str, Any] = {}
            for ep in _entry_points().select(group=self.group):
                found.setdefault(ep.name, ep)
            self._entry_points = found
        return self._entry_points

    def _load(self, name: str) -> PluginInfo:
        ep = self._eps()[name]
        source = f"entry point {self.group}:{ep.name} = {ep.value}"
        try:
            obj = ep.load()
        except Exception as e:
            msg = f"{self.kind} plug-in {name!r} failed to load ({source}): {type(e).__name__}: {e}"
            self._failed[name] = msg
            raise SpecError(msg.splitlines()[0]) from e
        info = plugin_info_from(obj, self.kind, name, source)
        self._infos[name] = info
        return info

    def names(self, include_hidden: bool = False) -> list[str]:
        """Sorted names: built-ins and every entry point of the group (not loaded)."""
        eps = self._eps()
        names = {n for n, i in self._infos.items() if include_hidden or not i.hidden}
        names.update(eps)
        return sorted(names)

    def get(self, name: str) -> PluginInfo:
        self._eps()
        info = self._infos.get(name)
        if info is not None:
            return info
        if name in self._eps():
            return self._load(name)
        raise UnknownPluginError(f"unknown {self.kind} {name!r} (known: {', '.join(self.names())})")

    def __contains__(self, name: object) -> bool:
        return isinstance(name, str) and (name in self._infos or name in self._eps())

    def infos(self, include_hidden: bool = False) -> Iterator[PluginInfo]:
        """Every plug-in, entry points loaded (one that fails to load raises :class:`SpecError`)."""
        for n in self.names(include_hidden):
            yield self.get(n)

    def help_lines(self) -> list[str]:
        """``name  summary (keys: ...)`` per listed plug-in; a plug-in that fails to load says so."""
        out = []
        for n in self.names():
            try:
                line = self.get(n).help_line()
            except SpecError as e:
                line = f"(failed to load: {e})"
            out.append(f"{n:<19} {line}")
        return out

    def resolve(self, spec: str, overrides: Mapping[str, Any] | None = None) -> tuple[PluginInfo, dict[str, Any]]:
        """``(PluginInfo, typed params)``: the spec's keys parsed and checked, ``overrides`` (keywords)
        on top.  Only the given keys are returned (the factory keeps its own defaults)."""
        name, raw = parse_spec(spec, self.kind)
        info = self.get(name)
        params = info.parse_params(raw)
        if overrides:
            params.update(info.coerce_params(overrides))
        return info, params


class RegistryView(Mapping[str, Any]):
    """A read-only live mapping over a registry's listed plug-ins: name -> ``value(PluginInfo)`` (default
    the PluginInfo itself); iterating lists built-ins and entry points."""

    def __init__(self, registry: Registry, value: Callable[[PluginInfo], Any] | None = None) -> None:
        self._registry = registry
        self._value = value

    def __getitem__(self, name: str) -> Any:
        if name not in self._registry.names():
            raise KeyError(name)
        info = self._registry.get(name)
        return info if self._value is None else self._value(info)

    def __iter__(self) -> Iterator[str]:
        return iter(self._registry.names())

    def __len__(self) -> int:
        return len(self._registry.names())

    def __repr__(self) -> str:
        return f"RegistryView({self._registry.kind}: {', '.join(self._registry.names())})"


_UNIT_SUFFIXES = (("_kg_m3", "kg/m^3"), ("_kg_m2", "kg m^2"), ("_m_s2", "m/s^2"), ("_m_s", "m/s"), ("_rad_s", "rad/s"),
                  ("_m2", "m^2"), ("_deg", "deg"), ("_rad", "rad"), ("_hz", "Hz"), ("_kg", "kg"), ("_nm", "N m"),
                  ("_us", "us"), ("_n", "N"), ("_s", "s"), ("_m", "m"))
_ANNOTATIONS = {"int": int, "float": float, "bool": bool, "str": str}


def unit_of(name: str) -> str:
    """The unit a parameter name carries in its suffix (``mean_m_s`` -> ``m/s``), or ``""``."""
    return next((u for suffix, u in _UNIT_SUFFIXES if name.endswith(suffix)), "")


def params_from_signature(fn: Callable[..., Any], skip: tuple[str, ...] = (),
                          help: Mapping[str, str] | None = None) -> tuple[Param, ...]:
    """Declared parameters read off a constructor's keyword parameters: type from the annotation (``int``,
    ``float``, ``bool``; anything else is a string), default, unit from the name's suffix."""
    import inspect

    out = []
    for n, p in inspect.signature(fn).parameters.items():
        if n in ("self", *skip) or p.kind in (p.VAR_KEYWORD, p.VAR_POSITIONAL):
            continue
        ann = p.annotation if isinstance(p.annotation, str) else getattr(p.annotation, "__name__", "")
        typ = _ANNOTATIONS.get(str(ann), str)
        default = None if p.default is p.empty else p.default
        out.append(Param(n, typ, default, unit_of(n), (help or {}).get(n, ""), optional=default is None))
    return tuple(out)
