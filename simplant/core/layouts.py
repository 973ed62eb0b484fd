"""The VehicleCore's packed vectors, declared once (:class:`simplant.layout.Layout`), and the index constants
the compiled period (:mod:`simplant.core.kernels`) uses.  A model part adds its controller state, setpoint
or telemetry fields with ``<LAYOUT>.extend(...)`` here; the existing offsets do not move.

The plant's state and parameter vectors are declared in :mod:`simplant.physics.rigid_body`
(``STATE_LAYOUT``, ``PARAM_LAYOUT``); the PX4 position controller's parameters in
:mod:`simplant.autopilot.px4_control` (``PC_LAYOUT``).
"""

from __future__ import annotations

from simplant.layout import Field, Layout

# inner-loop modes (SP_MODE) and autopilot kinds (SC_KIND)
MODE_OFF = 0
MODE_ATTITUDE = 1
MODE_RATES = 2
MODE_ACTUATOR = 3
KIND_PX4 = 0
KIND_CRAZYFLIE = 1

CONFIG = Layout("config", [
    Field("dt_s", 1, "physics step"),
    Field("k_att", 1, "physics steps per attitude-control update"),
    Field("k_rate", 1, "physics steps per rate-control update"),
    Field("kind", 1, "KIND_PX4 or KIND_CRAZYFLIE"),
    Field("thr_mdl_fac", 1, "PX4 THR_MDL_FAC, clipped to [0, 1]"),
    Field("alpha_gyro", 1, "gyro low-pass coefficient per physics step"),
    Field("alpha_dgyro", 1, "gyro-derivative low-pass coefficient per rate update"),
    Field("raw_min", 1, "motor raw command at u = 0"),
    Field("raw_max", 1, "motor raw command at u = 1"),
    Field("att_gain_1_s", 1, "complementary-filter correction gain of the onboard attitude estimator"),
])
SC_DT = CONFIG.offset("dt_s")
SC_K_ATT = CONFIG.offset("k_att")
SC_K_RATE = CONFIG.offset("k_rate")
SC_KIND = CONFIG.offset("kind")
SC_THR_FAC = CONFIG.offset("thr_mdl_fac")
SC_ALPHA_G = CONFIG.offset("alpha_gyro")
SC_ALPHA_DG = CONFIG.offset("alpha_dgyro")
SC_RAW_MIN = CONFIG.offset("raw_min")
SC_RAW_MAX = CONFIG.offset("raw_max")
SC_ATT_GAIN = CONFIG.offset("att_gain_1_s")
SC_N = CONFIG.size()

INNER_STATE = Layout("inner_state", [
    Field("rate_int_frd", 3, "rate-controller integrators"),
    Field("sat_pos_neg", 6, "allocation saturation flags: positive (3), negative (3)"),
    Field("gyro_f_frd_rad_s", 3, "low-passed gyro"),
    Field("dgyro_f_frd_rad_s2", 3, "low-passed gyro derivative"),
    Field("gyro_prev_frd_rad_s", 3, "last rate update's low-passed gyro"),
    Field("rates_sp_frd_rad_s", 3, "rate setpoint"),
    Field("torque_frd_norm", 3, "rate-controller output"),
    Field("landed", 1, "the land detector's verdict (rate integrators frozen)"),
    Field("init", 1, "filters initialized"),
    Field("q_est_frd2ned", 4, "onboard attitude estimate (complementary filter)"),
])
ST_RATE_INT = INNER_STATE.offset("rate_int_frd")
ST_SAT = INNER_STATE.offset("sat_pos_neg")
ST_GYRO_F = INNER_STATE.offset("gyro_f_frd_rad_s")
ST_DGYRO_F = INNER_STATE.offset("dgyro_f_frd_rad_s2")
ST_GYRO_PREV = INNER_STATE.offset("gyro_prev_frd_rad_s")
ST_RATES_SP = INNER_STATE.offset("rates_sp_frd_rad_s")
ST_TORQUE = INNER_STATE.offset("torque_frd_norm")
ST_LANDED = INNER_STATE.offset("landed")
ST_INIT = INNER_STATE.offset("init")
ST_QEST = INNER_STATE.offset("q_est_frd2ned")
ST_N = INNER_STATE.size()

INNER_SETPOINT = Layout("inner_setpoint", [
    Field("mode", 1, "MODE_*"),
    Field("q_sp_frd2ned", 4),
    Field("thrust_norm", 1),
    Field("rates_sp_frd_rad_s", 3),
    Field("yaw_rate_ff_rad_s", 1),
])
SP_MODE = INNER_SETPOINT.offset("mode")
SP_Q = INNER_SETPOINT.offset("q_sp_frd2ned")
SP_THRUST = INNER_SETPOINT.offset("thrust_norm")
SP_RATES = INNER_SETPOINT.offset("rates_sp_frd_rad_s")
SP_YAW_RATE_FF = INNER_SETPOINT.offset("yaw_rate_ff_rad_s")
SP_N = INNER_SETPOINT.size()

