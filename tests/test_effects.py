"""An effect the scene does not name is never traced (it is absent from the program)."""

import jax
import jax.numpy as jnp
from helpers import load

from sphjax.neighbors import neighbor_fn
from sphjax.step import make_step


def lowered_text(scene):
    nf = neighbor_fn(scene.spec.domain, scene.spec.neighbors)
    nbrs = nf.allocate(scene.particles.position)
    step = make_step(scene.spec, nf)
    state = scene.initial_state()
    lowered = jax.jit(step).lower(scene.params, (state, nbrs), jnp.asarray(1.0, state.time.dtype))
    jaxpr = jax.make_jaxpr(step)(scene.params, (state, nbrs), jnp.asarray(1.0, state.time.dtype))
    return lowered.as_text(debug_info=True), len(jaxpr.jaxpr.eqns) + sum(
        len(e.params["jaxpr"].eqns) for e in jaxpr.jaxpr.eqns if "jaxpr" in e.params
        and hasattr(e.params["jaxpr"], "eqns"))


def test_absent_effects_are_not_traced():
    full = load("taylor_green")  # viscosity + shifting + periodic
    bare = load("taylor_green", 'scene.effects=["periodic"]')
    text_full, n_full = lowered_text(full)
    text_bare, n_bare = lowered_text(bare)
    for effect in ("viscosity", "shifting"):
        assert f"/{effect}/" in text_full
        assert f"/{effect}/" not in text_bare
    assert n_bare < n_full


def test_les_and_open_boundaries_are_traced_only_when_named():
    les = load("taylor_green", 'scene.effects=["periodic", "viscosity", "les"]')
    text_les, n_les = lowered_text(les)
    text_plain, n_plain = lowered_text(load("taylor_green",
                                            'scene.effects=["periodic", "viscosity"]'))
    assert "/les/" in text_les and "/les/" not in text_plain
    assert n_plain < n_les
    text_open, _ = lowered_text(load("channel_open", "geometry.length=1.0",
                                     "geometry.resolution=8"))
    assert "/open_boundaries/" in text_open and "/open_boundaries/" not in text_les


def test_density_diffusion_is_traced_only_when_named():
    with_it = load("taylor_green", 'scene.effects=["periodic", "viscosity", '
                   '"density_diffusion"]', 'time.scheme="symplectic"')
    without = load("taylor_green", 'scene.effects=["periodic", "viscosity"]',
                   'time.scheme="symplectic"')
    text_with, n_with = lowered_text(with_it)
    text_without, n_without = lowered_text(without)
    assert "/density_diffusion/" in text_with
    assert "/density_diffusion/" not in text_without
    assert n_without < n_with


def test_gradient_correction_is_traced_only_when_named():
    with_it = load("taylor_green_re10k", 'scene.effects=["periodic", "gradient_correction"]',
                   "geometry.resolution=12")
    without = load("taylor_green_re10k", 'scene.effects=["periodic"]', "geometry.resolution=12")
    text_with, n_with = lowered_text(with_it)
    text_without, n_without = lowered_text(without)
    assert "/gradient_correction/" in text_with
    assert "/gradient_correction/" not in text_without
    assert n_without < n_with


def test_artificial_stress_is_traced_only_when_named():
    with_it = load("disordered_box", 'scene.effects=["viscosity", "walls", "summation_density", '
                   '"artificial_stress"]', "geometry.resolution=8")
    without = load("disordered_box", "geometry.resolution=8")
    text_with, n_with = lowered_text(with_it)
    text_without, n_without = lowered_text(without)
    assert "/artificial_stress/" in text_with
    assert "/artificial_stress/" not in text_without
    assert n_without < n_with


def test_wall_density_floor_is_traced_only_when_named():
    base = '"viscosity", "walls", "no_slip", "open_boundaries", "density_diffusion"'
    with_it = load("impulsive_start", f'scene.effects=[{base}, "wall_density_floor"]',
                   "geometry.resolution=8")
    without = load("impulsive_start", f"scene.effects=[{base}]", "geometry.resolution=8")
    text_with, n_with = lowered_text(with_it)
    text_without, n_without = lowered_text(without)
    assert "/wall_density_floor/" in text_with
    assert "/wall_density_floor/" not in text_without
    assert n_without < n_with
