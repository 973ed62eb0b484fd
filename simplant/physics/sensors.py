"""Sensor models: mocap-like position/attitude, velocity, gyro and accelerometer (pure, seeded).

Each sensor adds a constant bias and white Gaussian noise (1 sigma from the profile's
:class:`~firmware_profiles.schema.SensorNoise`; defaults in the profiles come from the ESO paper's Monte
Carlo table: 0.010 m, 0.010 m/s, 0.0175 rad, 0.0175 rad/s).  Attitude noise is a small random rotation:
``q_meas = q_true * exp(dtheta / 2)`` with ``dtheta ~ N(0, sigma^2 I)`` a rotation vector in FRD.

Every sensor owns a numpy ``Generator``; :class:`SensorSuite` spawns one per sensor from its seed (via
``SeedSequence.spawn``), so the same seed gives bit-identical output and turning one sensor's noise off
does not change the others' streams.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np
from numba import njit

from firmware_profiles.frames import quat_mul

from .rigid_body import IX_POS, IX_Q, IX_RATES, IX_VEL

if TYPE_CHECKING:
    from firmware_profiles.schema import SensorNoise

__all__ = [
    "SENSORS",
    "AccelSensor",
    "AttitudeSensor",
    "EstimateSample",
    "GyroSensor",
    "ImuSample",
    "PositionSensor",
    "Sensor",
    "SensorError",
    "SensorSuite",
    "VelocitySensor",
    "make_sensor",
    "rotvec_to_quat",
]


class SensorError(ValueError):
    """Bad sensor name or parameter."""


@runtime_checkable
class Sensor(Protocol):
    """One noisy measurement from the true state ``x`` (rigid_body layout) and the true specific force."""

    name: str

    def measure(self, x: np.ndarray, specific_force_frd_m_s2: np.ndarray) -> np.ndarray: ...


def rotvec_to_quat(rv: np.ndarray) -> np.ndarray:
    """Unit quaternion [w, x, y, z] of a rotation vector (axis * angle, rad)."""
    return _rotvec_to_quat(np.ascontiguousarray(rv, dtype=float))


def _vec3(v: Any, what: str) -> np.ndarray:
    a = np.broadcast_to(np.asarray(v, dtype=float), (3,)).copy()
    if not np.all(np.isfinite(a)):
        raise SensorError(f"{what} must be finite, got {v!r}")
    return a


class _VecSensor:
    name = "vec"
    _slice = slice(0, 3)

    def __init__(
        self, *, noise_std: float = 0.0, bias=(0.0, 0.0, 0.0), seed: int | np.random.SeedSequence = 0
    ):
        if not noise_std >= 0.0:
            raise SensorError(f"{self.name}: noise_std must be >= 0, got {noise_std}")
        self.noise_std = float(noise_std)
        self.bias = _vec3(bias, f"{self.name}: bias")
        self.rng = np.random.default_rng(seed)

    def _true(self, x: np.ndarray, sf: np.ndarray) -> np.ndarray:
        return x[self._slice]

    def measure(self, x: np.ndarray, specific_force_frd_m_s2: np.ndarray) -> np.ndarray:
        if self.noise_std > 0.0:
            out = self.rng.standard_normal(3)
            out *= self.noise_std
            out += self.bias
        else:
            out = self.bias.copy()
        out += self._true(x, specific_force_frd_m_s2)
        return out


class PositionSensor(_VecSensor):
    """Mocap-like position, NED (m)."""

    name = "position"
    _slice = slice(IX_POS, IX_POS + 3)


class VelocitySensor(_VecSensor):
    """Velocity, NED (m/s)."""

    name = "velocity"
    _slice = slice(IX_VEL, IX_VEL + 3)


class GyroSensor(_VecSensor):
    """Body rates, FRD (rad/s), with bias."""

    name = "gyro"
    _slice = slice(IX_RATES, IX_RATES + 3)


class AccelSensor(_VecSensor):
    """Specific force, FRD (m/s^2), with bias."""

    name = "accel"

    def _true(self, x: np.ndarray, sf: np.ndarray) -> np.ndarray:
        return np.asarray(sf, dtype=float)


class AttitudeSensor:
    """Mocap-like attitude q_frd2ned: the true attitude times a small random rotation (FRD rotation
    vector, ``noise_std`` rad per axis)."""

    name = "attitude"

    def __init__(self, *, noise_std: float = 0.0, seed: int | np.random.SeedSequence = 0) -> None:
        if not noise_std >= 0.0:
            raise SensorError(f"attitude: noise_std must be >= 0, got {noise_std}")
        self.noise_std = float(noise_std)
        self.rng = np.random.default_rng(seed)

    def measure(self, x: np.ndarray, specific_force_frd_m_s2: np.ndarray) -> np.ndarray:
        q = np.ascontiguousarray(x[IX_Q : IX_Q + 4], dtype=float)
        if self.noise_std == 0.0:
            return q.copy()
        rv = self.rng.standard_normal(3)
        rv *= self.noise_std
        return _perturb_quat(q, rv)


@njit(cache=True)
def _rotvec_to_quat(rv: np.ndarray) -> np.ndarray:
    ang = math.sqrt(rv[0] * rv[0] + rv[1] * rv[1] + rv[2] * rv[2])
    q = np.empty(4)
    if ang < 1e-12:
        q[0] = 1.0
        for i in range(3):
            q[i + 1] = 0.5 * rv[i]
        n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
        for i in range(4):
            q[i] /= n
        return q
    s = math.sin(0.5 * ang) / ang
    q[0] = math.cos(0.5 * ang)
    for i in range(3):
        q[i + 1] = s * rv[i]
    return q


@njit(cache=True)
def _perturb_quat(q: np.ndarray, rv_frd: np.ndarray) -> np.ndarray:
    """q * exp(rv/2): the attitude rotated by the small body-frame rotation vector ``rv_frd``."""
    return quat_mul(q, _rotvec_to_quat(rv_frd))


SENSORS: dict[str, type] = {
    "position": PositionSensor,
    "velocity": VelocitySensor,
    "attitude": AttitudeSensor,
    "gyro": GyroSensor,
    "accel": AccelSensor,
}


def make_sensor(name: str, **params: Any) -> Sensor:
    """``make_sensor("gyro", noise_std=0.0175, bias=(0.01, 0, 0), seed=3)``."""
    cls = SENSORS.get(name)
    if cls is None:
        raise SensorError(f"unknown sensor {name!r}; known: {', '.join(sorted(SENSORS))}")
    try:
        return cls(**params)
    except TypeError as e:
        raise SensorError(f"{name}: {e}") from None


@dataclass(frozen=True)
class EstimateSample:
    pos_ned_m: np.ndarray
    vel_ned_m_s: np.ndarray
    q_frd2ned: np.ndarray
    rates_frd_rad_s: np.ndarray


@dataclass(frozen=True)
class ImuSample:
    accel_frd_m_s2: np.ndarray
    gyro_frd_rad_s: np.ndarray


class SensorSuite:
    """All five sensors of one vehicle, configured from ``profile.sensors``.

    ``estimate(x)`` gives the mocap-like "estimate" (pos, vel, q, rates; the rates are bias-corrected
    like PX4's vehicle_angular_velocity, i.e. truth + gyro noise); ``imu(x, specific_force)`` the raw IMU
    (accel and gyro incl. their biases).  ``enabled=False`` returns the truth (no noise, no bias).
    """

    def __init__(self, noise: SensorNoise, seed: int = 0, enabled: bool = True) -> None:
        self.noise = noise
        self.enabled = bool(enabled)
        ss = np.random.SeedSequence(int(seed))
        s_pos, s_vel, s_att, s_gyro, s_acc, s_rates = ss.spawn(6)
        on = 1.0 if self.enabled else 0.0
        self.position = PositionSensor(noise_std=on * noise.pos_noise_m, seed=s_pos)
        self.velocity = VelocitySensor(noise_std=on * noise.vel_noise_m_s, seed=s_vel)
        self.attitude = AttitudeSensor(noise_std=on * noise.att_noise_rad, seed=s_att)
        self.gyro = GyroSensor(
            noise_std=on * noise.gyro_noise_rad_s, bias=on * np.asarray(noise.gyro_bias_rad_s), seed=s_gyro
        )
        self.rates = GyroSensor(noise_std=on * noise.gyro_noise_rad_s, seed=s_rates)
        self.accel = AccelSensor(
            noise_std=on * noise.accel_noise_m_s2, bias=on * np.asarray(noise.accel_bias_m_s2), seed=s_acc
        )

    def estimate(self, x: np.ndarray) -> EstimateSample:
        sf = np.zeros(3)  # unused by these sensors
        return EstimateSample(
            self.position.measure(x, sf),
            self.velocity.measure(x, sf),
            self.attitude.measure(x, sf),
            self.rates.measure(x, sf),
        )

    def imu(self, x: np.ndarray, specific_force_frd_m_s2: np.ndarray) -> ImuSample:
        return ImuSample(
            self.accel.measure(x, specific_force_frd_m_s2), self.gyro.measure(x, specific_force_frd_m_s2)
        )