OUTER_STATE = Layout("outer_state", [
    Field("pos_ned_m", 3, "onboard estimate"),
    Field("vel_ned_m_s", 3, "onboard estimate"),
    Field("q_frd2ned", 4, "onboard estimate"),
    Field("rates_frd_rad_s", 3, "onboard estimate"),
    Field("vel_prev_ned_m_s", 3),
    Field("vel_dot_ned_m_s2", 3, "low-passed velocity derivative"),
    Field("vel_int_ned", 3, "velocity integrators"),
    Field("thr_sp_ned_norm", 3),
    Field("vel_sp_ned_m_s", 3),
    Field("acc_sp_ned_m_s2", 3),
    Field("yaw_sp_rad", 1),
    Field("pc_failures", 1, "position-control failures (failsafe setpoint used)"),
    Field("init", 1),
    Field("alpha_veld", 1, "velocity-derivative low-pass coefficient (MPC_VELD_LP)"),
    Field("pos_dt_s", 1, "position-control period"),
    Field("thrust_norm", 1, "collective thrust of the position controller (PX4 normalized, force-linear)"),
])
OB_POS = OUTER_STATE.offset("pos_ned_m")
OB_VEL = OUTER_STATE.offset("vel_ned_m_s")
OB_Q = OUTER_STATE.offset("q_frd2ned")
OB_RATES = OUTER_STATE.offset("rates_frd_rad_s")
OB_VEL_PREV = OUTER_STATE.offset("vel_prev_ned_m_s")
OB_VEL_DOT = OUTER_STATE.offset("vel_dot_ned_m_s2")
OB_VEL_INT = OUTER_STATE.offset("vel_int_ned")
OB_THR_SP = OUTER_STATE.offset("thr_sp_ned_norm")
OB_VEL_SP = OUTER_STATE.offset("vel_sp_ned_m_s")
OB_ACC_SP = OUTER_STATE.offset("acc_sp_ned_m_s2")
OB_YAW_SP = OUTER_STATE.offset("yaw_sp_rad")
OB_PC_FAIL = OUTER_STATE.offset("pc_failures")
OB_INIT = OUTER_STATE.offset("init")
OB_ALPHA_VELD = OUTER_STATE.offset("alpha_veld")
OB_POS_DT = OUTER_STATE.offset("pos_dt_s")
OB_THRUST = OUTER_STATE.offset("thrust_norm")
OB_N = OUTER_STATE.size()

DIRECTIVE = Layout("directive", [
    Field("kind", 1, "DV_KINDS"),
    Field("pos_ned_m", 3), Field("vel_ned_m_s", 3), Field("acc_ned_m_s2", 3),
    Field("yaw_rad", 1), Field("yaw_rate_rad_s", 1),
    Field("vel_max_up_m_s", 1), Field("vel_max_dn_m_s", 1), Field("vel_max_xy_m_s", 1),
    Field("q_frd2ned", 4), Field("thrust_norm", 1), Field("rates_frd_rad_s", 3),
    Field("reset", 1, "reset the integrators"),
])
DV_KIND = DIRECTIVE.offset("kind")
DV_POS = DIRECTIVE.offset("pos_ned_m")
DV_VEL = DIRECTIVE.offset("vel_ned_m_s")
DV_ACC = DIRECTIVE.offset("acc_ned_m_s2")
DV_YAW = DIRECTIVE.offset("yaw_rad")
DV_YAW_RATE = DIRECTIVE.offset("yaw_rate_rad_s")
DV_VMAX_UP = DIRECTIVE.offset("vel_max_up_m_s")
DV_VMAX_DN = DIRECTIVE.offset("vel_max_dn_m_s")
DV_VMAX_XY = DIRECTIVE.offset("vel_max_xy_m_s")
DV_Q = DIRECTIVE.offset("q_frd2ned")
DV_THRUST = DIRECTIVE.offset("thrust_norm")
DV_RATES = DIRECTIVE.offset("rates_frd_rad_s")
DV_RESET = DIRECTIVE.offset("reset")
DV_N = DIRECTIVE.size()
DV_KINDS = {"off": 0, "position": 1, "attitude": 2, "rates": 3, "actuator": 4}

