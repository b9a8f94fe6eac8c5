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
    go to the neighbour ends. tape: a ``Tape`` when the rows are one block of a list
    that holds each pair once (``sphjax.physics.strategy``): the sums go into whole-list
    accumulators, and the term's row-level step runs once all blocks are summed.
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
    tape: Tape | None = None

    @property
    def replaying(self) -> bool:
        """Whether the sums are read off a ``Tape`` (the totals of a blocked once list)."""
        return self.tape is not None and self.tape.replaying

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
        if self.replaying:
            return self.tape.next()
        values = fn(self)
        if not self.once:
            return self.sum(values)
        mirror = self.mirror()
        if parity is None:
            other = fn(mirror)
        else:
            other = self.mirrored(values, parity) if mass else parity * values
        return self.both_ends("sum", values, mirror, other)

    def max_of(self, fn, symmetric: bool = False):
        """As ``sum_of``, the maximum of non-negative per-pair values; ``symmetric``:
        ``fn`` is the same seen from either end."""
        if self.replaying:
            return self.tape.next()
        values = fn(self)
        if not self.once:
            return self.max(values)
        mirror = self.mirror()
        return self.both_ends("max", values, mirror, values if symmetric else fn(mirror))

    def both_ends(self, op, values, mirror: PairContext, other):
        """``op`` ("sum" or "max", or a pytree of them matching ``values``) of per-pair
        ``values`` over each row plus of ``other`` (the same pairs' values seen from b,
        ``mirror``) over each neighbour end. Under a tape (one block of rows) both go
        into the tape's accumulators and the block's own row part is returned (its
        row-level step is traced but not used)."""
        def reduce(ctx, o, v):
            return ctx.sum(v) if o == "sum" else ctx.max(v)

        ops = _ops_like(op, values)
        rows = jax.tree.map(lambda o, v: reduce(self, o, v), ops, values)
        if self.tape is not None:
            self.tape.accumulate(ops, rows, mirror.pairs.b, other)
            return rows
        ends = jax.tree.map(lambda o, v: reduce(mirror, o, v), ops, other)
        return jax.tree.map(lambda o, x, y: x + y if o == "sum" else jnp.maximum(x, y),
                            ops, rows, ends)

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


def _ops_like(op, values):
    """``op`` as a pytree of the structure of ``values`` (a string applies to every leaf)."""
    return jax.tree.map(lambda _: op, values) if isinstance(op, str) else op


class Tape:
    """The pair sums of a once list evaluated in blocks of rows
    (``sphjax.physics.strategy``). A row's sums are complete only once every block is
    done (its pairs sit in other blocks' rows too), so the terms run twice:

    * recording, once per block: each ``sum_of`` / ``max_of`` / ``row_sums_of`` adds
      the block's rows and the pairs' other ends into its whole-list accumulator
      (``given``: the accumulators so far, in call order; None: start from zero), and
      the updated ones are ``taken`` out of the block;
    * replaying, once: the same calls, in the same order, return the totals, and the
      terms' row-level steps run on every row.

    rows: the block's particles, (B,) int; N marks a row an earlier block did (its
    sums are dropped)."""

    def __init__(self, given=None, rows=None, n: int = 0, replaying: bool = False):
        self.given = given
        self.rows = rows
        self.n = n
        self.replaying = replaying
        self.taken = []
        self.ops = []  # recording: each accumulator's ops ("sum" or "max"), in call order

    def next(self):
        value = self.given[len(self.taken)]
        self.taken.append(value)
        return value

    def accumulate(self, ops, rows, b, other):
        """Add (or take the max of) a block's row results ``rows`` (B, ...) at its rows
        and of per-pair ``other`` (B, K, ...) at the pairs' other ends ``b`` (N, a
        padded slot, is dropped)."""
        i = len(self.taken)

        def add(o, acc, row, pair):
            if acc is None:
                acc = jnp.zeros((self.n,) + row.shape[1:], row.dtype)
            at_rows = acc.at[self.rows]
            acc = at_rows.add(row, mode="drop", wrap_negative_indices=False) \
                if o == "sum" else at_rows.max(row, mode="drop", wrap_negative_indices=False)
            # a padded slot's other end is N: its (masked) share is dropped
            flat = pair.reshape((b.size,) + pair.shape[b.ndim:])
            at_b = acc.at[b.reshape(-1)]
            kw = dict(mode="drop", wrap_negative_indices=False)
            return at_b.add(flat, **kw) if o == "sum" else at_b.max(flat, **kw)

        self.ops.append(ops)
        if self.given is None:
            acc = jax.tree.map(lambda o, row, pair: add(o, None, row, pair), ops, rows, other)
        else:
            acc = jax.tree.map(add, ops, self.given[i], rows, other)
        self.taken.append(acc)


def _at_b(segment_op, values, b, n: int):
    """``segment_op`` of per-pair ``values`` (b.shape + ...) onto the particles ``b``."""
    flat = values.reshape((b.size,) + values.shape[b.ndim:])
    return segment_op(flat, b.reshape(-1), num_segments=n)
