"""The GP fusion model: its constants and the working values it is fitted to (compiled).

Per node and coordinate (x, y) an independent scalar GP in time (paper, "Fusion Mechanism"):

    f ~ GP(0, k),  k(t, t') = sf2 * exp(-(t - t')^2 / (2 l^2))                       (SE)
                   k(t, t') = sf2 * (exp(-(t - t')^2 / (2 l^2)) + TREND_BIAS + TREND_SLOPE_PER_S2 t t')
                                                                                   (SE + trend)
    y_i = f(t_i) + e_i,  e_i ~ N(0, max(v_i, NOISE_FLOOR))

with the senders' per-sample variances v_i as heteroscedastic observation noise, and (l, sf2) the
global maximum of the log marginal likelihood (LML) within the category's bounds.

- Category S: the pooled positions, normalized per node and coordinate to zero mean and unit
  (population) variance over the real samples (std floored at STD_FLOOR_M, variances scaled by the
  same factor); the posterior is de-normalized. SE kernel, sf2 within SF2_BOUNDS.
- Category L: the ego forecast is the prior, and the shares correct it. Residuals
  r_i = pooled_i - ego(t_i), where ego(t) is the receiver's forecast as a function of time from its
  current state at t = 0 through its H forecast samples (a local cubic through the 4 nearest of
  those H + 1 points, exact for the constant-acceleration rollout), in units of the ego's own std
  s(t) (its variance linear between the forecast samples, held outside, floored at
  EGO_VAR_FLOOR_M2): y_i = r_i / s(t_i), v_i = share variance / s(t_i)^2. The correction f is a
  zero-mean GP with sf2 = 1 (LOCAL_SF2_BOUNDS): a priori the ego is off by its own calibrated std
  (prediction/kalman_calibration.py), so a share counts by how its variance compares with the
  ego's at each time, and the length scale (by the LML) says how far a correction carries. A
  correction that is consistent in those units holds past the last shared sample and grows in
  metres as the ego's std does, to the end of the horizon. The reported LML is that of the
  residuals in metres (the scaling's Jacobian, -sum(log s_i), is added). Samples outside [0, t_H]
  are dropped: the model has no ego to compare them with, and the correction is not extrapolated
  from them. The fused forecast is ego(q) + s(q) * posterior mean, its variance the ego's times
  posterior / prior variance of f. LOCAL_TREND lets the SE + trend kernel compete by LML (an
  offset and a drift in the ego's units); it is off: on the default scenario (seed 1) it lowered
  every vehicle's L gain by 0.0003-0.0007 m ADE, fitting drifts that did not persist.

Samples within COINCIDENT_TOL_S of each other are merged by inverse-variance weighting at their
mean time before fitting. For equal times this is exact (the product of the Gaussian likelihoods is
the merged one times a constant that depends on neither f nor the hyperparameters; the constant is
added back, so reported LMLs are those of the unmerged samples). Samples 1 us apart are not quite
one time: merging them moves a kernel value by at most (1e-6 / 0.05)^2 / 2 = 2e-10 relative and
the LML by ~1e-5 nats (the wire format leaves lockstep shares ~3e-8 s off the receiver's grid:
~1e-7 nats).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from vehicle_agent.collaboration.fusion.gp_linalg import JIT_OPTIONS

# kernel length scale l. Its lower bound is a prior on how fast a forecast correction can vary:
# a correction that swings back and forth within 0.3 s (1.7 Hz) is faster than a car moves, and
# spans only 1.5-3 sample spacings of 5-10 Hz forecasts.
# Shorter optima are rare (10 of 9068 entries of a realtime run of the default scenario sat at
# the bound: some senders that disagree by more than their stated variances, some pools of one
# or two agreeing senders that bend within a few samples). The bound also keeps the unit kernel
# of a 2 s window at low numerical rank, which makes a search ~6x cheaper than a 0.05 s bound.
LENGTH_BOUNDS_S = (0.3, 20.0)
SF2_BOUNDS = (1e-6, 1e4)  # Category S: kernel signal variance, in normalized units
NOISE_FLOOR = 1e-8  # smallest observation variance used by the GP, in the working units
STD_FLOOR_M = 1e-3  # Category S normalization: smallest std used to scale a coordinate
TREND_BIAS = 1.0  # trend kernel: prior variance of the offset, in units of sf2
TREND_SLOPE_PER_S2 = 1.0  # ... and of the drift rate, in sf2 per s^2
COINCIDENT_TOL_S = 1e-6  # samples closer in time than this are merged (see the module docstring)
HORIZON_TOL_S = 1e-6  # Category L keeps samples in [-tol, t_H + tol]
MIN_VAR_RATIO = 1e-9  # floor of posterior / prior variance, keeps every output variance > 0
LOCAL_SF2_BOUNDS = (1.0, 1.0)  # Category L: sf2 in units of the ego's own variance (1: the calibrated ego as the prior)
LOCAL_TREND = False  # Category L: whether the SE + trend kernel competes with SE (see the module docstring)
EGO_VAR_FLOOR_M2 = 1e-6  # Category L: smallest ego variance used to scale the residuals

LOG_L_LO, LOG_L_HI = math.log(LENGTH_BOUNDS_S[0]), math.log(LENGTH_BOUNDS_S[1])
LOG_SF2_LO, LOG_SF2_HI = math.log(SF2_BOUNDS[0]), math.log(SF2_BOUNDS[1])
LOG_LOCAL_SF2_LO, LOG_LOCAL_SF2_HI = math.log(LOCAL_SF2_BOUNDS[0]), math.log(LOCAL_SF2_BOUNDS[1])
HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)

SE, TREND = 0, 1  # kernel of an entry


@njit(**JIT_OPTIONS)
def first_above(nodes, n_nodes, t, hint):
    """The index of the first node > t (n_nodes if none; nodes ascending). hint: the answer for an
    earlier, smaller t (0 if none): a sender's samples come in ascending time, so the answer is
    usually found a step or two after it, without a binary search's unpredictable branches."""
    hi = hint
    if hi > 0 and nodes[hi - 1] > t:  # t went back (a new sender's run): binary search
        hi, top = 0, n_nodes
        while hi < top:
            mid = (hi + top) // 2
            if nodes[mid] <= t:
                hi = mid + 1
            else:
                top = mid
        return hi
    while hi < n_nodes and nodes[hi] <= t:
        hi += 1
    return hi


