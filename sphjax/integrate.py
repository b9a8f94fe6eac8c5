"""Time step (eqs. 20-23) and the Verlet / Euler update (eqs. 18-19)."""

from __future__ import annotations

import jax.numpy as jnp

from sphjax import eos
from sphjax.neighbors import make_space
from sphjax.physics.rates import Rates, fluid_mask
from sphjax.safe import safe_divide, safe_norm, safe_sqrt
from sphjax.spec import Spec
from sphjax.state import Kind, Params, SimState, add_to_sums

#: accelerations (m/s^2) below this set no force bound on dt (sqrt(h / a) would be over
#: 3e4 s for h = 1 mm): it keeps h / a**2 and its gradient finite in float32
A_FLOOR = 1e-12


def _force_time_step(spec: Spec, h, a):
    """dt_f = cfl_force sqrt(h / |a|); +inf (no bound) where |a| is zero, e.g. from rest,
    with finite gradients there."""
    return spec.time.cfl_force * jnp.sqrt(safe_divide(h, a, A_FLOOR, jnp.inf))


def particle_time_steps(spec: Spec, params: Params, state: SimState, rates: Rates):
    """Per-particle min(dt_f, dt_cv) of eq. 20 (s), +inf for non-fluid; ``time_step`` is
    its minimum (the particle that sets dt is its argmin)."""
    h = spec.smoothing_length
    fluid = fluid_mask(spec, state.particles)
    dt_f = _force_time_step(spec, h, safe_norm(rates.acceleration))
    c = eos.sound_speed(state.particles.density, params)
    speed = c + rates.signal_speed + 2.5 * params.nu / h
    dt_cv = spec.time.cfl_acoustic * h / speed
    return jnp.where(fluid, jnp.minimum(dt_f, dt_cv), jnp.inf)


def time_step(spec: Spec, params: Params, state: SimState, rates: Rates):
    """dt = min(dt_f, dt_cv) (eqs. 20-21), with eq. 20 read as

        dt_f  = cfl_force    * min_a sqrt(h / |dv_a/dt|)
        dt_cv = cfl_acoustic * min_a h / (c_a + max_b |h x_ab.v_ab / (r_ab^2 + eps^2)| + 2.5 nu / h)

    where h = ``spec.smoothing_length`` (half the support radius by default), c_a from
    eq. 22, |dv/dt| from eq. 23, minima over fluid particles. A fixed dt bypasses this.
    """
    if spec.time.fixed_dt is not None:
        return jnp.asarray(spec.time.fixed_dt, state.time.dtype)
    h = spec.smoothing_length
    fluid = fluid_mask(spec, state.particles)
    a2 = jnp.sum(rates.acceleration**2, axis=-1)
    dt_f = _force_time_step(spec, h, safe_sqrt(jnp.max(jnp.where(fluid, a2, 0.0))))
    c = eos.sound_speed(state.particles.density, params)
    speed = c + rates.signal_speed + 2.5 * params.nu / h
    dt_cv = spec.time.cfl_acoustic * jnp.min(jnp.where(fluid, h / speed, jnp.inf))
    return jnp.minimum(dt_f, dt_cv)


def advance(spec: Spec, params: Params, state: SimState, rates: Rates, dt) -> SimState:
    """One step of eq. 18 (Verlet), or eq. 19 (Euler) every ``euler_every`` steps.

    Fluid: density and velocity by Verlet/Euler, position by
    x^{n+1} = x^n + dt (v^n + delta v_shift) + dt^2/2 a^n.
    Walls (dynamic boundary particles): density by the same scheme from eq. 9; velocity is
    the prescribed one and the position moves with it (zero for fixed walls).
    """
    p = state.particles
    every = spec.time.euler_every
    euler = state.step == 0
    if every > 0:
        euler = euler | (state.step % every == 0)
    rho_base = jnp.where(euler, p.density, state.density_prev)
    v_base = jnp.where(euler, p.velocity, state.velocity_prev)
    factor = jnp.where(euler, 1.0, 2.0).astype(dt.dtype)
    density = rho_base + factor * dt * rates.density_rate
    velocity = v_base + factor * dt * rates.acceleration
    drift = p.velocity if rates.shift_velocity is None else p.velocity + rates.shift_velocity
    displacement = dt * drift + 0.5 * dt**2 * rates.acceleration

    fluid = fluid_mask(spec, p)[:, None]
    displacement = jnp.where(fluid, displacement, dt * p.velocity)
    return _next_state(state, _move(spec, p, velocity, density, displacement, fluid), dt)


