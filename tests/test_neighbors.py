"""Neighbour-list sums equal brute-force all-pairs sums (2D/3D, periodic or not)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sphjax import Kind, Particles, neighbors
from sphjax.neighbors import Domain, NeighborSpec
from sphjax.physics.rates import make_rates
from sphjax.spec import Spec, TimeSpec
from sphjax.state import Params


def random_scene(dim, periodic, fmt, n_side=None):
    n_side = n_side or (12 if dim == 2 else 8)
    dx = 0.1
    side = n_side * dx
    margin = 0.0 if periodic else 0.6
    box = (side + 2 * margin,) * dim
    rng = np.random.default_rng(0)
    from sphjax.geometry import lattice

    pos = lattice((n_side,) * dim, dx) + margin + rng.uniform(-0.3, 0.3, (n_side**dim, dim)) * dx
    if periodic:
        pos = np.mod(pos, side)
    n = len(pos)
    domain = Domain(box, (periodic,) * dim, (0.0,) * dim, box)
    h = 2.5 * dx
    spec = Spec(dim=dim, dx=dx, h=h, effects=frozenset({"viscosity", "shifting", "body_force"} |
                ({"periodic"} if periodic else set())), domain=domain,
                neighbors=NeighborSpec(cutoff=h, skin=0.05, format=fmt),
                time=TimeSpec(), dtype="float64")
    particles = Particles(
        position=jnp.asarray(pos),
        velocity=jnp.asarray(rng.normal(size=(n, dim))),
        density=jnp.asarray(1000 * (1 + 0.01 * rng.normal(size=n))),
        mass=jnp.full(n, 1000 * dx**dim),
        kind=jnp.full(n, Kind.FLUID, jnp.int32),
    )
    params = Params.create(dim=dim, dtype=jnp.float64, rho0=1000.0, c0=20.0, nu=1e-2,
                           body_force=[0.0] * (dim - 1) + [-9.81])
    return spec, params, particles


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("periodic", [True, False])
@pytest.mark.parametrize("fmt", ["dense", "sparse"])
def test_neighbor_sums_equal_brute_force(dim, periodic, fmt):
    spec, params, particles = random_scene(dim, periodic, fmt)
    nbr_fn = neighbors.neighbor_fn(spec.domain, spec.neighbors)
    nbrs = nbr_fn.allocate(particles.position)
    rates = make_rates(spec)
    fast = rates(params, particles, nbrs.idx)
    dense_spec = Spec(**{**spec.__dict__, "neighbors": NeighborSpec(spec.h, 0.05, format="dense")})
    brute = make_rates(dense_spec)(params, particles, neighbors.all_pairs_idx(particles.n))
    # float64 round-off only (summation order differs): 1e-10 relative to the scale
    for a, b in [(fast.density_rate, brute.density_rate), (fast.acceleration, brute.acceleration),
                 (fast.shift_velocity, brute.shift_velocity)]:
        scale = float(jnp.max(jnp.abs(b)))
        assert scale > 0
        np.testing.assert_allclose(a, b, atol=1e-10 * scale)
    # the list really is a subset: a too-small cutoff would drop pairs and fail above
    assert int(jnp.sum(nbrs.idx < particles.n)) < particles.n * (particles.n - 1)


def test_gradient_through_padded_neighbour_slots_is_finite():
    # padded slots have r = 0 (b = a); the double-where must keep their gradient finite
    spec, params, particles = random_scene(2, True, "dense")
    nbrs = neighbors.neighbor_fn(spec.domain, spec.neighbors).allocate(particles.position)
    rates = make_rates(spec)
    g = jax.grad(lambda x: jnp.sum(rates(params, particles._replace(position=x), nbrs.idx)
                                   .acceleration ** 2))(particles.position)
    assert bool(jnp.all(jnp.isfinite(g)))
