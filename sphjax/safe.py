"""Gradient-safe division and norm: the one place every normalisation goes through.

Reverse mode differentiates both branches of a ``jnp.where``. A Shepard denominator
``d = sum_b W_ab`` that is positive but tiny (a lone neighbour at r just under the
support: W ~ 1e-26 in float32) gives a finite ``n / d`` forward, but the backward pass
forms ``-n / d**2``, whose ``d**2`` underflows to 0: inf * 0 = NaN in every gradient
(the float32 no-slip walls of issue 26). ``safe_divide`` treats any ``d <= floor`` as no
denominator at all, in the value and the gradient alike (the "double where"). The default
floor is the smallest denominator whose square is still a normal number of the dtype
(``tiny_denominator``: 4.4e-19 in float32, 6e-154 in float64), so the forward result
changes only where the backward pass would have been NaN: a wall particle that sees the
fluid through a weight of 1e-10 of the kernel's peak keeps using it.

``safe_norm`` is |x| with a zero (not NaN) gradient at x = 0, where sqrt' is infinite.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np


def tiny_denominator(dtype) -> float:
    """The smallest d whose d**2 (reverse mode of n / d) is a normal number, x4."""
    return 4.0 * float(np.sqrt(np.finfo(dtype).tiny))


def safe_divide(num, den, floor=None, fallback=0.0):
    """``num / den`` where ``den > floor``, ``fallback`` elsewhere, with finite gradients
    on both sides (the denominator that reaches the division is never below ``floor``;
    default ``tiny_denominator`` of ``den``'s dtype). Broadcasts like ``num / den``; give
    ``den[..., None]`` for a vector ``num``."""
    den = jnp.asarray(den)
    floor = tiny_denominator(den.dtype) if floor is None else floor
    ok = den > floor
    return jnp.where(ok, num / jnp.where(ok, den, 1.0), fallback)


def safe_sqrt(x):
    """sqrt(x) for x >= 0, 0 with a zero gradient at x = 0."""
    ok = x > 0
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, x, 1.0)), 0.0)


def safe_norm(x, axis=-1):
    """Euclidean norm along ``axis``, with a zero gradient at the zero vector."""
    return safe_sqrt(small_sum(x * x, axis))


def small_sum(x, axis=-1):
    """``jnp.sum(x, axis)``; over an axis of at most 4 (the components of a vector) as
    adds of its slices: XLA's CPU reduction over such a short axis of a pair array is
    several times slower than the adds (``benchmarks/bench_ops.py`` lists a rates
    pass's ops)."""
    size = x.shape[axis]
    if size > 4:
        return jnp.sum(x, axis=axis)
    parts = [jnp.take(x, k, axis=axis) for k in range(size)]
    total = parts[0]
    for part in parts[1:]:
        total = total + part
    return total
