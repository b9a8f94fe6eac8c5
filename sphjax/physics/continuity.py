"""Continuity equation (eq. 9): d rho_a/dt = sum_b m_b (v_a - v_b) . grad_a W_ab.

``gradient_correction`` (a remedy, not in the seed paper): eq. 9 with the kernel gradient
renormalised (Bonet & Lok 1999), grad W -> M_a^-1 grad W with

    M_a = -(1/rho_a) sum_b m_b F_ab x_ab (x) x_ab,        grad_a W_ab = F_ab x_ab,

the identity on a regular lattice. The corrected rate is exact for a linear velocity
field v = G x on *any* particle arrangement, d rho_a/dt = -rho_a tr G; plain eq. 9 gives
-rho_a tr(G M_a), so a lattice sheared by the flow (M_a no longer the identity) turns a
divergence-free strain into a spurious compression. In the Taylor-Green vortex at
Re = 10,000 that bias raises the mean density steadily (24^2, exact initial pressure,
measured: +2.2 % at step 300, t = 0.65; +0.4 % with the correction). Per row it needs
only sums over the row's own pairs:

    A_a = sum_b m_b F_ab x_ab (x) x_ab,   C_a = sum_b m_b F_ab v_ab (x) x_ab,
    d rho_a/dt = -rho_a tr(A_a^-1 C_a^T)     (plain eq. 9: tr C_a).

Where M_a is far from the identity (a free surface, a particle with few neighbours) the
row keeps plain eq. 9: fully below det M_a = ``MIN_DET``, blended linearly up to
``MIN_DET + BLEND``, so that d rho/dt stays continuous in the positions. M_a uses
m_b / rho_a where Bonet & Lok use V_b = m_b / rho_b; rho_a cancels from the corrected
rate, it only sets the scale of det M_a.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax.numpy as jnp

from sphjax import kernels
from sphjax.kernels import lattice_kernel_sum
from sphjax.neighbors import is_dense, pair_sum
from sphjax.physics.context import PairContext
from sphjax.physics.terms import Contribution, Stage, Term
from sphjax.state import Kind

#: det M_a below which a row keeps plain eq. 9. Measured (Wendland C2, h = 2.5-3 dx, 2D and
#: 3D): 0.93-1.00 on a lattice, 0.68-1.23 on a lattice jittered by +-0.3 dx, 0.28-0.37 on
#: the top layer of a lattice (a flat free surface, half the kernel missing)
MIN_DET = 0.4
BLEND = 0.2


def density_rate(ctx: PairContext, params):
    """Per-pair contribution to d rho_a / dt (kg m^-3 s^-1)."""
    vx = jnp.sum(ctx.v_ab * ctx.x_ab, axis=-1)
    return jnp.where(ctx.mask, ctx.m_b * ctx.grad_f * vx, 0.0)


def corrected_density_rate(ctx: PairContext, pairs, rho_rows, n: int, plain_rows=None):
    """d rho_a / dt per row with the renormalised kernel gradient (module docstring).
    ``rho_rows``: the density of the rows, shape (R,); ``plain_rows``: rows that keep
    plain eq. 9 (bool (R,), optional)."""
    w = jnp.where(ctx.mask, ctx.m_b * ctx.grad_f, 0.0)
    if is_dense(pairs):  # row sums as contractions: no (R, K, d, d) temporary
        wx = w[..., None] * ctx.x_ab
        a = jnp.einsum("rki,rkj->rij", wx, ctx.x_ab)
        c = jnp.einsum("rki,rkj->rij", ctx.v_ab, wx)
    else:
        w = w[..., None, None]
        a = pair_sum(w * ctx.x_ab[..., :, None] * ctx.x_ab[..., None, :], pairs, n)
        c = pair_sum(w * ctx.v_ab[..., :, None] * ctx.x_ab[..., None, :], pairs, n)
    dim = a.shape[-1]
    eye = jnp.eye(dim, dtype=a.dtype)
    det = jnp.linalg.det(-a / rho_rows[:, None, None])
    weight = jnp.clip((det - MIN_DET) / BLEND, 0.0, 1.0)  # 0: plain eq. 9, 1: corrected
    if plain_rows is not None:
        weight = jnp.where(plain_rows, 0.0, weight)
    a_safe = jnp.where((det > MIN_DET)[:, None, None], a, -eye)  # never solved singular
    corrected = -rho_rows * jnp.trace(jnp.linalg.solve(a_safe, jnp.swapaxes(c, -1, -2)),
                                      axis1=-2, axis2=-1)
    plain = jnp.trace(c, axis1=-2, axis2=-1)
    return plain + weight * (corrected - plain)


@dataclasses.dataclass(frozen=True)
class Continuity(Term):
    """Eq. 9 on the mobile rows."""

    name: ClassVar[str] = "continuity"
    once: ClassVar[bool] = True

    def pair(self, ctx, params):
        return Contribution(density_rate=ctx.sum_of(lambda c: density_rate(c, params), +1))


@dataclasses.dataclass(frozen=True)
class WallContinuity(Continuity):
    """Eq. 9 on the wall rows: dynamic boundary particles (``sphjax.physics.walls``)."""

    name: ClassVar[str] = "walls"
    stage: ClassVar[Stage] = Stage.WALLS
    once: ClassVar[bool] = False  # its rows are the wall rows, not the whole list


@dataclasses.dataclass(frozen=True)
class CorrectedContinuity(Term):
    """Eq. 9 with the renormalised kernel gradient (``gradient_correction``) on fluid
    rows; wall particles keep plain eq. 9, as in rows of their own (``WallContinuity``)."""

    name: ClassVar[str] = "gradient_correction"

    def pair(self, ctx, params):
        rho_rows = ctx.own(ctx.fields.density)
        walls = ctx.own(ctx.particles.kind) == Kind.WALL
        return Contribution(density_rate=corrected_density_rate(ctx, ctx.pairs, rho_rows,
                                                                ctx.n, walls))


@dataclasses.dataclass(frozen=True)
class SummedDensity(Term):
    """Fluid density as the kernel sum rho_a = sum_b m_b W_ab / sigma (self included),
    instead of eq. 9 (``summation_density``); other kinds keep their own. sigma =
    ``lattice_kernel_sum``: the sum's bias on the initial lattice, so a lattice at rest
    has rho0 exactly, like the inflow zone and the walls it meets. The post-step drops
    the fluid's eq. 9 rate wherever another term left one (walls in the mobile rows)."""

    h: float = 0.0
    dx: float = 0.0
    dim: int = 3
    name: ClassVar[str] = "summation_density"
    stage: ClassVar[Stage] = Stage.DENSITY
    once: ClassVar[bool] = True

    def pair(self, ctx, params):
        p = ctx.particles

        def mass_weight(c):
            return jnp.where(c.mask & (c.r < self.h), kernels.w(c.r, self.h, self.dim),
                             0.0) * c.m_b

        w0 = kernels.w(jnp.zeros((), ctx.r.dtype), self.h, self.dim)
        rho = ctx.sum_of(mass_weight, +1) + w0 * ctx.own(p.mass)
        rho = rho / lattice_kernel_sum(self.h / self.dx, self.dim)
        return Contribution(density=jnp.where(ctx.own(p.kind) == Kind.FLUID, rho,
                                              ctx.own(p.density)))

    def post(self, params, rows, c):
        if c.density_rate is None:
            return c
        return c._replace(density_rate=jnp.where(rows.kind == Kind.FLUID, 0.0,
                                                 c.density_rate))
