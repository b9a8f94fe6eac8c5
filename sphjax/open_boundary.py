"""Inflow zone, outflow zone and reservoir as fixed-size masked arrays.

Every particle slot exists for the whole run; its ``kind`` says what it is. After each
time step, ``recycle`` applies the transitions of section 2.4 / Figure 1 of the seed paper:

    INFLOW  --crosses the inlet plane-->            FLUID   (a PARKED slot refills the zone)
    PARKED  --fed to the inflow zone-->             INFLOW  (at x_crossed - zone_length n_in)
    FLUID   --crosses the outlet plane-->           OUTFLOW (and back, on backflow)
    OUTFLOW --leaves the zone (depth zone_length)-->PARKED  (at rest on a free parking spot)

A refill particle takes the transverse position of the particle that crossed, one zone
length upstream, so the five inflow columns stay regular. Matching "the k-th crossing
particle" with "the k-th parked slot" uses prefix sums, so shapes never change and the
whole update is a gather: differentiable in positions, velocities and
``Params.inlet_velocity`` (kinds and indices are integers and carry no gradient).

Parked particles sit on their own lattice of spots (``OpenSpec.parking_*``), spaced
beyond the neighbour-list reach and away from the pipe: they have no neighbours, so they
cost neither neighbour capacity nor cell-list crowding, and every pair with a parked
particle is masked anyway. A reservoir that runs dry (``RESERVOIR_EMPTY``) or a parking
lot that is full (``PARKING_FULL``) stops the run with the last good state.
"""

from __future__ import annotations

import math

import jax.numpy as jnp

from sphjax.safe import safe_divide, safe_sqrt
from sphjax.spec import OpenSpec, Spec
from sphjax.state import Kind, Params, SimState, Status, add_to_sums


def inlet_distance(open_spec: OpenSpec, position):
    """Signed distance past the inlet plane along the inflow direction (m)."""
    point = jnp.asarray(open_spec.inlet_point, position.dtype)
    normal = jnp.asarray(open_spec.inlet_normal, position.dtype)
    return (position - point) @ normal


def inlet_coordinates(open_spec: OpenSpec, position):
    """(s, r): signed distance past the inlet plane along the inflow direction, and the
    distance from the inlet axis (m)."""
    point = jnp.asarray(open_spec.inlet_point, position.dtype)
    normal = jnp.asarray(open_spec.inlet_normal, position.dtype)
    rel = position - point
    s = rel @ normal
    perp = rel - s[:, None] * normal
    r2 = jnp.sum(perp**2, axis=-1)
    r = safe_sqrt(r2)
    return s, r


def outlet_distance(open_spec: OpenSpec, position):
    """Signed distance past the outlet plane along its outward normal (m)."""
    point = jnp.asarray(open_spec.outlet_point, position.dtype)
    normal = jnp.asarray(open_spec.outlet_normal, position.dtype)
    return (position - point) @ normal


def inflow_velocity(open_spec: OpenSpec, params: Params, position):
    """Prescribed inflow velocity (N, d): v_B * profile(r/D) along the inlet normal."""
    normal = jnp.asarray(open_spec.inlet_normal, position.dtype)
    if open_spec.profile:
        _, r = inlet_coordinates(open_spec, position)
        table = jnp.asarray(open_spec.profile, position.dtype)
        shape = jnp.interp(r / open_spec.diameter, table[:, 0], table[:, 1])
    else:
        shape = jnp.ones(position.shape[0], position.dtype)
    return (params.inlet_velocity * shape)[:, None] * normal


def impose_inflow(spec: Spec, params: Params, particles):
    """Particles with the inflow zone's velocity set from ``params`` (start of a step)."""
    inflow = (particles.kind == Kind.INFLOW)[:, None]
    v = inflow_velocity(spec.open, params, particles.position)
    return particles._replace(velocity=jnp.where(inflow, v, particles.velocity))


