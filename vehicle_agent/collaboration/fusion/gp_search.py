"""The global maximum of the GP log marginal likelihood over (log l, log sf2), compiled.

At a fixed length scale l, with D = Sigma^-1/2 the whitening by one coordinate's noise and
W = D K1(l) D, the LML of every coordinate whose noise is proportional to it (Sigma_c = kappa_c
Sigma, e.g. x and y of a Kalman forecast) and of both kernels is a function of sf2 through
det(I + sf2 / kappa_c W) and quadratic forms in (I + sf2 / kappa_c W)^-1 only; the trend kernel
adds a rank-2 term handled by Woodbury's identity. One Householder tridiagonalization of W (or,
when K1 has low numerical rank, of the r x r matrix of its pivoted-Cholesky features, Sylvester's
determinant identity) turns each of those into an O(k) recurrence (`gp_linalg`). So a length
scale costs one factorization, and the LML can then be scanned over the whole sf2 range.

Search ("grid plus refinement"), per node, for every (coordinate, kernel):
1. Profile: at each length of the grid (`length_grid`: ratio 1.15 up to 0.4 s, 1.75 above; Category L: 1.15 throughout), the
   LML maximum over log sf2 within the category's bounds: log-spaced values SF2_SCAN_STEP (1.54)
   apart (both bounds included), a second scan of 16 values across the bracket of the best, and
   Brent's method in the bracket of that scan's best (where the bounds are equal, as Category L's
   are, sf2 is fixed and the profile is the LML itself). Each scan evaluates its values together,
   as independent lanes of one pass (`gp_linalg.tridiagonal_quad_lanes`).
2. Refinement: every local maximum of that profile within REFINE_WINDOW nats of the best is
   refined by Brent's method on the profile in its grid bracket (to LENGTH_XTOL in log l).
The best end is the optimum. Why this suffices: the profile is exact at every grid point (not a
local search from starts), so a mode is missed only if it lies entirely between two grid lengths
and below both of its grid neighbours. Narrow modes occur at short lengths, where a GP weaves
between the interleaved samples of senders that disagree by more than their stated variances (one
such mode, 0.3 in log l wide at 7 nats, hid between grid lengths 1.72 apart): there the grid is
1.15 apart (with the 0.3 s length bound of gp_model.LENGTH_BOUNDS_S, that is 0.3-0.4 s).
Category L, whose sf2 is fixed (the profile is the LML itself, one evaluation per
length), has modes 0.36-0.44 apart in log l above 0.4 s too (a biased sender's residuals in units
of the ego's std, which sf2 cannot absorb: 0.03-0.12 nats between them, found by the property
tests where a 1.75 or 1.3 grid put both in one cell or the higher one between two lower grid
points): its grid is 1.15 apart throughout. Over sf2 the LML at a fixed length is smooth with one or two maxima, which the scan
brackets. The tests check the result against scikit-learn's GaussianProcessRegressor (6-8
optimizer restarts, property tests over random pools: offsets, rates, horizons, variance spreads,
1-8 senders, disagreeing senders whose optimum sits at the shortest length; pools recorded from
real runs) and against an exhaustive 50-60 point grid per log-parameter with every grid peak
polished by L-BFGS-B: never more than 1e-3 nats below either.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from vehicle_agent.collaboration.fusion.gp_linalg import (
    JIT_OPTIONS,
    LANE_LOGDET,
    LANE_QUAD,
    LANE_S,
    N_LANES,
    cholesky,
    dot,
    find_runs,
    forward_solve,
    largest_residual,
    pivoted_cholesky,
    se_row,
    tridiagonal_forms,
    tridiagonal_quad_lanes,
    tridiagonalize,
)
from vehicle_agent.collaboration.fusion.gp_model import (
    HALF_LOG_2PI,
    LENGTH_BOUNDS_S,
    LOG_SF2_HI,
    LOG_SF2_LO,
    TREND_BIAS,
    TREND_SLOPE_PER_S2,
)

# The profile's grid of lengths: fine where the LML can have narrow peaks (short lengths, where a
# GP can weave between the interleaved samples of disagreeing senders), coarse where it is smooth.
FINE_UNTIL_S = 0.4
FINE_RATIO = 1.15
COARSE_RATIO = 1.75


def length_grid(lo_s: float = LENGTH_BOUNDS_S[0], hi_s: float = LENGTH_BOUNDS_S[1], fine_until_s: float = FINE_UNTIL_S) -> np.ndarray:
    """log lengths of the profile grid: ratio FINE_RATIO from lo_s up to fine_until_s, about
    COARSE_RATIO from there to hi_s (both bounds included)."""
    n_fine = int(math.ceil(math.log(fine_until_s / lo_s) / math.log(FINE_RATIO)))
    n_coarse = int(math.ceil(math.log(hi_s / fine_until_s) / math.log(COARSE_RATIO)))
    fine = np.linspace(math.log(lo_s), math.log(fine_until_s), n_fine + 1)
    coarse = np.linspace(math.log(fine_until_s), math.log(hi_s), n_coarse + 1)[1:]
    return np.concatenate([fine, coarse])


GRID_LOG_L = length_grid()  # Category S
GRID_LOG_L_LOCAL = length_grid(fine_until_s=LENGTH_BOUNDS_S[1])  # Category L: fine everywhere (see the module docstring)
N_GRID_LENGTHS = GRID_LOG_L.size
N_SCAN_SF2 = N_LANES  # over the full SF2_BOUNDS (one pass of the lanes); narrower bounds take as many at the same spacing (at least 3)
SF2_SCAN_STEP = (LOG_SF2_HI - LOG_SF2_LO) / (N_SCAN_SF2 - 1)
REFINE_WINDOW = 20.0  # nats: grid maxima this far below the best are not refined
FLAT_NATS = 1e-4  # profile differences below this count as flat: ties go to the longer length, flat maxima are not refined
LENGTH_XTOL = 1e-3  # in log l: an LML error of ~curvature * 1e-6 / 2
SF2_XTOL = 1e-4  # in log sf2: an LML error below 1e-5 nats
PIVOT_TOL = 1e-12  # residual diagonal of the unit-kernel factor (|K1 - g^T g| entries below it)
# A posterior takes the low-rank factor only while its error, summed over the samples (n sf2
# PIVOT_TOL), stays below this fraction of the smallest noise variance: the LML is then within
# ~1e-5 nats and the posterior mean within ~1e-7 relative of the dense computation (measured on
# the tests' pools; the error scales with this ratio).
LOW_RANK_NOISE_RATIO = 1e-2
LOW_RANK, DENSE = 0, 1
GOLDEN = 0.3819660112501051


class Scratch(NamedTuple):
    """Work arrays of one category call, sized for its largest node (`new_scratch`); every routine
    takes only the arrays it uses (a large tuple argument costs numba compile time per function)."""

    g: np.ndarray  # (cap + 2, n + h) pivot rows of the unit kernel (posterior: + 2 trend rows)
    gw: np.ndarray  # (cap + 2, n + h) the same rows over the noise
    a: np.ndarray  # (n + h, n + h) the matrix being reduced or factorized
    vec: np.ndarray  # (3, 4, n + h) [RAW, RAW_W, FORM] x 4 vectors: raw, raw over the noise, whitened / feature space
    sol: np.ndarray  # (3, n + h) forward substitutions of the tridiagonal forms
    lanes: np.ndarray  # (7, N_LANES) the sf2 scan's values evaluated together (`gp_linalg.tridiagonal_quad_lanes`)
    line: np.ndarray  # (8, n + h + 2) one-dimensional buffers, rows DIAG .. RESID
    gram: np.ndarray  # (4, 4) raw inner products of the vectors (low-rank forms)
    small: np.ndarray  # (3, 3) inner products under (I + s W)^-1
    rows: np.ndarray  # (3,) int64: which form vectors a solve uses
    runs: np.ndarray  # (2, n + h + 1) int64: uniform runs (`find_runs`) of [SAMPLES] t and of [POINTS] t + queries
    n_runs: np.ndarray  # (2,) int64


RAW, RAW_W, FORM = 0, 1, 2  # Scratch.vec blocks
DIAG, OFF, HV, HP, PIVOTS, LOWER, PTS, RESID = 0, 1, 2, 3, 4, 5, 6, 7  # Scratch.line rows
SAMPLES, POINTS = 0, 1  # Scratch.runs rows


@njit(**JIT_OPTIONS)
def new_scratch(n_max, h):
    """Work arrays for nodes of up to n_max working samples and h query times."""
    total = max(n_max + h, 1)
    cap = rank_cap(total) + 2
    return Scratch(
        np.zeros((cap, total)),
        np.zeros((cap, total)),
        np.zeros((total, total)),
        np.zeros((3, 4, total)),
        np.zeros((3, total)),
        np.zeros((7, N_LANES)),
        np.zeros((8, total + 2)),
        np.zeros((4, 4)),
        np.zeros((3, 3)),
        np.zeros(3, dtype=np.int64),
        np.zeros((2, total + 1), dtype=np.int64),
        np.zeros(2, dtype=np.int64),
    )


# --------------------------------------------------------------------------------------------
# Brent's method as a state machine: the caller evaluates, so one routine serves every profile.
# state (12,): a, b, x, w, v, fx, fw, fv, d, e, xtol, steps
# --------------------------------------------------------------------------------------------


@njit(**JIT_OPTIONS)
def brent_start(st, a, b, x, fx, xtol):
    st[0], st[1], st[2], st[3], st[4] = a, b, x, x, x
    st[5], st[6], st[7] = fx, fx, fx
    st[8], st[9], st[10], st[11] = 0.0, 0.0, xtol, 0.0


@njit(**JIT_OPTIONS)
def brent_propose(st):
    """The next point to evaluate, or NaN when the bracket is within tolerance (maximization)."""
    a, b, x, w, v = st[0], st[1], st[2], st[3], st[4]
    fx, fw, fv = st[5], st[6], st[7]
    d, e, xtol = st[8], st[9], st[10]
    xm = 0.5 * (a + b)
    tol2 = 2.0 * xtol
    if abs(x - xm) <= tol2 - 0.5 * (b - a) or st[11] >= 100:
        return np.nan
    golden = True
    if abs(e) > xtol:
        r = (x - w) * (fx - fv)
        q = (x - v) * (fx - fw)
        p = (x - v) * q - (x - w) * r
        q = 2.0 * (q - r)
        if q > 0.0:
            p = -p
        q = abs(q)
        e_old = e
        e = d
        if abs(p) < abs(0.5 * q * e_old) and p > q * (a - x) and p < q * (b - x):
            d = p / q
            u = x + d
            if u - a < tol2 or b - u < tol2:
                d = xtol if xm >= x else -xtol
            golden = False
    if golden:
        e = (a - x) if x >= xm else (b - x)
        d = GOLDEN * e
    st[8], st[9] = d, e
    return x + d if abs(d) >= xtol else x + (xtol if d > 0.0 else -xtol)


@njit(**JIT_OPTIONS)
def brent_accept(st, u, fu):
    """Record f(u) = fu; True when u is the new best point."""
    a, b, x, w, v = st[0], st[1], st[2], st[3], st[4]
    fx, fw, fv = st[5], st[6], st[7]
    st[11] += 1.0
    if fu >= fx:
        if u >= x:
            a = x
        else:
            b = x
        v, fv = w, fw
        w, fw = x, fx
        x, fx = u, fu
        st[0], st[1], st[2], st[3], st[4], st[5], st[6], st[7] = a, b, x, w, v, fx, fw, fv
        return True
    if u < x:
        a = u
    else:
        b = u
    if fu >= fw or w == x:
        v, fv = w, fw
        w, fw = u, fu
    elif fu >= fv or v == x or v == w:
        v, fv = u, fu
    st[0], st[1], st[3], st[4], st[6], st[7] = a, b, w, v, fw, fv
    return False


# --------------------------------------------------------------------------------------------
# The LML at one length scale, as a function of sf2 ("form")
# --------------------------------------------------------------------------------------------


@njit(**JIT_OPTIONS)
def rank_cap(n):
    """Largest rank kept in low-rank form: past it the dense tridiagonalization is cheaper."""
    return min(n, max(8, (11 * n) // 20))


@njit(**JIT_OPTIONS)
def build_form(lam, t, n, y, v_ref, coords, n_coords, trend, dense, sc):
    """The LML form of one coordinate group at log length lam: vectors z_c = D y_c for the
    group's coordinates (rows 0 .. n_coords - 1) and, with trend, D sqrt(TREND_BIAS) and
    D sqrt(TREND_SLOPE_PER_S2) t (rows n_coords, n_coords + 1), tridiagonalized with W (dense) or with
    the features' Gram matrix M (low rank, then sc.gram holds the raw inner products). dense: skip
    the low-rank attempt (the caller knows K1's rank is too high at this length).
    -> (mode, k): LOW_RANK or DENSE, and the size of T; mode -1 after a failed low-rank attempt
    is never returned (the dense form is built instead)."""
    inv_l2 = math.exp(-2.0 * lam)
    n_vecs = n_coords + (2 if trend else 0)
    raw, raw_w, vecs = sc.vec[RAW], sc.vec[RAW_W], sc.vec[FORM]
    for i in range(n):
        w = 1.0 / v_ref[i]
        for q in range(n_coords):
            raw[q, i] = y[coords[q], i]
        if trend:
            raw[n_coords, i] = math.sqrt(TREND_BIAS)
            raw[n_coords + 1, i] = math.sqrt(TREND_SLOPE_PER_S2) * t[i]
        for q in range(n_vecs):
            raw_w[q, i] = raw[q, i] * w
    a = sc.a
    line = sc.line
    if not dense:
        cap = rank_cap(n)
        r = pivoted_cholesky(t, n, sc.runs[SAMPLES], sc.n_runs[SAMPLES], inv_l2, PIVOT_TOL, cap, sc.g, line[RESID])
        if r < cap or largest_residual(line[RESID], n) <= PIVOT_TOL:
            g, gw = sc.g, sc.gw
            for p in range(r):
                for i in range(n):
                    gw[p, i] = g[p, i] / v_ref[i]
            for p in range(r):
                for q in range(p + 1):
                    a[p, q] = dot(gw[p], g[q], n)
                for q in range(n_vecs):
                    vecs[q, p] = dot(gw[p], raw[q], n)
            for q in range(n_vecs):
                for p in range(q + 1):
                    sc.gram[q, p] = dot(raw_w[q], raw[p], n)
                    sc.gram[p, q] = sc.gram[q, p]
            tridiagonalize(a, r, vecs, n_vecs, line[DIAG], line[OFF], line[HV], line[HP])
            return LOW_RANK, r
    di = line[PTS]
    for i in range(n):
        di[i] = 1.0 / math.sqrt(v_ref[i])
    for i in range(n):
        row = a[i]
        se_row(t, sc.runs[SAMPLES], sc.n_runs[SAMPLES], t[i], inv_l2, row)
        dd = di[i]
        for j in range(i):
            row[j] *= dd * di[j]
        row[i] = dd * dd
        for q in range(n_vecs):
            vecs[q, i] = raw[q, i] * dd
    tridiagonalize(a, n, vecs, n_vecs, line[DIAG], line[OFF], line[HV], line[HP])
    return DENSE, n


@njit(**JIT_OPTIONS)
def form_lml(mode, k, u, zi, ei, trend, kappa, n, ld_ref, const, diag, off, vecs, raw_gram, sol, pivots, lower, rows, gram):
    """LML at sf2 = exp(u) of the coordinate whose vector is row zi of the form (noise kappa *
    Sigma_ref), SE or with trend (its vectors at rows ei, ei + 1). const: the coordinate's merge
    constant. O(k) per call: the hot loop of the search."""
    s = math.exp(u)
    sp = s / kappa
    rows[0] = zi
    n_rhs = 1
    if trend:
        rows[1], rows[2] = ei, ei + 1
        n_rhs = 3
    logdet = tridiagonal_forms(diag, off, k, sp, vecs, rows, n_rhs, gram, sol, pivots, lower)
    if logdet == -np.inf:
        return -np.inf
    if mode == LOW_RANK:  # z^T (I + sp G^T G)^-1 z = z^T z - sp (G z)^T (I + sp G G^T)^-1 (G z)
        for p in range(n_rhs):
            for q in range(n_rhs):
                gram[p, q] = raw_gram[rows[p], rows[q]] - sp * gram[p, q]
    quad = gram[0, 0] / kappa
    logdet += n * math.log(kappa) + ld_ref
    if trend:
        # C_trend = C + s U U^T: Woodbury with B = U^T C^-1 U, h = U^T C^-1 y
        b00, b01, b11 = gram[1, 1] / kappa, gram[1, 2] / kappa, gram[2, 2] / kappa
        h0, h1 = gram[1, 0] / kappa, gram[2, 0] / kappa
        m00, m01, m11 = 1.0 + s * b00, s * b01, 1.0 + s * b11
        det2 = m00 * m11 - m01 * m01
        if not det2 > 0.0:
            return -np.inf
        logdet += math.log(det2)
        quad -= s * (m11 * h0 * h0 - 2.0 * m01 * h0 * h1 + m00 * h1 * h1) / det2
    return -0.5 * quad - 0.5 * logdet - HALF_LOG_2PI * n + const


@njit(**JIT_OPTIONS)
def _scan_lanes(mode, k, zi, kappa, n, ld_ref, const, diag, off, vecs, raw_gram, lanes, u0, step, n_pts):
    """`form_lml` (SE kernel) at log sf2 u0 + j step, j < n_pts <= N_LANES, in one pass of
    independent recurrences, each value bit for bit that of form_lml -> (u, lml, j) of the best."""
    for j in range(n_pts):
        lanes[LANE_S, j] = math.exp(u0 + j * step) / kappa
    tridiagonal_quad_lanes(diag, off, k, n_pts, vecs[zi], lanes)
    best_u, best_f, best_j = u0, -np.inf, 0
    for j in range(n_pts):
        logdet = lanes[LANE_LOGDET, j]
        if logdet == -np.inf:
            continue
        acc = lanes[LANE_QUAD, j]
        quad = (raw_gram[zi, zi] - lanes[LANE_S, j] * acc if mode == LOW_RANK else acc) / kappa
        logdet += n * math.log(kappa) + ld_ref
        f = -0.5 * quad - 0.5 * logdet - HALF_LOG_2PI * n + const
        if f > best_f:
            best_u, best_f, best_j = u0 + j * step, f, j
    return best_u, best_f, best_j


@njit(**JIT_OPTIONS)
def best_sf2(mode, k, zi, ei, trend, kappa, n, ld_ref, const, sc, st, u_lo, u_hi):
    """max over log sf2 in [u_lo, u_hi] of `form_lml` on the form in sc -> (u, lml): a scan of
    N_SCAN_SF2 values, then (SE kernel) a second scan of N_LANES values across the bracket of the
    best, then Brent's method (state st) in the bracket of the best; u_lo itself when the bounds
    are equal (a fixed sf2). The SE kernel's scans run as lanes (`_scan_lanes`): a pass of 16
    values costs about what 3 single evaluations do, and the second scan leaves Brent a bracket
    15 times narrower."""
    line = sc.line
    diag, off, vecs, raw_gram, sol, pivots, lower, rows, gram = (
        line[DIAG],
        line[OFF],
        sc.vec[FORM],
        sc.gram,
        sc.sol,
        line[PIVOTS],
        line[LOWER],
        sc.rows,
        sc.small,
    )
    if u_hi <= u_lo:
        return u_lo, form_lml(
            mode, k, u_lo, zi, ei, trend, kappa, n, ld_ref, const, diag, off, vecs, raw_gram, sol, pivots, lower, rows, gram
        )
    n_scan = max(3, min(N_SCAN_SF2, int(math.ceil((u_hi - u_lo) / SF2_SCAN_STEP)) + 1))
    step = (u_hi - u_lo) / (n_scan - 1)
    if trend:
        best_u, best_f, best_j = u_lo, -np.inf, 0
        for j in range(n_scan):
            u = u_lo + j * step
            f = form_lml(mode, k, u, zi, ei, trend, kappa, n, ld_ref, const, diag, off, vecs, raw_gram, sol, pivots, lower, rows, gram)
            if f > best_f:
                best_u, best_f, best_j = u, f, j
    else:
        best_u, best_f, best_j = _scan_lanes(mode, k, zi, kappa, n, ld_ref, const, diag, off, vecs, raw_gram, sc.lanes, u_lo, step, n_scan)
    lo = u_lo + max(best_j - 1, 0) * step
    hi = u_lo + min(best_j + 1, n_scan - 1) * step
    if not trend and best_f > -np.inf:
        step2 = (hi - lo) / (N_LANES - 1)
        u2, f2, j2 = _scan_lanes(mode, k, zi, kappa, n, ld_ref, const, diag, off, vecs, raw_gram, sc.lanes, lo, step2, N_LANES)
        if f2 > best_f:
            best_u, best_f = u2, f2
        else:  # the first scan's best (an end of the bracket, or a tie) stays the starting point
            j2 = int(round((best_u - lo) / step2))
        lo, hi = lo + max(j2 - 1, 0) * step2, lo + min(j2 + 1, N_LANES - 1) * step2
    brent_start(st, lo, hi, best_u, best_f, SF2_XTOL)
    while True:
        u = brent_propose(st)
        if math.isnan(u):
            break
        brent_accept(
            st, u, form_lml(mode, k, u, zi, ei, trend, kappa, n, ld_ref, const, diag, off, vecs, raw_gram, sol, pivots, lower, rows, gram)
        )
    return st[2], st[5]


# --------------------------------------------------------------------------------------------
# The search over one node's entries
# --------------------------------------------------------------------------------------------


@njit(**JIT_OPTIONS)
def coordinate_groups(n, v, kappa, group_of, coords):
    """Coordinates whose noise differs by a constant factor share one form: y's variances equal
    kappa * x's (a Kalman forecast's x and y variances are equal) -> the number of groups.
    kappa (2,), group_of (2,) and coords (2, 2) [group, slot] (coordinate, -1 for none) receive it."""
    ratio = v[1, 0] / v[0, 0] if n > 0 else 1.0
    proportional = n > 0
    for i in range(n):
        if abs(v[1, i] - ratio * v[0, i]) > 1e-12 * v[1, i]:
            proportional = False
            break
    if proportional:
        kappa[0], kappa[1] = 1.0, ratio
        group_of[0], group_of[1] = 0, 0
        coords[0, 0], coords[0, 1], coords[1, 0], coords[1, 1] = 0, 1, -1, -1
        return 1
    kappa[0], kappa[1] = 1.0, 1.0
    group_of[0], group_of[1] = 0, 1
    coords[0, 0], coords[0, 1], coords[1, 0], coords[1, 1] = 0, -1, 1, -1
    return 2


@njit(**JIT_OPTIONS)
def search_node(t, n, y, v, merge_const, want_trend, u_lo, u_hi, sc, theta_out, lml_out, counts, grid_log_l=GRID_LOG_L):
    """Global LML maxima of one node's entries (module docstring): for each coordinate c,
    theta_out[c] = (log l, log sf2, kernel) of the better kernel (SE only unless want_trend) and
    lml_out[c] its LML. t (n,), y / v (2, n) working values, merge_const (2,) their merge constants,
    [u_lo, u_hi] the bounds of log sf2.
    counts (4,) accumulates forms built low-rank, dense, failed low-rank attempts and searches.
    grid_log_l: the profile's grid (ascending log lengths, both bounds included)."""
    counts[3] += 1
    n_grid = grid_log_l.size
    sc.n_runs[SAMPLES] = find_runs(t, n, sc.runs[SAMPLES])
    kappa = np.empty(2)
    group_of = np.empty(2, dtype=np.int64)
    coords = np.empty((2, 2), dtype=np.int64)
    n_groups = coordinate_groups(n, v, kappa, group_of, coords)
    ld_ref = np.zeros(2)
    n_coords = np.zeros(2, dtype=np.int64)
    for g in range(n_groups):
        ref = coords[g, 0]
        n_coords[g] = 1 if coords[g, 1] < 0 else 2
        for i in range(n):
            ld_ref[g] += math.log(v[ref, i])
    n_kernels = 2 if want_trend else 1
    # combos (coordinate c, kernel) at index c * n_kernels + kernel
    n_combos = 2 * n_kernels
    prof_f = np.full((n_combos, n_grid), -np.inf)
    prof_u = np.zeros((n_combos, n_grid))
    grid = np.empty(n_grid)
    best = np.empty((n_combos, 3))  # (log l, log sf2, lml)
    st_u = np.zeros(12)
    st_l = np.zeros(12)
    dense_below = -np.inf  # log lengths at or below this take the dense form (K1's rank only grows as l shrinks)
    for gi in range(n_grid):
        i = n_grid - 1 - gi  # long lengths first: their low-rank forms are the cheap ones
        lam = grid_log_l[i]
        grid[i] = lam
        for g in range(n_groups):
            ref = coords[g, 0]
            mode, k = build_form(lam, t, n, y, v[ref], coords[g], n_coords[g], want_trend, lam <= dense_below, sc)
            counts[mode] += 1
            if mode == DENSE and lam > dense_below:
                dense_below = lam
                counts[2] += 1
            for slot in range(n_coords[g]):
                c = coords[g, slot]
                for kernel in range(n_kernels):
                    combo = c * n_kernels + kernel
                    u, f = best_sf2(mode, k, slot, n_coords[g], kernel == 1, kappa[c], n, ld_ref[g], merge_const[c], sc, st_u, u_lo, u_hi)
                    prof_u[combo, i], prof_f[combo, i] = u, f
    for c in range(2):
        g = group_of[c]
        ref = coords[g, 0]
        slot = 0 if coords[g, 0] == c else 1
        for kernel in range(n_kernels):
            combo = c * n_kernels + kernel
            f_max = -np.inf
            for i in range(n_grid):
                f_max = max(f_max, prof_f[combo, i])
            top = n_grid - 1  # the longest length within FLAT_NATS of the best (a pool without signal has a flat profile)
            while top > 0 and prof_f[combo, top] < f_max - FLAT_NATS:
                top -= 1
            b_lam, b_u, b_f = grid[top], prof_u[combo, top], prof_f[combo, top]
            for i in range(n_grid):
                f = prof_f[combo, i]
                left = prof_f[combo, i - 1] if i > 0 else -np.inf
                right = prof_f[combo, i + 1] if i < n_grid - 1 else -np.inf
                if f < left or f < right or f < f_max - REFINE_WINDOW or (f - left < FLAT_NATS and f - right < FLAT_NATS):
                    continue
                x_lam, x_u, x_f = grid[i], prof_u[combo, i], f
                lo, hi = grid[max(i - 1, 0)], grid[min(i + 1, n_grid - 1)]
                if i == 0 or i == n_grid - 1:
                    # a maximum at a bound of the length range: one step inside tells whether it is
                    # the bound itself (the profile falls) or an interior point of the outer cell
                    lam = grid[i] + (2.0 * LENGTH_XTOL if i == 0 else -2.0 * LENGTH_XTOL)
                    mode, k = build_form(lam, t, n, y, v[ref], coords[g], n_coords[g], kernel == 1, lam <= dense_below, sc)
                    counts[mode] += 1
                    p_u, p_f = best_sf2(
                        mode, k, slot, n_coords[g], kernel == 1, kappa[c], n, ld_ref[g], merge_const[c], sc, st_u, u_lo, u_hi
                    )
                    if p_f <= f:
                        if f > b_f:
                            b_lam, b_u, b_f = x_lam, x_u, x_f
                        continue
                    x_lam, x_u, x_f = lam, p_u, p_f
                brent_start(st_l, lo, hi, x_lam, x_f, LENGTH_XTOL)
                while True:
                    lam = brent_propose(st_l)
                    if math.isnan(lam):
                        break
                    mode, k = build_form(lam, t, n, y, v[ref], coords[g], n_coords[g], kernel == 1, lam <= dense_below, sc)
                    counts[mode] += 1
                    if mode == DENSE and lam > dense_below:
                        dense_below = lam
                        counts[2] += 1
                    u, fu = best_sf2(mode, k, slot, n_coords[g], kernel == 1, kappa[c], n, ld_ref[g], merge_const[c], sc, st_u, u_lo, u_hi)
                    if brent_accept(st_l, lam, fu):
                        x_u = u
                if st_l[5] > b_f:
                    b_lam, b_u, b_f = st_l[2], x_u, st_l[5]
            best[combo, 0], best[combo, 1], best[combo, 2] = b_lam, b_u, b_f
    for c in range(2):
        lml_out[c] = -np.inf
        for kernel in range(n_kernels):
            combo = c * n_kernels + kernel
            if best[combo, 2] > lml_out[c]:
                lml_out[c] = best[combo, 2]
                theta_out[c, 0], theta_out[c, 1], theta_out[c, 2] = best[combo, 0], best[combo, 1], float(kernel)


