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
from sphjax.neighbors import gather_pairs, make_space, pair_max, pair_sum, take_a, take_b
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


def summed_density(spec: Spec, particles: Particles, pairs, m_b, rows=slice(None)):
    """Fluid density as the kernel sum rho_a = sum_b m_b W_ab / sigma (self included);
    other kinds keep their own. Used instead of eq. 9 by the ``summation_density``
    effect. sigma = ``lattice_kernel_sum``: the sum's bias on the initial lattice, so a
    lattice at rest has rho0 exactly, like the inflow zone and the walls it meets.
    ``m_b``: neighbour masses per pair; ``rows``: the particles of the rows of ``pairs``
    (a slice or an index array)."""
    w = jnp.where(pairs.mask & (pairs.r < spec.h), kernels.w(pairs.r, spec.h, spec.dim), 0.0)
    w0 = kernels.w(jnp.zeros((), particles.position.dtype), spec.h, spec.dim)
    rho = pair_sum(w * m_b, pairs, particles.n) + w0 * particles.mass[rows]
    rho = rho / lattice_kernel_sum(spec.h / spec.dx, spec.dim)
    return jnp.where(particles.kind[rows] == Kind.FLUID, rho, particles.density[rows])


class NeighbourValues(NamedTuple):
    """Per-particle values gathered at the neighbour end of each pair (one gather)."""

    velocity: jax.Array
    mass: jax.Array
    kind: jax.Array


def neighbour_values(pairs, particles: Particles) -> NeighbourValues:
    return NeighbourValues(*take_b(pairs, particles.velocity, particles.mass, particles.kind))


def pair_context(spec: Spec, pairs, particles: Particles, nb: NeighbourValues, rho, p,
                 v_visc) -> PairContext:
    """Per-pair quantities of ``pairs`` from the neighbour values ``nb`` and per-particle
    density, pressure and the velocity the viscous term sees (all (N, ...); ``v_visc``
    None = the velocity). The neighbour-side fields are gathered together."""
    v_ab = take_a(pairs, particles.velocity) - nb.velocity
    if v_visc is None:
        rho_b, p_b = take_b(pairs, rho, p)
        v_ab_viscous = v_ab
    else:
        rho_b, p_b, v_visc_b = take_b(pairs, rho, p, v_visc)
        v_ab_viscous = take_a(pairs, v_visc) - v_visc_b
    return PairContext(
        mask=pairs.mask,
        within=pairs.mask & (pairs.r < spec.h),
        x_ab=pairs.x_ab,
        r=pairs.r,
        grad_f=kernels.grad_factor(pairs.r, spec.h, spec.dim),
        m_b=nb.mass,
        rho_a=take_a(pairs, rho),
        rho_b=rho_b,
        p_a=take_a(pairs, p),
        p_b=p_b,
        v_ab=v_ab,
        v_ab_viscous=v_ab_viscous,
        kind_a=take_a(pairs, particles.kind),
        kind_b=nb.kind,
        h_smooth=spec.smoothing_length,
        eps_factor=spec.eps_factor,
    )


