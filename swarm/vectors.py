"""3-vector arithmetic over numpy arrays ``(..., 3)`` [world frame], shared by the law and the
desired trajectories. Sums run left to right (x, then y, then z), so that a backend computing
on plain floats in that order gives the same bits."""

from __future__ import annotations

import math

import numpy as np

from swarm.native import accelerated

Array = np.ndarray


def dot(a: Array, b: Array) -> Array:
    """a . b over (..., 3), summed left to right (np.einsum sums in another order)."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def norm(a: Array) -> Array:
    """|a| over (..., 3), as sqrt(dot(a, a))."""
    return np.sqrt(dot(a, a))


#: |a| below which the sum of squares loses digits to float64's subnormals (or is 0).
_TINY = 1e-150


def length(a: Array) -> Array:
    """|a| over (..., 3) for the readings (d_i, distances, errors, peak_u): np.linalg.norm,
    and where the sum of squares overflowed though a is finite (|a| past 1.3e154) or lost its
    digits to underflow (|a| under 1e-150: 1e-300 was 0), the same of a scaled by its largest
    component, so that a finite vector has a finite length unless that length is past
    float64's range, and a vector that is not 0 a length that is not 0. (``norm`` is the
    law's, whose bits a backend repeats.)"""
    a = np.asarray(a, dtype=float)
    with np.errstate(over="ignore", under="ignore"):  # (done again; past float64's range,
        n = np.array(np.linalg.norm(a, axis=-1))  # near 1.8e308, it is inf)
        redo = np.isinf(n) | (n < _TINY)
        if redo.any():
            redo &= np.isfinite(a).all(axis=-1) & (a != 0).any(axis=-1)
            odd = a[redo]
            scale = np.abs(odd).max(axis=-1)
            n[redo] = scale * np.linalg.norm(odd / scale[..., None], axis=-1)
    return n if n.ndim else n[()]


def cross(a: Array, b: Array) -> Array:
    """a x b over (..., 3); numpy's np.cross costs ~50 us per call on 3-vectors, this ~5 us."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    x = a1 * b2 - a2 * b1  # its shape is the broadcast one (np.broadcast_shapes costs ~6 us)
    out = np.empty(x.shape + (3,))
    out[..., 0] = x
    out[..., 1] = a2 * b0 - a0 * b2
    out[..., 2] = a0 * b1 - a1 * b0
    return out


def skew(w: Array) -> Array:
    """w_x, the skew-symmetric matrix with w_x y = w cross y; w is (..., 3), result (..., 3, 3)."""
    w = np.asarray(w, dtype=float)
    out = np.zeros(w.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -w[..., 2], w[..., 1]
    out[..., 1, 0], out[..., 1, 2] = w[..., 2], -w[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -w[..., 1], w[..., 0]
    return out


@accelerated
def all_finite(*arrays: Array) -> bool:
    """Whether every value of every array is finite (neither NaN nor infinite).

    Asked on every tick (the world's state and measurements, each command), so it is cheap:
    a 3-vector's three values are asked one by one, and a larger array's dot product with
    zeros is NaN exactly when some value is not finite (0 x a finite value is 0: no overflow),
    half the cost of np.isfinite(a).all() on the (N, 3) arrays of a run. The C backend
    (swarm.native) checks float64 arrays and lists of floats value by value."""
    for a in arrays:
        if len(a) == 3 and np.ndim(a) == 1:
            if not (_isfinite(a[0]) and _isfinite(a[1]) and _isfinite(a[2])):
                return False
        else:
            flat = np.reshape(a, -1)
            zeros = _ZEROS.get(flat.size)
            if zeros is None:
                zeros = _ZEROS[flat.size] = np.zeros(flat.size)
            if not _isfinite(flat.dot(zeros)):
                return False
    return True


_isfinite = math.isfinite
_ZEROS: dict[int, Array] = {}  # the zeros of all_finite's dot product, by size


def first_not_finite(x: Array) -> int:
    """The first row of x (N, 3) holding a value that is not finite, or -1."""
    bad = np.nonzero(~np.isfinite(np.reshape(x, (-1, 3))).all(axis=1))[0]
    return int(bad[0]) if len(bad) else -1
