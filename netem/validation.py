"""Check recorded deliveries against the channel model: exact delay quantiles of a packet-size
mix, binomial acceptance intervals for drops, and a per-size-class comparison for metrics.json.

The delay of a packet of b bytes is s * (k*b + X) with ln X ~ N(mu, sigma^2) and s the delay
scale, so the delay of a random packet of a recorded size mix is a mixture of shifted log-normals; its quantile is the
root of the mixture CDF minus q, bracketed by the smallest and largest per-size quantiles.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from netem.params import ChannelParams

PAPER_PARAMS = ChannelParams()


def size_class_labels(params: ChannelParams | None = None) -> tuple[str, ...]:
    """Labels of the drop size classes: ("<=400", "400-900", ">900") for the paper's."""
    bounds = [bound for bound, _ in (params or PAPER_PARAMS).drop_classes]
    labels = []
    for index, bound in enumerate(bounds):
        lower = bounds[index - 1] if index else None
        if lower is None:
            labels.append("all" if math.isinf(bound) else f"<={bound:g}")
        else:
            labels.append(f">{lower:g}" if math.isinf(bound) else f"{lower:g}-{bound:g}")
    return tuple(labels)


def size_class_index(sizes_bytes: np.ndarray, params: ChannelParams | None = None) -> np.ndarray:
    """(N,) index of the drop size class of every size (class i holds bound[i-1] < b <= bound[i])."""
    bounds = np.array([bound for bound, _ in (params or PAPER_PARAMS).drop_classes])
    return np.searchsorted(bounds, np.asarray(sizes_bytes, dtype=np.float64), side="left")


def size_class(size_bytes: float, params: ChannelParams | None = None) -> str:
    """The drop size class of one packet size: "<=400", "400-900" or ">900" for the paper's."""
    return size_class_labels(params)[int(size_class_index(np.array([size_bytes]), params)[0])]


def model_delay_quantile_ms(sizes_bytes: np.ndarray, q: float, params: ChannelParams | None = None) -> float:
    """Exact quantile q of the model's delay (ms) of a packet drawn uniformly from `sizes_bytes`.

    0 when the model's delay is off. Raises ValueError on empty sizes or q outside (0, 1).
    """
    params = params or PAPER_PARAMS
    if not 0.0 < q < 1.0:
        raise ValueError(f"quantile q must be in (0, 1), got {q}")
    sizes = np.asarray(sizes_bytes, dtype=np.float64).ravel()
    if sizes.size == 0:
        raise ValueError("model_delay_quantile_ms needs at least one packet size")
    if not np.all(np.isfinite(sizes)) or np.any(sizes < 0):
        raise ValueError("packet sizes must be finite and non-negative")
    if not params.delay_enabled or params.delay_scale == 0.0:
        return 0.0
    from scipy import optimize, stats  # here, not at import: scipy.stats costs ~1.5 s, and most runs have no channel to check

    unique, counts = np.unique(sizes, return_counts=True)
    weights = counts / counts.sum()
    # s * (k*b + X) = s*k*b + s*X, and s*X is log-normal with ln(s*X) ~ N(mu + ln s, sigma^2).
    shifts_ms = params.delay_scale * params.k_ms_per_byte * unique
    jitter = stats.lognorm(s=params.lognormal_sigma, scale=params.delay_scale * math.exp(params.lognormal_mu))
    per_size_ms = shifts_ms + jitter.ppf(q)
    lo, hi = float(per_size_ms.min()), float(per_size_ms.max())
    if hi - lo <= 1e-12 * max(1.0, hi):  # one size (or sizes too close to matter): closed form
        return hi

    def cdf_minus_q(t_ms: float) -> float:
        return float(np.dot(weights, jitter.cdf(t_ms - shifts_ms))) - q

    # The mixture CDF at lo is <= q and at hi >= q: every component's CDF crosses q in [lo, hi].
    return float(optimize.brentq(cdf_minus_q, lo, hi, xtol=1e-10, rtol=1e-12))