@njit(**JIT_OPTIONS)
def _cubic_weights(nodes, n_nodes, t, hi, w):
    """Lagrange weights w[:4] over the 4 nodes nearest t (fewer when there are fewer nodes), hi the
    first node > t -> the first node's index and the number of nodes used."""
    used = min(n_nodes, 4)
    lo = min(max(hi - 2, 0), n_nodes - used)
    for a in range(used):
        num = 1.0
        den = 1.0
        ta = nodes[lo + a]
        for b in range(used):
            if b != a:
                num *= t - nodes[lo + b]
                den *= ta - nodes[lo + b]
        w[a] = num / den
    return lo, used


@njit(**JIT_OPTIONS)
def ego_at(nodes, values, n_nodes, t, hi, node, out, w):
    """The ego trajectory values[node, :n_nodes, :] (on nodes [0, q_1 .. q_H]) at time t, hi the
    first node > t (`first_above`) -> out (2,)."""
    lo, used = _cubic_weights(nodes, n_nodes, t, hi, w)
    for c in range(2):
        acc = 0.0
        for a in range(used):
            acc += w[a] * values[node, lo + a, c]
        out[c] = acc


@njit(**JIT_OPTIONS)
def sort_by_time(keys, order, n, buffer):
    """Stable sort of order[:n] (indices) by keys[order]: a natural merge sort (pools are a few
    ascending runs, one per sender, so this is a handful of linear merges). buffer: (n,) scratch."""
    descents = 0
    for i in range(1, n):
        if keys[order[i]] < keys[order[i - 1]]:
            descents += 1
    if descents == 0:
        return
    src, dst = order, buffer
    in_order = True  # whether src is `order` (the passes alternate between the two arrays)
    while True:
        # one pass: merge consecutive pairs of runs from src into dst
        runs = 0
        lo = 0
        while lo < n:
            mid = lo + 1
            while mid < n and keys[src[mid]] >= keys[src[mid - 1]]:
                mid += 1
            hi = mid
            if mid < n:
                hi = mid + 1
                while hi < n and keys[src[hi]] >= keys[src[hi - 1]]:
                    hi += 1
            a, b, out = lo, mid, lo
            while a < mid and b < hi:
                if keys[src[b]] < keys[src[a]]:
                    dst[out] = src[b]
                    b += 1
                else:
                    dst[out] = src[a]
                    a += 1
                out += 1
            while a < mid:
                dst[out] = src[a]
                a += 1
                out += 1
            while b < hi:
                dst[out] = src[b]
                b += 1
                out += 1
            runs += 1
            lo = hi
        src, dst = dst, src
        in_order = not in_order
        if runs == 1:
            break
    if not in_order:
        for q in range(n):
            order[q] = src[q]