# --------------------------------------------------------------------------------------------
# Posterior at fixed hyperparameters
# --------------------------------------------------------------------------------------------


@njit(**JIT_OPTIONS)
def low_rank_accurate(u, n, v_min):
    """Whether a low-rank posterior at log sf2 u over n samples is accurate (LOW_RANK_NOISE_RATIO)."""
    return math.exp(u) * PIVOT_TOL * n <= LOW_RANK_NOISE_RATIO * v_min


@njit(**JIT_OPTIONS)
def posterior_factor(t, n, lam, u, v_min, tq, sc):
    """The unit-kernel factor of a posterior at log length lam over the samples t[:n] and the query
    times tq: -> its rank r (pivot rows in sc.g, residuals in sc.line[RESID]), or -1 for the dense
    path: when K1's numerical rank is too high, or when the factor's error (entries below
    PIVOT_TOL of sf2 = exp(u)) would not be negligible against the smallest noise v_min (the
    reported LML and the posterior are then accurate to ~1e-6 relative, not just the search's
    1e-3 nats). Depends on times and length only, so coordinates that share both share it."""
    if not low_rank_accurate(u, n, v_min):
        return -1
    h = tq.size
    line = sc.line
    pts = line[PTS]
    for i in range(n):
        pts[i] = t[i]
    for q in range(h):
        pts[n + q] = tq[q]
    total = n + h
    sc.n_runs[POINTS] = find_runs(pts, total, sc.runs[POINTS])
    cap = rank_cap(total)
    r = pivoted_cholesky(pts, total, sc.runs[POINTS], sc.n_runs[POINTS], math.exp(-2.0 * lam), PIVOT_TOL, cap, sc.g, line[RESID])
    return r if r < cap or largest_residual(line[RESID], total) <= PIVOT_TOL else -1


