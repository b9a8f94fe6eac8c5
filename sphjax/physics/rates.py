"""Right-hand sides of eqs. 9-11, assembled at trace time from the scene's effects.

An effect the ``Spec`` does not name is never traced: the choice is a Python ``if`` on
static configuration, not a zero coefficient.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from sphjax import eos, kernels, open_boundary
from sphjax.kernels import lattice_kernel_sum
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
    """Per-particle values gathered at the neighbour end of each pair (one gather).
    kind is None where no term of the scene reads it."""

    velocity: jax.Array
    mass: jax.Array
    kind: jax.Array | None


def needs_kind(spec: Spec) -> bool:
    """Whether any term reads the neighbour's kind (walls' no-slip average, density
    diffusion, the open boundaries' masks and outflow sums, extrapolated wall pressure)."""
    return (spec.has("open_boundaries") or spec.has("no_slip")
            or spec.has("density_diffusion") or spec.wall_pressure == "extrapolated")


def neighbour_values(pairs, particles: Particles, with_kind: bool = True) -> NeighbourValues:
    if not with_kind:
        return NeighbourValues(*take_b(pairs, particles.velocity, particles.mass), None)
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
        kind_a=None if nb.kind is None else take_a(pairs, particles.kind),
        kind_b=nb.kind,
        h_smooth=spec.smoothing_length,
        eps_factor=spec.eps_factor,
    )


