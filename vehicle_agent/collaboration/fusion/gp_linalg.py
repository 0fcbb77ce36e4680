"""Compiled (numba) linear algebra of the GP fusers, on one entry (node, coordinate) at a time.

Problems are small (tens to a couple of hundred samples) and numerous, so numpy's per-call
overhead would dominate; each routine is a plain loop nest over caller-owned work arrays.

- `pivoted_cholesky`: a low-rank factor of the unit squared-exponential kernel matrix, to a
  stated tolerance on the residual diagonal (the SE kernel's spectrum decays super-exponentially,
  so at length scales above a few sample spacings the rank is a small fraction of the samples).
- `tridiagonalize`: Householder reduction T = Q^T A Q of a symmetric matrix, with Q^T applied to
  a few vectors. After it, det(I + s A) and x^T (I + s A)^-1 y are O(k) functions of s
  (`tridiagonal_forms`, `tridiagonal_quad_lanes`), which makes the GP marginal likelihood a cheap function of the signal
  variance at a fixed length scale.
- `cholesky` / `forward_solve`: dense factorization for posteriors.
"""

from __future__ import annotations

import math
from typing import TypedDict

import numpy as np
from numba import njit


class JitOptions(TypedDict):
    cache: bool
    nogil: bool


JIT_OPTIONS: JitOptions = {"cache": True, "nogil": True}  # deterministic: no parallel reductions, no fastmath


@njit(**JIT_OPTIONS)
def dot(a, b, n):
    """sum(a[:n] * b[:n]) in four interleaved partial sums (fixed order: deterministic)."""
    s0 = s1 = s2 = s3 = 0.0
    i = 0
    while i + 4 <= n:
        s0 += a[i] * b[i]
        s1 += a[i + 1] * b[i + 1]
        s2 += a[i + 2] * b[i + 2]
        s3 += a[i + 3] * b[i + 3]
        i += 4
    while i < n:
        s0 += a[i] * b[i]
        i += 1
    return (s0 + s1) + (s2 + s3)


@njit(**JIT_OPTIONS)
def se_unit(dt: float, inv_l2: float) -> float:
    """exp(-dt^2 / (2 l^2)), with inv_l2 = 1 / l^2."""
    return math.exp(-0.5 * dt * dt * inv_l2)


RUN_TOL_S = 1e-14  # a point belongs to a uniform run if within this of the run's ideal grid
REANCHOR_STEPS = 16  # `se_row` recomputes one exact value per this many steps along a run


@njit(**JIT_OPTIONS)
def find_runs(t, n, starts):
    """Split t[:n] into maximal runs on uniform grids (t_a + k dt within RUN_TOL_S; sender
    forecasts and query horizons are such runs): starts[:runs + 1] their boundaries -> runs."""
    runs = 0
    a = 0
    while a < n:
        b = a + 1
        if b < n:
            dt = t[b] - t[a]
            b += 1
            while b < n and abs(t[b] - (t[a] + (b - a) * dt)) <= RUN_TOL_S:
                b += 1
            if b - a == 2 and b < n:  # a pair that does not continue: leave its second point to the next run
                b -= 1
        starts[runs] = a
        runs += 1
        a = b
    starts[runs] = n
    return runs


@njit(**JIT_OPTIONS)
def se_row(t, starts, runs, tp, inv_l2, out):
    """out[i] = exp(-(t[i] - tp)^2 / (2 l^2)) over the runs of `find_runs`. Along a run on the grid
    t_a + k dt consecutive values differ by a factor that itself changes by exp(-dt^2 / l^2) per
    step, so a run costs a few exponentials (from its point nearest tp outwards, one exact value
    every REANCHOR_STEPS), not one per point: relative error below 1e-13 (grid deviations up to
    RUN_TOL_S included, at the shortest length of the bounds)."""
    half = 0.5 * inv_l2
    for q in range(runs):
        a, b = starts[q], starts[q + 1]
        m = b - a
        if m <= 3:
            for i in range(a, b):
                d = t[i] - tp
                out[i] = math.exp(-half * d * d)
            continue
        dt = (t[b - 1] - t[a]) / (m - 1)
        # the nearest point to tp, then outwards both ways on the ideal grid
        c = int(round((tp - t[a]) / dt)) if dt > 0.0 else 0
        c = min(max(c, 0), m - 1)
        step2 = math.exp(-dt * dt * inv_l2)
        k = c
        while k < m:  # forwards from c
            d = t[a] + k * dt - tp
            val = math.exp(-half * d * d)
            out[a + k] = val
            ratio = math.exp(-half * dt * (2.0 * d + dt))
            stop = min(m, k + REANCHOR_STEPS)
            k += 1
            while k < stop:
                val *= ratio
                ratio *= step2
                out[a + k] = val
                k += 1
        k = c - 1
        while k >= 0:  # backwards from c - 1
            d = t[a] + k * dt - tp
            val = math.exp(-half * d * d)
            out[a + k] = val
            ratio = math.exp(half * dt * (2.0 * d - dt))
            stop = max(-1, k - REANCHOR_STEPS)
            k -= 1
            while k > stop:
                val *= ratio
                ratio *= step2
                out[a + k] = val
                k -= 1