@njit(**JIT_OPTIONS)
def posterior(t, n, y, v, lam, u, trend, tq, rank, mean_out, var_out, prior_out, sc, want_lml=True):
    """Posterior mean and variance of the latent f at the query times tq (h,) of one entry (t, y,
    v (n,)) at log length lam, log sf2 u, SE or trend kernel, with the factor of `posterior_factor`
    (rank; -1: dense Cholesky); prior_out (h,) the prior variance k(t*, t*). -> the LML of the
    samples (without any merge constant; 0 unless want_lml on the low-rank path)."""
    h = tq.size
    s = math.exp(u)
    for q in range(h):
        prior_out[q] = s * (1.0 + (TREND_BIAS + TREND_SLOPE_PER_S2 * tq[q] * tq[q] if trend else 0.0))
    if n == 0:
        for q in range(h):
            mean_out[q] = 0.0
            var_out[q] = prior_out[q]
        return 0.0
    line = sc.line
    if rank >= 0:
        lml = _posterior_low_rank(
            line[PTS],
            n,
            h,
            rank,
            y,
            v,
            s,
            trend,
            mean_out,
            var_out,
            sc.g,
            sc.gw,
            sc.a,
            line[RESID],
            sc.vec[RAW_W, 0],
            line[HV],
            line[HP],
            line[PIVOTS],
            line[LOWER],
            want_lml,
        )
    else:
        sc.n_runs[SAMPLES] = find_runs(t, n, sc.runs[SAMPLES])
        lml = _posterior_dense(
            t,
            n,
            sc.runs[SAMPLES],
            sc.n_runs[SAMPLES],
            y,
            v,
            s,
            math.exp(-2.0 * lam),
            trend,
            tq,
            mean_out,
            var_out,
            sc.a,
            line[HV],
            line[PIVOTS],
            line[LOWER],
        )
    for q in range(h):
        var_out[q] = max(var_out[q], 1e-9 * prior_out[q])
    return lml