def inflow_density(open_spec: OpenSpec, params: Params, particles, s_in):
    """The density the inflow particles carry: ``rho0`` ('prescribed', the paper) or
    ('extrapolated') the mass-weighted mean density of the fluid within
    ``inflow_slab`` past the inlet plane (``rho0`` while that slab is empty).

    With the density prescribed, both the velocity and the pressure are fixed at a
    subsonic inlet: the fluid next to it cannot hold a pressure other than p(rho0), and a
    pipe whose pressure falls below it is pulled away from the inflow zone (measured:
    ``configs/pipe_straight.toml``, README "Open boundaries"). Extrapolated, only the
    velocity is imposed and the inflow particles press on the fluid with its own
    pressure."""
    if open_spec.inflow_density == "prescribed":
        return params.rho0
    near = (particles.kind == Kind.FLUID) & (s_in >= 0) & (s_in < open_spec.inflow_slab)
    m = jnp.where(near, particles.mass, 0.0)
    total = jnp.sum(m)
    return safe_divide(jnp.sum(m * particles.density), total, fallback=params.rho0)


def _spot_of(open_spec: OpenSpec, position):
    """Index of the parking spot a position sits on (meaningful for parked slots only)."""
    counts = jnp.asarray(open_spec.parking_counts)
    origin = jnp.asarray(open_spec.parking_origin, position.dtype)
    cell = jnp.rint((position - origin) / open_spec.parking_spacing).astype(jnp.int32)
    cell = jnp.clip(cell, 0, counts - 1)
    flat = cell[:, 0]
    for k in range(1, len(open_spec.parking_counts)):
        flat = flat * counts[k] + cell[:, k]
    return flat


def _rank(mask, order=None):
    """Rank of each True slot among the True slots of ``mask``, counted in the original
    slot order: ``order`` (the original slot of each slot, ``sphjax.reorder``) or, if
    None, the slots' own."""
    if order is None:
        return jnp.cumsum(mask) - 1
    in_original = jnp.zeros(mask.shape[0], jnp.int32).at[order].set(mask.astype(jnp.int32))
    return (jnp.cumsum(in_original) - 1)[order]


def match_by_rank(src_mask, dst_mask, src_order=None, dst_order=None):
    """For each True slot of ``dst_mask``, the index of the source slot with the same
    rank among the True slots of ``src_mask`` (``len(src_mask)`` if there is none).

    Source slots beyond the number of destinations stay unmatched. ``src_order``,
    ``dst_order``: count the ranks in that original order (a permuted state, see
    ``_rank``); the indices returned are the current slots."""
    n_src = src_mask.shape[0]
    src_rank = _rank(src_mask, src_order)
    by_rank = jnp.full(n_src + 1, n_src, jnp.int32)
    by_rank = by_rank.at[jnp.where(src_mask, src_rank, n_src)].set(
        jnp.arange(n_src, dtype=jnp.int32), mode="drop")
    dst_rank = _rank(dst_mask, dst_order)
    return jnp.where(dst_mask, by_rank[jnp.clip(dst_rank, 0, n_src)], n_src)


