"""The sensors PX4 reads in HIL: IMU, magnetometer, barometer and GPS, from the true plant (pure, seeded).

The IMU is simplant's own accelerometer and gyro (:mod:`simplant.physics.sensors`, the profile's
``[sensors]`` sigmas and biases).  PX4's simulator_mavlink adds no noise of its own; the magnetometer,
barometer and GPS models follow PX4 v1.17's own simulated sensors (src/modules/simulation/sensor_*_sim,
what SIH flies on), so a real PX4 sees the noise its EKF2 defaults are tuned for:

* magnetometer: the earth field at home (NED, gauss; simplant's ``MAG_NED_GAUSS``, about 0.48 G at 64 deg
  inclination and 4 deg declination, as PX4's WMM tables give for its Zurich default home) rotated into FRD,
  plus white noise of 0.02 / 0.02 / 0.03 G (sensor_mag_sim);
* barometer: the ISA troposphere PX4 uses (288 K at MSL, 0.0065 K/m lapse, p = 101325 Pa (T/288)^5.256,
  temperature in deg C as T - 273), plus 1 Pa RMS white noise (sensor_baro_sim); sent in hPa;
* GPS: first-order Gauss-Markov position and velocity errors with sensor_gps_sim's constants (which PX4
  rate-corrected to its 8 Hz; used here at the profile's GPS rate, 10 Hz by default, so the correlation time is
  a little shorter), eph 0.9 m, epv 1.78 m, a 3D fix with 10 satellites.

Every sensor owns a numpy ``Generator`` spawned from one seed (``SeedSequence.spawn``): the same seed gives
bit-identical samples.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from firmware_profiles.frames import ned_to_geodetic, rotate_ned2frd
from firmware_profiles.schema import SensorNoise

from ..physics.rigid_body import IX_POS, IX_Q, IX_RATES, IX_VEL
from ..physics.sensors import AccelSensor, GyroSensor

__all__ = [
    "BARO_NOISE_PA",
    "GPS_EPH_M",
    "GPS_EPV_M",
    "GPS_SATELLITES",
    "IMU_BLOCK",
    "MAG_NOISE_GAUSS",
    "BaroSample",
    "GpsSample",
    "HilSensors",
    "Home",
    "isa_pressure_pa",
    "isa_temperature_k",
]

IMU_BLOCK = 256
"""IMU noise samples drawn per numpy call (:meth:`HilSensors.imu_list`)."""
MAG_NOISE_GAUSS = (0.02, 0.02, 0.03)
"""PX4 v1.17 sensor_mag_sim: ``noiseGauss3f(0.02f, 0.02f, 0.03f)``."""
BARO_NOISE_PA = 1.0
"""PX4 v1.17 sensor_baro_sim: 1 Pa RMS noise."""
GPS_EPH_M = 0.9
GPS_EPV_M = 1.78
GPS_SATELLITES = 10
# sensor_gps_sim.hpp: position and velocity Gauss-Markov noise (amplitude, random walk / density, decay).
_POS_NOISE_AMPLITUDE = 0.8
_POS_RANDOM_WALK = 0.02
_POS_MARKOV = 0.76
_VEL_NOISE_AMPLITUDE = 0.05
_VEL_NOISE_DENSITY = 0.4
_VEL_MARKOV = 0.54

_T_MSL_K = 288.0
_LAPSE_K_M = 0.0065
_P_MSL_PA = 101325.0


def isa_temperature_k(alt_amsl_m: float) -> float:
    """PX4's ISA troposphere temperature (K) at an altitude above mean sea level."""
    return _T_MSL_K - _LAPSE_K_M * alt_amsl_m


def isa_pressure_pa(alt_amsl_m: float) -> float:
    """PX4's ISA pressure (Pa): ``101325 / (288 / T)^5.256`` (sensor_baro_sim)."""
    return _P_MSL_PA / (_T_MSL_K / isa_temperature_k(alt_amsl_m)) ** 5.256


def isa_altitude_m(pressure_pa: float) -> float:
    """Inverse of :func:`isa_pressure_pa` (the pressure altitude, m AMSL)."""
    return (_T_MSL_K - _T_MSL_K * (pressure_pa / _P_MSL_PA) ** (1.0 / 5.256)) / _LAPSE_K_M


@dataclass(frozen=True)
class Home:
    """Where NED's origin is on the earth (PX4 SITL's default home, Zurich)."""

    lat_deg: float = 47.397742
    lon_deg: float = 8.545594
    alt_amsl_m: float = 488.0
    mag_ned_gauss: tuple[float, float, float] = (0.21, 0.015, 0.43)


@dataclass(frozen=True)
class BaroSample:
    abs_pressure_hpa: float
    pressure_alt_m: float
    temperature_degc: float


@dataclass(frozen=True)
class GpsSample:
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    vel_ned_m_s: np.ndarray
    eph_m: float
    epv_m: float
    satellites: int
    fix_type: int


