"""PX4 parameter wiring: the autopilot's parameters (``ParamStore`` names as PX4's) into the packed gain
vectors of the compiled loops.  Called at construction and on every parameter change."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from simplant.autopilot import px4_control as px4

from .layouts import KIND_CRAZYFLIE, SC_ALPHA_DG, SC_ALPHA_G, SC_THR_FAC

CRAZYFLIE_GYRO_LPF_HZ = 80.0
"""The Crazyflie firmware's GYRO_LPF_CUTOFF_FREQ (it has no IMU_GYRO_CUTOFF parameter)."""


def lowpass_alpha(dt_s: float, cutoff_hz: float) -> float:
    """First-order low-pass coefficient per sample of ``dt_s`` (1 = no filtering for a cutoff <= 0)."""
    return 1.0 if cutoff_hz <= 0 else dt_s / (dt_s + 1.0 / (2 * math.pi * cutoff_hz))


def load_gains(
    v: Callable[[str], float], kind: int, dt_s: float, k_rate: int, k_pos: int,
    pc: np.ndarray, ac: np.ndarray, rc: np.ndarray, sc: np.ndarray,
) -> float:
    """Fill the position-control ``pc`` (``px4.PC_LAYOUT``), attitude ``ac`` (``AC_LAYOUT``) and rate ``rc``
    (3, ``RC_LAYOUT``)
    gains and the config vector's parameter-derived entries from ``v(name)``; returns the velocity
    derivative's low-pass coefficient (MPC_VELD_LP, per position-control period)."""
    pc[px4.PC_XY_P] = v("MPC_XY_P")
    pc[px4.PC_Z_P] = v("MPC_Z_P")
    pc[px4.PC_XY_VEL_P] = v("MPC_XY_VEL_P_ACC")
    pc[px4.PC_XY_VEL_I] = v("MPC_XY_VEL_I_ACC")
    pc[px4.PC_XY_VEL_D] = v("MPC_XY_VEL_D_ACC")
    pc[px4.PC_Z_VEL_P] = v("MPC_Z_VEL_P_ACC")
    pc[px4.PC_Z_VEL_I] = v("MPC_Z_VEL_I_ACC")
    pc[px4.PC_Z_VEL_D] = v("MPC_Z_VEL_D_ACC")
    pc[px4.PC_VEL_MAX_XY] = v("MPC_XY_VEL_MAX")
    pc[px4.PC_VEL_MAX_UP] = v("MPC_Z_VEL_MAX_UP")
    pc[px4.PC_VEL_MAX_DN] = v("MPC_Z_VEL_MAX_DN")
    pc[px4.PC_HOVER] = v("MPC_THR_HOVER")
    pc[px4.PC_THR_MIN] = v("MPC_THR_MIN")
    pc[px4.PC_THR_MAX] = v("MPC_THR_MAX")
    pc[px4.PC_TILT] = math.radians(v("MPC_TILTMAX_AIR"))
    pc[px4.PC_XY_MARGIN] = v("MPC_THR_XY_MARG")
    ac[px4.AC_P : px4.AC_P + 3] = [v("MC_ROLL_P"), v("MC_PITCH_P"), v("MC_YAW_P")]
    ac[px4.AC_YAW_WEIGHT] = v("MC_YAW_WEIGHT")
    ac[px4.AC_RATE_MAX : px4.AC_RATE_MAX + 3] = [
        math.radians(v("MC_ROLLRATE_MAX")), math.radians(v("MC_PITCHRATE_MAX")), math.radians(v("MC_YAWRATE_MAX"))
    ]
    for i, (ax, lim) in enumerate((("ROLLRATE", "RR"), ("PITCHRATE", "PR"), ("YAWRATE", "YR"))):
        k = v(f"MC_{ax}_K")
        r = rc[i]
        r[px4.RC_P] = k * v(f"MC_{ax}_P")
        r[px4.RC_I] = k * v(f"MC_{ax}_I")
        r[px4.RC_D] = k * v(f"MC_{ax}_D")
        r[px4.RC_FF] = v(f"MC_{ax}_FF")
        r[px4.RC_INT_LIM] = v(f"MC_{lim}_INT_LIM")
        r[px4.RC_K] = k
    sc[SC_THR_FAC] = min(max(v("THR_MDL_FAC"), 0.0), 1.0)
    fc_g = CRAZYFLIE_GYRO_LPF_HZ if kind == KIND_CRAZYFLIE else v("IMU_GYRO_CUTOFF")
    sc[SC_ALPHA_G] = lowpass_alpha(dt_s, fc_g)
    sc[SC_ALPHA_DG] = lowpass_alpha(dt_s * k_rate, v("IMU_DGYRO_CUTOFF"))
    return lowpass_alpha(dt_s * k_pos, v("MPC_VELD_LP"))