@njit(**JIT_OPTIONS)
def pivoted_cholesky(t, n, starts, runs, inv_l2, tol, rmax, g, resid):
    """Greedy (largest residual first) pivoted Cholesky of the unit SE kernel over t[:n] (runs of
    `find_runs` in starts).

    Writes r rows g[:r, :n] with K1 ~= g^T g and the residual diagonal resid[:n] = diag(K1 - g^T g)
    (every entry of the residual matrix is bounded by the largest residual diagonal, a PSD
    matrix's property). Stops when every residual is <= tol, or after rmax pivots -> r. A
    caller that gets r == rmax with a residual above tol must not use the factor."""
    for i in range(n):
        resid[i] = 1.0
    r = 0
    p = 0  # every residual is 1: the first point pivots
    largest = 1.0 if n > 0 else 0.0
    while r < rmax and largest > tol:
        row = g[r]
        se_row(t, starts, runs, t[p], inv_l2, row)
        for k in range(r):
            c = g[k, p]
            if c != 0.0:
                gk = g[k]
                for i in range(n):
                    row[i] -= c * gk[i]
        inv = 1.0 / math.sqrt(largest)
        resid[p] = 0.0
        row[p] = largest  # exactly: its scaled value is then sqrt(largest)
        # scale, update the residuals and find the next pivot in one pass
        nxt, largest = 0, -1.0
        for i in range(n):
            x = row[i] * inv
            row[i] = x
            ri = max(resid[i] - x * x, 0.0)
            resid[i] = ri
            if ri > largest:
                largest, nxt = ri, i
        resid[p] = 0.0
        p = nxt
        r += 1
    return r


@njit(**JIT_OPTIONS)
def largest_residual(resid, n):
    out = 0.0
    for i in range(n):
        out = max(out, resid[i])
    return out


@njit(**JIT_OPTIONS)
def tridiagonalize(a, k, vecs, n_vecs, diag, off, v, p):
    """Householder reduction of the symmetric a[:k, :k] (lower triangle read, destroyed) to the
    tridiagonal T = Q^T a Q: diag[:k], off[:k-1]; vecs[:n_vecs, :k] are replaced by Q^T vecs.
    v, p: (k,) scratch. About (2/3) k^3 multiply-adds; the symmetric product accumulates in four
    independent partial sums (a fixed order: deterministic, and not bound by one add's latency)."""
    for j in range(k - 2):
        m = k - j - 1
        o = j + 1
        x0 = a[o, j]
        tail = 0.0
        for i in range(o + 1, k):
            tail += a[i, j] * a[i, j]
        if tail <= 1e-300:  # already tridiagonal in this column
            off[j] = x0
            continue
        norm = math.sqrt(x0 * x0 + tail)
        alpha = -norm if x0 >= 0.0 else norm
        v[0] = x0 - alpha
        for i in range(1, m):
            v[i] = a[o + i, j]
        tau = 2.0 / (v[0] * v[0] + tail)
        # p = tau A' v, A' = a[o:, o:] from its lower triangle: row i holds A'[i, :i + 1]
        for i in range(m):
            p[i] = 0.0
        for i in range(m):
            row = a[o + i]
            vi = v[i]
            s0 = s1 = s2 = s3 = 0.0
            q = 0
            while q + 4 <= i:
                x0_, x1_, x2_, x3_ = row[o + q], row[o + q + 1], row[o + q + 2], row[o + q + 3]
                s0 += x0_ * v[q]
                s1 += x1_ * v[q + 1]
                s2 += x2_ * v[q + 2]
                s3 += x3_ * v[q + 3]
                p[q] += x0_ * vi
                p[q + 1] += x1_ * vi
                p[q + 2] += x2_ * vi
                p[q + 3] += x3_ * vi
                q += 4
            while q < i:
                x = row[o + q]
                s0 += x * v[q]
                p[q] += x * vi
                q += 1
            p[i] += (s0 + s1) + (s2 + s3) + row[o + i] * vi
        half = 0.0
        for i in range(m):
            p[i] *= tau
            half += v[i] * p[i]
        half *= 0.5 * tau
        for i in range(m):
            p[i] -= half * v[i]
        # A' -= v p^T + p v^T (lower triangle)
        for i in range(m):
            row = a[o + i]
            vi, pi = v[i], p[i]
            for q in range(i + 1):
                row[o + q] -= vi * p[q] + pi * v[q]
        off[j] = alpha
        for w in range(n_vecs):
            vec = vecs[w]
            acc = 0.0
            for i in range(m):
                acc += v[i] * vec[o + i]
            acc *= tau
            for i in range(m):
                vec[o + i] -= acc * v[i]
    if k >= 2:
        off[k - 2] = a[k - 1, k - 2]
    for i in range(k):
        diag[i] = a[i, i]


