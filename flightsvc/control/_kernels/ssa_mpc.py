"""The compiled twin of the SSA-MPC-SMC cascade (``control/ssa_mpc_smc.py``): the horizon cost of a whole
population in one call, and the SSA / GA / PSO loops of :mod:`flightsvc.optimize` around it, as numba
kernels fed the same pre-drawn random numbers (the draws of ``optimize.<method>.draws``; the SSA takes them as
views of ``optimize.ssa.raw_draws``' three generator calls); and the rest of ``MpcSmc.step`` (input checks,
the MPC set-up, the OSQP data of ``qp_mpc_smc``, the inner sliding-mode loop, the predicted path).  Tested
equal to the readable NumPy versions in ``tests/test_ssa_mpc_smc.py``."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numba import njit

from firmware_profiles.frames import GRAVITY_M_S2, R_frd2ned, dcm_to_quat, quat_to_euler, wrap_pi
from flightsvc.optimize import ga as ga_mod
from flightsvc.optimize import pso as pso_mod
from flightsvc.optimize import ssa as ssa_mod

NX = 6
E3 = np.array([0.0, 0.0, 1.0])


@njit(cache=True)
def _row_cost(X, k, A, B, theta_prev, ref, q, r, u_lo, u_hi, y_lo, y_hi, n_c, w_pen):
    """J of row k of X: the rollout of ``ssa_mpc_smc.horizon_cost``; NaN -> inf.  Uses the model's structure
    (``ssa_mpc_smc.linearize``; checked by :func:`cost_args`): the position rows are ``x += B_pp v`` (A_pp =
    I, no angle terms), the angle rows ``delta = A_aa delta + B_aa omega``."""
    n_p = ref.shape[0]
    c = 0.0
    for i in range(n_c):
        for j in range(NX):
            d = X[k, i * NX + j]
            c += r[j] * d * d
    t0, t1, t2, t3, t4, t5 = theta_prev[0], theta_prev[1], theta_prev[2], theta_prev[3], theta_prev[4], \
        theta_prev[5]
    e0 = e1 = e2 = e3 = e4 = e5 = 0.0
    for i in range(n_p):
        if i < n_c:
            o = i * NX
            t0 += X[k, o]
            t1 += X[k, o + 1]
            t2 += X[k, o + 2]
            t3 += X[k, o + 3]
            t4 += X[k, o + 4]
            t5 += X[k, o + 5]
            c += w_pen * (_excess(t0, u_lo[0], u_hi[0]) + _excess(t1, u_lo[1], u_hi[1])
                          + _excess(t2, u_lo[2], u_hi[2]) + _excess(t3, u_lo[3], u_hi[3])
                          + _excess(t4, u_lo[4], u_hi[4]) + _excess(t5, u_lo[5], u_hi[5]))
        e0 = e0 + B[0, 0] * t0 + B[0, 1] * t1 + B[0, 2] * t2
        e1 = e1 + B[1, 0] * t0 + B[1, 1] * t1 + B[1, 2] * t2
        e2 = e2 + B[2, 0] * t0 + B[2, 1] * t1 + B[2, 2] * t2
        n3 = A[3, 3] * e3 + A[3, 4] * e4 + A[3, 5] * e5 + B[3, 3] * t3 + B[3, 4] * t4 + B[3, 5] * t5
        n4 = A[4, 3] * e3 + A[4, 4] * e4 + A[4, 5] * e5 + B[4, 3] * t3 + B[4, 4] * t4 + B[4, 5] * t5
        n5 = A[5, 3] * e3 + A[5, 4] * e4 + A[5, 5] * e5 + B[5, 3] * t3 + B[5, 4] * t4 + B[5, 5] * t5
        e3, e4, e5 = n3, n4, n5
        d0, d1, d2 = e0 - ref[i, 0], e1 - ref[i, 1], e2 - ref[i, 2]
        d3, d4, d5 = e3 - ref[i, 3], e4 - ref[i, 4], e5 - ref[i, 5]
        c += q[0] * d0 * d0 + q[1] * d1 * d1 + q[2] * d2 * d2 + q[3] * d3 * d3 + q[4] * d4 * d4 + q[5] * d5 * d5
        c += w_pen * (_excess(e0, y_lo[0], y_hi[0]) + _excess(e1, y_lo[1], y_hi[1])
                      + _excess(e2, y_lo[2], y_hi[2]) + _excess(e3, y_lo[3], y_hi[3])
                      + _excess(e4, y_lo[4], y_hi[4]) + _excess(e5, y_lo[5], y_hi[5]))
    return math.inf if math.isnan(c) else c


@njit(cache=True, inline="always")
def _excess(v, lo, hi):
    """max(v - hi, 0)^2 + max(lo - v, 0)^2."""
    a = max(v - hi, 0.0)
    b = max(lo - v, 0.0)
    return a * a + b * b


@njit(cache=True)
def horizon_cost_batch(X, A, B, theta_prev, ref, q, r, u_lo, u_hi, y_lo, y_hi, n_c, w_pen, out):
    """``out[k]`` = J of row k of X (P, Nc * 6) (:func:`_row_cost`)."""
    for k in range(X.shape[0]):
        out[k] = _row_cost(X, k, A, B, theta_prev, ref, q, r, u_lo, u_hi, y_lo, y_hi, n_c, w_pen)


@njit(cache=True)
def _argsort(a):
    """np.argsort(a, kind="stable") by insertion sort: the populations are ~20 long, where numba's argsort
    costs microseconds a call (measured: 100 of them were a quarter of a solve)."""
    n = a.shape[0]
    out = np.empty(n, dtype=np.int64)
    for i in range(n):
        j = i - 1
        while j >= 0 and a[out[j]] > a[i]:
            out[j + 1] = out[j]
            j -= 1
        out[j + 1] = i
    return out


@njit(cache=True)
def _clip_row(x, lo, hi):
    for j in range(x.shape[0]):
        if x[j] < lo[j]:
            x[j] = lo[j]
        elif x[j] > hi[j]:
            x[j] = hi[j]


@njit(cache=True)
def _init(u0, lo, hi, x0, has_x0):
    X = np.empty(u0.shape)
    for i in range(u0.shape[0]):
        for j in range(u0.shape[1]):
            X[i, j] = lo[j] + u0[i, j] * (hi[j] - lo[j])
    if has_x0:
        X[0] = x0
        _clip_row(X[0], lo, hi)
    return X


@njit(cache=True)
def _eval_rows(X, idx, cost_args, fit):
    A, B, theta_prev, ref, q, r, u_lo, u_hi, y_lo, y_hi, n_c, w_pen = cost_args
    for a in range(idx.shape[0]):
        fit[idx[a]] = _row_cost(X, idx[a], A, B, theta_prev, ref, q, r, u_lo, u_hi, y_lo, y_hi, n_c, w_pen)


@njit(cache=True)
def ssa_kernel(lo, hi, x0, has_x0, u0, r2, alpha_u, d_disc, d_foll, bits, danger, beta, k_u, n_pd, st, eps,
               cost_args):
    """``optimize.ssa.ssa_loop`` compiled: (x_best, f_best, history).  Takes ``optimize.ssa.draws`` as views of
    the raw draws: alpha = 1 - alpha_u, A = 2 bits - 1, K = 2 k_u - 1 formed here (the same operations)."""
    n, d = u0.shape
    r_max = r2.shape[0]
    everyone = np.arange(n)
    pX = _init(u0, lo, hi, x0, has_x0)
    pF = np.empty(n)
    _eval_rows(pX, everyone, cost_args, pF)
    x = pX.copy()
    fit = pF.copy()
    i_best = np.argmin(pF)
    x_best = pX[i_best].copy()
    f_best = pF[i_best]
    hist = np.empty(r_max)
    for g in range(r_max):
        order = _argsort(pF)
        x_worst = x[np.argmax(fit)].copy()
        for a in range(n_pd):
            i = order[a]
            if r2[g] < st:
                fac = math.exp(-(a + 1.0) / ((1.0 - alpha_u[g, a]) * r_max))
                for j in range(d):
                    x[i, j] = pX[i, j] * fac
            else:
                for j in range(d):
                    x[i, j] = pX[i, j] + d_disc[g, a]
            _clip_row(x[i], lo, hi)
        _eval_rows(x, order[:n_pd], cost_args, fit)
        a_P = 0
        for a in range(1, n_pd):
            if fit[order[a]] < fit[order[a_P]]:
                a_P = a
        x_P = x[order[a_P]].copy()
        for a in range(n_pd, n):
            i = order[a]
            p = a + 1.0
            if p > n / 2.0:
                for j in range(d):
                    x[i, j] = d_foll[g, a - n_pd] * math.exp((x_worst[j] - pX[i, j]) / (p * p))
            else:
                s = 0.0
                for j in range(d):
                    s += abs(pX[i, j] - x_P[j]) * (2.0 * bits[g, a - n_pd, j] - 1.0)
                s /= d
                for j in range(d):
                    x[i, j] = x_P[j] + s
            _clip_row(x[i], lo, hi)
        _eval_rows(x, order[n_pd:], cost_args, fit)
        i_w = np.argmax(fit)
        x_worst = x[i_w].copy()
        f_worst = fit[i_w]
        idx = np.empty(danger.shape[1], dtype=np.int64)
        for m in range(danger.shape[1]):
            i = order[danger[g, m]]
            idx[m] = i
            if pF[i] > f_best:
                for j in range(d):
                    x[i, j] = x_best[j] + beta[g, m, j] * abs(pX[i, j] - x_best[j])
            else:
                f = (2.0 * k_u[g, m] - 1.0) * (1.0 / ((pF[i] - f_worst) + eps))
                for j in range(d):
                    x[i, j] = pX[i, j] + f * abs(pX[i, j] - x_worst[j])
            _clip_row(x[i], lo, hi)
        _eval_rows(x, idx, cost_args, fit)
        for i in range(n):
            if fit[i] < pF[i]:
                pF[i] = fit[i]
                pX[i] = x[i]
        i_best = np.argmin(pF)
        if pF[i_best] < f_best:
            x_best = pX[i_best].copy()
            f_best = pF[i_best]
        hist[g] = f_best
    return x_best, f_best, hist


@njit(cache=True)
def pso_kernel(lo, hi, x0, has_x0, u0, r1, r2, w, c1, c2, vmax_fraction, cost_args):
    """``optimize.pso.pso_loop`` compiled."""
    n, d = u0.shape
    everyone = np.arange(n)
    X = _init(u0, lo, hi, x0, has_x0)
    V = np.zeros((n, d))
    F = np.empty(n)
    _eval_rows(X, everyone, cost_args, F)
    P = X.copy()
    PF = F.copy()
    i = np.argmin(PF)
    gx = P[i].copy()
    gf = PF[i]
    hist = np.empty(r1.shape[0])
    for g in range(r1.shape[0]):
        for k in range(n):
            for j in range(d):
                vmax = vmax_fraction * (hi[j] - lo[j])
                v = w * V[k, j] + c1 * r1[g, k, j] * (P[k, j] - X[k, j]) + c2 * r2[g, k, j] * (gx[j] - X[k, j])
                v = min(max(v, -vmax), vmax)
                V[k, j] = v
                X[k, j] = min(max(X[k, j] + v, lo[j]), hi[j])
        _eval_rows(X, everyone, cost_args, F)
        for k in range(n):
            if F[k] < PF[k]:
                PF[k] = F[k]
                P[k] = X[k]
        i = np.argmin(PF)
        if PF[i] < gf:
            gx = P[i].copy()
            gf = PF[i]
        hist[g] = gf
    return gx, gf, hist


@njit(cache=True)
def ga_kernel(lo, hi, x0, has_x0, u0, tour, cx, wd, mut, noise, pc, pm, mutation_scale, cost_args):
    """``optimize.ga.ga_loop`` compiled."""
    n, d = u0.shape
    X = _init(u0, lo, hi, x0, has_x0)
    F = np.empty(n)
    _eval_rows(X, np.arange(n), cost_args, F)
    kids_idx = np.arange(n - 1)
    hist = np.empty(cx.shape[0])
    pairs = cx.shape[1]
    par = np.empty(2 * pairs, dtype=np.int64)
    kids = np.empty((2 * pairs, d))
    for g in range(cx.shape[0]):
        for t in range(2 * pairs):
            a, b = tour[g, t, 0], tour[g, t, 1]
            par[t] = a if F[a] <= F[b] else b
        for m in range(pairs):
            w = wd[g, m] if cx[g, m] < pc else 1.0
            for j in range(d):
                xa, xb = X[par[2 * m], j], X[par[2 * m + 1], j]
                kids[2 * m, j] = w * xa + (1.0 - w) * xb
                kids[2 * m + 1, j] = (1.0 - w) * xa + w * xb
        K = np.empty((n - 1, d))
        for k in range(n - 1):
            for j in range(d):
                v = kids[k, j]
                if mut[g, k, j] < pm:
                    v = v + mutation_scale * (hi[j] - lo[j]) * noise[g, k, j]
                K[k, j] = min(max(v, lo[j]), hi[j])
        i_best = np.argmin(F)
        fk = np.empty(n - 1)
        _eval_rows(K, kids_idx, cost_args, fk)
        Xn = np.empty((n, d))
        Fn = np.empty(n)
        Xn[0] = X[i_best]
        Fn[0] = F[i_best]
        for k in range(n - 1):
            Xn[k + 1] = K[k]
            Fn[k + 1] = fk[k]
        X, F = Xn, Fn
        hist[g] = np.min(F)
    i_best = np.argmin(F)
    return X[i_best].copy(), F[i_best], hist


@njit(cache=True)
def ssa_solve(lo, hi, x0, has_x0, u, bits, z, n, g, n_pd, n_sd, st, eps, cost_args):
    """``optimize.ssa.draws`` from its three generator calls (``optimize.ssa.raw_draws``) as views, and the SSA
    loop, one call: (x_best, f_best, history)."""
    d = lo.shape[0]
    nf = n - n_pd
    o = n * d
    u0 = u[:o].reshape(n, d)
    r2 = u[o:o + g]
    o += g
    alpha_u = u[o:o + g * n_pd].reshape(g, n_pd)
    o += g * n_pd
    danger = np.empty((g, n_sd), dtype=np.int64)
    for a in range(g):
        srt = _argsort(u[o + a * n:o + (a + 1) * n])   # ranks, no repeats (distinct uniforms: any sort)
        for b in range(n_sd):
            danger[a, b] = srt[b]
    o += g * n
    k_u = u[o:o + g * n_sd].reshape(g, n_sd)
    d_disc = z[:g * n_pd].reshape(g, n_pd)
    o = g * n_pd
    d_foll = z[o:o + g * nf].reshape(g, nf)
    o += g * nf
    beta = z[o:o + g * n_sd * d].reshape(g, n_sd, d)
    return ssa_kernel(lo, hi, x0, has_x0, u0, r2, alpha_u, d_disc, d_foll, bits.reshape(g, nf, d), danger, beta,
                      k_u, n_pd, st, eps, cost_args)


# ---------------------------------------------------------------- the rest of a step (ssa_mpc_smc.MpcSmc)
@njit(cache=True)
def inputs_finite(pos, vel, q, rates, ref_pos, ref_vel, ref_acc, ref_yaw, ref_yaw_rate, pv_pos, pv_yaw):
    """``smc.finite_inputs`` and the preview's finiteness check of ``MpcSmc.step``, one call."""
    for a in (pos, vel, q, rates, ref_pos, ref_vel, ref_acc):
        for v in a:
            if not math.isfinite(v):
                return False
    if not (math.isfinite(ref_yaw) and math.isfinite(ref_yaw_rate)):
        return False
    for v in pv_pos.ravel():
        if not math.isfinite(v):
            return False
    return np.all(np.isfinite(pv_yaw))