class HilSensors:
    """The sensor suite of one HIL vehicle; ``enabled=False`` gives the exact values (no noise, no bias)."""

    def __init__(self, noise: SensorNoise, home: Home, seed: int = 0, enabled: bool = True) -> None:
        self.home = home
        self.enabled = bool(enabled)
        on = 1.0 if enabled else 0.0
        s_acc, s_gyro, s_mag, s_baro, s_gps = np.random.SeedSequence(int(seed)).spawn(5)
        self.accel = AccelSensor(noise_std=on * noise.accel_noise_m_s2, bias=on * np.asarray(noise.accel_bias_m_s2),
                                 seed=s_acc)
        self.gyro = GyroSensor(noise_std=on * noise.gyro_noise_rad_s, bias=on * np.asarray(noise.gyro_bias_rad_s),
                               seed=s_gyro)
        self._mag_rng = np.random.default_rng(s_mag)
        self._baro_rng = np.random.default_rng(s_baro)
        self._gps_rng = np.random.default_rng(s_gps)
        self._mag_sigma = on * np.asarray(MAG_NOISE_GAUSS)
        self._baro_sigma_pa = on * BARO_NOISE_PA
        self._gps_on = on
        self._mag_ned = np.asarray(home.mag_ned_gauss, dtype=float)
        self._imu_noise: list[list[float]] = []
        self.imu_noise_block = np.zeros((0, 6))
        self._imu_i = 0
        self._gps_pos_err_ned_m = np.zeros(3)
        self._gps_vel_err_ned_m_s = np.zeros(3)

    def imu(self, x: np.ndarray, specific_force_frd_m_s2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(accel_frd_m_s2, gyro_frd_rad_s)``: the sensors' own ``measure`` (one draw each)."""
        return self.accel.measure(x, specific_force_frd_m_s2), self.gyro.measure(x, specific_force_frd_m_s2)

    def imu_list(self, x: np.ndarray, specific_force_frd_m_s2: np.ndarray) -> list[float]:
        """The same model as :meth:`imu` (truth + ``noise_std`` x N(0, 1) + bias, from each sensor's own
        generator) as six floats ``[ax, ay, az, gx, gy, gz]``, the noise drawn in blocks of
        :data:`IMU_BLOCK` samples (one numpy call per block instead of several per sample: the 250 Hz hot
        path).  Deterministic for a seed; not the same numbers as :meth:`imu`."""
        i = self.imu_noise_index()
        n = self._imu_noise[i]
        a0, a1, a2 = specific_force_frd_m_s2.tolist()
        g0, g1, g2 = x[IX_RATES:IX_RATES + 3].tolist()
        return [a0 + n[0], a1 + n[1], a2 + n[2], g0 + n[3], g1 + n[4], g2 + n[5]]

    def imu_noise_index(self) -> int:
        """Advance the IMU noise by one sample: its row in :attr:`imu_noise_block` (``[accel xyz, gyro xyz]``,
        noise_std x N(0, 1) + bias; a new block of :data:`IMU_BLOCK` rows is drawn when one is used up)."""
        i = self._imu_i
        if i >= len(self._imu_noise):
            na = self.accel.rng.standard_normal((IMU_BLOCK, 3)) * self.accel.noise_std + self.accel.bias
            ng = self.gyro.rng.standard_normal((IMU_BLOCK, 3)) * self.gyro.noise_std + self.gyro.bias
            self.imu_noise_block = np.hstack((na, ng))
            self._imu_noise = self.imu_noise_block.tolist()
            i = 0
        self._imu_i = i + 1
        return i

    def mag(self, x: np.ndarray) -> np.ndarray:
        """Magnetic field in FRD (gauss)."""
        q = np.ascontiguousarray(x[IX_Q:IX_Q + 4])
        out = rotate_ned2frd(q, self._mag_ned)
        if self.enabled:
            out += self._mag_rng.standard_normal(3) * self._mag_sigma
        return out

    def baro(self, x: np.ndarray) -> BaroSample:
        alt = self.home.alt_amsl_m - float(x[IX_POS + 2])
        p = isa_pressure_pa(alt)
        if self.enabled:
            p += float(self._baro_rng.standard_normal()) * self._baro_sigma_pa
        return BaroSample(p / 100.0, isa_altitude_m(p), isa_temperature_k(alt) - 273.0)

    def gps(self, x: np.ndarray) -> GpsSample:
        """One GPS fix (call once per GPS period: the Gauss-Markov errors advance one step per call)."""
        if self.enabled:
            w = self._gps_rng.standard_normal(6)
            pe, ve = self._gps_pos_err_ned_m, self._gps_vel_err_ned_m_s
            scale_d = (1.0, 1.0, 1.5)
            scale_vd = (1.0, 1.0, 1.2)
            for j in range(3):
                pe[j] = _POS_MARKOV * pe[j] + _POS_RANDOM_WALK * w[j] * _POS_NOISE_AMPLITUDE * scale_d[j]
                ve[j] = _VEL_MARKOV * ve[j] + _VEL_NOISE_DENSITY * w[3 + j] * _VEL_NOISE_AMPLITUDE * scale_vd[j]
        p = x[IX_POS:IX_POS + 3] + self._gps_pos_err_ned_m
        lat, lon, alt = ned_to_geodetic(float(p[0]), float(p[1]), float(p[2]), self.home.lat_deg,
                                        self.home.lon_deg, self.home.alt_amsl_m)
        v = x[IX_VEL:IX_VEL + 3] + self._gps_vel_err_ned_m_s
        return GpsSample(lat, lon, alt, np.array(v), GPS_EPH_M, GPS_EPV_M, GPS_SATELLITES, 3)


def ground_speed_m_s(vel_ned_m_s: np.ndarray) -> float:
    return math.hypot(float(vel_ned_m_s[0]), float(vel_ned_m_s[1]))