def drop_interval(n: int, p: float, confidence: float = 0.99) -> tuple[float, float]:
    """Central binomial acceptance interval of the drop *rate* of n packets with drop
    probability p: a measured rate outside it rejects the model at 1 - confidence.
    n = 0 gives (0, 1) (nothing to test)."""
    if n < 0:
        raise ValueError(f"n must be non-negative, got {n}")
    if not 0.0 <= p <= 1.0:
        raise ValueError(f"p must be in [0, 1], got {p}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    if n == 0:
        return 0.0, 1.0
    from scipy import stats

    lo, hi = stats.binom.interval(confidence, n, p)
    return float(lo) / n, float(hi) / n


def _rel_err(measured: float, model: float) -> float | None:
    if model > 0:
        return (measured - model) / model
    return 0.0 if measured == 0 else None


def _delay_stats(sizes: np.ndarray, delays: np.ndarray, params: ChannelParams, tolerance: float, min_samples: int) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for q, key in ((0.5, "p50"), (0.95, "p95")):
        if delays.size == 0:
            out.update({f"measured_{key}_ms": None, f"model_{key}_ms": None, f"rel_err_{key}": None, f"{key}_pass": None})
            continue
        measured = float(np.quantile(delays, q))
        model = model_delay_quantile_ms(sizes, q, params)
        err = _rel_err(measured, model)
        # Too few samples: the empirical quantile's own scatter exceeds the tolerance, no verdict.
        verdict = None if delays.size < min_samples else bool(err is not None and abs(err) <= tolerance)
        out.update({f"measured_{key}_ms": measured, f"model_{key}_ms": model, f"rel_err_{key}": err, f"{key}_pass": verdict})
    return out


def _drop_stats(sizes: np.ndarray, dropped: np.ndarray, params: ChannelParams, confidence: float) -> dict[str, Any]:
    n = int(sizes.size)
    if n == 0:
        return {"measured_drop_rate": None, "model_drop_rate": None, "drop_interval": None, "drop_pass": None}
    measured = float(dropped.mean())
    # Mean of the per-packet probabilities (all equal within one drop class). Over mixed classes
    # the count is Poisson-binomial, whose variance is below the binomial's: the interval is conservative.
    unique, counts = np.unique(sizes, return_counts=True)
    model = float(np.dot([params.drop_probability(b) for b in unique], counts) / n)
    lo, hi = drop_interval(n, model, confidence)
    return {"measured_drop_rate": measured, "model_drop_rate": model, "drop_interval": [lo, hi], "drop_pass": bool(lo <= measured <= hi)}


def compare_with_model(
    sizes_bytes: np.ndarray,
    delays_ms: np.ndarray,
    dropped: np.ndarray,
    params: ChannelParams | None = None,
    *,
    tolerance: float = 0.05,
    confidence: float = 0.99,
    min_samples: int = 100,
    out_of_range: np.ndarray | None = None,
) -> dict[str, Any]:
    """Measured vs model delay quantiles and drop rates, per drop size class and over all packets.

    sizes_bytes, delays_ms, dropped: (N,) per packet that reached the channel's random draws, i.e.
    in range (leave out `out_of_range` losses, or pass their (N,) mask as `out_of_range`);
    `dropped` is True for reason "dropped"; delays_ms of dropped and out-of-range packets are
    ignored (NaN or -1 is fine), those of delivered ones must be finite.
    Returns a JSON-friendly dict:
      {"classes": {label: stats}, "all": stats, "pass": bool, "tolerance", "confidence", "min_samples"}
    where stats = n, n_delivered, n_dropped, measured/model p50 and p95 (ms, of delivered packets),
    rel_err_p50/p95, p50_pass/p95_pass (|rel_err| <= tolerance; None below min_samples delivered),
    measured/model drop rate, drop_interval [lo, hi] (binomial, `confidence`), drop_pass.
    "pass" is True when no flag of any class is False.
    """
    params = params or PAPER_PARAMS
    sizes = np.asarray(sizes_bytes, dtype=np.float64).ravel()
    delays = np.asarray(delays_ms, dtype=np.float64).ravel()
    lost = np.asarray(dropped, dtype=bool).ravel()
    if not sizes.size == delays.size == lost.size:
        raise ValueError(f"sizes_bytes, delays_ms and dropped must have the same length, got {sizes.size}, {delays.size}, {lost.size}")
    if out_of_range is not None:
        in_range = ~np.asarray(out_of_range, dtype=bool).ravel()
        if in_range.size != sizes.size:
            raise ValueError(f"out_of_range must have the length of sizes_bytes ({sizes.size}), got {in_range.size}")
        sizes, delays, lost = sizes[in_range], delays[in_range], lost[in_range]
    if not np.all(np.isfinite(delays[~lost])):
        raise ValueError("delays_ms must be finite for every delivered (not dropped) packet")

    def group(mask: np.ndarray) -> dict[str, Any]:
        delivered = mask & ~lost
        stats_ = {"n": int(mask.sum()), "n_delivered": int(delivered.sum()), "n_dropped": int((mask & lost).sum())}
        stats_.update(_delay_stats(sizes[delivered], delays[delivered], params, tolerance, min_samples))
        stats_.update(_drop_stats(sizes[mask], lost[mask], params, confidence))
        return stats_

    index = size_class_index(sizes, params)
    classes = {label: group(index == k) for k, label in enumerate(size_class_labels(params))}
    overall = group(np.ones(sizes.size, dtype=bool))
    flags = [g[f] for g in (*classes.values(), overall) for f in ("p50_pass", "p95_pass", "drop_pass")]
    return {
        "classes": classes,
        "all": overall,
        "pass": all(flag is not False for flag in flags),
        "tolerance": tolerance,
        "confidence": confidence,
        "min_samples": min_samples,
    }