@njit(cache=True)
def _euler_rate_matrix(roll, pitch, out):
    """``smc.euler_rate_matrix`` into out (3, 3)."""
    sp, cp = math.sin(roll), math.cos(roll)
    ct = math.cos(pitch)
    ct = math.copysign(max(abs(ct), 1e-3), ct)
    tt = math.sin(pitch) / ct
    out[0, 0], out[0, 1], out[0, 2] = 1.0, sp * tt, cp * tt
    out[1, 0], out[1, 1], out[1, 2] = 0.0, cp, -sp
    out[2, 0], out[2, 1], out[2, 2] = 0.0, sp / ct, cp / ct


@njit(cache=True)
def _jacobian_times(eta, theta, out):
    """out = J(eta) theta (``ssa_mpc_smc.kinematic_jacobian``): the position rows theta[:3], the angle rows
    R(delta) theta[3:] (the zero blocks' products kept, so a NaN spreads as in the 6 x 6 product)."""
    R = np.empty((3, 3))
    _euler_rate_matrix(eta[3], eta[4], R)
    for i in range(3):
        out[i] = theta[i] + 0.0 * (theta[3] + theta[4] + theta[5])
        out[i + 3] = 0.0 * (theta[0] + theta[1] + theta[2]) + R[i, 0] * theta[3] + R[i, 1] * theta[4] \
            + R[i, 2] * theta[5]


