"""Percentiles of the figures a run reports (message ages, tick lateness): numpy's linear
percentile, to the same bits, of values each given once or with a count.

``np.percentile`` imports ``numpy.ma`` on its first call (its generic quantile machinery asks
whether the array is masked), 1.3 MB of resident memory in every process that summarizes its
links at its end; this sorts and interpolates as numpy's ``method="linear"`` does, and takes a
histogram as it is (values and their counts) instead of repeating each value.
"""

from __future__ import annotations

import math
from typing import Iterable, Sequence

import numpy as np


def percentiles(values: Sequence[float] | np.ndarray, qs: Iterable[float],
                counts: Sequence[int] | np.ndarray | None = None) -> list[float]:
    """``np.percentile(x, qs)`` (each q in [0, 100]) as floats, where x holds each of
    ``values`` ``counts`` times (default: once). NaN for every q if a value is NaN; raises
    ValueError on no values."""
    v = np.asarray(values, dtype=float).reshape(-1)
    c = (np.ones(v.size, dtype=np.int64) if counts is None
         else np.asarray(counts, dtype=np.int64).reshape(-1))
    if v.size != c.size:
        raise ValueError(f"{v.size} values and {c.size} counts")
    keep = c > 0
    v, c = v[keep], c[keep]
    if not v.size:
        raise ValueError("percentiles of no values")
    qs = [float(q) for q in qs]
    if np.isnan(v).any():
        return [math.nan] * len(qs)
    order = np.argsort(v, kind="stable")
    v = v[order]
    ends = np.cumsum(c[order])  # the index, in x sorted, past each value's last copy
    n = int(ends[-1])
    out = []
    with np.errstate(invalid="ignore"):  # (inf - inf: NaN, as numpy gives)
        for q in qs:
            out.append(_interpolated(v, ends, n, q))
    return out


def named(values: Sequence[float] | np.ndarray, qs: Iterable[float] = (50, 90, 99),
          counts: Sequence[int] | np.ndarray | None = None) -> dict[str, float]:
    """percentiles(values, qs, counts) keyed as summary.json has them: {"p50": ..., ...}."""
    qs = list(qs)
    return {f"p{q:g}": p for q, p in zip(qs, percentiles(values, qs, counts))}


def _interpolated(v: np.ndarray, ends: np.ndarray, n: int, q: float) -> float:
    """numpy's linear percentile q of n values, whose distinct ones sorted are ``v`` and the
    copies of each end at ``ends`` in their sorted order."""
    h = (n - 1) * (q / 100)  # numpy's virtual index
    if h >= n - 1:  # numpy's last value, through its interpolation (inf - inf is NaN)
        a = b = v[-1]
        t = h + 1
    else:
        lo = math.floor(h)
        a, b = v[np.searchsorted(ends, [lo, lo + 1], side="right")]
        t = h - lo
    diff = b - a  # numpy's _lerp, which is exact at both ends
    return float(b - diff * (1 - t) if t >= 0.5 else a + diff * t)
