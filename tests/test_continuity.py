"""The ``gradient_correction`` remedy: eq. 9 with the renormalised kernel gradient is exact
for a linear velocity field on a disordered particle cloud, where plain eq. 9 is not."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_neighbors import random_scene

from sphjax import kernels, neighbors
from sphjax.physics import continuity
from sphjax.physics.rates import make_rates

G2 = np.array([[0.3, 1.2], [-0.7, -0.3]])  # divergence-free strain + rotation (1/s)
G3 = np.array([[0.3, 1.2, 0.1], [-0.7, -0.5, 0.4], [0.2, 0.6, 0.2]])


def linear_flow(dim, fmt, g, corrected):
    """(spec, params, particles, neighbour idx, interior mask) of a cloud jittered by
    +-0.3 dx moving with v = G x."""
    spec, params, particles = random_scene(dim, False, fmt, n_side=12 if dim == 2 else 10)
    effects = set(spec.effects) - {"shifting"}
    if corrected:
        effects.add("gradient_correction")
    spec = dataclasses.replace(spec, effects=frozenset(effects))
    x = np.asarray(particles.position)
    particles = particles._replace(velocity=jnp.asarray(x @ g.T),
                                   density=jnp.full(particles.n, 1000.0))
    nbrs = neighbors.neighbor_fn(spec.domain, spec.neighbors).allocate(particles.position)
    lo, hi = x.min(0) + spec.h, x.max(0) - spec.h  # rows whose kernel is full
    interior = np.all((x > lo) & (x < hi), axis=1)
    assert interior.sum() >= 10
    return spec, params, particles, nbrs.idx, interior


def linear_flow_rates(dim, fmt, g, corrected):
    spec, params, particles, idx, interior = linear_flow(dim, fmt, g, corrected)
    drho = np.asarray(make_rates(spec)(params, particles, idx).density_rate)
    return drho[interior], spec


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("fmt", ["dense", "sparse", "blocked"])
def test_corrected_continuity_is_exact_for_linear_flow_on_a_disordered_cloud(dim, fmt):
    """Jitter +-0.3 dx, v = G x, tr G = 0 and tr G != 0: d rho/dt = -rho tr G to float64
    round-off (1e-9 of rho |G|); plain eq. 9 misses by more than 1 % of rho |G| (it sees
    tr(G M) with M the cloud's moment matrix; measured 5-30 %)."""
    g = G2 if dim == 2 else G3
    for trace in (0.0, 0.5):
        gt = g - np.eye(dim) * (np.trace(g) - trace) / dim
        exact = -1000.0 * trace
        scale = 1000.0 * np.abs(gt).max()
        fixed, _ = linear_flow_rates(dim, fmt, gt, corrected=True)
        plain, _ = linear_flow_rates(dim, fmt, gt, corrected=False)
        assert np.max(np.abs(fixed - exact)) < 1e-9 * scale
        assert np.max(np.abs(plain - exact)) > 1e-2 * scale


def test_rows_near_the_cloud_edge_fall_back_to_plain_continuity_smoothly():
    """Rows with det M_a <= MIN_DET (the cloud's edge, a free surface) get plain eq. 9
    exactly; between MIN_DET and MIN_DET + BLEND a blend; the rates and their gradient
    with respect to the positions are finite everywhere (float64)."""
    spec, params, particles, idx, _ = linear_flow(2, "dense", G2, corrected=True)
    plain_spec = dataclasses.replace(spec, effects=spec.effects - {"gradient_correction"})
    fixed = np.asarray(make_rates(spec)(params, particles, idx).density_rate)
    plain = np.asarray(make_rates(plain_spec)(params, particles, idx).density_rate)
    # det M_a per row, as the module computes it
    x = np.asarray(particles.position)
    d = x[:, None, :] - x[None, :, :]
    r = np.linalg.norm(d, axis=-1)
    near = (r > 0) & (r < spec.h)
    f = np.where(near, np.asarray(kernels.grad_factor(
        jnp.asarray(np.where(near, r, 1.0)), spec.h, spec.dim)), 0.0)
    m = np.asarray(particles.mass)
    a = np.einsum("ab,abi,abj->aij", f * m[None, :], d, d)
    det = np.linalg.det(-a / 1000.0)
    edge = det <= continuity.MIN_DET
    assert edge.sum() >= 5 and (~edge).sum() >= 5
    np.testing.assert_allclose(fixed[edge], plain[edge], rtol=0, atol=1e-9 * np.abs(plain).max())
    rates = make_rates(spec)

    def loss(pos):
        return jnp.sum(rates(params, particles._replace(position=pos), idx).density_rate ** 2)

    g = jax.grad(loss)(particles.position)
    assert bool(jnp.all(jnp.isfinite(g)))
