"""Compiled (numba) kernels of the "gp" fuser: one call fuses every node of a category.

The batched numpy formulation of the same policy spent most of its time in numpy's per-call
overhead (problems of ~21 x 21, dozens of small array operations per Newton step). Here every
node is handled on its own, in one compiled loop: working values (L residuals or S normalized
values), the inverse-variance merge of coincident times, the closed-form quiet test, the cached
or Newton-refined hyperparameters and the posterior. Each (node, coordinate) entry only sees its
own real samples, so there is no padding. The policy and the numerics are those documented in
`fusion.GPFuser`; the kernels are deterministic (no parallel reductions, no fastmath).

Compiled on first use and cached on disk (`cache=True`): the first process after an installation
(or a change of this file) compiles them, ~15 s of one core; later processes load the machine
code in ~0.2 s (see `layer.warm_up_kernels`). Sample times on the receiver's query grid take their
kernel values from a table over the time lags (`_grid_lags`).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# The model's constants, shared with fusion.py, which takes them from here (numba freezes module
# globals at compile time, so the kernels read the scalar and array forms below).
LENGTH_BOUNDS_S = (0.05, 20.0)  # kernel length scale l
SF2_BOUNDS = (1e-6, 1e4)  # kernel signal variance, in the working units (m^2 for L, normalized for S)
NOISE_FLOOR = 1e-8  # smallest observation variance used by the GP, in the working units
STD_FLOOR_M = 1e-3  # Category S normalization: smallest std used to scale a coordinate
HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)
MIN_VAR_RATIO = 1e-9  # floor of posterior / prior variance, keeps every output variance > 0
GRID_LENGTHS_S = (0.08, 0.17, 0.35, 0.7, 1.4, 2.8, 5.6, 12.0)  # the cold-start LML grid: lengths
GRID_SF2_FACTORS = (0.01, 0.1, 1.0, 10.0, 100.0, 1000.0)  # ... and sf2 as factors of the mean y^2
LOG_L_LO, LOG_L_HI = math.log(LENGTH_BOUNDS_S[0]), math.log(LENGTH_BOUNDS_S[1])
LOG_SF2_LO, LOG_SF2_HI = math.log(SF2_BOUNDS[0]), math.log(SF2_BOUNDS[1])
SF2_LO, SF2_HI = SF2_BOUNDS
GAIN_TOL = 1e-6
SWITCH_MARGIN = 1e-3
QUIET_FIRST_ORDER_TOL = 1e-2
BOUND_TOL = 1e-6
QUIET_TEST_LOG_L = np.log(np.array([0.08, 0.5, 20.0]))
PRIOR_LOG_L = np.log(np.array([0.7, 0.17, 5.6]))
GRID_LOG_L = np.log(np.array(GRID_LENGTHS_S))
GRID_LOG_SF2_FACTORS = np.log(np.array(GRID_SF2_FACTORS))
MAX_STEP = 2.0  # Newton step cap in log-parameters

QUIET, WARM, COLD = 0, 1, 2  # entry kinds counted per cycle
LAG_CAP = 512  # longest lag table (in query steps) of `_grid_lags`
# Times within this of the query grid count as on it (the wire format's step and stamps leave
# shares ~3e-8 s off the receiver's grid): a kernel value that matters (|dt| <= 3 l) moves by at
# most 6e-6 s / l relative (1e-4 at the shortest length scale), i.e. sub-micrometre forecasts.
GRID_TOL_S = 1e-6

_JIT = {"cache": True, "nogil": True}


def kernel_array(arr: np.ndarray, dtype: type = np.float64) -> np.ndarray:
    """arr as a writable C-contiguous array of dtype (a copy only where needed): numba compiles one
    specialization per dtype, layout and read-only flag, so every kernel input is normalized."""
    if arr.dtype == dtype and arr.flags.c_contiguous and arr.flags.writeable:
        return arr
    return np.array(arr, dtype=dtype, order="C")


@njit(**_JIT)
def cycle_inputs_ok(tq, ego_mean, ego_var, shared_mask):
    """Query times finite and strictly increasing, ego mean finite, ego variance finite and > 0,
    and every Category S node with a real sample (the value checks of `fusion._check_cycle_inputs`)."""
    for h in range(tq.size):
        if not math.isfinite(tq[h]) or (h and not tq[h] > tq[h - 1]):
            return False
    for i in range(ego_mean.shape[0]):
        for h in range(ego_mean.shape[1]):
            for c in range(2):
                if not math.isfinite(ego_mean[i, h, c]) or not (0.0 < ego_var[i, h, c] < math.inf):
                    return False
    for i in range(shared_mask.shape[0]):
        found = False
        for j in range(shared_mask.shape[1]):
            if shared_mask[i, j]:
                found = True
                break
        if not found:
            return False
    return True


# --------------------------------------------------------------------------------------------
# Inputs of one node: working values and the merge
# --------------------------------------------------------------------------------------------


@njit(**_JIT)
def _working_values(tq, times, mean, var, mask, ego_mean, node, is_local, t_out, y_out, v_out, mu_std):
    """Real samples of `node` in their original order -> count; y_out / v_out (2, M) hold the
    working values and floored noise: L residuals pooled - ego (ego interpolated linearly on tq,
    clamped), S values normalized per coordinate (mu_std (2, 2) receives [coordinate, (mu, std)])."""
    m_all = times.shape[1]
    h = tq.size
    n = 0
    for j in range(m_all):
        if mask[node, j]:
            t_out[n] = times[node, j]
            for c in range(2):
                y_out[c, n] = mean[node, j, c]
                v_out[c, n] = var[node, j, c]
            n += 1
    if is_local:
        for i in range(n):
            t = t_out[i]
            if h == 1:
                for c in range(2):
                    y_out[c, i] -= ego_mean[node, 0, c]
            else:
                hi = np.searchsorted(tq, t, side="right")
                hi = min(max(hi, 1), h - 1)
                t0 = tq[hi - 1]
                w = min(max((t - t0) / (tq[hi] - t0), 0.0), 1.0)
                for c in range(2):
                    y_out[c, i] -= ego_mean[node, hi - 1, c] * (1.0 - w) + ego_mean[node, hi, c] * w
            for c in range(2):
                v_out[c, i] = max(v_out[c, i], NOISE_FLOOR)
    else:
        count = max(n, 1)
        for c in range(2):
            s = 0.0
            for i in range(n):
                s += y_out[c, i]
            mu = s / count
            ss = 0.0
            for i in range(n):
                d = y_out[c, i] - mu
                y_out[c, i] = d
                ss += d * d
            std = max(math.sqrt(ss / count), STD_FLOOR_M)
            inv = 1.0 / std
            for i in range(n):
                y_out[c, i] *= inv
                v_out[c, i] = max(v_out[c, i] * (inv * inv), NOISE_FLOOR)
            mu_std[c, 0], mu_std[c, 1] = mu, std
    return n


@njit(**_JIT)
def _stable_order(keys, n, descending):
    """Stable argsort of keys[:n] by insertion (pools are a few sorted runs; np.argsort would
    compile numba's generic sort, seconds of compile time per caller)."""
    order = np.empty(n, dtype=np.int64)
    for i in range(n):
        j = i
        key = keys[i]
        while j > 0 and ((keys[order[j - 1]] < key) if descending else (keys[order[j - 1]] > key)):
            order[j] = order[j - 1]
            j -= 1
        order[j] = i
    return order


@njit(**_JIT)
def _merge(t_raw, y_raw, v_raw, n_raw, tol_s, t_m, y_m, v_m):
    """Inverse-variance merge of samples less than tol_s apart (runs cut into windows of tol_s,
    as `fusion._merge_close`): t_m (2, m) per-coordinate times (the common time of a group of
    coincident samples, else its precision-weighted centroid), y_m / v_m (2, m) merged values
    and variances -> m."""
    if n_raw == 0:
        return 0
    order = _stable_order(t_raw, n_raw, False)
    m = -1
    run_start = 0.0
    prev_t = 0.0
    prev_window = 0.0
    first_t = 0.0
    sw = np.zeros(2)
    swy = np.zeros(2)
    swt = np.zeros(2)
    coincident = True
    for r in range(n_raw + 1):
        if r < n_raw:
            i = order[r]
            t = t_raw[i]
            new = r == 0 or t - prev_t > tol_s
            if new:
                run_start = t
            window = math.floor((t - run_start) / tol_s)
            if not new and window != prev_window:
                new = True
        else:
            new = True  # flush the last group
        if new and m >= 0:
            for c in range(2):
                inv = 1.0 / sw[c]
                y_m[c, m] = swy[c] * inv
                v_m[c, m] = inv
                t_m[c, m] = first_t if coincident else swt[c] * inv
        if r == n_raw:
            break
        if new:
            m += 1
            first_t = t
            coincident = True
            for c in range(2):
                sw[c] = 0.0
                swy[c] = 0.0
                swt[c] = 0.0
        elif t != first_t:
            coincident = False
        for c in range(2):
            w = 1.0 / v_raw[c, i]
            sw[c] += w
            swy[c] += w * y_raw[c, i]
            swt[c] += w * t
        prev_t = t
        prev_window = window
    return m + 1


# --------------------------------------------------------------------------------------------
# GP core of one entry (n real samples)
# --------------------------------------------------------------------------------------------


@njit(**_JIT)
def _grid_lags(t, n, tq, lag):
    """Whether the n times t and the query times tq lie on one uniform grid (tq[0] + g dt, integer
    g, within GRID_TOL_S): then lag[:n] = g and -> (dt, number of lags to tabulate), else (0, 0).
    Shares from peers on the receiver's tick grid (lockstep) land there: every kernel value is then
    a function of the integer lag, one exp per lag instead of one per pair of times."""
    h = tq.size
    if h < 2:
        return 0.0, 0
    dt = (tq[h - 1] - tq[0]) / (h - 1)
    if not dt > 0.0:
        return 0.0, 0
    for q in range(h):
        if abs(tq[q] - (tq[0] + q * dt)) > GRID_TOL_S:
            return 0.0, 0
    lo, hi = 0, h - 1
    for i in range(n):
        g = round((t[i] - tq[0]) / dt)
        if abs(t[i] - (tq[0] + g * dt)) > GRID_TOL_S or abs(g) > LAG_CAP:
            return 0.0, 0
        lag[i] = int(g)
        lo, hi = min(lo, lag[i]), max(hi, lag[i])
    if hi - lo + 1 > LAG_CAP:
        return 0.0, 0
    return dt, hi - lo + 1


@njit(**_JIT)
def _cholesky(c, n):
    """In-place lower Cholesky factor of c[:n, :n] (lower triangle read); False if not PD."""
    for i in range(n):
        for j in range(i + 1):
            s = c[i, j]
            for k in range(j):
                s -= c[i, k] * c[j, k]
            if i == j:
                if not s > 0.0:
                    return False
                c[i, i] = math.sqrt(s)
            else:
                c[i, j] = s / c[j, j]
    return True


@njit(**_JIT)
def _evaluate(t, y, noise, n, log_l, log_sf2, level, mats, vec, deriv, chol, alpha, lag, delta, n_lag, tab):
    """LML of one entry at (log l, log sf2); with level >= 2 also its gradient and Hessian in
    (log l, log sf2) into deriv = [g_l, g_sf2, H_ll, H_lsf2, H_sf2sf2] (formulas of `fusion._evaluate`). The Cholesky factor L of
    C = K + diag(noise) goes to chol, alpha = C^-1 y to alpha; mats (6, m, m) and vec (6, m) are
    scratch. A last-resort jitter of 1e-9 sf2 on the diagonal as in the numpy path. Times on a
    grid (delta > 0, see `_grid_lags`) take their kernel values from a table over the lags.

    A leaf (it calls nothing compiled but `_cholesky`): numba re-optimizes a callee's code inside
    every caller, so the heavy code is kept out of deep call chains to bound the compile time."""
    kern, scl, z = mats[0], mats[1], vec[4]

    inv_l2 = math.exp(-2.0 * log_l)
    if delta > 0.0:
        for q in range(n_lag):
            dd = q * delta
            tab[0, q] = dd * dd * inv_l2
            tab[1, q] = math.exp(tab[0, q] * -0.5 + log_sf2)
    for i in range(n):
        for j in range(i + 1):
            if delta > 0.0:
                q = abs(lag[i] - lag[j])
                s, k = tab[0, q], tab[1, q]
            else:
                d = t[i] - t[j]
                s = d * d * inv_l2
                k = math.exp(s * -0.5 + log_sf2)
            kern[i, j] = k
            kern[j, i] = k
            scl[i, j] = s
            scl[j, i] = s
    for attempt in range(2):
        for i in range(n):
            for j in range(i):
                chol[i, j] = kern[i, j]
            chol[i, i] = kern[i, i] + noise[i] + (1e-9 * kern[i, i] if attempt else 0.0)
        if _cholesky(chol, n):
            break
    logdet = 0.0
    zz = 0.0
    for i in range(n):
        s = y[i]
        for k in range(i):
            s -= chol[i, k] * z[k]
        z[i] = s / chol[i, i]
        zz += z[i] * z[i]
        logdet += math.log(chol[i, i])
    for i in range(n - 1, -1, -1):
        s = z[i]
        for k in range(i + 1, n):
            s -= chol[k, i] * alpha[k]
        alpha[i] = s / chol[i, i]
    logdet *= 2.0
    lml = -0.5 * zz - 0.5 * logdet - HALF_LOG_2PI * n
    if level < 2:
        for i in range(5):
            deriv[i] = 0.0
        return lml
    linv, cinv, ks, pu = mats[2], mats[3], mats[4], mats[5]

    # L^-1 by rows, then C^-1 = L^-T L^-1 (lower triangle accumulated, then mirrored)
    for i in range(n):
        for j in range(n):
            linv[i, j] = 0.0
        linv[i, i] = 1.0
        for k in range(i):
            lik = chol[i, k]
            for j in range(k + 1):
                linv[i, j] -= lik * linv[k, j]
        d = 1.0 / chol[i, i]
        for j in range(i + 1):
            linv[i, j] *= d
    for i in range(n):
        for j in range(n):
            cinv[i, j] = 0.0
    for k in range(n):
        for i in range(k + 1):
            a = linv[k, i]
            for j in range(i + 1):
                cinv[i, j] += a * linv[k, j]
    for i in range(n):
        for j in range(i):
            cinv[j, i] = cinv[i, j]
    # ks = K S; v0 = K a, v1 = K S a, v2 = K S^2 a
    v0, v1, w0, w1 = vec[0], vec[1], vec[2], vec[3]
    quad0 = quad1 = quad2 = 0.0
    tr0 = tr1 = 0.0
    for i in range(n):
        s0 = s1 = s2 = 0.0
        for j in range(n):
            k = kern[i, j]
            kss = k * scl[i, j]
            ks[i, j] = kss
            aj = alpha[j]
            s0 += k * aj
            s1 += kss * aj
            s2 += kss * scl[i, j] * aj
            tr0 += cinv[i, j] * kss
            tr1 += cinv[i, j] * kss * scl[i, j]
        v0[i], v1[i] = s0, s1
        quad0 += s0 * alpha[i]
        quad1 += s1 * alpha[i]
        quad2 += s2 * alpha[i]
    tr_w = float(n)
    tr_cs = 0.0
    tr_cscs = 0.0
    for i in range(n):
        tr_cs += cinv[i, i] * noise[i]
        for j in range(n):
            cij = cinv[i, j]
            tr_cscs += cij * cij * noise[i] * noise[j]
    tr_w -= tr_cs
    # pu = C^-1 K S
    for i in range(n):
        for j in range(n):
            pu[i, j] = 0.0
        for k in range(n):
            a = cinv[i, k]
            for j in range(n):
                pu[i, j] += a * ks[k, j]
    tr_uu = 0.0
    tr_cspu = 0.0
    for i in range(n):
        for j in range(n):
            tr_uu += pu[i, j] * pu[j, i]
            tr_cspu += cinv[i, j] * noise[j] * pu[j, i]
    tr_ww = n - 2.0 * tr_cs + tr_cscs
    tr_wu = tr0 - tr_cspu
    # a^T C_i C^-1 C_j a = (L^-1 v_i) . (L^-1 v_j)
    for i in range(n):
        s0 = v0[i]
        s1 = v1[i]
        for k in range(i):
            s0 -= chol[i, k] * w0[k]
            s1 -= chol[i, k] * w1[k]
        w0[i] = s0 / chol[i, i]
        w1[i] = s1 / chol[i, i]
    vcv00 = vcv01 = vcv11 = 0.0
    for i in range(n):
        vcv00 += w0[i] * w0[i]
        vcv01 += w0[i] * w1[i]
        vcv11 += w1[i] * w1[i]
    deriv[0] = 0.5 * (quad1 - tr0)
    deriv[1] = 0.5 * (quad0 - tr_w)
    deriv[2] = -vcv11 + 0.5 * (quad2 - 2.0 * quad1 + tr_uu - (tr1 - 2.0 * tr0))
    deriv[3] = -vcv01 + 0.5 * (quad1 + tr_wu - tr0)
    deriv[4] = -vcv00 + 0.5 * (quad0 + tr_ww - tr_w)
    return lml


@njit(**_JIT)
def _newton_step(th0, th1, deriv):
    """Projected, regularized Newton ascent step (fusion._newton_direction) at (th0, th1) with
    deriv of `_evaluate`: coordinates at a bound whose gradient points outwards are frozen, the
    2 x 2 Hessian of the rest is shifted to be negative definite (Levenberg style), the step
    length is capped at MAX_STEP -> (step_l, step_sf2)."""
    eps = 1e-12
    f0 = (th0 <= LOG_L_LO + eps and deriv[0] < 0.0) or (th0 >= LOG_L_HI - eps and deriv[0] > 0.0)
    f1 = (th1 <= LOG_SF2_LO + eps and deriv[1] < 0.0) or (th1 >= LOG_SF2_HI - eps and deriv[1] > 0.0)
    g0 = 0.0 if f0 else deriv[0]
    g1 = 0.0 if f1 else deriv[1]
    h00, h11 = deriv[2], deriv[4]
    a = -abs(h11) - 1e-300 if f0 else h00
    c = -abs(h00) - 1e-300 if f1 else h11
    b = deriv[3] if not f0 and not f1 else 0.0
    lam_max = 0.5 * (a + c) + math.sqrt(0.25 * (a - c) ** 2 + b * b)
    margin = 1e-3 * (abs(a) + abs(c)) + 1e-12
    shift = max(lam_max + margin, 0.0)
    a -= shift
    c -= shift
    det = a * c - b * b
    s0 = -(c * g0 - b * g1) / det
    s1 = -(a * g1 - b * g0) / det
    norm = math.sqrt(s0 * s0 + s1 * s1)
    factor = min(1.0, MAX_STEP / max(norm, 1e-300))
    return s0 * factor, s1 * factor


@njit(**_JIT)
def _log_second_moment(y, n):
    """log of the mean of y^2 over the first n entries, clamped to SF2_BOUNDS (the zero-mean prior's
    natural sf2 scale, as `fusion._second_moment`)."""
    second = 0.0
    for i in range(n):
        second += y[i] * y[i]
    return math.log(min(max(second / max(n, 1), SF2_LO), SF2_HI))


@njit(**_JIT)
def _grid_starts(t, y, noise, n, k, mats, vec, starts, lag, delta, n_lag, tab):
    """K starting points from the coarse LML grid (as `fusion._grid_starts_batch`): per length the
    best sf2 of the grid, local maxima of that profile over l first (best first), then the best
    remaining lengths."""
    nl, ns = GRID_LOG_L.size, GRID_LOG_SF2_FACTORS.size
    log_second = _log_second_moment(y, n)
    log_sf2 = np.empty(ns)
    for j in range(ns):
        log_sf2[j] = min(max(log_second + GRID_LOG_SF2_FACTORS[j], LOG_SF2_LO), LOG_SF2_HI)
    profile = np.empty(nl)
    best_s = np.zeros(nl, dtype=np.int64)
    kern, chol = mats[0], mats[2]
    z = vec[4]
    for a in range(nl):
        inv_l2 = math.exp(-2.0 * GRID_LOG_L[a])
        if delta > 0.0:
            for q in range(n_lag):
                dd = q * delta
                tab[0, q] = math.exp(-0.5 * (dd * dd) * inv_l2)
        for i in range(n):
            for j in range(i + 1):
                if delta > 0.0:
                    kern[i, j] = tab[0, abs(lag[i] - lag[j])]
                else:
                    d = t[i] - t[j]
                    kern[i, j] = math.exp(-0.5 * (d * d) * inv_l2)
        best = -np.inf
        for s in range(ns):
            sf2 = math.exp(log_sf2[s])
            for i in range(n):
                for j in range(i):
                    chol[i, j] = sf2 * kern[i, j]
                chol[i, i] = sf2 * kern[i, i] + noise[i]
            value = -np.inf
            if _cholesky(chol, n):
                logdet = 0.0
                zz = 0.0
                for i in range(n):
                    acc = y[i]
                    for q in range(i):
                        acc -= chol[i, q] * z[q]
                    z[i] = acc / chol[i, i]
                    zz += z[i] * z[i]
                    logdet += math.log(chol[i, i])
                value = -0.5 * zz - logdet
            if value > best or s == 0:
                best = value
                best_s[a] = s
        profile[a] = best
    # rank: peaks before the rest, higher profile first, ties in length order (a stable lexsort)
    peak = np.empty(nl, dtype=np.bool_)
    for a in range(nl):
        left = profile[a - 1] if a > 0 else -np.inf
        right = profile[a + 1] if a < nl - 1 else -np.inf
        peak[a] = profile[a] >= left and profile[a] >= right
    used = np.zeros(nl, dtype=np.bool_)
    for r in range(min(k, nl)):
        pick = -1
        for a in range(nl):
            if used[a]:
                continue
            if pick < 0 or (peak[a] and not peak[pick]) or (peak[a] == peak[pick] and profile[a] > profile[pick]):
                pick = a
        used[pick] = True
        starts[r, 0] = GRID_LOG_L[pick]
        starts[r, 1] = log_sf2[best_s[pick]]


@njit(**_JIT)
def _quiet_lml(y, noise, n):
    """LML at sf2 -> 0 (pure noise) and sum of 1 / noise."""
    lml0 = 0.0
    inv_sum = 0.0
    for i in range(n):
        inv = 1.0 / noise[i]
        lml0 += -0.5 * y[i] * y[i] * inv - 0.5 * math.log(noise[i])
        inv_sum += inv
    return lml0 - HALF_LOG_2PI * n, inv_sum


@njit(**_JIT)
def _quiet_test(t, y, noise, n, y2, noise2, pair, out, lag, delta, n_lag, tab):
    """Whether d LML / d sf2 at sf2 -> 0, (u^T R(l) u - sum(1 / noise)) / 2 with u = y / noise,
    is > 0 at any test length, and the (log) length where it is largest: out[0] = signal,
    out[1] = log l. With pair, also for (y2, noise2) on the same times into out[2], out[3]
    (one kernel value per pair of times serves both)."""
    n_e = 2 if pair else 1
    u = np.empty((2, n))
    inv_sum = np.zeros(2)
    for i in range(n):
        u[0, i] = y[i] / noise[i]
        inv_sum[0] += 1.0 / noise[i]
        if pair:
            u[1, i] = y2[i] / noise2[i]
            inv_sum[1] += 1.0 / noise2[i]
    best = np.full(2, -np.inf)
    best_l = np.full(2, QUIET_TEST_LOG_L[0])
    for a in range(QUIET_TEST_LOG_L.size):
        coef = -0.5 * math.exp(-2.0 * QUIET_TEST_LOG_L[a])
        if delta > 0.0:
            for q in range(n_lag):
                dd = q * delta
                tab[0, q] = math.exp(dd * dd * coef)
        q0 = 0.0
        q1 = 0.0
        for i in range(n):
            r0 = 0.0
            r1 = 0.0
            for j in range(i):
                if delta > 0.0:
                    r = tab[0, abs(lag[i] - lag[j])]
                else:
                    d = t[i] - t[j]
                    r = math.exp(d * d * coef)
                r0 += r * u[0, j]
                if pair:
                    r1 += r * u[1, j]
            q0 += u[0, i] * (u[0, i] + 2.0 * r0)
            if pair:
                q1 += u[1, i] * (u[1, i] + 2.0 * r1)
        for e in range(n_e):
            slope = (q0 if e == 0 else q1) - inv_sum[e]
            if slope > best[e]:
                best[e] = slope
                best_l[e] = QUIET_TEST_LOG_L[a]
    for e in range(n_e):
        out[2 * e] = 1.0 if best[e] > 0.0 else 0.0
        out[2 * e + 1] = best_l[e]


@njit(**_JIT)
def _posterior(t, n, log_l, log_sf2, chol, alpha, tq, kq, mean_out, var_out, col, lag, delta, n_lag, tab):
    """Posterior mean and variance of the latent f at tq into mean_out / var_out[:, col], from the
    factor of `_evaluate`; kq (m, H) scratch. L^-1 K* is solved for all query times at once (the
    inner loops run over the H query times)."""
    h_n = tq.size
    inv_l2 = math.exp(-2.0 * log_l)
    sf2 = math.exp(log_sf2)
    if delta > 0.0:
        for q in range(n_lag):
            dd = q * delta
            tab[0, q] = math.exp(dd * dd * inv_l2 * -0.5 + log_sf2)
    for h in range(h_n):
        mean_out[h, col] = 0.0
        var_out[h, col] = 0.0
    for i in range(n):
        for h in range(h_n):
            if delta > 0.0:
                kq[i, h] = tab[0, abs(h - lag[i])]
            else:
                d = tq[h] - t[i]
                kq[i, h] = math.exp(d * d * inv_l2 * -0.5 + log_sf2)
            mean_out[h, col] += kq[i, h] * alpha[i]
        for k in range(i):
            lik = chol[i, k]
            for h in range(h_n):
                kq[i, h] -= lik * kq[k, h]
        inv = 1.0 / chol[i, i]
        for h in range(h_n):
            kq[i, h] *= inv
            var_out[h, col] += kq[i, h] * kq[i, h]
    for h in range(h_n):
        var_out[h, col] = max(sf2 - var_out[h, col], MIN_VAR_RATIO * sf2)


@njit(**_JIT)
def _quiet_posterior(t, n, log_l, tq, y, noise, col, y2, noise2, col2, pair, mean_out, var_out, lag, delta, n_lag, tab):
    """Posterior at sf2 = its lower bound, to first order in sf2, into mean_out / var_out[:, col]
    (with pair, also for (y2, noise2) on the same times and length into [:, col2])."""
    sf2 = SF2_LO
    coef = -0.5 * math.exp(-2.0 * log_l)
    if delta > 0.0:
        for q in range(n_lag):
            dd = q * delta
            tab[0, q] = math.exp(dd * dd * coef)
    n_e = 2 if pair else 1
    u = np.empty((2, n))
    inv = np.empty((2, n))
    for i in range(n):
        inv[0, i] = 1.0 / noise[i]
        u[0, i] = y[i] * inv[0, i]
        if pair:
            inv[1, i] = 1.0 / noise2[i]
            u[1, i] = y2[i] * inv[1, i]
    for h in range(tq.size):
        m0 = m1 = q0 = q1 = 0.0
        for i in range(n):
            if delta > 0.0:
                rq = tab[0, abs(h - lag[i])]
            else:
                d = tq[h] - t[i]
                rq = math.exp(d * d * coef)
            m0 += rq * u[0, i]
            q0 += rq * rq * inv[0, i]
            if pair:
                m1 += rq * u[1, i]
                q1 += rq * rq * inv[1, i]
        for e in range(n_e):
            c = col if e == 0 else col2
            mean_out[h, c] = sf2 * (m0 if e == 0 else m1)
            var_out[h, c] = max(sf2 - sf2 * sf2 * (q0 if e == 0 else q1), MIN_VAR_RATIO * sf2)


@njit(**_JIT)
def _copy_factor(facs, alps, src, dst, n):
    """facs[dst] = facs[src], alps[dst] = alps[src] over the first n rows / entries."""
    for i in range(n):
        for j in range(i + 1):
            facs[dst, i, j] = facs[src, i, j]
        alps[dst, i] = alps[src, i]


# `_optimize_entry`: how an entry is treated, and the slots of its factor buffers (facs, alps)
HELD, REFIT, FROM_GRID = 0, 1, 2
BEST, TRIAL, PROBE, RUNS = 0, 1, 2, 3  # the result, a trial point, the probed mode, one per cold run


@njit(**_JIT)
def _optimize_entry(
    t,
    y,
    noise,
    n,
    starts,
    mode,
    probe_slot,
    max_iter,
    warm_cap,
    extend_step,
    step_tol,
    final_tol,
    mats,
    vec,
    small,
    facs,
    alps,
    theta,
    modes,
    lag,
    delta,
    n_lag,
    tab,
):
    """Hyperparameters of one entry (fusion `_optimize_batch` and `_maximize_newton`), as a
    sequence of projected Newton runs on the LML: HELD: the cached optimum starts[0] as it is (one
    evaluation). REFIT (warm): a run from starts[0] (at most warm_cap steps, more while a step
    exceeds extend_step, up to max_iter) and, on probe cycles (probe_slot >= 0), the cached
    alternative in slot 1 + probe_slot % (K - 1) probed by value and, if it beats the optimum by
    SWITCH_MARGIN, run too (it becomes the optimum if it ends higher). FROM_GRID (cold): a run from
    each start, the K ends kept best first (a run that ended in the best mode keeps its start as the
    alternative). A run stops on a step below step_tol, a promised gain below GAIN_TOL, right after
    a step below final_tol, or at its cap; a failed step is shortened 4-fold.
    theta (2,), modes (K, 2) and the factor at theta (facs[BEST], alps[BEST]; facs (RUNS + K, m, m),
    alps (RUNS + K, m) are the buffers) receive the result -> its LML. small (5 + 3 K,) scratch.
    One `_evaluate` call site and no array temporaries: numba compiles every call site and array
    expression into the caller, which made this function alone take seconds to compile."""
    k = starts.shape[0]
    deriv = small[:5]
    lmls = small[5 : 5 + k]
    ends = small[5 + k : 5 + 3 * k]  # (l, sf2) pairs in rank order
    slot = 1 + max(probe_slot, 0) % max(k - 1, 1)
    probing = mode == REFIT and k > 1 and probe_slot >= 0
    best_lml = -np.inf
    best_run = 0
    run = 0
    while True:
        # this run: start row, iteration caps, extension, first evaluation level, factor slot
        row, cap, hard, extend, first_level, out = 0, max_iter, max_iter, extend_step, 2, BEST
        if mode == HELD:
            cap, hard, first_level = 0, 0, 0
        elif mode == REFIT:
            if run == 0:
                cap = warm_cap
            else:
                row, out = slot, PROBE
                if run == 1:  # the value probe of the cached alternative
                    cap, hard, first_level = 0, 0, 0
                else:
                    hard, extend = 0, np.inf
        else:
            row, out = run, RUNS + run
        if first_level >= 2:
            trial0 = min(max(starts[row, 0], LOG_L_LO), LOG_L_HI)
            trial1 = min(max(starts[row, 1], LOG_SF2_LO), LOG_SF2_HI)
        else:
            trial0, trial1 = starts[row, 0], starts[row, 1]
        # -- one Newton run; iteration -1 evaluates the start
        th0, th1 = trial0, trial1
        g0 = g1 = h00 = h01 = h11 = 0.0
        n_iter = max(cap, hard)
        lml = -np.inf
        scale = 1.0
        last_size = 0.0
        last = False
        iteration = -1
        while True:
            level = first_level
            if iteration >= 0:
                if not (cap > iteration or (last_size > extend and iteration < hard)):
                    break
                deriv[0], deriv[1], deriv[2], deriv[3], deriv[4] = g0, g1, h00, h01, h11
                s0, s1 = _newton_step(th0, th1, deriv)
                size = max(abs(s0), abs(s1))
                gain = g0 * s0 + g1 * s1
                if size < step_tol or gain < GAIN_TOL or scale < 1e-4:
                    break
                last_size = size
                at_cap = iteration >= cap - 1 and (size <= extend or iteration >= hard - 1)
                last = (size < final_tol and scale == 1.0) or at_cap
                trial0 = min(max(th0 + s0 * scale, LOG_L_LO), LOG_L_HI)
                trial1 = min(max(th1 + s1 * scale, LOG_SF2_LO), LOG_SF2_HI)
                level = 0 if last else 2
            at_start = iteration < 0
            dst = out if at_start else TRIAL  # the start is accepted as it is
            lml_t = _evaluate(t, y, noise, n, trial0, trial1, level, mats, vec, deriv, facs[dst], alps[dst], lag, delta, n_lag, tab)
            if at_start or lml_t >= lml - 1e-12 * (1.0 + abs(lml)):
                th0, th1 = trial0, trial1
                lml = lml_t
                g0, g1, h00, h01, h11 = deriv[0], deriv[1], deriv[2], deriv[3], deriv[4]
                if not at_start:
                    _copy_factor(facs, alps, TRIAL, out, n)
                scale = 1.0
                if last:
                    break
            else:
                scale *= 0.25
            iteration += 1
            if iteration >= n_iter:
                break
        # -- what the run means for the entry
        if mode == HELD:
            theta[0], theta[1] = th0, th1
            return lml
        if mode == REFIT:
            if run == 0:
                for j in range(k):
                    modes[j, 0], modes[j, 1] = starts[j, 0], starts[j, 1]
                modes[0, 0], modes[0, 1] = th0, th1
                theta[0], theta[1] = th0, th1
                best_lml = lml
                if not probing:
                    return best_lml
            elif run == 1:
                if not lml > best_lml + SWITCH_MARGIN:
                    return best_lml
            else:
                modes[slot, 0], modes[slot, 1] = th0, th1
                if lml > best_lml:
                    modes[slot, 0], modes[slot, 1] = modes[0, 0], modes[0, 1]
                    modes[0, 0], modes[0, 1] = th0, th1
                    theta[0], theta[1] = th0, th1
                    best_lml = lml
                    _copy_factor(facs, alps, PROBE, BEST, n)
                return best_lml
        else:
            lmls[run] = lml
            modes[run, 0], modes[run, 1] = th0, th1  # ends in run order, sorted below
            if lml > best_lml or run == 0:
                best_lml, best_run = lml, run
            if run == k - 1:
                break
        run += 1
    # cold: ends best first (stable), a run that ended in the best mode keeps its start
    order = _stable_order(lmls, k, True)
    b0, b1 = modes[best_run, 0], modes[best_run, 1]
    for r in range(k):
        j = order[r]
        e0, e1 = modes[j, 0], modes[j, 1]
        if r > 0 and max(abs(e0 - b0), abs(e1 - b1)) < 0.1:
            e0, e1 = starts[j, 0], starts[j, 1]
        ends[2 * r], ends[2 * r + 1] = e0, e1
    for r in range(k):
        modes[r, 0], modes[r, 1] = ends[2 * r], ends[2 * r + 1]
    theta[0], theta[1] = b0, b1
    _copy_factor(facs, alps, RUNS + best_run, BEST, n)
    return best_lml


# --------------------------------------------------------------------------------------------
# One category of one cycle
# --------------------------------------------------------------------------------------------


@njit(**_JIT)
def fuse_category(
    tq,
    times,
    mean,
    var,
    mask,
    ego_mean,
    ego_var,
    is_local,
    modes,
    known,
    hold_cycle,
    probe_slot,
    new_from_grid,
    max_iter,
    warm_cap,
    extend_step,
    step_tol,
    final_tol,
    merge_tol_s,
    mean_out,
    var_out,
    theta_out,
    counts,
):
    """Fuse the N nodes of one category with the "gp" policy of `fusion.GPFuser` (the pooled arrays
    of `fusion.PooledSamples`; ego (N, H, 2) for L nodes, ignored for S). modes (N, 2, K, 2): the
    cached modes per node and coordinate, best first (rows of unknown nodes, known (N,) False, are
    ignored), updated in place; mean_out / var_out (N, H, 2) receive the fused forecast (L: ego +
    correction, ego_var * posterior / prior variance; S: de-normalized), theta_out (N, 2, 2) the
    chosen (log l, log sf2) per coordinate, counts (3,) the QUIET / WARM / COLD entries."""
    n_nodes, m_all = times.shape
    h = tq.size
    m = max(m_all, 1)
    k = modes.shape[2]
    t_raw = np.empty(m)
    y_raw = np.empty((2, m))
    v_raw = np.empty((2, m))
    t_m = np.empty((2, m))
    y_m = np.empty((2, m))
    v_m = np.empty((2, m))
    mu_std = np.empty((2, 2))
    mats = np.empty((6, m, m))
    vec = np.empty((6, m))
    kq = np.empty((m, h))
    facs = np.empty((RUNS + k, m, m))  # factor buffers of `_optimize_entry`, facs[BEST] the result's
    alps = np.empty((RUNS + k, m))
    small = np.empty(5 + 3 * k)
    post_mean = np.empty((h, 2))
    post_var = np.empty((h, 2))
    starts = np.empty((k, 2))
    lags = np.zeros((2, m), dtype=np.int64)  # per coordinate: grid index of each merged time (`_grid_lags`)
    delta = np.zeros(2)
    n_lag = np.zeros(2, dtype=np.int64)
    tab = np.empty((2, LAG_CAP))
    tested = np.zeros(4)  # per coordinate: signal (1.0 / 0.0) and log l of the quiet test
    test = np.zeros(2, dtype=np.bool_)
    quiet = np.zeros(2, dtype=np.bool_)
    for node in range(n_nodes):
        n_raw = _working_values(tq, times, mean, var, mask, ego_mean, node, is_local, t_raw, y_raw, v_raw, mu_std)
        n = _merge(t_raw, y_raw, v_raw, n_raw, merge_tol_s, t_m, y_m, v_m)
        same_times = True  # exact merges give both coordinates the same times: kernel values serve both
        for i in range(n):
            if t_m[0, i] != t_m[1, i]:
                same_times = False
                break
        for c in range(2):
            if c == 0 or not same_times:
                delta[c], n_lag[c] = _grid_lags(t_m[c], n, tq, lags[c])
            else:
                delta[1], n_lag[1] = delta[0], n_lag[0]
                lags[1, :n] = lags[0, :n]
        known_node = known[node]
        for c in range(2):
            if not known_node:
                for j in range(k):
                    modes[node, c, j, 0] = modes[node, c, j, 1] = 0.0
            # a new entry, or one cached at the sf2 bound, is tested for signal in closed form
            test[c] = (not known_node) or modes[node, c, 0, 1] <= LOG_SF2_LO + BOUND_TOL
        paired = test[0] and test[1] and same_times
        for c in range(1 if paired else 2):
            if test[c]:
                _quiet_test(t_m[c], y_m[c], v_m[c], n, y_m[1], v_m[1], paired, tested[2 * c :], lags[c], delta[c], n_lag[c], tab)
        for c in range(2):
            # -- the policy of fusion.GPFuser for entry (node, c)
            md = modes[node, c]
            th = theta_out[node, c]
            signal = test[c] and tested[2 * c] > 0.0
            lml0, inv_sum = _quiet_lml(y_m[c], v_m[c], n)
            first_order = SF2_LO * inv_sum <= QUIET_FIRST_ORDER_TOL
            quiet[c] = test[c] and not signal and first_order
            cold = test[c] and signal
            counts[QUIET if quiet[c] else (COLD if cold else WARM)] += 1
            th[0], th[1] = tested[2 * c + 1], LOG_SF2_LO
            if test[c] and not signal:  # at the bound: a new entry's modes all start there, a known one's first
                for j in range(k if not known_node else 1):
                    md[j, 0], md[j, 1] = th[0], th[1]
            if quiet[c]:
                continue
            for j in range(k):
                starts[j, 0], starts[j, 1] = md[j, 0], md[j, 1]
            mode = REFIT
            if hold_cycle and not cold:
                mode = HELD  # between refit cycles a warm entry keeps its cached optimum
            elif cold and new_from_grid:
                mode = FROM_GRID
                _grid_starts(t_m[c], y_m[c], v_m[c], n, k, mats, vec, starts, lags[c], delta[c], n_lag[c], tab)
            elif cold:
                # a fixed prior instead of the grid, then refined like a warm entry
                log_second = _log_second_moment(y_m[c], n)
                for j in range(k):
                    starts[j, 0], starts[j, 1] = PRIOR_LOG_L[j % PRIOR_LOG_L.size], log_second
            lml = _optimize_entry(
                t_m[c],
                y_m[c],
                v_m[c],
                n,
                starts,
                mode,
                probe_slot,
                max_iter,
                warm_cap,
                extend_step,
                step_tol,
                final_tol,
                mats,
                vec,
                small,
                facs,
                alps,
                th,
                md,
                lags[c],
                delta[c],
                n_lag[c],
                tab,
            )
            if first_order and lml0 > lml:
                # the pure-noise optimum at the bound is higher: the entry turns quiet, its mode kept second
                for j in range(k - 1, 0, -1):
                    md[j, 0], md[j, 1] = md[j - 1, 0], md[j - 1, 1]
                md[0, 1] = LOG_SF2_LO
                th[0], th[1] = md[0, 0], md[0, 1]
                quiet[c] = True
            else:
                _posterior(
                    t_m[c], n, th[0], th[1], facs[BEST], alps[BEST], tq, kq, post_mean, post_var, c, lags[c], delta[c], n_lag[c], tab
                )
        paired = quiet[0] and quiet[1] and same_times and theta_out[node, 0, 0] == theta_out[node, 1, 0]
        for c in range(1 if paired else 2):
            if quiet[c]:
                _quiet_posterior(
                    t_m[c],
                    n,
                    theta_out[node, c, 0],
                    tq,
                    y_m[c],
                    v_m[c],
                    c,
                    y_m[1],
                    v_m[1],
                    1,
                    paired,
                    post_mean,
                    post_var,
                    lags[c],
                    delta[c],
                    n_lag[c],
                    tab,
                )
        for c in range(2):
            if is_local:
                sf2 = math.exp(theta_out[node, c, 1])
                for q in range(h):
                    ratio = min(max(post_var[q, c] / sf2, MIN_VAR_RATIO), 1.0)
                    mean_out[node, q, c] = ego_mean[node, q, c] + post_mean[q, c]
                    var_out[node, q, c] = ego_var[node, q, c] * ratio
            else:
                mu, std = mu_std[c, 0], mu_std[c, 1]
                for q in range(h):
                    mean_out[node, q, c] = post_mean[q, c] * std + mu
                    var_out[node, q, c] = post_var[q, c] * (std * std)
