"""Right-hand sides of eqs. 9-11, assembled at trace time from the scene's effects.

An effect the ``Spec`` does not name is never traced: the choice is a Python ``if`` on
static configuration, not a zero coefficient.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from sphjax import eos, kernels
from sphjax.neighbors import gather_pairs, make_space, pair_max, pair_sum
from sphjax.physics import continuity, diffusion, les, outflow, pressure, shifting, viscosity, walls
from sphjax.physics.context import PairContext
from sphjax.spec import Spec
from sphjax.state import Kind, Params, Particles


class Rates(NamedTuple):
    """density_rate (N,) kg m^-3 s^-1.  acceleration (N, d) m/s^2.
    shift_velocity (N, d) m/s or None.  signal_speed (N,) m/s: max_b |h x.v/(r^2+eps^2)|
    of eq. 20 (None with a fixed dt).  pressure (N,) Pa.  density (N,) kg/m^3: the
    density the rates used (the kernel sum for fluid under ``summation_density``)."""

    density_rate: jax.Array
    acceleration: jax.Array
    shift_velocity: jax.Array | None
    signal_speed: jax.Array | None
    pressure: jax.Array
    density: jax.Array


def fluid_mask(spec: Spec, particles: Particles):
    """Particles whose velocity and density are integrated (fluid, and outflow particles
    with their own equations); walls, inflow and parked particles have prescribed motion."""
    if spec.has("open_boundaries"):
        return (particles.kind == Kind.FLUID) | (particles.kind == Kind.OUTFLOW)
    if spec.has("walls"):
        return particles.kind == Kind.FLUID
    return jnp.ones(particles.n, bool)


def lattice_kernel_sum(h_over_dx: float, dim: int) -> float:
    """sum_b dx^d W(|x_b|) over a cubic lattice of spacing dx (1 for an exact kernel;
    Wendland C2 gives 1.0338 at h = 2 dx and 1.0031 at h = 3 dx in 3D)."""
    n = int(np.ceil(h_over_dx))
    axes = np.meshgrid(*[np.arange(-n, n + 1)] * dim, indexing="ij")
    r = np.sqrt(sum(a.astype(float) ** 2 for a in axes))
    q = np.clip(r / h_over_dx, 0.0, 1.0)
    return float(kernels.normalisation(h_over_dx, dim) * np.sum((1 - q) ** 4 * (1 + 4 * q)))


def summed_density(spec: Spec, particles: Particles, pairs):
    """Fluid density as the kernel sum rho_a = sum_b m_b W_ab / sigma (self included);
    other kinds keep their own. Used instead of eq. 9 by the ``summation_density``
    effect. sigma = ``lattice_kernel_sum``: the sum's bias on the initial lattice, so a
    lattice at rest has rho0 exactly, like the inflow zone and the walls it meets."""
    w = jnp.where(pairs.mask & (pairs.r < spec.h), kernels.w(pairs.r, spec.h, spec.dim), 0.0)
    w0 = kernels.w(jnp.zeros((), particles.position.dtype), spec.h, spec.dim)
    rho = pair_sum(w * particles.mass[pairs.b], pairs, particles.n) + w0 * particles.mass
    rho = rho / lattice_kernel_sum(spec.h / spec.dx, spec.dim)
    return jnp.where(particles.kind == Kind.FLUID, rho, particles.density)


def make_rates(spec: Spec):
    """Return ``rates(params, particles, idx) -> Rates`` for this scene."""
    displacement, _ = make_space(spec.domain)
    dense = spec.neighbors.format == "dense"
    need_signal = spec.time.fixed_dt is None
    h_dt = spec.smoothing_length

    def rates(params: Params, particles: Particles, idx) -> Rates:
        n = particles.n
        pairs = gather_pairs(idx, particles.position, displacement, dense)
        if spec.has("open_boundaries"):
            # parked particles neither receive nor give anything (exactly, by mask)
            active = particles.kind != Kind.PARKED
            pairs = pairs._replace(mask=pairs.mask & active[pairs.a] & active[pairs.b])
        rho = particles.density
        if spec.has("summation_density"):
            with jax.named_scope("summation_density"):
                rho = summed_density(spec, particles, pairs)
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
        if spec.has("density_diffusion"):
            with jax.named_scope("density_diffusion"):
                drho = drho + pair_sum(diffusion.density_rate(
                    ctx, params, particles.kind[pairs.a], particles.kind[pairs.b]), pairs, n)
        if spec.has("summation_density"):
            drho = jnp.where(particles.kind == Kind.FLUID, 0.0, drho)

        pair_accel = pressure.acceleration(ctx, params)
        if spec.has("viscosity"):
            with jax.named_scope("viscosity"):
                pair_accel = pair_accel + viscosity.acceleration(ctx, params)
        if spec.has("les"):
            with jax.named_scope("les"):
                grad_v = les.velocity_gradient(pairs, ctx.within, ctx.grad_f,
                                               particles.velocity, ctx.m_b / ctx.rho_b, n)
                tau, _, _ = les.stress(grad_v, rho, params, spec.h)
                fluid = particles.kind == Kind.FLUID
                tau = jnp.where(fluid[:, None, None], tau, 0.0)
                pair_accel = pair_accel + les.acceleration(pairs, ctx.within, ctx.grad_f, tau,
                                                           rho, ctx.m_b)
        accel = pair_sum(pair_accel, pairs, n)
        if spec.has("body_force"):
            with jax.named_scope("body_force"):
                accel = accel + params.body_force

        if spec.has("open_boundaries"):
            with jax.named_scope("open_boundaries"):
                kind = particles.kind
                out_accel, out_drho = outflow.outflow_rates(
                    ctx, pairs, particles, params, spec.open, spec.h, spec.dim,
                    spec.has("viscosity"))
                is_out = kind == Kind.OUTFLOW
                accel = jnp.where(is_out[:, None], out_accel, accel)
                if out_drho is not None:
                    drho = jnp.where(is_out, out_drho, drho)
                prescribed = (kind == Kind.INFLOW) | (kind == Kind.PARKED)
                drho = jnp.where(prescribed, 0.0, drho)
                accel = jnp.where(prescribed[:, None], 0.0, accel)

        shift_v = None
        if spec.has("shifting"):
            with jax.named_scope("shifting"):
                shift_v = shifting.shift_velocity(ctx, pairs, params, n)
                if spec.has("open_boundaries"):  # shifting moves fluid particles only
                    shift_v = jnp.where((particles.kind == Kind.FLUID)[:, None], shift_v, 0.0)

        signal = None
        if need_signal:
            xv = jnp.abs(jnp.sum(ctx.x_ab * ctx.v_ab, axis=-1)) * h_dt / (ctx.r**2 + ctx.eps2)
            signal = pair_max(jnp.where(ctx.mask, xv, 0.0), pairs, n)
        return Rates(drho, accel, shift_v, signal, p, rho)

    return rates
