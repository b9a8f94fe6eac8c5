"""Dynamic boundary particles (Crespo et al. 2007) and the optional no-slip extrapolation.

Dynamic boundary particles are ordinary SPH particles whose density follows eq. 9 and
whose pressure repels the fluid, while their position and velocity are prescribed (see
``sphjax.integrate.advance``). With zero velocity in all wall layers, the viscous term
sees the wall as a block at rest, which places the effective no-slip plane about half a
spacing inside the wall and over-predicts the near-wall velocity (measured: +2.7 % of
u_max for plane Poiseuille at d/30, see tests/test_validation.py).

The ``no_slip`` effect (Morris et al. 1997; Adami et al. 2012) gives wall particles, *in
the viscous term only*, an extrapolated velocity, so that the velocity field changes sign
across the wall as the antisymmetric extension of a no-slip profile does. With v~_w the
kernel-weighted (Shepard) average of the neighbouring fluid velocity around wall particle
w:

* ``"distance"`` (the default; ``Spec.wall_surface`` is the geometry's no-slip surface):
  v_w* = v_wall - (d_w / d~_w) (v~_w - v_wall), with d_w the depth of w below the
  surface and d~_w the same kernel-weighted average of the fluid neighbours' distances
  from it (floored at dx / 2). It is exact for a velocity that varies linearly with the
  distance from the wall, whatever the curvature of the surface, where the plain form
  below assumes d~_w = d_w (at h = 3 dx the second wall layer, 1.5 dx deep, sees fluid
  0.5 dx above the surface on average). Measured on plane Poiseuille flow: the steady
  error falls from 2.2 % to 2.0 % of u_max at d/10 (t = 15 s) and from 0.63 % to 0.58 %
  at d/30 (tests/test_validation.py). On the planes and ring sections of the channels
  and pipes every fluid particle starts at least dx / 2 inside, so the floor does not
  act; the bend's square-lattice section has fluid as close as 0.05 dx to the surface,
  the floor holds on most of its wall particles, and there the form is close to
  Shepard's (an error of 2.5 G dx against 2.7 G dx for u = G d at t = 0).
* ``"shepard"`` (Adami et al. 2012 as printed; tanks, which have no single surface):
  v_w* = 2 v_wall - v~_w.

``walls.pressure = "extrapolated"`` (Adami et al. 2012, eq. 27, fixed walls) replaces the
walls' eq. 9 density by the pressure of the fluid next to them:

    p_w = sum_f W_wf [p_f + rho_f g . (x_w - x_f)] / sum_f W_wf,

the body-force term giving the hydrostatic head across the wall, and the density by the
inverse of eq. 3. A dynamic wall particle's density integrates the flow towards and away
from it since the start, so a transient leaves it offset for good (measured in the Re 50
open pipe: the first wall ring near -8 Pa while the fluid next to it was at -1 Pa).
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax.numpy as jnp

from sphjax import eos, kernels
from sphjax.neighbors import Pairs, pair_sum, take_a, take_b
from sphjax.physics.terms import Contribution, Stage, Term
from sphjax.safe import safe_divide, tiny_denominator
from sphjax.state import Kind, flowing


def viscous_velocity(particles, pairs: Pairs, kind_b, velocity_b, h: float, dim: int,
                     rows=slice(None), surface=None, dx: float = 0.0, depth=None):
    """Velocity used by the viscous term on the rows of ``pairs`` (the particles
    ``rows``, a slice or index array; default all, shape (N, d)): extrapolated on walls,
    v elsewhere. ``kind_b``, ``velocity_b``: the neighbours' kind and velocity per pair.
    ``surface``: the no-slip surface (a ``sphjax.spec.Containment``) for the distance
    form, None for the Shepard form; ``dx`` (m) floors d~_w at dx / 2, the distance of
    the first fluid row, so that a wall particle seeing only grazing fluid stays bounded.
    ``depth``: every particle's depth below the surface (N,), read at the neighbours;
    None evaluates it at each pair's image of the neighbour next to the row's particle
    (what a periodic box needs, where that image may lie across a seam)."""
    if surface is not None and not dx > 0:
        raise ValueError("viscous_velocity: the distance form needs dx > 0")
    n = particles.n
    fluid_b = flowing(kind_b) & pairs.mask
    weight = jnp.where(fluid_b, kernels.w(pairs.r, h, dim), 0.0)
    total = pair_sum(weight, pairs, n)
    floor = tiny_denominator(total.dtype)
    mean_v = safe_divide(pair_sum(weight[..., None] * velocity_b, pairs, n),
                         total[:, None], floor)
    velocity = particles.velocity[rows]
    wall = (particles.kind[rows] == Kind.WALL) & (total > floor)
    if surface is None:
        ratio = 1.0
    else:
        if depth is None:
            x_b = take_a(pairs, particles.position) - pairs.x_ab  # the image next to a
            depth_a, depth_b = surface.depth(particles.position[rows]), surface.depth(x_b)
        else:
            depth_a, (depth_b,) = depth[rows], take_b(pairs, depth)
        mean_d = safe_divide(pair_sum(weight * depth_b, pairs, n), total, floor)
        ratio = (-depth_a / jnp.maximum(mean_d, 0.5 * dx))[:, None]
    return jnp.where(wall[:, None], velocity - ratio * (mean_v - velocity), velocity)


def extrapolated_pressure(particles, pairs: Pairs, kind_b, p, rho, params, h: float,
                          dim: int):
    """Wall pressure from the neighbouring fluid (the ``walls.pressure = "extrapolated"``
    form above) on the rows of ``pairs``, and whether the row has a fluid neighbour (a
    wall without one keeps its own pressure). ``p``, ``rho``: per-particle, shape (N,).

    A wall does not pull on a lone fluid particle: where the fluid a wall particle sees
    is one particle (``lone_fluid``) a negative extrapolated pressure is scaled down to
    zero; a positive one, which pushes the fluid off the wall, is kept. A wall that
    mirrors the tension of a splash particle left beside it with no fluid around holds
    the particle there, and its oscillation against the wall grows: with one particle
    thrown at a wall from 2 dx at 0.9 rho0 its peak speed grew from 5.89 to 6.23 m/s in
    600 steps, and fell from 5.84 to 5.75 m/s over the same time at a quarter of the
    time step (the time integration of a stiff spring). In the 1:2 dam break at a/20
    (``DAM12`` in tests/test_hard_cases.py) the plain mirror let a lone particle on the
    far wall swing at up to 12.1 m/s, its density between 0.707 and 1.251 rho0, until
    the density guard stopped the run at T = t sqrt(2 g / a) = 5.06; with this the run
    reaches T = 5.4 (the numbers are in that test). Measured alternatives: flooring
    every wall pressure at zero also reaches T = 5.4, in all three variants of the run
    measured (this: two of three) and at lower speeds, but it drops the tension of a
    fluid at rest that fills the wall's kernel, which the extrapolation must continue
    (tests/test_walls.py); scaling the tension
    down up to n_eff = 2 instead of 1.5 spoils the H x H dam break (a tension clump in
    its run-up, 96.5 % of the fluid within 1 %); flooring it at the pressure of
    0.97 rho0 still lets the density guard stop the 1:2 run (T = 5.33)."""
    n = particles.n
    weight = jnp.where(flowing(kind_b) & pairs.mask, kernels.w(pairs.r, h, dim), 0.0)
    p_b, rho_b = take_b(pairs, p, rho)
    head = rho_b * jnp.sum(pairs.x_ab * params.body_force, axis=-1)  # g . (x_w - x_f)
    total = pair_sum(weight, pairs, n)
    summed = pair_sum(weight * (p_b + head), pairs, n)
    floor = tiny_denominator(total.dtype)
    p_w = safe_divide(summed, total, floor)
    lone = lone_fluid(weight, total, pairs, n, h, dim, floor)
    return jnp.where(p_w < 0, (1.0 - lone) * p_w, p_w), total > floor


LONE_NEFF = 1.5  # n_eff at which the fluid a wall sees stops counting as one particle
LONE_EDGE = 1e-3  # of the kernel's peak W(0): a particle beyond 0.88 of the support radius


def lone_fluid(weight, total, pairs: Pairs, n: int, h: float, dim: int, floor):
    """How far the fluid a wall row sees is one particle, from 0 to 1: 1 at n_eff = 1,
    falling linearly to 0 at ``LONE_NEFF``, with n_eff = (sum W)^2 / sum W^2 the effective
    number of fluid neighbours (1 for a single one, 2 for two at the same weight; a wall
    row under a fluid at rest sees 2.4 from 2 dx away and 3.3 from 1 dx, measured in the
    Poiseuille channel), and faded out where the fluid's total weight is below
    ``LONE_EDGE`` W(0): a particle that far out feels at most 1.5 % of the kernel's
    largest gradient from the wall, and there the plain extrapolation is kept (it must
    be exact for the outermost wall row, which sees the fluid a kernel radius away).
    ``weight``: the fluid pairs' W (0 elsewhere); ``total``: its row sums."""
    squares = pair_sum(weight * weight, pairs, n)
    n_eff = safe_divide(total * total, squares, floor)
    edge = LONE_EDGE * kernels.w(jnp.zeros((), total.dtype), h, dim)
    single = jnp.clip((LONE_NEFF - n_eff) / (LONE_NEFF - 1.0), 0.0, 1.0)
    return single * jnp.minimum(total / edge, 1.0)


