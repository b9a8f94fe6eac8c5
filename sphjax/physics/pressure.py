"""Symmetric pressure gradient of eq. 10 (Colagrossi & Landrini 2003), and the
``artificial_stress`` remedy against the tensile instability.

a_a = -(1/rho_a) sum_b (m_b/rho_b) (p_a + p_b) grad_a W_ab. The pair force
m_a a_a is antisymmetric in (a, b), so total momentum is conserved to round-off.

Artificial stress (Monaghan 2000; Gray, Monaghan & Swift 2001), for a fluid whose stress
is -p I: where p < 0 the pair term gets a repulsion that is large only for pairs much
closer than the particle spacing,

    a_a += -sum_b m_b (R_a + R_b) f_ab^n grad_a W_ab,   f_ab = W(r_ab) / W(dx),
    R_a = epsilon max(-p_a, 0) / rho_a^2,   n = 4,

with epsilon = ``Params.artificial_stress`` (0.2 in those papers). At h = 3 dx,
W(dx) = 0.461 W(0), so f^n <= 21.9; for two particles at the same tension the pair term
is proportional to (epsilon f^4 - 1), so with epsilon = 0.2 the repulsion outweighs the
tension's attraction for pairs closer than 0.67 dx and is below 1 % of it beyond 1.43 dx.
Under compression it is zero.
The pair force is antisymmetric, so momentum is still conserved.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax.numpy as jnp

from sphjax import kernels
from sphjax.physics.context import PairContext
from sphjax.physics.terms import Contribution, PairwiseTerm

#: exponent n of the artificial stress (Monaghan 2000)
STRESS_EXPONENT = 4


def acceleration(ctx: PairContext, params):
    """Per-pair pressure acceleration of particle a (m/s^2), shape (..., d)."""
    coef = -ctx.m_b * (ctx.p_a + ctx.p_b) * ctx.grad_f / (ctx.rho_a * ctx.rho_b)
    return jnp.where(ctx.mask, coef, 0.0)[..., None] * ctx.x_ab


def artificial_stress(ctx: PairContext, params, dx: float, h: float, dim: int):
    """Per-pair artificial-stress acceleration of particle a (m/s^2), shape (..., d):
    zero unless p_a or p_b is negative (module docstring)."""
    def tension(p, rho):
        return params.artificial_stress * jnp.maximum(-p, 0.0) / rho**2

    w_dx = float(kernels.w_numpy(dx, h, dim))
    f = kernels.w(ctx.r, h, dim) / w_dx
    coef = -ctx.m_b * (tension(ctx.p_a, ctx.rho_a) + tension(ctx.p_b, ctx.rho_b)) \
        * f**STRESS_EXPONENT * ctx.grad_f
    return jnp.where(ctx.within, coef, 0.0)[..., None] * ctx.x_ab


@dataclasses.dataclass(frozen=True)
class Pressure(PairwiseTerm):
    """The symmetric pressure gradient of eq. 10 (every scene)."""

    name: ClassVar[str] = "pressure"
    parity: ClassVar[int | None] = -1  # the pair force is antisymmetric

    def per_pair(self, ctx, params):
        return Contribution(acceleration=acceleration(ctx, params))


@dataclasses.dataclass(frozen=True)
class ArtificialStress(PairwiseTerm):
    """Monaghan's repulsion where the pressure is negative (module docstring);
    dx, h (m), dim: the lattice spacing, support radius and dimension."""

    dx: float = 0.0
    h: float = 0.0
    dim: int = 3
    name: ClassVar[str] = "artificial_stress"
    parity: ClassVar[int | None] = -1  # the pair force is antisymmetric

    def per_pair(self, ctx, params):
        return Contribution(acceleration=artificial_stress(ctx, params, self.dx, self.h,
                                                           self.dim))