@njit(**JIT_OPTIONS)
def _posterior_low_rank(pts, n, h, r, y, v, s, trend, mean_out, var_out, psi, gw, a, resid, wy, b, cb, col, lq, want_lml):
    """f = Psi^T w, w ~ N(0, s I), Psi the r pivot rows (+ 2 trend rows): posterior of w with
    precision A / s, A = I + s Psi_S Sigma^-1 Psi_S^T, mean s A^-1 Psi_S Sigma^-1 y."""
    k = r + (2 if trend else 0)
    if trend:  # rows r, r + 1 of the pivot rows receive the trend features
        sq_b, sq_s = math.sqrt(TREND_BIAS), math.sqrt(TREND_SLOPE_PER_S2)
        for i in range(n + h):
            psi[r, i] = sq_b
            psi[r + 1, i] = sq_s * pts[i]
    inv_v = col  # scratch: 1 / v first, later the query columns
    for i in range(n):
        inv_v[i] = 1.0 / v[i]
        wy[i] = y[i] * inv_v[i]
    for p in range(k):
        src, dst = psi[p], gw[p]
        for i in range(n):
            dst[i] = src[i] * inv_v[i]
    for p in range(k):
        b[p] = dot(gw[p], y, n)
        for q in range(p + 1):
            a[p, q] = s * dot(gw[p], psi[q], n)
        a[p, p] += 1.0
    if not cholesky(a, k):
        return -np.inf
    forward_solve(a, k, b, cb)
    for q in range(h):
        for p in range(k):
            col[p] = psi[p, n + q]
        forward_solve(a, k, col, lq)
        mean_out[q] = s * dot(lq, cb, k)
        var_out[q] = s * dot(lq, lq, k) + s * resid[n + q]
    if not want_lml:
        return 0.0
    logdet_a = 0.0
    for p in range(k):
        logdet_a += math.log(a[p, p])
    ld = 0.0
    for i in range(n):
        ld += math.log(v[i])
    return -0.5 * (dot(y, wy, n) - s * dot(cb, cb, k)) - logdet_a - 0.5 * ld - HALF_LOG_2PI * n


