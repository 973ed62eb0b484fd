"""State estimators (pure): ``vehicle`` (the vehicle's own estimate), ``kalman``, ``eso``."""

from __future__ import annotations

from typing import Any

from .base import Estimator, EstimatorHealth
from .eso import LinearESO, PositionESO
from .kalman import KalmanConfig, KalmanEstimator
from .vehicle import VehicleEstimator

ESTIMATORS = ("vehicle", "kalman", "eso")


def make_estimator(name: str, profile: Any = None, **params: Any) -> Estimator:
    """Build an estimator by name.  ``profile`` (a firmware_profiles Profile) supplies the sensor noise
    (kalman) and the nominal mass/inertia (eso) unless overridden in ``params``."""
    if name == "vehicle":
        return VehicleEstimator(**params)
    if name == "kalman":
        if profile is not None:
            params.setdefault("pos_noise_m", max(profile.sensors.pos_noise_m, 1e-4))
        return KalmanEstimator(**params)
    if name == "eso":
        if profile is not None:
            params.setdefault("mass_kg", profile.vehicle.mass_kg)
            params.setdefault("inertia_kg_m2", profile.vehicle.inertia)
        return PositionESO(**params)
    raise ValueError(f"unknown estimator {name!r}; choose one of {', '.join(ESTIMATORS)}")


__all__ = ["ESTIMATORS", "Estimator", "EstimatorHealth", "KalmanConfig", "KalmanEstimator", "LinearESO",
           "PositionESO", "VehicleEstimator", "make_estimator"]