def floor_wall_density(params: Params, state: SimState) -> SimState:
    """The ``wall_density_floor`` remedy: wall density at least rho0 after each step.

    A dynamic boundary particle takes its density from eq. 9, which reads fluid moving
    away from it (the upstream end of a wall beside an inflow zone, fluid leaving a wall
    after an impact) as an expansion: its pressure turns negative and the wall pulls the
    fluid in. With the floor a wall only ever pushes. (DualSPHysics bounds its boundary
    density the same way.) Fluid density is left alone. Applied to the end of each step:
    the symplectic scheme's predictor (half a step) is not floored.
    """
    p = state.particles
    lifted = (p.kind == Kind.WALL) & (p.density < params.rho0)
    floored = jnp.where(lifted, params.rho0, p.density)  # no gradient split at the tie
    return state._replace(particles=p._replace(density=floored))


def _next_state(state: SimState, particles, dt) -> SimState:
    p = state.particles
    state = state._replace(
        particles=particles,
        velocity_prev=p.velocity,
        density_prev=p.density,
        step=state.step + 1,
        dt=dt,
    )
    return add_to_sums(state, time=dt)


def _move(spec: Spec, particles, velocity, density, displacement, fluid):
    _, shift = make_space(spec.domain)
    velocity = jnp.where(fluid, velocity, particles.velocity)
    return particles._replace(
        position=shift(particles.position, displacement), velocity=velocity, density=density
    )


def advance_symplectic(spec: Spec, params: Params, state: SimState, rates: Rates, dt,
                       rates_at) -> SimState:
    """Second-order symplectic position-Verlet (predictor-corrector), two rate evaluations.

    Not the paper's scheme: the leapfrog velocity update of eq. 18 is Richardson's scheme
    for the viscous term, unconditionally unstable when nu k^2 dt is not small, and the
    Euler form (eq. 19) every step is unstable for sound waves. Low-Reynolds validation
    scenes therefore use this scheme (``time.scheme = "symplectic"``):

        predictor:  x*, v*, rho* = x^n, v^n, rho^n + dt/2 (v^n, a^n, drho^n)
        corrector:  v^{n+1} = v^n + dt a*,  x^{n+1} = x^n + dt (v^n + v^{n+1})/2 + dt dv_shift*
                    rho^{n+1} = rho^n (2 - e)/(2 + e),  e = -dt drho*/rho*
    """
    p = state.particles
    fluid = fluid_mask(spec, p)[:, None]
    half = 0.5 * dt
    wall_move = dt * p.velocity
    pred_disp = jnp.where(fluid, half * p.velocity, 0.5 * wall_move)
    predicted = _move(spec, p, p.velocity + half * rates.acceleration,
                      p.density + half * rates.density_rate, pred_disp, fluid)
    mid = rates_at(predicted)
    velocity = p.velocity + dt * mid.acceleration
    velocity = jnp.where(fluid, velocity, p.velocity)
    drift = 0.5 * (p.velocity + velocity)
    if mid.shift_velocity is not None:
        drift = drift + mid.shift_velocity
    disp = jnp.where(fluid, dt * drift, wall_move)
    e = -dt * mid.density_rate / predicted.density
    density = p.density * (2.0 - e) / (2.0 + e)
    return _next_state(state, _move(spec, p, velocity, density, disp, fluid), dt)
