"""Per-pair quantities shared by all pair terms (gathered once per step)."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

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
    once: the list holds each pair in one of its two rows (``NeighborSpec.once``), so a
    term sums ``fn(ctx)`` with ``ctx.sum_of(fn)`` (``max_of``), which adds the pair's
    share to the other end too (``mirror``). reverse: this is such a mirror, whose sums
    go to the neighbour ends.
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
    once: bool = False
    reverse: bool = False

    def sum(self, values):
        """Per-row sum over the row's pairs of ``values`` (pairs.shape + ...)."""
        if self.reverse:
            return _at_b(jax.ops.segment_sum, values, self.pairs.b, self.n)
        return pair_sum(values, self.pairs, self.n)

    def max(self, values):
        """Per-row max over the row's pairs (zero where a row has none)."""
        if self.reverse:
            return jnp.maximum(_at_b(jax.ops.segment_max, values, self.pairs.b, self.n), 0.0)
        return pair_max(values, self.pairs, self.n)

    def own(self, values):
        """The rows' own entries of a per-particle array (N, ...) -> (R, ...)."""
        return values[self.pairs.b] if self.reverse else values[self.rows]

    def sum_of(self, fn, parity: int | None = None, mass: bool = True):
        """Per-row sums of the per-pair values ``fn(ctx)``, over every pair of each
        particle whether the list holds a pair in both rows or in one (``once``).
        ``parity`` (+1 or -1): ``fn(ctx)`` is m_b g(a, b) with g(b, a) = parity g(a, b)
        (``mass`` False: ``fn(ctx)`` is g(a, b) itself), so b's share is read off,
        parity (m_a / m_b) fn(ctx), not evaluated again."""
        values = fn(self)
        total = self.sum(values)
        if self.once:
            mirror = self.mirror()
            if parity is None:
                other = fn(mirror)
            else:
                other = self.mirrored(values, parity) if mass else parity * values
            total = total + mirror.sum(other)
        return total

    def max_of(self, fn, symmetric: bool = False):
        """As ``sum_of``, the maximum of non-negative per-pair values; ``symmetric``:
        ``fn`` is the same seen from either end."""
        values = fn(self)
        top = self.max(values)
        if self.once:
            mirror = self.mirror()
            top = jnp.maximum(top, mirror.max(values if symmetric else fn(mirror)))
        return top

    def mirrored(self, values, parity: int):
        """b's share of per-pair ``values`` m_b g(a, b) whose g has ``parity``."""
        ratio = self.particles.mass[self.rows][:, None] / self.m_b
        ratio = ratio.reshape(ratio.shape + (1,) * (values.ndim - ratio.ndim))
        return (parity * ratio) * values

    def mirror(self) -> PairContext:
        """The pairs seen from their other end (b receiving from a): the same gathered
        values with the two ends' roles swapped, summed onto b (whole-list rows only)."""
        p = self.particles
        rows = self.rows
        return self._replace(
            x_ab=-self.x_ab, m_b=p.mass[rows][:, None], rho_a=self.rho_b,
            rho_b=self.rho_a, p_a=self.p_b, p_b=self.p_a, v_ab=-self.v_ab,
            v_ab_viscous=-self.v_ab_viscous, kind_a=self.kind_b, kind_b=self.kind_a,
            v_b=p.velocity[rows][:, None], once=False, reverse=True)

    @property
    def eps2(self) -> float:
        """Regulariser epsilon^2 = (eps_factor h)^2 of eq. 10 (m^2), h the smoothing length;
        the paper's 0.01 h^2 is eps_factor = 0.1. It biases the viscous Laplacian low by
        about 1.5 % at h = 3 dx (measured); 0.03 brings that below 0.3 %.

        With h the *support* radius (3 dx) epsilon would be 0.3 dx and would cut the
        nearest-neighbour viscous weight by 8 %; the DualSPHysics meaning (half the
        support) gives 0.15 dx."""
        return (self.eps_factor * self.h_smooth) ** 2


def _at_b(segment_op, values, b, n: int):
    """``segment_op`` of per-pair ``values`` (b.shape + ...) onto the particles ``b``."""
    flat = values.reshape((b.size,) + values.shape[b.ndim:])
    return segment_op(flat, b.reshape(-1), num_segments=n)
