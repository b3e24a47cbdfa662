"""swarm.law.checked: what a user's law may return. Numpy turns strings, None, booleans and
other shapes into numbers or into 3 values; the law's result is refused instead."""

from __future__ import annotations

from decimal import Decimal

import numpy as np
import pytest

from swarm.law import LawError, checked

GOOD = [
    ([1.0, 2.0, 3.0], [1.0, 2.0, 3.0]),
    ((1, 2, 3), [1.0, 2.0, 3.0]),
    (np.array([1, 2, 3], dtype=np.int32), [1.0, 2.0, 3.0]),
    (np.array([0.5, 0.0, -1.0], dtype=np.float32), [0.5, 0.0, -1.0]),
    ([np.float64(1.0), np.int64(2), 3.0], [1.0, 2.0, 3.0]),
    ([Decimal("1.5"), 0, 0], [1.5, 0.0, 0.0]),  # a number of another type (its __float__)
]

BAD = [
    (["1", "2", "3"], "returned ['1', '2', '3']"),
    ([None, 0.0, 0.0], "returned [None, 0.0, 0.0]"),
    (None, "returned None"),
    ([True, False, False], "returned [True, False, False]"),
    ([np.True_, 0.0, 0.0], "returned [np.True_, 0.0, 0.0]"),
    ([[0.0, 0.0, 0.0]], "returned [[0.0, 0.0, 0.0]]"),
    (np.zeros((3, 1)), "returned [[0.] [0.] [0.]]"),
    (np.zeros((1, 3)), "returned [[0. 0. 0.]]"),
    ([1.0, 2.0], "returned [1.0, 2.0]"),
    (3.0, "returned 3.0"),
    ([1 + 0j, 0, 0], "returned [(1+0j), 0, 0]"),
    ({"u": [0, 0, 0]}, "returned {'u': [0, 0, 0]}"),
    (np.array(["a", "b", "c"]), "returned ['a' 'b' 'c']"),
]


@pytest.mark.parametrize("out, u", GOOD, ids=[repr(o)[:30] for o, _ in GOOD])
def test_three_real_numbers_are_taken_as_float64(out, u) -> None:
    got = checked(out)
    assert got.dtype == np.float64 and got.tolist() == u


@pytest.mark.parametrize("out, what", BAD, ids=[repr(o)[:30] for o, _ in BAD])
def test_anything_else_is_the_laws_failure_naming_what_it_returned(out, what) -> None:
    with pytest.raises(LawError) as err:
        checked(out)
    assert err.value.what == what and err.value.detail == "expected 3 numbers"


def test_numbers_that_are_not_finite_are_not_its_failure() -> None:
    """(They are the run's divergence: agents.agent.)"""
    assert np.isnan(checked([np.nan, 0.0, 0.0])[0]) and np.isinf(checked((np.inf, 0, 0))[0])


def test_a_masked_value_is_no_number() -> None:
    """np.asarray of a masked array is its data, the masked values included: they were taken
    as the law's command. A masked value is NaN now (the run diverges there)."""
    u = checked(np.ma.masked_array([1.0, 2.0, 3.0], mask=[False, True, False]))
    assert u[0] == 1.0 and np.isnan(u[1]) and u[2] == 3.0
    assert checked(np.ma.masked_array([1, 2, 3])).tolist() == [1.0, 2.0, 3.0]
