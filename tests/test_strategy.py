"""The evaluation strategy (``sphjax.physics.strategy``) changes how the neighbour list is
walked, never the rates: every strategy equals the plain whole-list evaluation (dense
rows, every term on every row, no blocks) on a bend with every effect and a perturbed
state, to float64 round-off. Tolerance: 1e-12 of each field's largest magnitude; the
strategies sum the same pairs in another order (blocks, gathered rows, a sparse list's
segment sums, jax-md's neighbour order), which moves float64 sums by ~1e-15 relative."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import load

import sphjax
from sphjax.physics.rates import make_rates
from sphjax.physics.terms import Group, Stage
from sphjax.state import Kind

EVERY = ('"viscosity", "walls", "no_slip", "open_boundaries", "summation_density", "les", '
         '"shifting", "density_diffusion"')
# eq. 9 on fluid rows, so the corrected gradient and the diffusion act there
CORRECTED = ('"viscosity", "walls", "no_slip", "open_boundaries", "gradient_correction", '
             '"density_diffusion", "artificial_stress", "les", "shifting"')


def perturbed_bend(effects: str):
    sc = load("bend_re500_cpu", "geometry.resolution=4", 'run.dtype="float64"',
              f"scene.effects=[{effects}]")
    p = sc.particles
    kind = np.asarray(p.kind)
    rng = np.random.default_rng(1)
    moving = jnp.asarray(kind != Kind.WALL)[:, None]
    # positions off the lattice by 1e-3 dx: on it, pairs sit exactly at the support
    # radius, where the shifting's neighbour count (eq. 12, r < h) is decided by the
    # last bit of r, which another fusion of the same sum rounds the other way
    jitter = 1e-3 * sc.spec.dx * rng.standard_normal(p.position.shape)
    p = p._replace(position=p.position + moving * jitter,
                   velocity=p.velocity + 2e-3 * moving * rng.standard_normal(p.velocity.shape),
                   density=p.density * (1 + 2e-3 * rng.standard_normal(p.n)))
    return sc, p


def plain(spec):
    """Every term on every row of the whole dense list, in one piece."""
    return dataclasses.replace(
        spec, wall_rows=0, open=dataclasses.replace(spec.open, outflow_capacity=0),
        neighbors=dataclasses.replace(spec.neighbors, blocked=False, wall_rows=0))


def strategies(spec):
    nb = spec.neighbors
    blocked = dataclasses.replace(nb, blocked=True, block_rows=97)  # several blocks
    assert nb.wall_rows == spec.wall_rows  # the scene's wall rows list mobile neighbours only
    return {
        "row groups": spec,
        "row groups, blocked": dataclasses.replace(spec, neighbors=blocked),
        "row groups, wall rows listing every neighbour": dataclasses.replace(
            spec, neighbors=dataclasses.replace(nb, wall_rows=0)),
        "blocked, no groups": dataclasses.replace(plain(spec), neighbors=dataclasses.replace(
            blocked, wall_rows=0)),
        "sparse": dataclasses.replace(plain(spec), neighbors=dataclasses.replace(
            nb, format="sparse", build="jax_md", blocked=False, wall_rows=0)),
        "jax-md dense build": dataclasses.replace(spec, neighbors=dataclasses.replace(
            nb, build="jax_md")),
    }


def rates_of(spec, params, p):
    nbrs = sphjax.neighbors.neighbor_fn(spec.domain, spec.neighbors).allocate(p.position)
    wall_k = sphjax.neighbors.wall_columns(nbrs)  # the wall rows' columns, as a step has
    assert (wall_k is not None) == bool(spec.neighbors.wall_rows and spec.wall_rows
                                        and spec.neighbors.build == "cells")
    return jax.jit(make_rates(spec), static_argnums=3)(params, p, nbrs.idx, wall_k)


def assert_same_rates(got, want, kind, label):
    used = {"density_rate": kind != -1, "pressure": kind != -1, "density": kind != -1,
            # walls' acceleration, shift and signal speed are never used (prescribed motion)
            "acceleration": kind != Kind.WALL, "shift_velocity": kind != Kind.WALL,
            "signal_speed": kind != Kind.WALL}
    for name, rows in used.items():
        a, b = np.asarray(getattr(got, name))[rows], np.asarray(getattr(want, name))[rows]
        scale = np.max(np.abs(b))
        assert scale > 0, name
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12 * scale,
                                   err_msg=f"{label}: {name}")


@pytest.mark.parametrize("effects", [EVERY, CORRECTED], ids=["summation", "corrected"])
def test_every_strategy_gives_the_plain_rates(effects):
    sc, p = perturbed_bend(effects)
    kind = np.asarray(p.kind)
    assert sc.spec.wall_rows > 0 and sc.spec.open.outflow_capacity > 0
    assert np.count_nonzero(kind == Kind.OUTFLOW) > 0  # the outflow rows are exercised
    want = rates_of(plain(sc.spec), sc.params, p)
    chosen = strategies(sc.spec)
    if effects == CORRECTED:  # the layouts that differ most from the plain one
        chosen = {k: chosen[k] for k in ("row groups, blocked", "sparse")}
    for label, spec in chosen.items():
        assert_same_rates(rates_of(spec, sc.params, p), want, kind, label)


def test_blocked_rows_give_the_grouped_rates_with_extrapolated_wall_pressure():
    """The walls' extrapolated pressure needs wall rows, so its reference is the grouped
    whole-list evaluation, on a list whose wall rows list every neighbour."""
    sc, p = perturbed_bend(EVERY)
    spec = dataclasses.replace(sc.spec, wall_pressure="extrapolated")
    blocked = dataclasses.replace(spec, neighbors=dataclasses.replace(
        spec.neighbors, blocked=True, block_rows=97))
    kind = np.asarray(p.kind)
    # the reference's wall rows list every neighbour; both others only the mobile ones
    want = rates_of(dataclasses.replace(spec, neighbors=dataclasses.replace(
        spec.neighbors, wall_rows=0)), sc.params, p)
    assert_same_rates(rates_of(spec, sc.params, p), want, kind, "wall rows, mobile only")
    assert_same_rates(rates_of(blocked, sc.params, p), want, kind, "blocked")
    wall_p = np.asarray(want.pressure)[kind == Kind.WALL]
    assert np.ptp(wall_p) > 0  # the walls took the fluid's varying pressure


def test_terms_run_on_the_rows_the_scene_gives_them():
    """Walls in rows of their own get eq. 9 and the no-slip velocity in the walls' pass;
    the outflow equations run on the outflow group; without wall rows the no-slip
    extrapolation runs on the mobile rows."""
    sc = load("bend_re500_cpu", "geometry.resolution=4")
    by_name = {(t.name, t.stage): t.group for t in sc.spec.terms}
    assert by_name[("no_slip", Stage.WALLS)] == Group.WALL
    assert by_name[("open_boundaries", Stage.RATES)] in (Group.OUTFLOW, Group.MOBILE)
    assert Group.OUTFLOW in {t.group for t in sc.spec.terms}
    terms = plain(sc.spec).terms
    assert {t.group for t in terms if t.name == "no_slip"} == {Group.MOBILE}
    assert all(t.group != Group.WALL for t in terms)
