"""Particle state, physical parameters and the integrator state (all registered pytrees).

Separation of concerns (see ``sphjax.scene.Spec``):

* ``Spec`` (static, hashable) says *which* physics runs; changing it recompiles.
* ``Params`` (arrays) says *how much*; ``jax.grad`` and optax may touch every field.
* ``Particles`` / ``SimState`` hold the evolving fields.
"""

from __future__ import annotations

import enum
from typing import NamedTuple

import jax
import jax.numpy as jnp


class Kind(enum.IntEnum):
    """What a particle slot is. Stored as ``int32`` in ``Particles.kind``."""

    FLUID = 0
    WALL = 1  # dynamic boundary particle (Crespo et al. 2007): fixed or prescribed motion
    INFLOW = 2  # inflow zone: prescribed velocity and density (open boundaries)
    OUTFLOW = 3  # non-reflecting outflow zone (eqs. 14-17)
    PARKED = 4  # reservoir slot: at rest on a parking spot, contributes nothing


def flowing(kind):
    """Slots that carry fluid: fluid, inflow and outflow particles (not walls or parked)."""
    return (kind == Kind.FLUID) | (kind == Kind.INFLOW) | (kind == Kind.OUTFLOW)


class Status(enum.IntFlag):
    """Guard flags raised inside the scanned step and checked on the host."""

    OK = 0
    NONFINITE = 1
    DT_FLOOR = 2
    DENSITY_RANGE = 4
    ESCAPED = 8
    THROUGH_WALL = 16
    RESERVOIR_EMPTY = 32
    PARKING_FULL = 64
    NEIGHBOR_OVERFLOW = 128  # set on the host: the list still overflows after re-allocation
    OUTFLOW_FULL = 256  # more outflow particles than OpenSpec.outflow_capacity


class Particles(NamedTuple):
    """Per-particle fields; ``N`` particles in ``d`` = 2 or 3 dimensions.

    position: (N, d) m.  velocity: (N, d) m/s.  density: (N,) kg/m^3.
    mass: (N,) kg.  kind: (N,) int32, values of ``Kind``.
    """

    position: jax.Array
    velocity: jax.Array
    density: jax.Array
    mass: jax.Array
    kind: jax.Array

    @property
    def n(self) -> int:
        return self.position.shape[0]


class Params(NamedTuple):
    """Every physical constant a user may differentiate (all scalars or (d,) arrays).

    rho0: reference density (kg/m^3).  c0: numerical sound speed (m/s).
    gamma: Tait exponent (-).  nu: kinematic viscosity (m^2/s).
    body_force: (d,) acceleration, gravity included (m/s^2).
    background_pressure: added to eq. 3 (Pa), 0 in the paper.
    shift_beta: shifting coefficient beta of eq. 11 (-), 0.04 in the paper.
    v_max: estimated maximum flow speed used by shifting (eq. 11) (m/s).
    inlet_velocity: bulk inflow speed v_B of the open boundaries (m/s).
    les_cs, les_ci: Smagorinsky C_s and Yoshizawa C_I of eq. 7 (paper: 0.12, 0.00066).
    les_filter: filter width Delta / kernel support radius h (paper: 1).
    les_shear: factor on the 2 nu_t S_ij shear term of eq. 7 (paper: 1; DualSPHysics'
      SPS form: 2/3, i.e. 4/3 nu_t S_ij).
    diffusion_delta: delta of the ``density_diffusion`` remedy (-), 0.1 by default.
    artificial_stress: epsilon of the ``artificial_stress`` remedy (-), 0.2 by default.
    """

    rho0: jax.Array
    c0: jax.Array
    gamma: jax.Array
    nu: jax.Array
    body_force: jax.Array
    background_pressure: jax.Array
    shift_beta: jax.Array
    v_max: jax.Array
    inlet_velocity: jax.Array
    les_cs: jax.Array
    les_ci: jax.Array
    les_filter: jax.Array
    les_shear: jax.Array
    diffusion_delta: jax.Array
    artificial_stress: jax.Array

    @classmethod
    def create(cls, *, dim, dtype=jnp.float32, body_force=None, **values) -> Params:
        defaults = dict(gamma=7.0, nu=0.0, background_pressure=0.0, shift_beta=0.04, v_max=1.0,
                        inlet_velocity=0.0, les_cs=0.12, les_ci=0.00066, les_filter=1.0,
                        les_shear=1.0, diffusion_delta=0.1, artificial_stress=0.2)
        defaults.update(values)
        bf = jnp.zeros(dim) if body_force is None else jnp.asarray(body_force)
        if bf.shape != (dim,):
            raise ValueError(f"body_force must have {dim} components, got shape {bf.shape}")
        fields = {k: jnp.asarray(v, dtype) for k, v in defaults.items()}
        return cls(body_force=bf.astype(dtype), **fields)