def make_rates(spec: Spec):
    """Return ``rates(params, particles, idx) -> Rates`` for this scene.

    Rows of the neighbour list are evaluated in groups, so that each particle gets only
    the sums it uses (all static; a dense list only, a sparse list has no rows):

    * mobile rows, slots ``0 .. N - spec.wall_rows``: every term the scene names;
    * wall rows, the last ``spec.wall_rows`` slots: continuity (eq. 9) and the no-slip
      extrapolation. Walls have prescribed motion (their acceleration, shift and LES
      stress are never used) and dt is set by fluid particles only;
    * outflow rows, ``spec.open.outflow_capacity`` rows gathered by kind: the outflow
      equations (eqs. 14-17), which the other rows would discard.
    """
    displacement, _ = make_space(spec.domain)
    dense = spec.neighbors.format == "dense"
    need_signal = spec.time.fixed_dt is None
    h_dt = spec.smoothing_length
    n_wall = spec.wall_rows if dense else 0
    open_ = spec.has("open_boundaries")
    out_cap = spec.open.outflow_capacity if (open_ and dense) else 0

    def rates(params: Params, particles: Particles, idx) -> Rates:
        n = particles.n
        m = n - n_wall  # mobile rows: 0 .. m-1
        dtype = particles.position.dtype
        kind = particles.kind
        mob = slice(0, m)
        pairs = gather_pairs(idx[:m] if dense else idx, particles.position, displacement,
                             dense)
        wall_pairs = None
        if n_wall:
            wall_pairs = gather_pairs(idx[m:], particles.position, displacement, dense,
                                      rows=jnp.arange(m, n))
        nb = neighbour_values(pairs, particles)
        wall_nb = neighbour_values(wall_pairs, particles) if n_wall else None
        if open_:
            # parked particles neither receive nor give anything (exactly, by mask)
            pairs = pairs._replace(mask=pairs.mask & (take_a(pairs, kind) != Kind.PARKED)
                                   & (nb.kind != Kind.PARKED))
            if n_wall:
                wall_pairs = wall_pairs._replace(mask=wall_pairs.mask
                                                 & (wall_nb.kind != Kind.PARKED))

        rho = particles.density
        if spec.has("summation_density"):
            with jax.named_scope("summation_density"):
                rho = rho.at[mob].set(summed_density(spec, particles, pairs, nb.mass, mob))
        p = eos.pressure(rho, params)
        v_visc = None
        if spec.has("no_slip"):
            with jax.named_scope("no_slip"):
                if n_wall:
                    v_wall = walls.viscous_velocity(particles, wall_pairs, wall_nb.kind,
                                                    wall_nb.velocity, spec.h, spec.dim,
                                                    slice(m, n))
                    v_visc = particles.velocity.at[m:].set(v_wall)
                else:
                    v_visc = walls.viscous_velocity(particles, pairs, nb.kind, nb.velocity,
                                                    spec.h, spec.dim)
        ctx = pair_context(spec, pairs, particles, nb, rho, p, v_visc)

        drho = pair_sum(continuity.density_rate(ctx, params), pairs, n)
        if spec.has("density_diffusion"):
            with jax.named_scope("density_diffusion"):
                drho = drho + pair_sum(diffusion.density_rate(
                    ctx, params, ctx.kind_a, ctx.kind_b), pairs, n)
        if spec.has("summation_density"):
            drho = jnp.where(kind[mob] == Kind.FLUID, 0.0, drho)

        pair_accel = pressure.acceleration(ctx, params)
        if spec.has("viscosity"):
            with jax.named_scope("viscosity"):
                pair_accel = pair_accel + viscosity.acceleration(ctx, params)
        if spec.has("les"):
            with jax.named_scope("les"):
                grad_v = les.velocity_gradient(pairs, ctx.within, ctx.grad_f, ctx.v_ab,
                                               ctx.m_b / ctx.rho_b, n)
                tau, _, _ = les.stress(grad_v, rho[mob], params, spec.h)
                tau = jnp.where((kind[mob] == Kind.FLUID)[:, None, None], tau, 0.0)
                tau = jnp.zeros((n, spec.dim, spec.dim), dtype).at[mob].set(tau)
                pair_accel = pair_accel + les.acceleration(pairs, ctx.within, ctx.grad_f, tau,
                                                           rho, ctx.m_b)
        accel = pair_sum(pair_accel, pairs, n)
        if spec.has("body_force"):
            with jax.named_scope("body_force"):
                accel = accel + params.body_force

        if open_:
            with jax.named_scope("open_boundaries"):
                accel, drho = _outflow(spec, params, particles, idx, pairs, ctx, rho, p,
                                       v_visc, accel, drho, m, out_cap, displacement, dense)
                prescribed = (kind[mob] == Kind.INFLOW) | (kind[mob] == Kind.PARKED)
                drho = jnp.where(prescribed, 0.0, drho)
                accel = jnp.where(prescribed[:, None], 0.0, accel)

        shift_v = None
        if spec.has("shifting"):
            with jax.named_scope("shifting"):
                shift_v = shifting.shift_velocity(ctx, pairs, params, n)
                if open_:  # shifting moves fluid particles only
                    shift_v = jnp.where((kind[mob] == Kind.FLUID)[:, None], shift_v, 0.0)

        signal = None
        if need_signal:
            xv = jnp.abs(jnp.sum(ctx.x_ab * ctx.v_ab, axis=-1)) * h_dt / (ctx.r**2 + ctx.eps2)
            signal = pair_max(jnp.where(ctx.mask, xv, 0.0), pairs, n)

        if n_wall:  # walls: eq. 9 only; zero acceleration, shift and signal
            v_ab = take_a(wall_pairs, particles.velocity) - wall_nb.velocity
            wctx = PairContext(  # what continuity needs, nothing else
                mask=wall_pairs.mask, within=None, x_ab=wall_pairs.x_ab, r=wall_pairs.r,
                grad_f=kernels.grad_factor(wall_pairs.r, spec.h, spec.dim),
                m_b=wall_nb.mass, rho_a=None, rho_b=None, p_a=None, p_b=None, v_ab=v_ab,
                v_ab_viscous=v_ab, kind_a=None, kind_b=wall_nb.kind,
                h_smooth=spec.smoothing_length, eps_factor=spec.eps_factor)
            drho = jnp.concatenate([drho, pair_sum(continuity.density_rate(wctx, params),
                                                   wall_pairs, n)])
            accel = jnp.concatenate([accel, jnp.zeros((n_wall, spec.dim), dtype)])
            if shift_v is not None:
                shift_v = jnp.concatenate([shift_v, jnp.zeros((n_wall, spec.dim), dtype)])
            if signal is not None:
                signal = jnp.concatenate([signal, jnp.zeros(n_wall, dtype)])
        return Rates(drho, accel, shift_v, signal, p, rho)

    return rates