@dataclasses.dataclass(frozen=True)
class NoSlip(Term):
    """The velocity the viscous term sees at walls (``no_slip``; the extrapolation above),
    set on the rows as a field for the later stages. h (m), dim: the support radius and
    dimension; surface, dx: as ``viscous_velocity``. ``depth_per_particle`` (a box
    without periodic axes, where a neighbour's image is the neighbour): the distance
    form reads each particle's depth, evaluated once a rates call (``Fields.depth``),
    not at every pair: the bend's rates pass took 0.87 of its time so
    (docs/performance.md)."""

    h: float = 0.0
    dim: int = 3
    surface: object = None
    dx: float = 0.0
    depth_per_particle: bool = False
    name: ClassVar[str] = "no_slip"
    stage: ClassVar[Stage] = Stage.WALLS
    reads_kind: ClassVar[bool] = True

    def fields(self, particles):
        if self.surface is None or not self.depth_per_particle:
            return {}
        return {"depth": self.surface.depth(particles.position)}

    def pair(self, ctx, params):
        return Contribution(viscous_velocity=viscous_velocity(
            ctx.particles, ctx.pairs, ctx.kind_b, ctx.v_b, self.h, self.dim, ctx.rows,
            self.surface, self.dx, ctx.fields.depth))


@dataclasses.dataclass(frozen=True)
class ExtrapolatedPressure(Term):
    """``walls.pressure = "extrapolated"``: the walls' pressure from the fluid next to them
    (a wall without fluid keeps its own; one that sees a lone fluid particle does not
    pull on it, ``extrapolated_pressure``), their density by the inverse of eq. 3, and
    no eq. 9 rate; set as fields before the fluid's terms read them."""

    h: float = 0.0
    dim: int = 3
    name: ClassVar[str] = "walls"
    stage: ClassVar[Stage] = Stage.WALLS
    reads_kind: ClassVar[bool] = True

    def pair(self, ctx, params):
        f = ctx.fields
        p_fluid, seen = extrapolated_pressure(ctx.particles, ctx.pairs, ctx.kind_b,
                                              f.pressure, f.density, params, self.h,
                                              self.dim)
        p_wall = jnp.where(seen, p_fluid, ctx.own(f.pressure))
        rho_wall = eos.density_from_pressure(p_wall - params.background_pressure,
                                             params.rho0, params.c0, params.gamma)
        return Contribution(density_rate=jnp.zeros_like(p_wall), pressure=p_wall,
                            density=rho_wall)