@njit(**JIT_OPTIONS)
def ego_std_at(query, ego_var, node, t, hi, out):
    """The ego's standard deviation of both coordinates at time t -> out (2,): its variance linear
    in t between the query times (its forecast samples), held before the first and after the last;
    floored. hi: the first query time > t (`first_above`; at a query time itself either
    neighbouring interval gives its variance exactly)."""
    h = query.size
    if t <= query[0] or t >= query[h - 1]:
        k = 0 if t <= query[0] else h - 1
        for c in range(2):
            out[c] = math.sqrt(max(ego_var[node, k, c], EGO_VAR_FLOOR_M2))
        return
    lo = hi - 1  # query[lo] <= t < query[hi]
    a = (t - query[lo]) / (query[hi] - query[lo])
    for c in range(2):
        var = (1.0 - a) * ego_var[node, lo, c] + a * ego_var[node, hi, c]
        out[c] = math.sqrt(max(var, EGO_VAR_FLOOR_M2))


@njit(**JIT_OPTIONS)
def working_values(
    node, times, mean, var, mask, is_local, ego_nodes, ego_values, ego_var, t_out, y_out, v_out, scale_out, merge_const, order, buffer
):
    """The samples of `node` that the GP of its category fits, merged (see the module docstring)
    -> their number n. They stay in pool (sender) order when no two coincide, which keeps each
    sender's samples a uniform run (`gp_linalg.se_row`); otherwise they are sorted by time.

    times / mean / var / mask: the padded pool arrays (N, M) / (N, M, 2). L (is_local): residuals
    against the ego trajectory ego_values (N, H + 1, 2) on ego_nodes (H + 1,) = [0, q_1 .. q_H],
    in units of the ego's std (ego_var (N, H, 2) on q_1 .. q_H), samples outside [0, q_H] dropped;
    scale_out (2, 2) = [(0, 1), (0, 1)]. S: values normalized per
    coordinate, scale_out[c] = (mean, std). t_out (M,), y_out / v_out (2, M) receive the samples
    (noise floored at NOISE_FLOOR), merge_const (2,) the LML constant of the merge per coordinate.
    order: (M,), buffer: (2 M,) int64 scratch."""
    m_all = times.shape[1]
    n_nodes = ego_nodes.size
    t_end = ego_nodes[n_nodes - 1] + HORIZON_TOL_S if is_local else np.inf
    row_t = times[node]
    n = 0
    for j in range(m_all):
        if mask[node, j] and (not is_local or (-HORIZON_TOL_S <= row_t[j] <= t_end)):
            order[n] = j
            n += 1
    # the samples' times in t_out, in pool order for the sort below
    for i in range(n):
        t_out[i] = row_t[order[i]]
    # coincident samples? (in time order they are neighbours)
    for i in range(n):
        buffer[i] = i
    sort_by_time(t_out, buffer, n, buffer[n:])
    coincide = False
    for i in range(1, n):
        if t_out[buffer[i]] - t_out[buffer[i - 1]] <= COINCIDENT_TOL_S:
            coincide = True
            break
    if coincide:  # time order (positions into `order`), else the pool order (uniform sender runs)
        for i in range(n):
            buffer[n + i] = order[buffer[i]]
        for i in range(n):
            order[i] = buffer[n + i]
    for c in range(2):
        scale_out[c, 0], scale_out[c, 1] = 0.0, 1.0
    jacobian = np.zeros(2)
    if is_local:
        # residuals against the ego at each sample's time, in units of the ego's std there; the
        # LML of the residuals in metres is that of the scaled ones minus sum(log s_i) (the
        # scaling's Jacobian), added to the merge constant
        w = np.empty(4)
        ego = np.zeros(2)
        std = np.empty(2)
        prod = np.ones(2)  # of the stds: one log per block of samples, never out of range
        h = ego_var.shape[1]
        first_q = n_nodes - h  # ego_nodes[first_q:] are the query times (1 when the state leads them)
        query = ego_nodes[first_q:]
        hint = 0
        for i in range(n):
            j = order[i]
            t = row_t[j]
            t_out[i] = t
            tc = min(max(t, 0.0), ego_nodes[n_nodes - 1])
            hint = first_above(ego_nodes, n_nodes, tc, hint)
            ego_at(ego_nodes, ego_values, n_nodes, tc, hint, node, ego, w)
            ego_std_at(query, ego_var, node, t, min(max(hint - first_q, 1), h - 1), std)
            for c in range(2):
                sd = std[c]
                y_out[c, i] = (mean[node, j, c] - ego[c]) / sd
                v_out[c, i] = var[node, j, c] / (sd * sd)
                prod[c] *= sd
                if prod[c] > 1e150 or prod[c] < 1e-150:
                    jacobian[c] -= math.log(prod[c])
                    prod[c] = 1.0
        for c in range(2):
            jacobian[c] -= math.log(prod[c])
    else:
        for i in range(n):
            j = order[i]
            t_out[i] = row_t[j]
            for c in range(2):
                y_out[c, i] = mean[node, j, c]
                v_out[c, i] = var[node, j, c]
    if not is_local and n > 0:
        for c in range(2):
            mu = 0.0
            for i in range(n):
                mu += y_out[c, i]
            mu /= n
            ss = 0.0
            for i in range(n):
                d = y_out[c, i] - mu
                ss += d * d
            std = max(math.sqrt(ss / n), STD_FLOOR_M)
            for i in range(n):
                y_out[c, i] = (y_out[c, i] - mu) / std
                v_out[c, i] = v_out[c, i] / (std * std)
            scale_out[c, 0], scale_out[c, 1] = mu, std
    for c in range(2):
        for i in range(n):
            v_out[c, i] = max(v_out[c, i], NOISE_FLOOR)
    if coincide:
        n = _merge_coincident(t_out, y_out, v_out, n, merge_const)
    else:
        for c in range(2):
            merge_const[c] = 0.0
    for c in range(2):
        merge_const[c] += jacobian[c]
    return n