@njit(cache=True)
def outer_problem(pos_ned_m, q_frd2ned, theta_prev, ts_s, pv_pos_ned_m, pv_yaw_rad, tilt_ref, max_tilt_rad,
                  n_p, big):
    """``MpcSmc.problem`` at the measured state, compiled: (eta0, A, B, ref, y_lo, y_hi) --
    ``ssa_mpc_smc.linearize`` (the same central differences) and the preview's references and the tilt
    bounds in deviations from eta_0."""
    eta0 = np.empty(NX)
    eta0[:3] = pos_ned_m
    eta0[3:] = quat_to_euler(q_frd2ned)
    A = np.eye(NX)
    h = 1e-6
    fp = np.empty(NX)
    fm = np.empty(NX)
    for j in range(3, 6):
        ep = eta0.copy()
        em = eta0.copy()
        ep[j] += h
        em[j] -= h
        _jacobian_times(ep, theta_prev, fp)
        _jacobian_times(em, theta_prev, fm)
        for i in range(NX):
            A[i, j] += ts_s * (fp[i] - fm[i]) / (2.0 * h)
    R = np.empty((3, 3))
    _euler_rate_matrix(eta0[3], eta0[4], R)
    B = np.zeros((NX, NX))
    for i in range(3):
        B[i, i] = ts_s
        for m in range(3):
            B[i + 3, m + 3] = ts_s * R[i, m]
    ref = np.empty((n_p, NX))
    for i in range(n_p):
        for j in range(3):
            ref[i, j] = pv_pos_ned_m[i + 1, j] - eta0[j]
        ref[i, 3] = tilt_ref[0] - eta0[3]
        ref[i, 4] = tilt_ref[1] - eta0[4]
        ref[i, 5] = wrap_pi(pv_yaw_rad[i + 1] - eta0[5])
    y_hi = np.full(NX, big)
    y_lo = np.full(NX, -big)
    for j in range(3, 5):
        y_hi[j] = max_tilt_rad - eta0[j]
        y_lo[j] = -max_tilt_rad - eta0[j]
    return eta0, A, B, ref, y_lo, y_hi


