"""Per-pair quantities shared by all pair terms (gathered once per step)."""

from __future__ import annotations

from typing import NamedTuple

import jax

from sphjax.neighbors import pair_max, pair_sum


class PairContext(NamedTuple):
    """Quantities of pair (a, b), each of shape ``pairs.shape`` (+ (d,) for vectors).

    mask: the pair is real and b contributes.  within: mask and r < support radius
    (the neighbour list also holds pairs in the skin).  x_ab: x_a - x_b (m).  r: |x_ab| (m).
    grad_f: F with grad_a W_ab = F x_ab (1/m^(d+2)).  m_b: neighbour mass (kg).
    rho_a, rho_b: densities (kg/m^3).  p_a, p_b: pressures (Pa).
    v_ab: v_a - v_b (m/s).  v_ab_viscous: the same with the wall velocity seen by the
    viscous term (equal to v_ab unless the ``no_slip`` effect is on).
    kind_a, kind_b: ``Kind`` of the two ends (int32); None where no term of the scene
    reads kinds (``rates.needs_kind``).
    Receiving-side values of a dense list (rho_a, p_a, kind_a) have shape (R, 1): they
    broadcast along the row.
    h_smooth: smoothing length of eqs. 10 and 20 (m, static),
    ``Spec.smoothing_length`` = half the support radius.
    v_b: the neighbour's velocity (m/s).
    pairs: the gathered ``sphjax.neighbors.Pairs``; n: particle count (static);
    rows: the particles of the rows (a slice or an index array of shape (R,));
    particles: every particle's ``Particles`` (N, ...); fields: the per-particle
    ``sphjax.physics.terms.Fields`` the earlier stages set. Sum a per-pair value over
    each row with ``ctx.sum``, read a row's own value with ``ctx.own``.
    """

    mask: jax.Array
    within: jax.Array
    x_ab: jax.Array
    r: jax.Array
    grad_f: jax.Array
    m_b: jax.Array
    rho_a: jax.Array
    rho_b: jax.Array
    p_a: jax.Array
    p_b: jax.Array
    v_ab: jax.Array
    v_ab_viscous: jax.Array
    kind_a: jax.Array
    kind_b: jax.Array
    h_smooth: float
    eps_factor: float = 0.1
    v_b: jax.Array | None = None
    pairs: object = None
    n: int = 0
    rows: object = slice(None)
    particles: object = None
    fields: object = None

    def sum(self, values):
        """Per-row sum over the row's pairs of ``values`` (pairs.shape + ...)."""
        return pair_sum(values, self.pairs, self.n)

    def max(self, values):
        """Per-row max over the row's pairs (zero where a row has none)."""
        return pair_max(values, self.pairs, self.n)

    def own(self, values):
        """The rows' own entries of a per-particle array (N, ...) -> (R, ...)."""
        return values[self.rows]

    @property
    def eps2(self) -> float:
        """Regulariser epsilon^2 = (eps_factor h)^2 of eq. 10 (m^2), h the smoothing length;
        the paper's 0.01 h^2 is eps_factor = 0.1. It biases the viscous Laplacian low by
        about 1.5 % at h = 3 dx (measured); 0.03 brings that below 0.3 %.

        With h the *support* radius (3 dx) epsilon would be 0.3 dx and would cut the
        nearest-neighbour viscous weight by 8 %; the DualSPHysics meaning (half the
        support) gives 0.15 dx."""
        return (self.eps_factor * self.h_smooth) ** 2