def _outflow(spec, params, particles, idx, pairs, ctx, rho, p, v_visc, accel, drho, m,
             out_cap, displacement, dense):
    """Replace the rates of outflow particles by eqs. 14-17 (rows 0 .. m-1)."""
    kind = particles.kind
    is_out = kind[:m] == Kind.OUTFLOW
    if not out_cap:  # every mobile row
        out_accel, out_drho = outflow.outflow_rates(
            ctx, pairs, particles, params, spec.open, spec.h, spec.dim,
            spec.has("viscosity"), slice(0, m))
        accel = jnp.where(is_out[:, None], out_accel, accel)
        if out_drho is not None:
            drho = jnp.where(is_out, out_drho, drho)
        return accel, drho
    # the outflow rows, gathered: fixed size, padded with row index n (all pairs masked)
    n = particles.n
    rows = jnp.nonzero(is_out, size=out_cap, fill_value=n)[0]
    out_pairs = gather_pairs(idx[jnp.minimum(rows, n - 1)], particles.position,
                             displacement, dense, rows=rows)
    out_nb = neighbour_values(out_pairs, particles)
    out_pairs = out_pairs._replace(mask=out_pairs.mask & (out_nb.kind != Kind.PARKED))
    out_ctx = pair_context(spec, out_pairs, particles, out_nb, rho, p, v_visc)
    out_accel, out_drho = outflow.outflow_rates(
        out_ctx, out_pairs, particles, params, spec.open, spec.h, spec.dim,
        spec.has("viscosity"), jnp.minimum(rows, n - 1))
    accel = accel.at[rows].set(out_accel, mode="drop")
    if out_drho is not None:
        drho = drho.at[rows].set(out_drho, mode="drop")
    return accel, drho
