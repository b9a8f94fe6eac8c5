"""Dynamic boundary particles (Crespo et al. 2007) and the optional no-slip extrapolation.

Dynamic boundary particles are ordinary SPH particles whose density follows eq. 9 and
whose pressure repels the fluid, while their position and velocity are prescribed (see
``sphjax.integrate.advance``). With zero velocity in all wall layers, the viscous term
sees the wall as a block at rest, which places the effective no-slip plane about half a
spacing inside the wall and over-predicts the near-wall velocity (measured: +2.7 % of
u_max for plane Poiseuille at d/30, see tests/test_validation.py).

The ``no_slip`` effect (Morris et al. 1997; Adami et al. 2012) gives wall particles, *in
the viscous term only*, the velocity 2 v_wall - v~_w, where v~_w is the kernel-weighted
(Shepard) average of the neighbouring fluid velocity. The velocity field then changes
sign across the wall, as the antisymmetric extension of a no-slip profile does.
"""

from __future__ import annotations

import jax.numpy as jnp

from sphjax import kernels
from sphjax.neighbors import Pairs, pair_sum
from sphjax.state import Kind


def viscous_velocity(particles, pairs: Pairs, kind_b, velocity_b, h: float, dim: int,
                     rows=slice(None)):
    """Velocity used by the viscous term on the rows of ``pairs`` (the particles
    ``rows``, a slice or index array; default all, shape (N, d)): extrapolated on walls,
    v elsewhere. ``kind_b``, ``velocity_b``: the neighbours' kind and velocity per pair."""
    n = particles.n
    flowing = (kind_b == Kind.FLUID) | (kind_b == Kind.INFLOW) | (kind_b == Kind.OUTFLOW)
    fluid_b = flowing & pairs.mask
    weight = jnp.where(fluid_b, kernels.w(pairs.r, h, dim), 0.0)
    total = pair_sum(weight, pairs, n)
    mean_v = pair_sum(weight[..., None] * velocity_b, pairs, n)
    mean_v = mean_v / jnp.where(total > 0, total, 1.0)[:, None]
    velocity = particles.velocity[rows]
    wall = (particles.kind[rows] == Kind.WALL) & (total > 0)
    return jnp.where(wall[:, None], 2.0 * velocity - mean_v, velocity)
