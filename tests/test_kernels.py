import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sphjax import geometry, kernels


@pytest.mark.parametrize("dim", [2, 3])
def test_integral_is_one(dim):
    # radial quadrature of int W dV with 20k midpoints: exact normalisation to 1e-6
    r = (np.arange(20000) + 0.5) / 20000
    shell = 2 * np.pi * r if dim == 2 else 4 * np.pi * r**2
    total = float(np.sum(np.asarray(kernels.w(jnp.asarray(r), 1.0, dim)) * shell) / 20000)
    assert abs(total - 1.0) < 1e-6


# Lattice sums sum_b V_b W_ab converge to 1 as h/dx grows. Measured here: 2D 5.1e-3 at
# h = 3 dx, 1.2e-3 at 4 dx; 3D 3.1e-3 at 3 dx, 5.5e-4 at 4 dx. The 1e-3 holds in
# 3D from h = 3.75 dx and in 2D from 4.25 dx (scan in steps of dx/8; not met at our
# default 3 dx: we assert the measured bounds). The summed density (summation_density)
# divides by this node-centred sum; at off-node points of the lattice the sum at 3 dx
# ranges over -3.0e-3 .. +5.1e-3 (2D) and -1.3e-3 .. +2.9e-3 (3D) about 1, so no constant
# rescale reaches 1e-3 either.
@pytest.mark.parametrize(("dim", "h_over_dx", "tol"), [
    (2, 4.0, 1.5e-3), (3, 4.0, 1e-3), (2, 3.0, 6e-3), (3, 3.0, 4e-3)])
def test_partition_of_unity_on_lattice(dim, h_over_dx, tol):
    dx = 1.0
    n = int(2 * h_over_dx) + 3
    n += n % 2 == 0
    pts = geometry.lattice((n,) * dim, dx)
    centre = pts[np.argmin(np.sum((pts - pts.mean(0)) ** 2, 1))]
    r = np.linalg.norm(pts - centre, axis=1)
    total = float(jnp.sum(kernels.w(jnp.asarray(r), h_over_dx * dx, dim))) * dx**dim
    assert abs(total - 1.0) < tol


@pytest.mark.parametrize("dim", [2, 3])
def test_gradient_matches_autodiff_and_is_antisymmetric(dim):
    h = 0.7
    key = jax.random.PRNGKey(1)
    xa, xb = jax.random.uniform(key, (2, dim), minval=-0.3, maxval=0.3, dtype=jnp.float64)

    def w_of(xa):
        return kernels.w(jnp.linalg.norm(xa - xb), h, dim)

    grad_ad = jax.grad(w_of)(xa)
    f_ab = kernels.grad_factor(jnp.linalg.norm(xa - xb), h, dim)
    np.testing.assert_allclose(f_ab * (xa - xb), grad_ad, rtol=1e-12)
    # grad_b W_ba = F (x_b - x_a) = -grad_a W_ab
    f_ba = kernels.grad_factor(jnp.linalg.norm(xb - xa), h, dim)
    np.testing.assert_allclose(f_ba * (xb - xa), -grad_ad, rtol=1e-12)


def test_gradient_is_finite_at_zero_distance():
    g = jax.grad(lambda r: kernels.w(r, 1.0, 3))(jnp.asarray(0.0))
    assert np.isfinite(float(g))
    assert float(kernels.grad_factor(jnp.asarray(0.0), 1.0, 3)) < 0
    assert float(kernels.w(jnp.asarray(1.2), 1.0, 3)) == 0.0
