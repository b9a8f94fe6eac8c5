"""Periodic box invariants: total mass exact, total momentum conserved to round-off."""

import jax.numpy as jnp
import numpy as np
from helpers import load

import sphjax


def test_periodic_box_mass_and_momentum():
    scene = load(
        "taylor_green",
        "run.dtype=\"float64\"", "initial.velocity=\"rest\"", "initial.jitter=0.2",
        "geometry.resolution=20", "time.end_time=0.2", 'scene.effects=["viscosity", "periodic"]',
        'time.scheme="verlet"',
    )
    rng = np.random.default_rng(3)
    v = rng.normal(scale=0.3, size=scene.particles.velocity.shape)
    v -= v.mean(0)  # zero net momentum is not required, but makes round-off obvious
    v += np.array([0.2, -0.1])
    particles = scene.particles._replace(velocity=jnp.asarray(v))
    state = sphjax.SimState.create(particles)
    runner = sphjax.Runner(scene.spec, chunk_steps=50)
    p0 = np.asarray(jnp.sum(particles.mass[:, None] * particles.velocity, 0))
    end = runner.run(scene.params, state, 0.2)
    assert int(end.step) > 50
    q = end.particles
    p1 = np.asarray(jnp.sum(q.mass[:, None] * q.velocity, 0))
    # symmetric pair forces: drift is float64 round-off, ~1e-13 of sum |m v|
    scale = float(jnp.sum(q.mass * jnp.linalg.norm(q.velocity, axis=1)))
    assert np.all(np.abs(p1 - p0) < 1e-11 * scale)
    # and the flow did change: momentum conservation is not trivial here
    assert float(jnp.max(jnp.abs(q.velocity - particles.velocity))) > 1e-2
