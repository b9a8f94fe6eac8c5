"""Wendland C2 smoothing kernel (seed paper, eq. 13).

Convention: ``h`` is the *support radius* (``q = r / h <= 1``), as in eq. 13.
The normalisation is 7 / (pi h^2) in 2D and 21 / (2 pi h^3) in 3D.

The gradient is returned as a scalar factor ``F(r)`` with ``grad_a W_ab = F(r_ab) x_ab``
(``x_ab = x_a - x_b``). Because ``dW/dr / r`` is a polynomial in ``q`` for Wendland C2,
``F`` has no division by ``r`` and is finite (and differentiable) at ``r = 0``.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np


def normalisation(h: float, dim: int) -> float:
    """Kernel constant alpha_d with support radius ``h`` (1/m^dim)."""
    if dim == 2:
        return 7.0 / (math.pi * h**2)
    if dim == 3:
        return 21.0 / (2.0 * math.pi * h**3)
    raise ValueError(f"dimension must be 2 or 3, got {dim}")


def _shape(q):
    """(1 - q)^4 (1 + 4 q): eq. 13 without its constant, for q already clipped to [0, 1]
    (plain arithmetic, so it serves JAX and NumPy arrays alike)."""
    return (1.0 - q) ** 4 * (1.0 + 4.0 * q)


def w(r, h: float, dim: int):
    """W(r, h) = alpha (1 - q)^4 (1 + 4 q) for q = r/h <= 1, else 0 (eq. 13)."""
    return normalisation(h, dim) * _shape(jnp.clip(r / h, 0.0, 1.0))


def w_numpy(r, h: float, dim: int):
    """``w`` on the host in float64 (NumPy), for layouts built before anything is traced."""
    return normalisation(h, dim) * _shape(np.clip(np.asarray(r, float) / h, 0.0, 1.0))


def grad_factor(r, h: float, dim: int):
    """F(r) such that grad_a W_ab = F(r_ab) * x_ab (units 1/m^(dim+2)).

    dW/dr = -20 alpha q (1 - q)^3 / h, so F = dW/dr / r = -20 alpha (1 - q)^3 / h^2.
    F <= 0: the gradient points from a towards b.
    """
    q = jnp.clip(r / h, 0.0, 1.0)
    return -20.0 * normalisation(h, dim) * (1.0 - q) ** 3 / h**2


def lattice_kernel_sum(h_over_dx: float, dim: int) -> float:
    """sum_b dx^d W(|x_b|) over a cubic lattice of spacing dx (1 for an exact kernel;
    Wendland C2 gives 1.0338 at h = 2 dx and 1.0031 at h = 3 dx in 3D)."""
    n = int(np.ceil(h_over_dx))
    axes = np.meshgrid(*[np.arange(-n, n + 1)] * dim, indexing="ij")
    r = np.sqrt(sum(a.astype(float) ** 2 for a in axes))
    return float(np.sum(w_numpy(r, h_over_dx, dim)))
