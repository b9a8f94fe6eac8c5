"""Particle shifting (eqs. 11-12), after Xu, Stansby & Laurence (2009).

Our reading. Printed, eq. 11 is dimensionally inconsistent (it yields 1/s, not m/s) and
sums over *all* fluid particles, which is O(N^2). We use the form of the reference it
cites, restricted to kernel neighbours (the far field nearly cancels):

    delta v_a = beta * x0_a^2 * v_max * sum_b x_ab / |x_ab|^3,
    x0_a = (1/n_a) sum_b |x_ab|          (eq. 12 over the n_a kernel neighbours),

with beta = 0.04. The sum runs over fluid *and* wall neighbours, so particles are not
shifted into walls. The shift velocity moves fluid positions only (eq. 11 changes
d x / dt, not the momentum). On a perfect lattice the sum is exactly zero.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax.numpy as jnp

from sphjax import open_boundary
from sphjax.physics.context import PairContext
from sphjax.physics.terms import Contribution, Term
from sphjax.spec import OpenSpec
from sphjax.state import Kind


def shift_velocity(ctx: PairContext, params):
    """Shifting velocity delta v_a (m/s) of the rows, shape (R, d)."""
    def repulsion(c):  # antisymmetric: x_ab changes sign
        inv_r3 = jnp.where(c.within, 1.0 / jnp.where(c.within, c.r, 1.0)**3, 0.0)
        return inv_r3[..., None] * c.x_ab

    count = ctx.sum_of(lambda c: c.within.astype(c.r.dtype), +1, mass=False)
    x0 = ctx.sum_of(lambda c: jnp.where(c.within, c.r, 0.0), +1, mass=False)
    x0 = x0 / jnp.maximum(count, 1.0)
    return (params.shift_beta * params.v_max * x0**2)[:, None] * ctx.sum_of(
        repulsion, -1, mass=False)


@dataclasses.dataclass(frozen=True)
class Shifting(Term):
    """The shifting velocity. With open boundaries (``open`` set) only fluid particles
    shift, and none within ``open.shift_margin`` of the inlet or outlet plane."""

    open: OpenSpec | None = None
    name: ClassVar[str] = "shifting"
    once: ClassVar[bool] = True

    def pair(self, ctx, params):
        return Contribution(shift_velocity=shift_velocity(ctx, params))

    def post(self, params, rows, c):
        if self.open is None:
            return c
        shift = jnp.where((rows.kind == Kind.FLUID)[:, None], c.shift_velocity, 0.0)
        if self.open.shift_margin > 0:  # static: no shift next to the open planes
            s_in = open_boundary.inlet_distance(self.open, rows.position)
            d_out = open_boundary.outlet_distance(self.open, rows.position)
            away = (s_in > self.open.shift_margin) & (d_out < -self.open.shift_margin)
            shift = jnp.where(away[:, None], shift, 0.0)
        return c._replace(shift_velocity=shift)