@njit(cache=True)
def predicted_positions(eta0, A, B, theta_prev, du, n_c, n_p):
    """eta_0[:3] + ``ssa_mpc_smc.rollout``'s positions (Np, 3)."""
    th = theta_prev.copy()
    eta = np.zeros(NX)
    nxt = np.empty(NX)
    out = np.empty((n_p, 3))
    for i in range(n_p):
        if i < n_c:
            for j in range(NX):
                th[j] += du[i * NX + j]
        for j in range(NX):
            s = 0.0
            for m in range(NX):
                s += A[j, m] * eta[m]
            t = 0.0
            for m in range(NX):
                t += B[j, m] * th[m]
            nxt[j] = s + t
        eta[:] = nxt
        for j in range(3):
            out[i, j] = eta0[j] + eta[j]
    return out


@njit(cache=True)
def _surface_law(lam, k_sw, phi, integ, limit, e, e_dot, dt_s):
    """``smc.SlidingSurface.law``: (feedback, new integral, s)."""
    integ = integ.copy()
    if math.isfinite(dt_s) and dt_s > 0.0 and np.all(np.isfinite(e)):
        for j in range(3):
            integ[j] = min(max(integ[j] + e[j] * dt_s, -limit), limit)
    s = e_dot + 2.0 * lam * e + lam ** 2 * integ
    fb = -2.0 * lam * e_dot - lam ** 2 * e - k_sw * np.minimum(np.maximum(s / phi, -1.0), 1.0)
    return fb, integ, s


