"""Latency histograms (HdrHistogram) and the ratios between a figure and its baseline."""

from __future__ import annotations

import numpy as np
from hdrh.histogram import HdrHistogram

PERCENTILES = (("p50", 50.0), ("p90", 90.0), ("p99", 99.0), ("p99.9", 99.9))
MAX_NS = 10_000_000_000


def new_histogram() -> HdrHistogram:
    """Nanosecond values from 1 ns to 10 s, 3 significant digits."""
    return HdrHistogram(1, MAX_NS, 3)


def summarize(h: HdrHistogram, unit_ns: float = 1000.0) -> dict[str, float]:
    """p50/p90/p99/p99.9/max and count of a histogram of ns values, in ``unit_ns`` units (us)."""
    if h.get_total_count() == 0:
        return {"count": 0}
    out = {name: h.get_value_at_percentile(p) / unit_ns for name, p in PERCENTILES}
    out["max"] = h.get_max_value() / unit_ns
    out["count"] = h.get_total_count()
    return out


def ratio(measured: dict[str, float], baseline: dict[str, float], key: str = "p99") -> float | None:
    """measured[key] / baseline[key], or None when either is missing or the baseline is 0."""
    a, b = measured.get(key), baseline.get(key)
    if a is None or b is None or b <= 0:
        return None
    return a / b


def finite(values: np.ndarray) -> np.ndarray:
    """The finite values (a NaN row is a cycle without that figure, e.g. no SENSOR)."""
    return values[np.isfinite(values)]


def spread(a: dict[str, float], b: dict[str, float], key: str = "p99") -> float | None:
    """How far apart two measurements of the same thing are: the larger ``key`` over the
    smaller (>= 1; None if either is missing or zero). For a baseline's own two halves
    (even and odd blocks) it is the noise floor of a ratio taken in the same run."""
    hi, lo = ratio(a, b, key), ratio(b, a, key)
    return None if hi is None or lo is None else max(hi, lo)


def histogram_of(values_ns: np.ndarray) -> HdrHistogram:
    h = new_histogram()
    for v in np.clip(np.asarray(values_ns, dtype=np.int64), 1, MAX_NS):
        h.record_value(int(v))
    return h


def write_hgrm(h: HdrHistogram, path: str) -> None:
    """HdrHistogram percentile distribution, values in microseconds."""
    with open(path, "wb") as fh:  # hdrh writes bytes
        h.output_percentile_distribution(fh, 1000.0)
