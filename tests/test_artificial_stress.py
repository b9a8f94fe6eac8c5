"""The artificial_stress remedy (Monaghan 2000): a repulsion between close pairs under
tension, nothing under compression, momentum conserved."""

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import load

from sphjax import kernels
from sphjax.neighbors import neighbor_fn
from sphjax.physics import pressure
from sphjax.physics.context import PairContext
from sphjax.physics.rates import make_rates
from sphjax.state import Params

DX, H, DIM = 1.0, 3.0, 2


def pair_acceleration(r_over_dx, p, with_stress):
    """Pressure (+ artificial stress) acceleration of a in a two-particle system, a at
    (r, 0) and b at the origin, both at density rho0 = 1, mass 1 and pressure p; returns
    its component along x_ab (positive: pushed apart)."""
    params = Params.create(dim=DIM, dtype=jnp.float64, rho0=1.0, c0=10.0)
    r = jnp.asarray(r_over_dx * DX, jnp.float64)
    one = jnp.ones((), jnp.float64)
    ctx = PairContext(mask=jnp.asarray(True), within=r < H, x_ab=jnp.stack([r, 0.0 * r]),
                      r=r, grad_f=kernels.grad_factor(r, H, DIM), m_b=one, rho_a=one,
                      rho_b=one, p_a=p * one, p_b=p * one, v_ab=None, v_ab_viscous=None,
                      kind_a=None, kind_b=None, h_smooth=0.5 * H)
    a = pressure.acceleration(ctx, params)
    if with_stress:
        a = a + pressure.artificial_stress(ctx, params, DX, H, DIM)
    return float(a[0])


@pytest.mark.parametrize("r", [0.3, 0.5, 0.6])
def test_close_pairs_under_tension_repel_only_with_the_stress(r):
    """Under tension (p < 0) the symmetric pressure term pulls every pair together (the
    tensile instability); with epsilon = 0.2 the stress turns that into a push for pairs
    closer than 0.67 dx, where epsilon (W(r)/W(dx))^4 = 1."""
    assert pair_acceleration(r, -1.0, with_stress=False) < 0
    assert pair_acceleration(r, -1.0, with_stress=True) > 0


@pytest.mark.parametrize("r", [0.75, 1.0, 1.5])
def test_pairs_at_the_spacing_keep_the_attraction_of_the_tension(r):
    """Beyond the crossover the pair term stays attractive, weakened by the factor
    (1 - epsilon f^4) of the module docstring (computed here from eq. 13 directly)."""
    bare = pair_acceleration(r, -1.0, with_stress=False)
    total = pair_acceleration(r, -1.0, with_stress=True)
    shape = lambda q: (1 - q) ** 4 * (1 + 4 * q)  # noqa: E731
    f = shape(r * DX / H) / shape(DX / H)
    assert total < 0
    np.testing.assert_allclose(total / bare, 1.0 - 0.2 * f**4, rtol=1e-12)


def test_no_stress_under_compression():
    for r in (0.3, 1.0):
        assert pair_acceleration(r, 2.0, True) == pair_acceleration(r, 2.0, False)


def test_momentum_is_conserved_with_the_stress_on_a_disordered_cloud():
    """Jittered periodic lattice with the kernel-sum density: about half the particles are
    below rho0 (tension). The stress changes the accelerations but sum_a m_a a_a stays
    zero to round-off (float64), relative to sum_a m_a |a_a|."""
    sc = load("taylor_green", 'scene.effects=["periodic", "summation_density", '
              '"artificial_stress"]', "initial.jitter=0.2", "initial.amplitude=0.0",
              "geometry.resolution=16", "run.dtype='float64'")
    plain = load("taylor_green", 'scene.effects=["periodic", "summation_density"]',
                 "initial.jitter=0.2", "initial.amplitude=0.0", "geometry.resolution=16",
                 "run.dtype='float64'")
    p = sc.particles
    idx = neighbor_fn(sc.spec.domain, sc.spec.neighbors).allocate(p.position).idx
    rates = make_rates(sc.spec)(sc.params, p, idx)
    base = make_rates(plain.spec)(plain.params, p, idx)
    assert float(jnp.mean(rates.pressure < 0)) > 0.2  # tension somewhere
    diff = np.asarray(rates.acceleration - base.acceleration)
    m = np.asarray(p.mass)[:, None]
    assert np.abs(diff).max() > 1e-3 * np.abs(np.asarray(base.acceleration)).max()
    total = np.abs((m * np.asarray(rates.acceleration)).sum(axis=0))
    scale = (m * np.abs(np.asarray(rates.acceleration))).sum(axis=0)
    assert np.all(total < 1e-12 * scale), total / scale
