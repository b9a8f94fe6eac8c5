"""Chunked scan: overflow recovery, guards that stop runs with a report, exact end time."""

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import load

import sphjax
from sphjax.state import Status

CONVERGING = (
    'run.dtype="float64"', 'initial.velocity="rest"', "geometry.resolution=24",
    'scene.effects=["periodic"]', "time.dt=0.002", "neighbors.capacity_multiplier=1.0",
    "neighbors.skin_over_dx=0.3", "run.chunk_steps=20",
)


def converging_state(scene):
    x = np.asarray(scene.particles.position)
    v = -1.5 * np.sin(2 * np.pi * (x - 0.5)) / (2 * np.pi) * 2
    return sphjax.SimState.create(scene.particles._replace(velocity=jnp.asarray(v)))


def test_forced_overflow_is_recovered_and_matches_large_allocation():
    scene = load("taylor_green", *CONVERGING)
    t_end = 0.12
    small = sphjax.Runner(scene.spec, chunk_steps=20)
    out_small = small.run(scene.params, converging_state(scene), t_end)
    assert small.reallocations >= 1  # the compression really overflowed the list
    large = sphjax.Runner(scene.spec, chunk_steps=20, extra_capacity=40)
    out_large = large.run(scene.params, converging_state(scene), t_end)
    assert large.reallocations == 0
    assert sphjax.neighbors.capacity(large.neighbors) >= sphjax.neighbors.capacity(small.neighbors)
    # same physics; only the summation order over padded slots may differ (float64)
    for a, b in [(out_small.particles.position, out_large.particles.position),
                 (out_small.particles.velocity, out_large.particles.velocity),
                 (out_small.particles.density, out_large.particles.density)]:
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
    # and the particles did pile up (density rose well above rho0)
    assert float(out_small.particles.density.max()) > 1.05


def run_expecting(scene, state, flag):
    runner = sphjax.Runner(scene.spec, chunk_steps=10)
    with pytest.raises(sphjax.SimulationError) as info:
        runner.run(scene.params, state, scene.end_time)
    err = info.value
    assert Status(int(err.state.status)) & flag
    assert "at step" in err.report and "last good state kept" in err.report
    return err


def test_guard_nonfinite_keeps_last_good_state():
    scene = load("taylor_green", "geometry.resolution=16", "time.end_time=0.05")
    state = scene.initial_state()
    runner = sphjax.Runner(scene.spec, chunk_steps=10)
    state = runner.advance(scene.params, state, scene.end_time)  # 10 good steps
    bad = state.particles.velocity.at[5, 0].set(jnp.nan)
    state = state._replace(particles=state.particles._replace(velocity=bad))
    err = run_expecting(scene, state, Status.NONFINITE)
    assert int(err.state.fail_step) == 10
    assert "NONFINITE" in err.report


def test_guard_dt_floor():
    scene = load("taylor_green", "geometry.resolution=16", "time.end_time=0.05",
                 "time.dt_floor=1.0")
    err = run_expecting(scene, scene.initial_state(), Status.DT_FLOOR)
    assert int(err.state.step) == 0 and "dt_floor" in err.report


def test_guard_density_range():
    scene = load("taylor_green", "geometry.resolution=16", "time.end_time=0.05")
    p = scene.particles
    state = sphjax.SimState.create(p._replace(density=p.density.at[7].set(1.4)))
    err = run_expecting(scene, state, Status.DENSITY_RANGE)
    assert int(err.state.fail_particle) == 7 and "particle 7" in err.report


def test_guard_particle_escaping_the_domain():
    scene = load("hydrostatic", "geometry.resolution=8", "time.end_time=0.2")
    p = scene.particles
    top = int(np.argmax(np.where(np.asarray(p.kind) == 0, np.asarray(p.position[:, 1]), -1)))
    # a lone particle just below the top of the domain, leaving upwards
    y = scene.spec.domain.upper[1] - 0.05 * scene.spec.dx
    state = sphjax.SimState.create(p._replace(position=p.position.at[top, 1].set(y),
                                              velocity=p.velocity.at[top, 1].set(5.0)))
    err = run_expecting(scene, state, Status.ESCAPED)
    assert int(err.state.fail_particle) == top


def test_run_ends_exactly_at_end_time():
    scene = load("taylor_green", "geometry.resolution=16", "time.end_time=0.0123")
    end = sphjax.Runner(scene.spec, chunk_steps=7).run(scene.params, scene.initial_state(),
                                                        scene.end_time)
    assert float(end.time) == pytest.approx(0.0123, rel=1e-6)
