"""Laminar viscosity of eq. 10 (Lo & Shao 2002; Morris et al. 1997 form).

a_a = 4 nu sum_b m_b (v_a - v_b)/(rho_a + rho_b) (x_ab . grad_a W_ab)/(|x_ab|^2 + eps^2),
eps^2 = 0.01 h^2. With grad_a W = F x_ab, x_ab . grad_a W = F r^2.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax.numpy as jnp

from sphjax.physics.context import PairContext
from sphjax.physics.terms import Contribution, PairwiseTerm


def acceleration(ctx: PairContext, params):
    """Per-pair viscous acceleration of particle a (m/s^2), shape (..., d)."""
    coef = 4.0 * params.nu * ctx.m_b / (ctx.rho_a + ctx.rho_b)
    coef = coef * ctx.grad_f * ctx.r**2 / (ctx.r**2 + ctx.eps2)
    return jnp.where(ctx.mask, coef, 0.0)[..., None] * ctx.v_ab_viscous


@dataclasses.dataclass(frozen=True)
class Viscosity(PairwiseTerm):
    """The laminar viscous term of eq. 10."""

    name: ClassVar[str] = "viscosity"
    parity: ClassVar[int | None] = -1  # the pair force is antisymmetric

    def per_pair(self, ctx, params):
        return Contribution(acceleration=acceleration(ctx, params))
