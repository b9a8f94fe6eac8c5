"""Right-hand sides of eqs. 9-11: a fold over the scene's terms.

The terms (``sphjax.physics.terms``) say what is summed, the strategy
(``sphjax.physics.strategy``) how the neighbour list is walked. An effect the ``Spec``
does not name has no term, so it is never traced: the choice is static configuration,
not a zero coefficient.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from sphjax import eos
from sphjax.physics.strategy import Strategy
from sphjax.physics.terms import Contribution, Fields, Group, Stage, combine, fold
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


def make_rates(spec: Spec):
    """Return ``rates(params, particles, idx, wall_k=None, layout=None, halo=None) ->
    Rates`` for this scene (``wall_k``: the columns the list's wall rows fill,
    ``neighbors.wall_columns``, None walks all; ``layout``: the order of its rows over
    the devices, ``neighbors.row_order``, None by slot; ``halo``: the slots of a list
    with each pair once that a device reads from each neighbouring device,
    ``neighbors.slot_halo``, None every particle's): one fold over
    the scene's terms (``Spec.terms``), stage by stage, each stage one pass over the rows
    of each group its terms run on, laid out by the scene's ``Strategy``. A stage's
    fields (summed density, the walls' pressure and velocity, the LES stress) are
    written back to the particles before the next stage reads them at every neighbour.
    Then the outflow particles take the outflow terms' rates, the post-steps run on the
    mobile rows, and the wall rows' eq. 9 rates are appended."""
    terms = spec.terms
    strategy = Strategy.for_spec(spec, terms)
    passes = []  # (stage, group, the terms of that pass), in order
    for stage in sorted({t.stage for t in terms}):
        for group in sorted({t.group for t in terms if t.stage == stage}):
            passes.append((stage, group, tuple(t for t in terms
                                               if t.stage == stage and t.group == group)))

    def rates(params: Params, particles: Particles, idx, wall_k: int | None = None,
              layout=None, halo: int | None = None) -> Rates:
        ev = strategy.bind(particles, idx, wall_k, layout, halo)
        fields = Fields(particles.density, eos.pressure(particles.density, params))
        for term in terms:
            fields = fields._replace(**term.fields(particles))
        out = {}
        for stage, group, selected in passes:
            c = ev.run(group, lambda ctx, prm, selected=selected: fold(selected, ctx, prm),
                       fields, final=stage >= Stage.GRADIENT, params=params)
            fields = ev.set_fields(group, fields, c, lambda rho: eos.pressure(rho, params))
            out[group] = combine(out.get(group, Contribution()), c)
        rows = ev.mobile_rows()
        dtype = particles.position.dtype
        mobile = out[Group.MOBILE]
        mobile = mobile._replace(
            density_rate=(jnp.zeros(rows.n, dtype) if mobile.density_rate is None
                          else mobile.density_rate))
        if Group.OUTFLOW in out:
            mobile = ev.replace_outflow(mobile, out[Group.OUTFLOW])
        for term in terms:
            mobile = term.post(params, rows, mobile)
        c = ev.with_wall_rows(mobile, out.get(Group.WALL))
        return Rates(c.density_rate, c.acceleration, c.shift_velocity, c.signal_speed,
                     fields.pressure, fields.density)

    return rates