@njit(cache=True)
def cascade_inner(d0, ts_s, dt_s, vel_ref, rate_ref, u_hi, vel_ned_m_s, rates_frd_rad_s, q_frd2ned, euler,
                  yaw_d_rad, lam_v, k_v, phi_v, integ1_v, integ_v, lam_a, k_a, phi_a, integ_a, integral_limit,
                  mass_kg, max_tilt_rad, max_thrust_n, J, max_torque_nm):
    """The inner sliding-mode loop of ``MpcSmc.step`` after the solve, compiled (the readable law:
    ``MpcSmc._inner_reference``, ``smc.thrust_and_tilt``, ``smc.SlidingSurface``).  Returns (thrust_n,
    M (3,), vel_ref', rate_ref', delta_d, e_v, e_att, s_vel, s_att, integ1_v', integ_v', integ_a')."""
    tick = dt_s if (math.isfinite(dt_s) and dt_s > 0.0) else 0.0
    acc_ref = d0[:3] / ts_s
    vel_ref = np.minimum(np.maximum(vel_ref + tick * acc_ref, -u_hi[:3]), u_hi[:3])
    rate_ref = np.minimum(np.maximum(rate_ref + (tick / ts_s) * d0[3:], -u_hi[3:]), u_hi[3:])
    theta_dot_w = d0[3:] / ts_s
    # translation: the velocity surface on the integral of the seed's s (VelocitySurface.feedback)
    e_v = vel_ned_m_s - vel_ref
    integ1_v = integ1_v.copy()
    if math.isfinite(dt_s) and dt_s > 0.0 and np.all(np.isfinite(e_v)):
        for j in range(3):
            integ1_v[j] = min(max(integ1_v[j] + e_v[j] * dt_s, -integral_limit), integral_limit)
    fb, integ_v, s_vel = _surface_law(lam_v, k_v, phi_v, integ_v, integral_limit, integ1_v, e_v, dt_s)
    a_cmd = acc_ref + fb
    R = R_frd2ned(q_frd2ned)
    # smc.thrust_and_tilt
    w = GRAVITY_M_S2 * E3 - a_cmd
    if w[2] < 1e-3:
        w[2] = 1e-3
    horiz = math.hypot(w[0], w[1])
    lim = math.tan(max_tilt_rad) * w[2]
    if horiz > lim:
        w[0] = w[0] * lim / horiz
        w[1] = w[1] * lim / horiz
    b3d = w / np.linalg.norm(w)
    thrust_n = 0.0
    for i in range(3):
        thrust_n += (mass_kg * w[i]) * R[i, 2]
    b1c = np.array([math.cos(yaw_d_rad), math.sin(yaw_d_rad), 0.0])
    b2d = _cross(b3d, b1c)
    b2d = b2d / np.linalg.norm(b2d)
    Rd = np.empty((3, 3))
    Rd[:, 0] = _cross(b2d, b3d)
    Rd[:, 1] = b2d
    Rd[:, 2] = b3d
    eul_d = quat_to_euler(dcm_to_quat(Rd))
    delta_d = np.array([eul_d[0], eul_d[1], yaw_d_rad])
    thrust_n = min(max(thrust_n, 0.0), max_thrust_n)
    # rotation: the attitude surface, rate error against the MPC's omega_d, omega_d_dot feed-forward
    Rm = np.empty((3, 3))
    _euler_rate_matrix(euler[0], euler[1], Rm)
    e_att = np.array([euler[0] - delta_d[0], euler[1] - delta_d[1], wrap_pi(euler[2] - delta_d[2])])
    e_w = rates_frd_rad_s - rate_ref
    fa, integ_a, s_att = _surface_law(lam_a, k_a, phi_a, integ_a, integral_limit, e_att, Rm @ e_w, dt_s)
    w_dot = theta_dot_w + np.linalg.solve(Rm, fa)
    M = J * w_dot + _cross(rates_frd_rad_s, J * rates_frd_rad_s)
    M = np.minimum(np.maximum(M, -max_torque_nm), max_torque_nm)
    return thrust_n, M, vel_ref, rate_ref, delta_d, e_v, e_att, s_vel, s_att, integ1_v, integ_v, integ_a


