"""Symmetric pressure gradient of eq. 10 (Colagrossi & Landrini 2003).

a_a = -(1/rho_a) sum_b (m_b/rho_b) (p_a + p_b) grad_a W_ab. The pair force
m_a a_a is antisymmetric in (a, b), so total momentum is conserved to round-off.
"""

from __future__ import annotations

import jax.numpy as jnp

from sphjax.physics.context import PairContext


def acceleration(ctx: PairContext, params):
    """Per-pair pressure acceleration of particle a (m/s^2), shape (..., d)."""
    coef = -ctx.m_b * (ctx.p_a + ctx.p_b) * ctx.grad_f / (ctx.rho_a * ctx.rho_b)
    return jnp.where(ctx.mask, coef, 0.0)[..., None] * ctx.x_ab