class SimState(NamedTuple):
    """Integrator state at step n (Verlet needs step n-1 for velocity and density).

    particles: state at t^n.  velocity_prev, density_prev: v^{n-1}, rho^{n-1}.
    time: t^n (s).  step: n.  dt: last time step (s).
    status: ``Status`` bitmask, nonzero freezes the state at the last good step.
    fail_step, fail_particle: where the first guard fired (-1 if none).
    mass_in, mass_out: fluid mass that has crossed the inlet and (net) the outlet plane
      since the start (kg; zero without open boundaries).
    sum_error: (3,) what rounding has so far left out of time, mass_in and mass_out
      (``SUMS``; the exact sum less the stored one), carried into their next increment
      (``add_to_sums``): a float32 run at a fixed dt would otherwise round every step's
      addition to the time the same way (the paper's 54,000 steps of 3.7e-5 s would end
      9.3e-4 s short).
    """

    particles: Particles
    velocity_prev: jax.Array
    density_prev: jax.Array
    time: jax.Array
    step: jax.Array
    dt: jax.Array
    status: jax.Array
    fail_step: jax.Array
    fail_particle: jax.Array
    mass_in: jax.Array
    mass_out: jax.Array
    sum_error: jax.Array

    @classmethod
    def create(cls, particles: Particles) -> SimState:
        dtype = particles.position.dtype
        return cls(
            particles=particles,
            velocity_prev=particles.velocity,
            density_prev=particles.density,
            time=jnp.zeros((), dtype),
            step=jnp.zeros((), jnp.int32),
            dt=jnp.zeros((), dtype),
            status=jnp.zeros((), jnp.int32),
            fail_step=-jnp.ones((), jnp.int32),
            fail_particle=-jnp.ones((), jnp.int32),
            mass_in=jnp.zeros((), dtype),
            mass_out=jnp.zeros((), dtype),
            sum_error=jnp.zeros(len(SUMS), dtype),
        )


#: the running sums of a ``SimState`` added with compensation, in ``sum_error``'s order
SUMS = ("time", "mass_in", "mass_out")


def add_to_sums(state: SimState, **increments) -> SimState:
    """``state`` with the running sums named (of ``SUMS``) increased by the increments
    given, compensated: each increment first takes in what rounding left out of its
    sum so far (``sum_error``), and what this addition leaves out is found exactly
    (Knuth's two-sum, right whatever the sizes and signs of the sum and the increment:
    ``mass_out`` goes up and down) and kept for the next. The sum stays within about
    one rounding of the exact sum of the increments however many steps, where a plain
    float32 sum drifts by up to half a rounding of the total a step. (XLA keeps the
    order of floating-point operations, so the two-sum is not simplified away.)"""
    error = state.sum_error
    out = {}
    for i, name in enumerate(SUMS):
        if name not in increments:
            continue
        old = getattr(state, name)
        y = jnp.asarray(increments.pop(name), old.dtype) + error[i]
        new = old + y
        back = new - old  # the part of y the sum took
        lost = (old - (new - back)) + (y - back)  # exactly (old + y) - new
        error = error.at[i].set(lost)
        out[name] = new
    if increments:
        raise TypeError(f"add_to_sums: {sorted(increments)} are not running sums; "
                        f"those are {SUMS}")
    return state._replace(sum_error=error, **out)
