"""An effect the scene does not name is never traced: it has no term in the scene's term
tuple (``Spec.terms``) and is absent from the lowered program."""

import jax
import jax.numpy as jnp
from helpers import load

from sphjax.neighbors import neighbor_fn
from sphjax.physics.terms import names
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


def term_names(scene) -> set[str]:
    return names(scene.spec.terms)


def assert_only_with(effect: str, with_it, without):
    """``effect`` has a term in ``with_it``'s tuple and none in ``without``'s."""
    assert effect in term_names(with_it), effect
    assert effect not in term_names(without), effect


# the equation counts compare like with like: both scenes with every pair in both rows
# (``neighbors.pairs = "once"`` adds the other ends' shares, so more equations)
BOTH = 'neighbors.pairs="both"'


def test_absent_effects_are_not_traced():
    full = load("taylor_green", BOTH)  # viscosity + shifting + periodic
    bare = load("taylor_green", 'scene.effects=["periodic"]', BOTH)
    text_full, n_full = lowered_text(full)
    text_bare, n_bare = lowered_text(bare)
    for effect in ("viscosity", "shifting"):
        assert_only_with(effect, full, bare)
        assert f"/{effect}/" in text_full
        assert f"/{effect}/" not in text_bare
    assert n_bare < n_full


def test_les_and_open_boundaries_are_traced_only_when_named():
    les = load("taylor_green", 'scene.effects=["periodic", "viscosity", "les"]')
    plain = load("taylor_green", 'scene.effects=["periodic", "viscosity"]')
    assert_only_with("les", les, plain)
    text_les, n_les = lowered_text(les)
    text_plain, n_plain = lowered_text(plain)
    assert "/les/" in text_les and "/les/" not in text_plain
    assert n_plain < n_les
    channel = load("channel_open", "geometry.length=1.0", "geometry.resolution=8")
    assert_only_with("open_boundaries", channel, les)
    text_open, _ = lowered_text(channel)
    assert "/open_boundaries/" in text_open and "/open_boundaries/" not in text_les


def test_density_diffusion_is_traced_only_when_named():
    with_it = load("taylor_green", 'scene.effects=["periodic", "viscosity", '
                   '"density_diffusion"]', 'time.scheme="symplectic"')
    without = load("taylor_green", 'scene.effects=["periodic", "viscosity"]',
                   'time.scheme="symplectic"')
    assert_only_with("density_diffusion", with_it, without)
    text_with, n_with = lowered_text(with_it)
    text_without, n_without = lowered_text(without)
    assert "/density_diffusion/" in text_with
    assert "/density_diffusion/" not in text_without
    assert n_without < n_with


def test_gradient_correction_is_traced_only_when_named():
    with_it = load("taylor_green_re10k", 'scene.effects=["periodic", "gradient_correction"]',
                   "geometry.resolution=12", BOTH)
    without = load("taylor_green_re10k", 'scene.effects=["periodic"]', "geometry.resolution=12",
                   BOTH)
    assert_only_with("gradient_correction", with_it, without)
    text_with, n_with = lowered_text(with_it)
    text_without, n_without = lowered_text(without)
    assert "/gradient_correction/" in text_with
    assert "/gradient_correction/" not in text_without
    assert n_without < n_with


def test_artificial_stress_is_traced_only_when_named():
    with_it = load("disordered_box", 'scene.effects=["viscosity", "walls", "summation_density", '
                   '"artificial_stress"]', "geometry.resolution=8")
    without = load("disordered_box", "geometry.resolution=8")
    assert_only_with("artificial_stress", with_it, without)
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


def test_every_named_effect_of_the_rates_has_a_term():
    """The term tuple is derived from the scene: each effect the rates act on has its term,
    and the tuple holds nothing the scene did not call for beyond the always-present
    pressure gradient, eq. 9 and the dt signal speed."""
    effects = ('"viscosity", "walls", "no_slip", "open_boundaries", "gradient_correction", '
               '"density_diffusion", "artificial_stress", "les", "shifting"')
    scene = load("bend_re500_cpu", "geometry.resolution=4", f"scene.effects=[{effects}]")
    names = term_names(scene)
    assert set(scene.spec.effects) - {"periodic"} <= names
    assert names - set(scene.spec.effects) <= {"pressure", "signal_speed"}
    bare = load("taylor_green", 'scene.effects=["periodic"]')
    adaptive = {"signal_speed"} if bare.spec.time.fixed_dt is None else set()
    assert term_names(bare) == {"continuity", "pressure"} | adaptive
