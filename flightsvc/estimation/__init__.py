"""State estimators (pure): ``vehicle`` (the vehicle's own estimate), ``kalman``, ``eso``.

``make_estimator("kalman:fd_gate_sigma=4", profile)`` builds one from a spec string; ``ESTIMATOR_REGISTRY``
holds the declarations (built-ins and ``flightsvc.estimators`` entry points: a factory taking
``(profile, **params)``; see ``estimator_template.py``)."""

from __future__ import annotations

import dataclasses
from typing import Any

from firmware_profiles.specs import Param, Registry, RegistryView, unit_of

from .base import Estimator, EstimatorHealth
from .eso import LinearESO, PositionESO
from .estimator_template import AlphaBeta
from .kalman import KalmanConfig, KalmanEstimator
from .vehicle import VehicleEstimator

ESTIMATOR_REGISTRY = Registry("estimator", "flightsvc.estimators")

_CHOICES = {"velocity": ("filter", "finite_difference"), "update": ("compiled", "filterpy")}
_TYPES = {"float": float, "int": int, "str": str, "bool": bool}


def _kalman_params() -> tuple[Param, ...]:
    out = []
    for f in dataclasses.fields(KalmanConfig):
        ann = str(f.type).replace(" ", "")
        optional = ann.endswith("|None")
        typ = _TYPES.get(ann.removesuffix("|None"), str)
        out.append(Param(f.name, typ, f.default, unit_of(f.name), choices=_CHOICES.get(f.name), optional=optional))
    return tuple(out)


def _vehicle(profile: Any = None, **params: Any) -> Estimator:
    return VehicleEstimator(**params)


def _kalman(profile: Any = None, **params: Any) -> Estimator:
    if profile is not None:
        params.setdefault("pos_noise_m", max(profile.sensors.pos_noise_m, 1e-4))
    return KalmanEstimator(**params)


def _eso(profile: Any = None, **params: Any) -> Estimator:
    if profile is not None:
        params.setdefault("mass_kg", profile.vehicle.mass_kg)
        params.setdefault("inertia_kg_m2", profile.vehicle.inertia)
    return PositionESO(**params)


ESTIMATOR_REGISTRY.register("vehicle", _vehicle, summary="pass-through of the vehicle's own estimate",
                            params=(Param("stale_after_us", int, 200_000, "us", "pose age counted stale", low=0),))
ESTIMATOR_REGISTRY.register("kalman", _kalman, summary="Kalman filter on mocap poses + IMU (pos_noise_m from "
                            "the profile)", params=_kalman_params())
ESTIMATOR_REGISTRY.register(
    "eso", _eso, summary="extended state observer (ESO paper): state + lumped disturbance (mass from the profile)",
    params=(Param("pos_bandwidth_rad_s", float, 15.0, "rad/s", "translational observer bandwidth", low=0.0),
            Param("att_bandwidth_rad_s", float, 40.0, "rad/s", "rotational observer bandwidth", low=0.0),
            Param("stale_after_us", int, 200_000, "us", "pose age counted stale", low=0)))

ESTIMATOR_REGISTRY.register("estimator_template", AlphaBeta, params=AlphaBeta.PARAMS, hidden=True,
                            summary="alpha-beta position filter (the estimator template)")

ESTIMATORS = RegistryView(ESTIMATOR_REGISTRY, lambda info: info.factory)
"""name -> factory of every listed estimator."""


def make_estimator(spec: str, profile: Any = None, **params: Any) -> Estimator:
    """Build an estimator from ``NAME[:key=value,...]``.  ``profile`` (a firmware_profiles Profile) supplies
    the sensor noise (kalman) and the nominal mass/inertia (eso) unless overridden in ``params``."""
    info, kw = ESTIMATOR_REGISTRY.resolve(spec, params)
    return info.factory(profile, **kw)


__all__ = ["ESTIMATORS", "ESTIMATOR_REGISTRY", "Estimator", "EstimatorHealth", "KalmanConfig", "KalmanEstimator",
           "LinearESO", "PositionESO", "VehicleEstimator", "make_estimator"]
