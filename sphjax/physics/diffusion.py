"""delta-SPH density diffusion (Molteni & Colagrossi 2009), a named remedy.

Added to the continuity equation (eq. 9) of fluid particles when a scene names the
``density_diffusion`` effect (not in the seed paper):

    D_a = 2 delta h c0 sum_b V_b (rho_b - rho_a) (-F_ab) r_ab^2 / (r_ab^2 + eps^2),

with grad_a W_ab = F_ab x_ab (F < 0), V_b = m_b / rho_b, h the smoothing length of
eqs. 10 and 20 (``Spec.smoothing_length``), eps^2 that of eq. 10 and delta = 0.1 by
default (``Params.diffusion_delta``). It is a Laplacian of the density: it removes
the high-frequency density noise of continuity-density WCSPH and leaves a uniform or
linear density field unchanged (in the bulk). Only pairs of flowing particles (fluid,
inflow, outflow) exchange density: dynamic wall particles keep eq. 9, so a wall is not
drained into the fluid. Each pair term is antisymmetric in (a, b) up to V_b / V_a, so
the total mass of a uniform-volume fluid is unchanged to round-off.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax.numpy as jnp

from sphjax.physics.context import PairContext
from sphjax.physics.terms import Contribution, Term
from sphjax.state import flowing


def density_rate(ctx: PairContext, params, kind_a, kind_b):
    """Per-pair diffusive contribution to d rho_a / dt (kg m^-3 s^-1)."""
    weight = -ctx.grad_f * ctx.r**2 / (ctx.r**2 + ctx.eps2)
    coef = 2.0 * params.diffusion_delta * ctx.h_smooth * params.c0 * ctx.m_b / ctx.rho_b
    term = coef * (ctx.rho_b - ctx.rho_a) * weight
    pair = ctx.within & flowing(kind_a) & flowing(kind_b)
    return jnp.where(pair, term, 0.0)


@dataclasses.dataclass(frozen=True)
class DensityDiffusion(Term):
    """The delta-SPH diffusive term added to eq. 9 (module docstring)."""

    name: ClassVar[str] = "density_diffusion"
    reads_kind: ClassVar[bool] = True
    once: ClassVar[bool] = True

    def pair(self, ctx, params):
        return Contribution(density_rate=ctx.sum_of(
            lambda c: density_rate(c, params, c.kind_a, c.kind_b)))