TELEMETRY = Layout("telemetry", [
    Field("pos_ned_m", 3, "estimate"),
    Field("vel_ned_m_s", 3, "estimate"),
    Field("q_frd2ned", 4, "estimate"),
    Field("rates_frd_rad_s", 3, "estimate"),
    Field("rpy_rad", 3, "the estimate's roll, pitch, yaw"),
    Field("mag_frd_gauss", 3, "magnetometer"),
    Field("vel_frd_m_s", 3, "the estimate's velocity in FRD"),
    Field("accel_frd_m_s2", 3, "raw IMU specific force"),
    Field("gyro_frd_rad_s", 3, "raw IMU gyro"),
])
""":meth:`VehicleCore.telemetry_flat`, one frame's values."""
TEL_POS = TELEMETRY.offset("pos_ned_m")
TEL_VEL = TELEMETRY.offset("vel_ned_m_s")
TEL_Q = TELEMETRY.offset("q_frd2ned")
TEL_RATES = TELEMETRY.offset("rates_frd_rad_s")
TEL_RPY = TELEMETRY.offset("rpy_rad")
TEL_MAG = TELEMETRY.offset("mag_frd_gauss")
TEL_VEL_FRD = TELEMETRY.offset("vel_frd_m_s")
TEL_ACC = TELEMETRY.offset("accel_frd_m_s2")
TEL_GYRO = TELEMETRY.offset("gyro_frd_rad_s")
TEL_N = TELEMETRY.size()

TEL_PARAMS = Layout("telemetry_params", [
    Field("sig_pos_m", 1), Field("sig_vel_m_s", 1), Field("sig_att_rad", 1), Field("sig_gyro_rad_s", 1),
    Field("sig_acc_m_s2", 1), Field("acc_bias_frd_m_s2", 3), Field("gyro_bias_frd_rad_s", 3),
    Field("mag_ned_gauss", 3),
])
TP_SIG_POS = TEL_PARAMS.offset("sig_pos_m")
TP_SIG_VEL = TEL_PARAMS.offset("sig_vel_m_s")
TP_SIG_ATT = TEL_PARAMS.offset("sig_att_rad")
TP_SIG_GYRO = TEL_PARAMS.offset("sig_gyro_rad_s")
TP_SIG_ACC = TEL_PARAMS.offset("sig_acc_m_s2")
TP_ACC_BIAS = TEL_PARAMS.offset("acc_bias_frd_m_s2")
TP_GYRO_BIAS = TEL_PARAMS.offset("gyro_bias_frd_rad_s")
TP_MAG = TEL_PARAMS.offset("mag_ned_gauss")
TP_N = TEL_PARAMS.size()

# unit-variance noise rows (one per telemetry frame, per position-control period, per physics step)
TEL_NOISE = Layout("telemetry_noise", [
    Field("pos", 3), Field("vel", 3), Field("att", 3), Field("rates", 3), Field("accel", 3), Field("gyro", 3),
])
TZ_POS = TEL_NOISE.offset("pos")
TZ_VEL = TEL_NOISE.offset("vel")
TZ_ATT = TEL_NOISE.offset("att")
TZ_RATES = TEL_NOISE.offset("rates")
TZ_ACC = TEL_NOISE.offset("accel")
TZ_GYRO = TEL_NOISE.offset("gyro")
TZ_N = TEL_NOISE.size()
OUTER_NOISE = Layout("outer_noise", [Field("pos", 3), Field("vel", 3), Field("att", 3), Field("rates", 3)])
OZ_POS = OUTER_NOISE.offset("pos")
OZ_VEL = OUTER_NOISE.offset("vel")
OZ_ATT = OUTER_NOISE.offset("att")
OZ_RATES = OUTER_NOISE.offset("rates")
OZ_N = OUTER_NOISE.size()
INNER_NOISE = Layout("inner_noise", [Field("gyro_frd_rad_s", 3, "scaled + bias"), Field("att_rad", 3, "scaled")])
IZ_GYRO = INNER_NOISE.offset("gyro_frd_rad_s")
IZ_ATT = INNER_NOISE.offset("att_rad")
IZ_N = INNER_NOISE.size()
OUTER_SIGMAS = Layout("outer_sigmas", [Field("pos_m", 1), Field("vel_m_s", 1), Field("att_rad", 1), Field("gyro_rad_s", 1)])
SG_POS = OUTER_SIGMAS.offset("pos_m")
SG_VEL = OUTER_SIGMAS.offset("vel_m_s")
SG_ATT = OUTER_SIGMAS.offset("att_rad")
SG_GYRO = OUTER_SIGMAS.offset("gyro_rad_s")
SG_N = OUTER_SIGMAS.size()