@njit(cache=True)
def _cross(a, b):
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


@njit(cache=True)
def qp_data(A, B, theta_prev, ref, q, r, u_lo, u_hi, du_lo, du_hi, y_lo, y_hi, n_c):
    """``ssa_mpc_smc.QpSolver.solve``'s OSQP data, compiled: (P_data, A_data, G, l, u) -- the values of
    ``dense_csc(triu(2 H), upper=True)`` and ``dense_csc(constraint_matrix)`` in CSC order, H and G of
    ``quadratic_form`` (Theta of ``prediction_matrices``), the bound vectors."""
    n_p = ref.shape[0]
    ny, nu = n_p * NX, n_c * NX
    y_free = np.zeros(ny)
    eta = np.zeros(NX)
    for i in range(n_p):
        eta = A @ eta + B @ theta_prev
        y_free[i * NX:(i + 1) * NX] = eta
    powers = np.empty((n_p + 1, NX, NX))
    powers[0] = np.eye(NX)
    for k in range(n_p):
        powers[k + 1] = A @ powers[k]
    Theta = np.zeros((ny, nu))
    for i in range(n_p):
        for j in range(min(i + 1, n_c)):
            blk = np.zeros((NX, NX))
            for m in range(j, i + 1):
                blk += powers[i - m] @ B
            Theta[i * NX:(i + 1) * NX, j * NX:(j + 1) * NX] = blk
    Qd = np.empty(ny)
    e0 = np.empty(ny)
    for i in range(n_p):
        for j in range(NX):
            Qd[i * NX + j] = q[j]
            e0[i * NX + j] = y_free[i * NX + j] - ref[i, j]
    QT = np.empty((ny, nu))
    for a in range(ny):
        for b in range(nu):
            QT[a, b] = Qd[a] * Theta[a, b]
    H = Theta.T @ QT
    for i in range(n_c):
        for j in range(NX):
            H[i * NX + j, i * NX + j] += r[j]
    G = 2.0 * (Theta.T @ (Qd * e0))
    P_data = np.empty(nu * (nu + 1) // 2)
    o = 0
    for j in range(nu):
        for a in range(j + 1):
            P_data[o] = 2.0 * H[a, j]
            o += 1
    n_rows = 2 * nu + ny
    A_data = np.empty(n_rows * nu)
    o = 0
    for j in range(nu):
        for a in range(nu):
            A_data[o + a] = 1.0 if a == j else 0.0
        for a in range(nu):   # S: vartheta(k+l) - vartheta(k-1) = sum_{m <= l} Delta(k+m)
            A_data[o + nu + a] = 1.0 if (a % NX == j % NX and a // NX >= j // NX) else 0.0
        for a in range(ny):
            A_data[o + 2 * nu + a] = Theta[a, j]
        o += n_rows
    lo = np.empty(n_rows)
    hi = np.empty(n_rows)
    for i in range(n_c):
        for j in range(NX):
            lo[i * NX + j] = du_lo[j]
            hi[i * NX + j] = du_hi[j]
            lo[nu + i * NX + j] = u_lo[j] - theta_prev[j]
            hi[nu + i * NX + j] = u_hi[j] - theta_prev[j]
    for i in range(n_p):
        for j in range(NX):
            lo[2 * nu + i * NX + j] = y_lo[j] - y_free[i * NX + j]
            hi[2 * nu + i * NX + j] = y_hi[j] - y_free[i * NX + j]
    return P_data, A_data, G, lo, hi


def cost_args(p: Any, check: bool = True) -> tuple:
    """The kernels' cost arguments; checks the structure :func:`horizon_cost_batch` relies on (``check=False``:
    the problem came from :func:`outer_problem`, which builds it so)."""
    A, B = np.asarray(p.A), np.asarray(p.B)
    if check and not (np.array_equal(A[:3, :3], np.eye(3)) and not A[:3, 3:].any() and not A[3:, :3].any()
            and not B[:3, 3:].any() and not B[3:, :3].any()):
        raise ValueError("horizon_cost_batch: the model has not the kinematic block structure it assumes")
    f = np.ascontiguousarray
    return (f(p.A, dtype=np.float64), f(p.B, dtype=np.float64), f(p.theta_prev, dtype=np.float64),
            f(p.ref, dtype=np.float64), f(p.q, dtype=np.float64), f(p.r, dtype=np.float64),
            f(p.u_lo, dtype=np.float64), f(p.u_hi, dtype=np.float64), f(p.y_lo, dtype=np.float64),
            f(p.y_hi, dtype=np.float64), int(p.n_c), float(p.w_pen))


def horizon_cost_compiled(X: np.ndarray, p: Any, check: bool = True) -> np.ndarray:
    out = np.empty(X.shape[0])
    args = cost_args(p, check)
    horizon_cost_batch(np.ascontiguousarray(X, dtype=np.float64), *args, out)
    return out


def solve_compiled(method: str, p: Any, lo: np.ndarray, hi: np.ndarray, x0: np.ndarray | None, population: int,
                   iterations: int, seed: int, check: bool = True) -> tuple[np.ndarray, float, np.ndarray]:
    """``optimize.minimize(method, horizon_cost, lo, hi, population=, iterations=, seed=, x0=)`` compiled,
    default options: (x, f, history)."""
    rng = np.random.default_rng(seed)
    n, d = population, lo.shape[0]
    args = cost_args(p, check)
    has_x0 = x0 is not None
    x0a = np.ascontiguousarray(x0 if has_x0 else np.zeros(d), dtype=np.float64)
    if method == "ssa":
        o = ssa_mod.DEFAULTS
        n_pd, n_sd = ssa_mod.counts(n, o["pd"], o["sd"])
        u, bits, z = ssa_mod.raw_draws(rng, n, d, iterations, n_pd, n_sd)
        return ssa_solve(lo, hi, x0a, has_x0, u, bits, z, n, iterations, n_pd, n_sd, o["st"], o["epsilon"], args)
    if method == "pso":
        o = pso_mod.DEFAULTS
        dr = pso_mod.draws(rng, n, d, iterations)
        return pso_kernel(lo, hi, x0a, has_x0, dr["u0"], dr["r1"], dr["r2"], o["w"], o["c1"], o["c2"],
                          o["vmax_fraction"], args)
    if method == "ga":
        o = ga_mod.DEFAULTS
        dr = ga_mod.draws(rng, n, d, iterations)
        return ga_kernel(lo, hi, x0a, has_x0, dr["u0"], dr["tour"], dr["cx"], dr["w"], dr["mut"], dr["noise"],
                         o["pc"], o["pm"], o["mutation_scale"], args)
    raise ValueError(f"solve_compiled: unknown method {method!r}")
