"""The Crazyflie firmware's attitude and rate PID (controller_pid.c, attitude_pid_controller.c, pid.c)
and its legacy quad-X power distribution, as numba kernels.

Units are the firmware's: Euler angle errors in degrees -> rate setpoints in deg/s -> int16 command units
-> uint16 motor commands (0..65535).  Frames: we keep FRD throughout (the firmware's own frame is
x-forward, y-left, z-up with an inverted legacy pitch; its sign flips cancel out, so in FRD the behaviour is
the same: a positive roll command rolls right-side down).  The mixer signs are taken from the profile's
rotor geometry (sign of each rotor's roll / pitch / yaw effectiveness), which for the Crazyflie's M1..M4
reproduces ``m1 = thrust - r/2 + p/2 + y`` etc. of ``power_distribution_quadrotor.c`` (legacy).

Gain table ``g`` (6, 5): rows roll, pitch, yaw (attitude), rollrate, pitchrate, yawrate; columns
``[kp, ki, kd, i_limit, output_limit]`` (a limit of 0 means none, as pid.c).  PID state ``s`` (6, 2):
``[integral, previous error]`` per row.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from firmware_profiles.schema import CrazyflieGains

__all__ = [
    "CF_INT16_MAX",
    "CF_UINT16_MAX",
    "cf_attitude_pid",
    "cf_gain_table",
    "cf_pid_update",
    "cf_power_distribution",
    "cf_rate_pid",
    "cf_reset",
]

CF_INT16_MAX = 32767.0
CF_UINT16_MAX = 65535.0


def cf_gain_table(g: CrazyflieGains) -> np.ndarray:
    """(6, 5) gain table from the profile's :class:`CrazyflieGains` (rate loops saturate at int16)."""
    return np.array(
        [
            [g.roll_kp, g.roll_ki, g.roll_kd, g.roll_i_limit, 0.0],
            [g.pitch_kp, g.pitch_ki, g.pitch_kd, g.pitch_i_limit, 0.0],
            [g.yaw_kp, g.yaw_ki, g.yaw_kd, g.yaw_i_limit, 0.0],
            [g.rollrate_kp, g.rollrate_ki, g.rollrate_kd, g.rollrate_i_limit, CF_INT16_MAX],
            [g.pitchrate_kp, g.pitchrate_ki, g.pitchrate_kd, g.pitchrate_i_limit, CF_INT16_MAX],
            [g.yawrate_kp, g.yawrate_ki, g.yawrate_kd, g.yawrate_i_limit, CF_INT16_MAX],
        ],
        dtype=float,
    )


@njit(cache=True)
def cf_pid_update(g: np.ndarray, s: np.ndarray, row: int, desired: float, measured: float, dt_s: float, is_yaw: bool) -> float:
    """pid.c pidUpdate: P on the error, D on the error difference, integral of the error clamped to
    ``i_limit`` (error x seconds), total clamped to ``output_limit``.  ``s[row]`` updated in place."""
    err = desired - measured
    if is_yaw:
        if err > 180.0:
            err -= 360.0
        elif err < -180.0:
            err += 360.0
    out = g[row, 0] * err
    out += g[row, 2] * (err - s[row, 1]) / dt_s
    integ = s[row, 0] + err * dt_s
    lim = g[row, 3]
    if lim != 0.0:
        integ = min(max(integ, -lim), lim)
    s[row, 0] = integ
    out += g[row, 1] * integ
    olim = g[row, 4]
    if olim != 0.0:
        out = min(max(out, -olim), olim)
    s[row, 1] = err
    return out


@njit(cache=True)
def cf_attitude_pid(
    euler_deg: np.ndarray, euler_sp_deg: np.ndarray, g: np.ndarray, s: np.ndarray, dt_s: float, out_rates_sp_deg_s: np.ndarray
) -> None:
    """attitudeControllerCorrectAttitudePID: roll, pitch, yaw (FRD Euler, deg) -> rate setpoints (deg/s)."""
    out_rates_sp_deg_s[0] = cf_pid_update(g, s, 0, euler_sp_deg[0], euler_deg[0], dt_s, False)
    out_rates_sp_deg_s[1] = cf_pid_update(g, s, 1, euler_sp_deg[1], euler_deg[1], dt_s, False)
    out_rates_sp_deg_s[2] = cf_pid_update(g, s, 2, euler_sp_deg[2], euler_deg[2], dt_s, True)


@njit(cache=True)
def cf_rate_pid(rates_deg_s: np.ndarray, rates_sp_deg_s: np.ndarray, g: np.ndarray, s: np.ndarray, dt_s: float, out_cmd: np.ndarray) -> None:
    """attitudeControllerCorrectRatePID + GetActuatorOutput: FRD rates (deg/s) -> int16 roll, pitch, yaw
    commands (saturated to +-32767)."""
    for i in range(3):
        v = cf_pid_update(g, s, 3 + i, rates_sp_deg_s[i], rates_deg_s[i], dt_s, False)
        out_cmd[i] = min(max(v, -CF_INT16_MAX), CF_INT16_MAX)


@njit(cache=True)
def cf_reset(s: np.ndarray) -> None:
    """attitudeControllerResetAllPID (done by controller_pid when the thrust setpoint is 0)."""
    for r in range(s.shape[0]):
        s[r, 0] = 0.0
        s[r, 1] = 0.0


@njit(cache=True)
def cf_power_distribution(thrust_u16: float, cmd: np.ndarray, signs: np.ndarray, out_motor_u16: np.ndarray) -> None:
    """Legacy quad-X power distribution: ``m_i = thrust + s_r r/2 + s_p p/2 + s_y y`` (``signs`` (n, 3):
    the sign of each rotor's roll, pitch, yaw effectiveness in FRD), each saturated to [0, 65535].  The
    firmware truncates r/2 and p/2 to int16; so do we."""
    r = float(int(cmd[0] / 2.0))
    p = float(int(cmd[1] / 2.0))
    y = cmd[2]
    for i in range(out_motor_u16.shape[0]):
        m = thrust_u16 + signs[i, 0] * r + signs[i, 1] * p + signs[i, 2] * y
        out_motor_u16[i] = min(max(m, 0.0), CF_UINT16_MAX)


def cf_mixer_signs(effectiveness: np.ndarray) -> np.ndarray:
    """(n, 3) signs of rows tau_x, tau_y, tau_z of the (4, n) effectiveness matrix (0 where negligible)."""
    B = np.asarray(effectiveness, dtype=float)
    scale = np.max(np.abs(B[1:4]), axis=1, keepdims=True)
    scale[scale == 0.0] = 1.0
    s = np.sign(B[1:4]) * (np.abs(B[1:4]) > 1e-6 * scale)
    return np.ascontiguousarray(s.T.astype(float))


