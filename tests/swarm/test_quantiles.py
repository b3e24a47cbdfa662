"""swarm.quantiles.percentiles against np.percentile, the reference it stands for."""

from __future__ import annotations

import math
import struct
import subprocess
import sys

import numpy as np
import pytest

from swarm.quantiles import percentiles

QS = (0, 1, 10, 25, 50, 62.5, 90, 99, 99.9, 100)


@pytest.mark.parametrize("n", [1, 2, 3, 7, 100, 1001])
def test_the_same_bits_as_numpy_on_values(n: int) -> None:
    rng = np.random.default_rng(n)
    for x in (rng.normal(size=n), rng.exponential(size=n) * 1e-3, np.round(rng.normal(size=n))):
        assert percentiles(x, QS) == [float(q) for q in np.percentile(x, QS)]


def test_the_same_bits_as_numpy_on_a_histogram() -> None:
    rng = np.random.default_rng(3)
    for _ in range(50):
        values = rng.choice(np.arange(40) * 0.01, size=rng.integers(1, 30), replace=False)
        counts = rng.integers(0, 9, size=values.size)
        counts[0] = max(counts[0], 1)
        expanded = np.repeat(values, counts)
        assert percentiles(values, QS, counts) == [float(q) for q in
                                                   np.percentile(expanded, QS)]


@pytest.mark.parametrize("x", [[np.inf], [-np.inf], [1.0, np.inf], [-np.inf, 1.0], [-0.0],
                               [0.0, -0.0], [-0.0, -0.0, 5.0]])
def test_the_same_bits_as_numpy_at_the_ends_infinities_and_signed_zeros(x) -> None:
    with np.errstate(invalid="ignore"):
        want = [float(q) for q in np.percentile(x, QS)]
    assert [struct.pack("<d", p) for p in percentiles(x, QS)] == \
        [struct.pack("<d", w) for w in want]


def test_nan_gives_nan_and_no_values_is_an_error() -> None:
    assert all(math.isnan(p) for p in percentiles([1.0, math.nan], (50, 99)))
    assert all(math.isnan(p) for p in np.percentile([1.0, math.nan], (50, 99)))
    with pytest.raises(ValueError):
        percentiles([], (50,))
    with pytest.raises(ValueError):
        percentiles([1.0, 2.0], (50,), [0, 0])


def test_it_leaves_numpy_ma_unimported() -> None:
    """What it is for: np.percentile imports numpy.ma (1.3 MB in every process)."""
    code = ("import sys; from swarm.quantiles import percentiles; percentiles([1.0, 2.0], (50,));"
            " print('numpy.ma' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_named_keys_them_as_summary_json_does() -> None:
    from swarm.quantiles import named

    x, counts = [0.5, 0.1, 0.3], [2, 1, 4]
    assert named(x, counts=counts) == dict(zip(("p50", "p90", "p99"),
                                               percentiles(x, (50, 90, 99), counts)))
    assert list(named(x, (50, 99))) == ["p50", "p99"]
