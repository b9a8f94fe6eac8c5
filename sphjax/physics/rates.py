"""Right-hand sides of eqs. 9-11, assembled at trace time from the scene's effects.

An effect the ``Spec`` does not name is never traced: the choice is a Python ``if`` on
static configuration, not a zero coefficient.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from sphjax import eos, kernels
from sphjax.neighbors import gather_pairs, make_space, pair_max, pair_sum
from sphjax.physics import continuity, pressure, shifting, viscosity, walls
from sphjax.physics.context import PairContext
from sphjax.spec import Spec
from sphjax.state import Kind, Params, Particles


class Rates(NamedTuple):
    """density_rate (N,) kg m^-3 s^-1.  acceleration (N, d) m/s^2.
    shift_velocity (N, d) m/s or None.  signal_speed (N,) m/s: max_b |h x.v/(r^2+eps^2)|
    of eq. 20 (None with a fixed dt).  pressure (N,) Pa."""

    density_rate: jax.Array
    acceleration: jax.Array
    shift_velocity: jax.Array | None
    signal_speed: jax.Array | None
    pressure: jax.Array


def fluid_mask(spec: Spec, particles: Particles):
    """Particles that move with the flow equations."""
    if spec.has("walls"):
        return particles.kind == Kind.FLUID
    return jnp.ones(particles.n, bool)


def make_rates(spec: Spec):
    """Return ``rates(params, particles, idx) -> Rates`` for this scene."""
    displacement, _ = make_space(spec.domain)
    dense = spec.neighbors.format == "dense"
    need_signal = spec.time.fixed_dt is None
    h_dt = spec.smoothing_length

    def rates(params: Params, particles: Particles, idx) -> Rates:
        n = particles.n
        pairs = gather_pairs(idx, particles.position, displacement, dense)
        rho = particles.density
        p = eos.pressure(rho, params)
        v_ab = particles.velocity[pairs.a] - particles.velocity[pairs.b]
        v_ab_viscous = v_ab
        if spec.has("no_slip"):
            with jax.named_scope("no_slip"):
                v_visc = walls.viscous_velocity(particles, pairs, spec.h, spec.dim)
                v_ab_viscous = v_visc[pairs.a] - v_visc[pairs.b]
        ctx = PairContext(
            mask=pairs.mask,
            within=pairs.mask & (pairs.r < spec.h),
            x_ab=pairs.x_ab,
            r=pairs.r,
            grad_f=kernels.grad_factor(pairs.r, spec.h, spec.dim),
            m_b=particles.mass[pairs.b],
            rho_a=rho[pairs.a],
            rho_b=rho[pairs.b],
            p_a=p[pairs.a],
            p_b=p[pairs.b],
            v_ab=v_ab,
            v_ab_viscous=v_ab_viscous,
            h_smooth=spec.smoothing_length,
            eps_factor=spec.eps_factor,
        )
        drho = pair_sum(continuity.density_rate(ctx, params), pairs, n)

        pair_accel = pressure.acceleration(ctx, params)
        if spec.has("viscosity"):
            with jax.named_scope("viscosity"):
                pair_accel = pair_accel + viscosity.acceleration(ctx, params)
        # slot for the sub-particle stress (LES, eq. 10 third term) of a later effect
        accel = pair_sum(pair_accel, pairs, n)
        if spec.has("body_force"):
            with jax.named_scope("body_force"):
                accel = accel + params.body_force

        shift_v = None
        if spec.has("shifting"):
            with jax.named_scope("shifting"):
                shift_v = shifting.shift_velocity(ctx, pairs, params, n)

        signal = None
        if need_signal:
            xv = jnp.abs(jnp.sum(ctx.x_ab * ctx.v_ab, axis=-1)) * h_dt / (ctx.r**2 + ctx.eps2)
            signal = pair_max(jnp.where(ctx.mask, xv, 0.0), pairs, n)
        return Rates(drho, accel, shift_v, signal, p)

    return rates
