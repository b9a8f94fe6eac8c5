"""Initial fields: the 3D Taylor-Green vortex and fields given as Python functions."""

import jax.numpy as jnp
import numpy as np
from helpers import load

import sphjax
from sphjax import eos
from sphjax.scene import taylor_green_field
from sphjax.state import Kind

BOX3D = {
    "scene": {"geometry": "periodic_box", "dimension": 3, "effects": ["viscosity"]},
    "fluid": {"rho0": 1.0, "nu": 0.01, "c0": 10.0, "v_max": 1.0},
    "geometry": {"size": [1.0, 1.0, 1.0], "resolution": 12},
    "initial": {"velocity": "taylor_green", "amplitude": 1.0, "pressure": True, "jitter": 0.0},
    "time": {"end_time": 0.1},
    "run": {"dtype": "float64"},
}


def test_3d_taylor_green_field_is_the_analytic_one_and_solenoidal():
    scene = sphjax.from_dict(BOX3D)
    p = scene.particles
    x = 2 * np.pi * np.asarray(p.position)
    u = np.sin(x[:, 0]) * np.cos(x[:, 1]) * np.cos(x[:, 2])
    v = -np.cos(x[:, 0]) * np.sin(x[:, 1]) * np.cos(x[:, 2])
    np.testing.assert_allclose(np.asarray(p.velocity), np.stack([u, v, 0 * u], -1),
                               atol=1e-12)
    pr = (np.cos(2 * x[:, 0]) + np.cos(2 * x[:, 1])) * (np.cos(2 * x[:, 2]) + 2) / 16
    np.testing.assert_allclose(np.asarray(eos.pressure(p.density, scene.params)), pr,
                               atol=1e-9)
    # divergence by central differences of the field function: zero to O(eps^2)
    rng = np.random.default_rng(0)
    pts, eps = rng.uniform(0, 1, (50, 3)), 1e-5
    div = sum((taylor_green_field(pts + eps * e, 1.0, 1.0, 1.0)[0][:, k]
               - taylor_green_field(pts - eps * e, 1.0, 1.0, 1.0)[0][:, k]) / (2 * eps)
              for k, e in enumerate(np.eye(3)))
    assert np.max(np.abs(div)) < 1e-8  # central differences: O(eps^2) = 1e-10 of k U


def test_the_2d_field_is_unchanged():
    scene = load("taylor_green", "geometry.resolution=16", "initial.jitter=0.0")
    x = 2 * np.pi * np.asarray(scene.particles.position)
    np.testing.assert_allclose(np.asarray(scene.particles.velocity)[:, 0],
                               -np.cos(x[:, 0]) * np.sin(x[:, 1]), atol=1e-6)


def test_initial_fields_from_python_functions_set_the_fluid_only():
    scene = load("poiseuille", "geometry.resolution=10", "geometry.length=1.0",
                 'run.dtype="float64"')
    kind = np.asarray(scene.particles.kind)
    fluid = kind == Kind.FLUID

    def shear(x):
        return np.stack([x[:, 1] ** 2, 0 * x[:, 0]], axis=-1)

    def pressure(x):
        return 0.01 * x[:, 1]

    state = scene.initial_state(velocity=shear, pressure=pressure)
    p = state.particles
    x = np.asarray(p.position)
    np.testing.assert_allclose(np.asarray(p.velocity)[fluid], shear(x)[fluid], atol=1e-12)
    np.testing.assert_array_equal(np.asarray(p.velocity)[~fluid],
                                  np.asarray(scene.particles.velocity)[~fluid])
    np.testing.assert_allclose(np.asarray(eos.pressure(p.density, scene.params))[fluid],
                               pressure(x)[fluid], atol=1e-12)
    np.testing.assert_array_equal(np.asarray(p.density)[~fluid],
                                  np.asarray(scene.particles.density)[~fluid])
    # a runnable state: one step from it stays finite
    runner = sphjax.Runner(scene.spec, chunk_steps=2)
    end = runner.run(scene.params, state, 1e9, max_steps=2)
    assert bool(jnp.all(jnp.isfinite(end.particles.velocity)))


def test_a_field_of_the_wrong_shape_is_a_clear_error():
    scene = load("taylor_green", "geometry.resolution=8")
    try:
        scene.initial_state(velocity=lambda x: x[:, 0])
    except ValueError as err:
        assert "velocity(x) returned shape (64,), expected (64, 2)" in str(err)
    else:
        raise AssertionError("no error")
