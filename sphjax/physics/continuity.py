"""Continuity equation (eq. 9): d rho_a/dt = sum_b m_b (v_a - v_b) . grad_a W_ab."""

from __future__ import annotations

import jax.numpy as jnp

from sphjax.physics.context import PairContext


def density_rate(ctx: PairContext, params):
    """Per-pair contribution to d rho_a / dt (kg m^-3 s^-1)."""
    vx = jnp.sum(ctx.v_ab * ctx.x_ab, axis=-1)
    return jnp.where(ctx.mask, ctx.m_b * ctx.grad_f * vx, 0.0)