@njit(**JIT_OPTIONS)
def _merge_coincident(t, y, v, n, merge_const):
    """Merge runs of sorted samples within COINCIDENT_TOL_S of the run's first one, in place -> the
    new count; merge_const[c] receives sum over merged groups of log(prod N(y_i; f, v_i) / N(y_bar; f, v_bar))."""
    for c in range(2):
        merge_const[c] = 0.0
    out = 0
    i = 0
    while i < n:
        j = i + 1
        while j < n and t[j] - t[i] <= COINCIDENT_TOL_S:
            j += 1
        if j - i == 1:
            t[out] = t[i]
            for c in range(2):
                y[c, out], v[c, out] = y[c, i], v[c, i]
        else:
            t_sum = 0.0
            for q in range(i, j):
                t_sum += t[q]
            t_mean = t_sum / (j - i)
            for c in range(2):
                sw = 0.0
                swy = 0.0
                part = 0.0
                prod = 1.0
                for q in range(i, j):
                    wq = 1.0 / v[c, q]
                    sw += wq
                    swy += wq * y[c, q]
                    part -= 0.5 * y[c, q] * y[c, q] * wq
                    prod *= v[c, q]
                    if prod > 1e150 or prod < 1e-150:  # one log per group, unless the product leaves the safe range
                        part -= 0.5 * math.log(prod)
                        prod = 1.0
                part -= 0.5 * math.log(prod) + HALF_LOG_2PI * (j - i)
                v_bar = 1.0 / sw
                y_bar = swy * v_bar
                merge_const[c] += part - (-HALF_LOG_2PI - 0.5 * math.log(v_bar) - 0.5 * y_bar * y_bar / v_bar)
                y[c, out], v[c, out] = y_bar, v_bar
            t[out] = t_mean
        out += 1
        i = j
    return out