def recycle(spec: Spec, params: Params, state: SimState,
            order=None) -> tuple[SimState, jnp.ndarray]:
    """Apply the kind transitions after a step. Returns (state, status bits).

    ``order`` (N,) int32: the original slot of each slot of a permuted state
    (``sphjax.reorder``), so that the k-th crossing particle and the k-th parked slot,
    and the k-th leaving particle and its spot, are those of the unpermuted state."""
    o = spec.open
    p = state.particles
    n = p.n
    dtype = p.position.dtype
    kind = p.kind
    s_in = inlet_distance(o, p.position)
    s_out = outlet_distance(o, p.position)

    # inflow particles past the inlet plane become fluid
    crossed = (kind == Kind.INFLOW) & (s_in >= 0)
    # fluid past the outlet plane enters the outflow zone; outflow pushed back leaves it
    to_outflow = (kind == Kind.FLUID) & (s_out >= 0)
    to_fluid = (kind == Kind.OUTFLOW) & (s_out < 0)
    # outflow particles beyond the zone go to the reservoir
    leaving = (kind == Kind.OUTFLOW) & (s_out >= o.zone_length)

    # refill: the k-th parked slot replaces the k-th crossing particle
    parked = kind == Kind.PARKED
    src = match_by_rank(crossed, parked, order, order)
    short_feed = jnp.sum(crossed) > jnp.sum(parked)
    fed = src < n
    src_safe = jnp.where(fed, src, 0)
    normal_in = jnp.asarray(o.inlet_normal, dtype)
    refill_pos = p.position[src_safe] - o.zone_length * normal_in

    # park: leaving particles take free spots (spots of slots fed this step are free)
    still_parked = parked & ~fed
    spots = _spot_of(o, p.position)
    n_spots = o.parking_spots
    taken = jnp.zeros(n_spots, bool).at[jnp.where(still_parked, spots, n_spots)].set(
        True, mode="drop")
    spot = match_by_rank(~taken, leaving, None, order)
    short_park = jnp.sum(leaving) > jnp.sum(~taken)
    spot_pos = (jnp.asarray(o.parking_origin, dtype)
                + o.parking_spacing * _unravel(spot, o.parking_counts, dtype))

    position = jnp.where(fed[:, None], refill_pos, p.position)
    position = jnp.where(leaving[:, None], spot_pos, position)
    new_kind = jnp.where(crossed | to_fluid, Kind.FLUID, kind)
    new_kind = jnp.where(to_outflow, Kind.OUTFLOW, new_kind)
    new_kind = jnp.where(fed, Kind.INFLOW, new_kind)
    new_kind = jnp.where(leaving, Kind.PARKED, new_kind).astype(jnp.int32)
    mass = jnp.where(fed, p.mass[src_safe], p.mass)

    inflow = new_kind == Kind.INFLOW
    velocity = jnp.where(inflow[:, None], inflow_velocity(o, params, position), p.velocity)
    velocity = jnp.where(leaving[:, None], 0.0, velocity)
    velocity_prev = state.velocity_prev
    if o.outflow_axial:  # static: traced only for scenes that ask for it
        n_out = jnp.asarray(o.outlet_normal, dtype)
        out = (new_kind == Kind.OUTFLOW)[:, None]
        velocity = jnp.where(out, (velocity @ n_out)[:, None] * n_out, velocity)
        velocity_prev = jnp.where(out, (velocity_prev @ n_out)[:, None] * n_out, velocity_prev)
    density = jnp.where(inflow, inflow_density(o, params, p._replace(kind=new_kind),
                                               s_in), p.density)
    density = jnp.where(leaving, params.rho0, density)

    changed = (fed | leaving)[:, None]
    particles = p._replace(position=position, velocity=velocity, density=density, mass=mass,
                           kind=new_kind)
    state = state._replace(
        particles=particles,
        velocity_prev=jnp.where(changed | inflow[:, None], velocity, velocity_prev),
        density_prev=jnp.where(changed[:, 0] | inflow, density, state.density_prev),
    )
    state = add_to_sums(state, mass_in=jnp.sum(jnp.where(crossed, p.mass, 0.0)),
                        mass_out=jnp.sum(jnp.where(to_outflow, p.mass, 0.0))
                        - jnp.sum(jnp.where(to_fluid, p.mass, 0.0)))
    status = (jnp.where(short_feed, Status.RESERVOIR_EMPTY, 0)
              | jnp.where(short_park, Status.PARKING_FULL, 0)).astype(jnp.int32)
    return state, status


def _unravel(flat, counts, dtype):
    flat = jnp.clip(flat, 0, math.prod(counts) - 1)
    coords = []
    for c in reversed(counts):
        coords.append(flat % c)
        flat = flat // c
    return jnp.stack(coords[::-1], axis=-1).astype(dtype)


def contained(spec: Spec, position):
    """True where a position is inside the region fluid may occupy."""
    c = spec.open.containment if spec.open is not None else None
    if c is None:
        return jnp.ones(position.shape[0], bool)
    if c.shape == "slab":
        x = position[:, c.axis]
        return (x >= c.lo) & (x <= c.hi)
    if c.shape == "bend":
        return c.bend.distance(position) <= c.radius
    point = jnp.asarray(c.point, position.dtype)
    direction = jnp.asarray(c.direction, position.dtype)
    rel = position - point
    perp = rel - (rel @ direction)[:, None] * direction
    return jnp.sum(perp**2, axis=-1) <= c.radius**2