def by_rows(fn, idx, lo: int, count: int, block: int):
    """``fn(idx_block, rows_block)`` -> per-row results (a pytree of (B, ...)) for the
    rows ``lo .. lo + count - 1`` of ``idx``, evaluated over blocks of ``block`` rows and
    written into (count, ...) results: the pair temporaries are those of one block. The
    blocks are sliced from ``idx`` as it is (no padded or sliced copy of the N x K list);
    the last block is shifted back to end at the last row, so it recomputes a few rows
    of the one before (the same values)."""
    rows_a_block = min(block, count)
    n_blocks = -(-count // rows_a_block)

    def first_of(i):  # row offset of block i within the group
        return jnp.minimum(i * rows_a_block, count - rows_a_block).astype(jnp.int32)

    def block_out(i):
        rel = first_of(i)
        ib = jax.lax.dynamic_slice_in_dim(idx, lo + rel, rows_a_block, axis=0)
        return fn(ib, lo + rel + jnp.arange(rows_a_block, dtype=jnp.int32))

    shapes = jax.eval_shape(block_out, jnp.int32(0))
    init = jax.tree.map(lambda a: jnp.zeros((count,) + a.shape[1:], a.dtype), shapes)

    def body(i, outs):
        rel = first_of(i)
        return jax.tree.map(lambda buf, v: jax.lax.dynamic_update_slice_in_dim(
            buf, v, rel, axis=0), outs, block_out(i))

    return jax.lax.fori_loop(0, n_blocks, body, init)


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

    The work runs in stages, each needing the previous one's per-particle result at every
    neighbour: summed density; the walls' no-slip velocity and continuity; the pair sums
    of eqs. 9-11 (and the LES velocity gradient); the LES stress divergence. With
    ``spec.neighbors.blocked`` every stage runs over blocks of ``block_rows`` rows
    (``by_rows``), so no pair temporary spans the whole list; otherwise each group's
    pairs are gathered once and shared by the stages.
    """
    displacement, _ = make_space(spec.domain)
    dense = spec.neighbors.format == "dense"
    blocked = dense and spec.neighbors.blocked
    need_signal = spec.time.fixed_dt is None
    h_dt = spec.smoothing_length
    n_wall = spec.wall_rows if dense else 0
    open_ = spec.has("open_boundaries")
    out_cap = spec.open.outflow_capacity if (open_ and dense) else 0
    with_kind = needs_kind(spec)  # static: a scene without such terms never gathers kinds
    extrapolated_walls = n_wall > 0 and spec.wall_pressure == "extrapolated"
    # under summation_density no mobile row keeps eq. 9: fluid takes the kernel sum, the
    # inflow zone and parked slots are prescribed, and outflow particles take eqs. 14-17,
    # except with the convective outflow, whose density follows eq. 9, and walls not in
    # rows of their own (a sparse list, or wall_rows = 0)
    eq9_on_mobile_rows = not spec.has("summation_density") or (
        open_ and spec.open.outflow == "convective") or (spec.has("walls") and not n_wall)

    def rates(params: Params, particles: Particles, idx) -> Rates:
        n = particles.n
        m = n - n_wall  # mobile rows: 0 .. m-1
        dtype = particles.position.dtype
        kind = particles.kind
        mob = slice(0, m)
        groups = {"mobile": (0, m)}  # rows lo .. lo + count - 1 of the list
        if n_wall:
            groups["wall"] = (m, n_wall)
        cache = {}

        def pairs_of(group, i, r):
            """Pairs of rows ``r`` and their neighbour values; parked ends masked."""
            if not blocked and group in cache:
                return cache[group]
            pairs = gather_pairs(i, particles.position, displacement, dense, r)
            nb = neighbour_values(pairs, particles, with_kind)
            if open_:  # parked particles neither receive nor give anything (by mask)
                pairs = pairs._replace(mask=pairs.mask & (take_a(pairs, kind) != Kind.PARKED)
                                       & (nb.kind != Kind.PARKED))
            if not blocked:
                cache[group] = pairs, nb
            return pairs, nb

        def stage(group, fn):
            """fn(pairs, nb, rows) -> per-row results, on every row of the group."""
            lo, count = groups[group]

            def on(ib, rb):
                pairs, nb = pairs_of(group, ib, rb)
                return fn(pairs, nb, slice(None) if pairs.rows is None else pairs.rows)

            if blocked:
                return by_rows(on, idx, lo, count, spec.neighbors.block_rows)
            if not dense:
                return on(idx, None)
            return on(idx[lo:lo + count], jnp.arange(lo, lo + count))

        rho = particles.density
        if spec.has("summation_density"):
            with jax.named_scope("summation_density"):
                rho = rho.at[mob].set(stage("mobile", lambda pairs, nb, rows: summed_density(
                    spec, particles, pairs, nb.mass, rows)))
        p = eos.pressure(rho, params)

        v_visc, drho_wall = None, None
        if n_wall:
            def wall_terms(pairs, nb, rows):
                out = {}
                if extrapolated_walls:  # the fluid's pressure instead of eq. 9
                    out["p_wall"] = walls.extrapolated_pressure(
                        particles, pairs, nb.kind, p, rho, params, spec.h, spec.dim)
                else:
                    v_ab = take_a(pairs, particles.velocity) - nb.velocity
                    wctx = PairContext(  # what continuity needs, nothing else
                        mask=pairs.mask, within=None, x_ab=pairs.x_ab, r=pairs.r,
                        grad_f=kernels.grad_factor(pairs.r, spec.h, spec.dim), m_b=nb.mass,
                        rho_a=None, rho_b=None, p_a=None, p_b=None, v_ab=v_ab,
                        v_ab_viscous=v_ab, kind_a=None, kind_b=nb.kind,
                        h_smooth=spec.smoothing_length, eps_factor=spec.eps_factor)
                    out["drho"] = pair_sum(continuity.density_rate(wctx, params), pairs, n)
                if spec.has("no_slip"):
                    out["v_visc"] = walls.viscous_velocity(
                        particles, pairs, nb.kind, nb.velocity, spec.h, spec.dim, rows,
                        spec.wall_surface, spec.dx)
                return out

            with jax.named_scope("walls"):
                wall_out = stage("wall", wall_terms)
            if extrapolated_walls:  # the walls' pressure follows the fluid's, no memory
                p_fluid, seen = wall_out["p_wall"]
                p_wall = jnp.where(seen, p_fluid, p[m:])
                p = p.at[m:].set(p_wall)
                rho = rho.at[m:].set(eos.density_from_pressure(
                    p_wall - params.background_pressure, params.rho0, params.c0, params.gamma))
                drho_wall = jnp.zeros(n_wall, dtype)
            else:
                drho_wall = wall_out["drho"]
            if spec.has("no_slip"):
                v_visc = particles.velocity.at[m:].set(wall_out["v_visc"])
        elif spec.has("no_slip"):
            with jax.named_scope("no_slip"):
                v_visc = particles.velocity.at[mob].set(stage(
                    "mobile", lambda pairs, nb, rows: walls.viscous_velocity(
                        particles, pairs, nb.kind, nb.velocity, spec.h, spec.dim, rows,
                        spec.wall_surface, spec.dx)))

        def mobile_terms(pairs, nb, rows):
            ctx = pair_context(spec, pairs, particles, nb, rho, p, v_visc)
            out = {}
            if not eq9_on_mobile_rows:  # the kernel sum replaces it for every mobile row
                drho = jnp.zeros(pairs.mask.shape[:1] if dense else (n,), dtype)
            elif spec.has("gradient_correction"):
                with jax.named_scope("gradient_correction"):
                    drho = continuity.corrected_density_rate(ctx, pairs, rho[rows], n)
            else:
                drho = pair_sum(continuity.density_rate(ctx, params), pairs, n)
            if eq9_on_mobile_rows and spec.has("density_diffusion"):
                with jax.named_scope("density_diffusion"):
                    drho = drho + pair_sum(diffusion.density_rate(
                        ctx, params, ctx.kind_a, ctx.kind_b), pairs, n)
            out["drho"] = drho
            pair_accel = pressure.acceleration(ctx, params)
            if spec.has("artificial_stress"):
                with jax.named_scope("artificial_stress"):
                    pair_accel = pair_accel + pressure.artificial_stress(
                        ctx, params, spec.dx, spec.h, spec.dim)
            if spec.has("viscosity"):
                with jax.named_scope("viscosity"):
                    pair_accel = pair_accel + viscosity.acceleration(ctx, params)
            out["accel"] = pair_sum(pair_accel, pairs, n)
            if spec.has("les"):
                with jax.named_scope("les"):
                    out["grad_v"] = les.velocity_gradient(pairs, ctx.within, ctx.grad_f,
                                                          ctx.v_ab, ctx.m_b / ctx.rho_b, n)
            if open_ and not out_cap:  # the outflow equations on every row
                with jax.named_scope("open_boundaries"):
                    out["out_accel"], out_drho = outflow.outflow_rates(
                        ctx, pairs, particles, params, spec.open, spec.h, spec.dim,
                        spec.has("viscosity"), rows)
                    if out_drho is not None:
                        out["out_drho"] = out_drho
            if spec.has("shifting"):
                with jax.named_scope("shifting"):
                    out["shift"] = shifting.shift_velocity(ctx, pairs, params, n)
            if need_signal:
                xv = (jnp.abs(jnp.sum(ctx.x_ab * ctx.v_ab, axis=-1)) * h_dt
                      / (ctx.r**2 + ctx.eps2))
                out["signal"] = pair_max(jnp.where(ctx.mask, xv, 0.0), pairs, n)
            return out

        out = stage("mobile", mobile_terms)
        drho, accel = out["drho"], out["accel"]
        kind_m = kind[mob]
        if spec.has("summation_density"):
            drho = jnp.where(kind_m == Kind.FLUID, 0.0, drho)
        if spec.has("les"):
            with jax.named_scope("les"):
                tau, _, _ = les.stress(out["grad_v"], rho[mob], params, spec.h)
                tau = jnp.where((kind_m == Kind.FLUID)[:, None, None], tau, 0.0)
                tau = jnp.zeros((n, spec.dim, spec.dim), dtype).at[mob].set(tau)

                def stress_terms(pairs, nb, rows):
                    within = pairs.mask & (pairs.r < spec.h)
                    grad_f = kernels.grad_factor(pairs.r, spec.h, spec.dim)
                    return pair_sum(les.acceleration(pairs, within, grad_f, tau, rho, nb.mass),
                                    pairs, n)

                accel = accel + stage("mobile", stress_terms)
        if spec.has("body_force"):
            with jax.named_scope("body_force"):
                accel = accel + params.body_force

        if open_:
            with jax.named_scope("open_boundaries"):
                is_out = kind_m == Kind.OUTFLOW
                if out_cap:
                    accel, drho = _outflow_rows(spec, params, particles, idx, rho, p, v_visc,
                                                accel, drho, m, out_cap, displacement, dense)
                else:
                    accel = jnp.where(is_out[:, None], out["out_accel"], accel)
                    if "out_drho" in out:
                        drho = jnp.where(is_out, out["out_drho"], drho)
                prescribed = (kind_m == Kind.INFLOW) | (kind_m == Kind.PARKED)
                drho = jnp.where(prescribed, 0.0, drho)
                accel = jnp.where(prescribed[:, None], 0.0, accel)

        shift_v = out.get("shift")
        if shift_v is not None and open_:  # shifting moves fluid particles only
            shift_v = jnp.where((kind_m == Kind.FLUID)[:, None], shift_v, 0.0)
            if spec.open.shift_margin > 0:  # static: no shift next to the open planes
                x = particles.position[mob]
                s_in = open_boundary.inlet_distance(spec.open, x)
                d_out = open_boundary.outlet_distance(spec.open, x)
                away = (s_in > spec.open.shift_margin) & (d_out < -spec.open.shift_margin)
                shift_v = jnp.where(away[:, None], shift_v, 0.0)
        signal = out.get("signal")

        if n_wall:  # walls: eq. 9 only; zero acceleration, shift and signal
            drho = jnp.concatenate([drho, drho_wall])
            accel = jnp.concatenate([accel, jnp.zeros((n_wall, spec.dim), dtype)])
            if shift_v is not None:
                shift_v = jnp.concatenate([shift_v, jnp.zeros((n_wall, spec.dim), dtype)])
            if signal is not None:
                signal = jnp.concatenate([signal, jnp.zeros(n_wall, dtype)])
        return Rates(drho, accel, shift_v, signal, p, rho)

    return rates


def _outflow_rows(spec, params, particles, idx, rho, p, v_visc, accel, drho, m, out_cap,
                  displacement, dense):
    """Replace the rates of outflow particles (rows 0 .. m-1) by eqs. 14-17, evaluated
    on ``out_cap`` rows gathered by kind: fixed size, padded with row index N (all pairs
    masked)."""
    kind = particles.kind
    is_out = kind[:m] == Kind.OUTFLOW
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
