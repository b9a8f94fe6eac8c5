"""The ``gradient_correction`` remedy: eq. 9 with the renormalised kernel gradient is exact
for a linear velocity field on a disordered particle cloud, where plain eq. 9 is not."""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest
from test_neighbors import random_scene

from sphjax import neighbors
from sphjax.physics.rates import make_rates

G2 = np.array([[0.3, 1.2], [-0.7, -0.3]])  # divergence-free strain + rotation (1/s)
G3 = np.array([[0.3, 1.2, 0.1], [-0.7, -0.5, 0.4], [0.2, 0.6, 0.2]])


def linear_flow_rates(dim, fmt, g, corrected):
    spec, params, particles = random_scene(dim, False, fmt, n_side=12 if dim == 2 else 10)
    effects = set(spec.effects) - {"shifting"}
    if corrected:
        effects.add("gradient_correction")
    spec = dataclasses.replace(spec, effects=frozenset(effects))
    x = np.asarray(particles.position)
    particles = particles._replace(velocity=jnp.asarray(x @ g.T),
                                   density=jnp.full(particles.n, 1000.0))
    nbrs = neighbors.neighbor_fn(spec.domain, spec.neighbors).allocate(particles.position)
    drho = np.asarray(make_rates(spec)(params, particles, nbrs.idx).density_rate)
    lo, hi = x.min(0) + spec.h, x.max(0) - spec.h  # rows whose kernel is full
    interior = np.all((x > lo) & (x < hi), axis=1)
    assert interior.sum() >= 10
    return drho[interior], spec


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("fmt", ["dense", "sparse"])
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
