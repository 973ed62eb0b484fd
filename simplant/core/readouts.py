"""What the server reads from :class:`~simplant.core.vehicle.VehicleCore` (a part of the class): the telemetry
estimate and raw IMU (truth + the profile's seeded noise, one compiled call per frame, cached), the truth,
and the setpoints the controllers are tracking.  All views copy or list the core's arrays (its layouts:
:mod:`simplant.core.layouts`); nothing here changes the simulation except consuming the telemetry noise
row once per ``advance``.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from firmware_profiles.frames import rotate_ned2frd
from simplant.physics import rigid_body as rb

from .kernels import tel_all
from .layouts import (
    DV_POS,
    OB_ACC_SP,
    OB_VEL_SP,
    OB_YAW_SP,
    SP_Q,
    SP_THRUST,
    ST_RATES_SP,
    TEL_ACC,
    TEL_GYRO,
    TEL_POS,
    TEL_Q,
    TEL_RATES,
    TEL_VEL,
    TZ_N,
)

if TYPE_CHECKING:
    from firmware_profiles.schema import ParamValue


class Readouts:
    """The readout part of VehicleCore (which provides the state below)."""

    # provided by VehicleCore
    t_us: int
    params: Any
    _x: np.ndarray
    _rotors: Any
    _phys_landed: bool
    _directive: Any
    _sp: np.ndarray
    _st: np.ndarray
    _ob: np.ndarray
    _dv: np.ndarray
    _u_out: np.ndarray
    _pp: np.ndarray
    _last_force: np.ndarray
    _last_wind: np.ndarray
    _rng_tel: np.random.Generator
    _blk: int
    _nz_tel: np.ndarray
    _nz_tel_i: int
    _tel_row: np.ndarray
    _tel_par: np.ndarray
    _tel_buf: np.ndarray
    _tel_cache: list[float] | None
    _tel_fresh: bool


    def _next_tel_row(self) -> None:
        """One telemetry noise row per advance (always consumed, so the streams are independent of how
        often estimate()/imu() are called); the samples themselves are computed lazily."""
        if self._nz_tel_i >= self._nz_tel.shape[0]:
            self._nz_tel = self._rng_tel.standard_normal((self._blk, TZ_N))
            self._nz_tel_i = 0
        self._tel_row = self._nz_tel[self._nz_tel_i]
        self._nz_tel_i += 1
        self._tel_cache = None
        self._tel_fresh = False

    def estimate(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(pos_ned_m, vel_ned_m_s, q_frd2ned, rates_frd_rad_s) at ``t_us``: truth + the profile's white
        noise (one seeded sample per advance, deterministic)."""
        if self._tel_cache is None:
            self.telemetry_flat()
        b = self._tel_buf
        return (b[TEL_POS : TEL_POS + 3].copy(), b[TEL_VEL : TEL_VEL + 3].copy(), b[TEL_Q : TEL_Q + 4].copy(),
                b[TEL_RATES : TEL_RATES + 3].copy())

    def imu(self) -> tuple[np.ndarray, np.ndarray]:
        """Raw IMU at ``t_us``: (accel_frd_m_s2 specific force, gyro_frd_rad_s) with noise and biases."""
        if self._tel_cache is None:
            self.telemetry_flat()
        b = self._tel_buf
        return b[TEL_ACC : TEL_ACC + 3].copy(), b[TEL_GYRO : TEL_GYRO + 3].copy()

    def telemetry_flat(self) -> list[float]:
        """The frame's estimate, its derived values and the raw IMU as one list of :data:`TEL_N` Python
        floats (one compiled call per advance, cached; the caller must not modify it): the telemetry's fast
        path.  The same values as :meth:`estimate` and :meth:`imu`."""
        c = self._tel_cache
        if c is None:
            if not self._tel_fresh:  # computed by the advance's last compiled call unless no step ran
                tel_all(self._x, self._tel_row, self._tel_par, self._pp, self._last_force, self._last_wind,
                         self._phys_landed, self._tel_buf)
            c = self._tel_cache = self._tel_buf.tolist()
        return c

    def truth(self) -> dict[str, object]:
        x = self._x
        return {
            "t_us": self.t_us,
            "pos_ned_m": x[rb.STATE["pos_ned_m"]].copy(),
            "vel_ned_m_s": x[rb.STATE["vel_ned_m_s"]].copy(),
            "q_frd2ned": x[rb.STATE["q_frd2ned"]].copy(),
            "rates_frd_rad_s": x[rb.STATE["rates_frd_rad_s"]].copy(),
            "rotor_speed_rad_s": x[self._rotors].copy(),
            "on_ground": bool(self._phys_landed),
        }

    def truth_flat(self) -> list[float]:
        """The exact pos_ned_m (3), vel_ned_m_s (3), q_frd2ned (4), rates_frd_rad_s (3) as one list (the
        values of :meth:`truth`, for the server's truth channel)."""
        return self._x[0 : rb.N_BASE].tolist()

    def attitude_target_flat(self) -> list[float]:
        """:meth:`attitude_target` as one list: q_sp (4), thrust_norm, body rates sp (3)."""
        sp = self._sp
        return [*sp[SP_Q : SP_Q + 4].tolist(), float(sp[SP_THRUST]), *self._st[ST_RATES_SP : ST_RATES_SP + 3].tolist()]

    def position_target_flat(self) -> list[float]:
        """:meth:`position_target` as one list: pos (3), vel (3), acc (3), yaw (NaN where not set)."""
        if self._directive.kind != "position":
            return [math.nan] * 10
        ob = self._ob
        return [*self._dv[DV_POS : DV_POS + 3].tolist(), *ob[OB_VEL_SP : OB_VEL_SP + 3].tolist(),
                *ob[OB_ACC_SP : OB_ACC_SP + 3].tolist(), float(ob[OB_YAW_SP])]

    def attitude_target(self) -> tuple[np.ndarray, float, np.ndarray]:
        """(q_sp_frd2ned, thrust_norm, body_rates_sp_frd_rad_s) the inner loops are tracking."""
        return (
            self._sp[SP_Q : SP_Q + 4].copy(),
            float(self._sp[SP_THRUST]),
            self._st[ST_RATES_SP : ST_RATES_SP + 3].copy(),
        )

    def position_target(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """(pos_sp_ned_m, vel_sp_ned_m_s, acc_sp_ned_m_s2, yaw_sp_rad) of the position controller (NaN
        where not position controlled)."""
        if self._directive.kind != "position":
            nan3 = np.full(3, np.nan)
            return nan3, nan3.copy(), nan3.copy(), math.nan
        ob = self._ob
        return (
            self._dv[DV_POS : DV_POS + 3].copy(),
            ob[OB_VEL_SP : OB_VEL_SP + 3].copy(),
            ob[OB_ACC_SP : OB_ACC_SP + 3].copy(),
            float(ob[OB_YAW_SP]),
        )

    def motor_outputs_norm(self) -> np.ndarray:
        return self._u_out.copy()

    def param_value(self, name: str) -> ParamValue:
        return self.params.get(name)

    def body_velocity_frd_m_s(self) -> np.ndarray:
        return rotate_ned2frd(self._x[rb.STATE["q_frd2ned"]].copy(), self._x[rb.STATE["vel_ned_m_s"]].copy())