@njit(**JIT_OPTIONS)
def tridiagonal_forms(diag, off, k, s, rhs, rows, n_rhs, gram, x, pivots, lower):
    """Quadratic forms of (I + s T)^-1, T = tridiag(off, diag, off) of size k: gram[p, q] =
    rhs[rows[p]]^T (I + s T)^-1 rhs[rows[q]] for p, q < n_rhs, by LDL^T with forward substitution
    only (a^T (L D L^T)^-1 b = (L^-1 a)^T D^-1 (L^-1 b)); I + s T is positive definite for s >= 0,
    T being positive semidefinite here. x: (n_rhs, k), pivots, lower: (k,) scratch.
    -> log det(I + s T), or -inf when a pivot is not positive."""
    logdet = 0.0
    prod = 1.0
    for i in range(k):
        d = 1.0 + s * diag[i]
        if i > 0:
            e = s * off[i - 1]
            lower[i] = e / pivots[i - 1]
            d -= lower[i] * e
        if not d > 0.0:
            return -np.inf
        pivots[i] = d
        prod *= d
        if prod > 1e150:  # one log per block of pivots (each >= 1), never out of range
            logdet += math.log(prod)
            prod = 1.0
    logdet += math.log(prod)
    for j in range(n_rhs):
        xj = x[j]
        b = rhs[rows[j]]
        xj[0] = b[0]
        for i in range(1, k):
            xj[i] = b[i] - lower[i] * xj[i - 1]
    for p in range(n_rhs):
        for q in range(p + 1):
            acc = 0.0
            for i in range(k):
                acc += x[p, i] * x[q, i] / pivots[i]
            gram[p, q] = acc
            gram[q, p] = acc
    return logdet


N_LANES = 16  # `tridiagonal_quad_lanes`: values of s evaluated together
LANE_S, LANE_LOGDET, LANE_QUAD, LANE_PIVOT, LANE_X, LANE_PROD, LANE_OK = 0, 1, 2, 3, 4, 5, 6  # rows of its lanes array


@njit(**JIT_OPTIONS)
def tridiagonal_quad_lanes(diag, off, k, n_s, z, lanes):
    """`tridiagonal_forms` for one vector z and n_s <= N_LANES values of s at once (lanes (7,
    N_LANES), row LANE_S): -> lanes[LANE_LOGDET, j] = log det(I + s_j T) and lanes[LANE_QUAD, j] =
    z^T (I + s_j T)^-1 z (-inf and NaN where a pivot is not positive). The lanes' recurrences are
    independent, so they overlap in the pipeline instead of each waiting on its own chain of
    divisions; a lane's arithmetic is that of `tridiagonal_forms`, bit for bit."""
    s, logdet, quad = lanes[LANE_S], lanes[LANE_LOGDET], lanes[LANE_QUAD]
    pivots, xs, prod, ok = lanes[LANE_PIVOT], lanes[LANE_X], lanes[LANE_PROD], lanes[LANE_OK]
    for j in range(n_s):
        logdet[j], quad[j], prod[j], ok[j] = 0.0, 0.0, 1.0, 1.0
    for i in range(k):
        di, zi = diag[i], z[i]
        oi = off[i - 1] if i > 0 else 0.0
        for j in range(n_s):
            sj = s[j]
            d = 1.0 + sj * di
            if i > 0:
                e = sj * oi
                low = e / pivots[j]
                d -= low * e
                xs[j] = zi - low * xs[j]
            else:
                xs[j] = zi
            if not d > 0.0:
                ok[j] = 0.0
                d = 1.0
            pivots[j] = d
            pj = prod[j] * d
            if pj > 1e150:
                logdet[j] += math.log(pj)
                pj = 1.0
            prod[j] = pj
            quad[j] += xs[j] * xs[j] / d  # in index order, as `tridiagonal_forms` sums it
    for j in range(n_s):
        logdet[j] += math.log(prod[j])
        if ok[j] == 0.0:
            logdet[j] = -np.inf
            quad[j] = np.nan


@njit(**JIT_OPTIONS)
def cholesky(a, n):
    """In-place lower Cholesky factor of a[:n, :n] (lower triangle read) -> False if not PD."""
    for i in range(n):
        row_i = a[i]
        for j in range(i + 1):
            row_j = a[j]
            acc = row_i[j]
            for q in range(j):
                acc -= row_i[q] * row_j[q]
            if i == j:
                if not acc > 0.0:
                    return False
                row_i[i] = math.sqrt(acc)
            else:
                row_i[j] = acc / row_j[j]
    return True


@njit(**JIT_OPTIONS)
def forward_solve(chol, n, b, out):
    """out = L^-1 b for the lower factor chol[:n, :n]."""
    for i in range(n):
        acc = b[i]
        row = chol[i]
        for q in range(i):
            acc -= row[q] * out[q]
        out[i] = acc / row[i]