@njit(**JIT_OPTIONS)
def _posterior_dense(t, n, starts, runs, y, v, s, inv_l2, trend, tq, mean_out, var_out, a, z, kq, lq):
    for i in range(n):
        row = a[i]
        se_row(t, starts, runs, t[i], inv_l2, row)
        for j in range(i + 1):
            k = row[j]
            if trend:
                k += TREND_BIAS + TREND_SLOPE_PER_S2 * t[i] * t[j]
            row[j] = s * k
        row[i] += v[i]
    if not cholesky(a, n):
        return -np.inf
    forward_solve(a, n, y, z)
    logdet = 0.0
    for i in range(n):
        logdet += math.log(a[i, i])
    for q in range(tq.size):
        se_row(t, starts, runs, tq[q], inv_l2, kq)
        for i in range(n):
            k = kq[i]
            if trend:
                k += TREND_BIAS + TREND_SLOPE_PER_S2 * tq[q] * t[i]
            kq[i] = s * k
        forward_solve(a, n, kq, lq)
        prior = s * (1.0 + (TREND_BIAS + TREND_SLOPE_PER_S2 * tq[q] * tq[q] if trend else 0.0))
        mean_out[q] = dot(lq, z, n)
        var_out[q] = prior - dot(lq, lq, n)
    return -0.5 * dot(z, z, n) - logdet - HALF_LOG_2PI * n
