"""The pure step ``(params, (state, neighbors), t_end) -> (state, neighbors)`` and guards.

A guard that fires (NaN/inf, dt below the floor, fluid density out of bounds, a particle
leaving the physical domain) sets a ``Status`` flag, records the step and the particle,
and freezes the state at the last good step; the host turns that into an exception.
Once ``time >= t_end`` the step is a no-op, so a chunk may overrun the end safely and the
run ends exactly at ``t_end`` (the last dt is clipped).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from sphjax import integrate, open_boundary, reorder
from sphjax.neighbors import row_order, slot_halo, wall_columns
from sphjax.physics.rates import fluid_mask, make_rates
from sphjax.spec import Spec
from sphjax.state import Kind, Params, SimState, Status, flowing


def guard_flags(spec: Spec, params: Params, new: SimState, dt):
    """(status bits, per-particle 'bad' mask) for a candidate new state."""
    p = new.particles
    finite = (
        jnp.all(jnp.isfinite(p.position), axis=-1)
        & jnp.all(jnp.isfinite(p.velocity), axis=-1)
        & jnp.isfinite(p.density)
    )
    lo_rho, hi_rho = spec.time.density_bounds
    ratio = p.density / params.rho0
    bad_density = fluid_mask(spec, p) & ((ratio < lo_rho) | (ratio > hi_rho))
    lower = jnp.asarray(spec.domain.lower, p.position.dtype)
    upper = jnp.asarray(spec.domain.upper, p.position.dtype)
    bounded = jnp.asarray([not per for per in spec.domain.periodic])
    outside = (p.position < lower) | (p.position > upper)
    escaped = jnp.any(outside & bounded, axis=-1)
    through_wall = jnp.zeros_like(escaped)
    if spec.has("open_boundaries"):
        escaped = escaped & (p.kind != Kind.PARKED)
        through_wall = flowing(p.kind) & ~open_boundary.contained(spec, p.position)
    elif spec.containment is not None:  # a closed scene: on or behind a wall line
        through_wall = flowing(p.kind) & (spec.containment.depth(p.position) <= 0)
    outflow_full = False
    if spec.has("open_boundaries") and spec.open.outflow_capacity:
        outflow_full = jnp.sum(p.kind == Kind.OUTFLOW) > spec.open.outflow_capacity
    status = (
        jnp.where(jnp.all(finite), 0, Status.NONFINITE)
        | jnp.where(dt < spec.time.dt_floor, Status.DT_FLOOR, 0)
        | jnp.where(jnp.any(bad_density), Status.DENSITY_RANGE, 0)
        | jnp.where(jnp.any(escaped), Status.ESCAPED, 0)
        | jnp.where(jnp.any(through_wall), Status.THROUGH_WALL, 0)
        | jnp.where(outflow_full, Status.OUTFLOW_FULL, 0)
    ).astype(jnp.int32)
    bad = ~finite | bad_density | escaped | through_wall
    return status, bad


def make_step(spec: Spec, neighbor_fn):
    """Build the scanned step for a scene (effects resolved here, at trace time).

    ``step(params, carry, t_end) -> carry`` with ``carry = (state, neighbors)``, or
    ``(state, neighbors, order)`` in a reordered scan (``sphjax.reorder``: ``order`` (N,)
    int32 is the original slot of each slot; the state is re-sorted into cell order at
    every rebuild of the list when ``spec.neighbors.reorder``, and whatever depends on
    the slots' order uses the original one)."""
    rates_fn = make_rates(spec)
    resort = reorder.make_resort(spec) if spec.neighbors.reorder else None

    def step(params: Params, carry, t_end):
        state, neighbors = carry[:2]
        order = carry[2] if len(carry) > 2 else None
        if order is not None and resort is not None:
            state, neighbors, order = resort(state, neighbors, order)
        neighbors = neighbor_fn.update(state.particles.position, neighbors)
        if spec.has("open_boundaries"):
            state = state._replace(
                particles=open_boundary.impose_inflow(spec, params, state.particles))
        wall_k = wall_columns(neighbors)  # static: the list's wall rows' width
        layout = row_order(neighbors)  # static: its rows' order over the devices
        halo = slot_halo(neighbors)  # static: the slots a device reads of its neighbours'
        rates = rates_fn(params, state.particles, neighbors.idx, wall_k, layout, halo)
        replaced = []  # kinds whose density rates set outright instead of eq. 9
        if spec.has("summation_density"):  # the kernel sum for fluid
            replaced.append(Kind.FLUID)
        if spec.wall_pressure == "extrapolated":  # the fluid's pressure for walls
            replaced.append(Kind.WALL)
        if replaced:
            kind = state.particles.kind
            state = state._replace(
                particles=state.particles._replace(density=rates.density),
                density_prev=jnp.where(jnp.isin(kind, jnp.asarray(replaced)), rates.density,
                                       state.density_prev))
        dt_stable = integrate.time_step(spec, params, state, rates)
        dt = jnp.minimum(dt_stable, jnp.maximum(t_end - state.time, 0.0)).astype(state.time.dtype)
        if spec.time.scheme == "symplectic":
            new = integrate.advance_symplectic(
                spec, params, state, rates, dt,
                lambda particles: rates_fn(params, particles, neighbors.idx, wall_k, layout,
                                           halo))
        else:
            new = integrate.advance(spec, params, state, rates, dt)
        if spec.has("wall_density_floor"):
            with jax.named_scope("wall_density_floor"):
                new = integrate.floor_wall_density(params, new)
        open_status = 0
        if spec.has("open_boundaries"):
            new, open_status = open_boundary.recycle(spec, params, new, order)
        status, bad = guard_flags(spec, params, new, dt_stable)
        if spec.time.fixed_dt is None:  # name the particle that sets a collapsing dt
            dts = integrate.particle_time_steps(spec, params, state, rates)
            if order is None:
                limiting = jnp.arange(bad.shape[0]) == jnp.argmin(dts)
            else:  # the first of the smallest in the original order, as argmin would
                limiting = order == reorder.first_in_order(dts == jnp.min(dts), order)
            bad = bad | ((dt_stable < spec.time.dt_floor) & limiting)
        status = status | open_status
        failed = status != 0
        new = new._replace(
            status=status,
            fail_step=jnp.where(failed, state.step, -1),
            fail_particle=jnp.where(failed & jnp.any(bad), reorder.first_in_order(bad, order),
                                    -1).astype(jnp.int32),
        )
        keep_old = (state.status != 0) | (state.time >= t_end)
        # on failure, keep the last good particles but report the failure
        frozen_particles = keep_old | failed
        out = jax.tree.map(lambda o, n: jnp.where(frozen_particles, o, n), state, new)
        out = out._replace(
            status=jnp.where(keep_old, state.status, new.status),
            fail_step=jnp.where(keep_old, state.fail_step, new.fail_step),
            fail_particle=jnp.where(keep_old, state.fail_particle, new.fail_particle),
        )
        return (out, neighbors) if order is None else (out, neighbors, order)

    return step
