"""Space (periodic or free) and jax-md neighbour lists, plus the pair gather/reduce.

All particles live inside ``Domain.box`` = [0, L_k) on every axis. Periodic axes wrap at
L_k; non-periodic axes carry a margin of at least one cut-off on each side so that a
jax-md periodic space (used whenever any axis is periodic) never couples particles
across a non-periodic axis. A particle entering the margin is reported as escaped.

Neighbour lists are allocated on the host (``allocate``) and updated inside the jitted
step; the skin ``dr_threshold`` means jax-md rebuilds only when a particle has moved
more than half of it. Formats: ``dense`` (N, K) and ``sparse`` (2, E).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from sphjax._jax_md import partition, space
from sphjax.safe import safe_norm


@dataclasses.dataclass(frozen=True)
class Domain:
    """Static box description.

    box: side lengths of the computational box (m), margins included.
    periodic: per-axis flag.  lower, upper: physical bounds on non-periodic axes (m);
    a particle outside them has escaped.
    """

    box: tuple[float, ...]
    periodic: tuple[bool, ...]
    lower: tuple[float, ...]
    upper: tuple[float, ...]

    @property
    def dim(self) -> int:
        return len(self.box)


@dataclasses.dataclass(frozen=True)
class NeighborSpec:
    """cutoff: kernel support h (m); skin: extra radius (m); format: 'dense'|'sparse'.
    build: 'cells' (``sphjax.cell_list``: particles sorted by cell, candidates from
    contiguous runs, tested in blocks of ``block_rows``; dense only) or 'jax_md'
    (``partition.neighbor_list``, for comparison and the sparse format).
    blocked: evaluate the rates (``sphjax.physics.strategy.by_rows``) in blocks of
    ``block_rows`` rows, so that no temporary grows with N x K; dense only.
    reorder: permute the mobile particle slots into cell order at every rebuild of the
    list (``sphjax.reorder``), so that a row's neighbours lie near it in memory; the
    results equal the unordered ones to round-off and every state a chunk returns is in
    the original slot order (a ``Runner`` keeps the cell order between its chunks).
    once: each pair is listed in one of its two rows (``sphjax.cell_list``), and the
    rates add a pair's share to both ends (``sphjax.physics.strategy``): half the slots
    and half the gathers. Only the sorted-cell build makes such lists; ``Spec`` sets it
    from ``neighbors.pairs`` where every term of the scene can run on it.
    wall_rows: the last ``wall_rows`` slots are walls that need only their mobile
    neighbours (``Spec.wall_rows`` of a scene whose walls all move alike, so that a pair
    of walls adds nothing to a wall's terms): the sorted-cell build lists only those in
    their rows, in columns of their own width (``cell_list.Widths``), and the rates walk
    only those columns (``wall_columns``). 0: every row lists every neighbour. A
    gradient in the walls' velocities misses the wall pairs' terms (zero in value, not
    in derivative): list every neighbour (0) to differentiate in those."""

    cutoff: float
    skin: float
    capacity_multiplier: float = 1.25
    format: str = "dense"
    blocked: bool = False
    block_rows: int = 4096
    build: str = "cells"
    reorder: bool = False
    once: bool = False
    wall_rows: int = 0


def wall_columns(neighbors) -> int | None:
    """The columns a wall row of ``neighbors`` fills (``NeighborSpec.wall_rows``), or
    None where its wall rows list every neighbour in all K columns."""
    return getattr(neighbors.cell_list_capacity, "wall_k", None)


def slot_halo(neighbors) -> int | None:
    """The slots a device reads from each neighbouring device's end of a list with each
    pair once on several devices (``cell_list.OnceWidths``), or None where each reads
    every particle's."""
    return getattr(neighbors.cell_list_capacity, "halo", None)


def row_order(neighbors):
    """The order of a dense list's rows over the devices it was allocated on
    (``sharding.RowLayout``, recorded in its ``cell_list_capacity``), or None where its
    rows are by particle slot."""
    return getattr(neighbors.cell_list_capacity, "layout", None)


def rows_by_slot(neighbors):
    """A dense list's index array on the host, (N, K), its rows by particle slot
    whatever their order over the devices (``row_order``): what checkpoints hold, and
    what ``profiling.neighbour_stats`` reads."""
    import numpy as np

    idx = np.asarray(neighbors.idx)
    layout = row_order(neighbors)
    return idx if layout is None else layout.to_slots(idx)


def make_space(domain: Domain):
    """(displacement, shift) acting on broadcastable arrays of shape (..., d).

    ``displacement(ra, rb)``: ra - rb for two positions in the box, across the seam of a
    periodic axis where they are more than half its length apart (nearest image), per
    axis with a compare and a select: exact where no seam is crossed, unlike the
    ``mod`` form of jax-md's periodic space (``mod(d + L/2, L) - L/2``), which rounds
    every separation and was the largest op of a rates pass on a CPU.
    ``shift(r, dr)``: r + dr, wrapped into the box on periodic axes."""
    box = domain.box
    periodic = tuple(bool(p) for p in domain.periodic)
    if any(periodic):

        def displacement(ra, rb):
            d = ra - rb
            side = jnp.asarray(box, d.dtype)
            per = jnp.asarray(periodic)  # closed axes: the plain difference
            half = 0.5 * side
            return jnp.where(per & (d > half), d - side,
                             jnp.where(per & (d < -half), d + side, d))

        def shift(r, dr):
            return space.periodic_shift(jnp.asarray(box, r.dtype), r, dr)

    else:

        def displacement(ra, rb):
            return ra - rb

        def shift(r, dr):
            return r + dr

    return displacement, shift


def sorted_cell_build(domain: Domain, spec: NeighborSpec) -> bool:
    """Whether ``neighbor_fn`` builds this list with ``sphjax.cell_list`` (a dense list,
    ``build = "cells"``, and a box its stencil fits, ``cell_list.grid_for``), not
    jax-md."""
    if spec.format != "dense" or spec.build != "cells":
        return False
    from sphjax import cell_list

    return cell_list.grid_for(domain, spec.cutoff + spec.skin) is not None


def neighbor_fn(domain: Domain, spec: NeighborSpec):
    """jax-md ``NeighborListFns`` for this domain (cell list, skin, capacity).

    A dense list is built by ``sphjax.cell_list`` unless ``spec.build == "jax_md"``, or
    the box is too short along a periodic axis for its stencil (2s + 1 cells, see
    ``cell_list.grid_for``), where jax-md's build (which needs 3 cells) is used."""
    if spec.build not in ("cells", "jax_md"):
        raise ValueError(f"neighbors.build: {spec.build!r}; accepted: 'cells', 'jax_md'")
    if spec.blocked and spec.format != "dense":
        raise ValueError("neighbors.blocked evaluates dense lists only")
    if sorted_cell_build(domain, spec):
        from sphjax import cell_list

        return cell_list.sorted_neighbor_fn(domain, spec)
    if spec.once:
        raise ValueError("a list with each pair once needs the sorted-cell build "
                         "(neighbors.build = \"cells\", dense format, a periodic box at "
                         "least 2.5 cut-offs + skins long); set neighbors.pairs = \"both\"")
    box = jnp.asarray(domain.box)
    if any(domain.periodic):
        disp, _ = space.periodic(box)
    else:
        disp, _ = space.free()
    fmt = {"dense": partition.Dense, "sparse": partition.Sparse}[spec.format]
    return partition.neighbor_list(
        disp,
        box,
        r_cutoff=spec.cutoff,
        dr_threshold=spec.skin,
        capacity_multiplier=spec.capacity_multiplier,
        format=fmt,
    )


def even_blocks(count: int, block: int) -> tuple[int, int]:
    """(rows a block, blocks) for ``count`` rows in blocks of at most ``block``: the
    fewest blocks, of equal size, so that the last block, shifted back to end at the
    last row, repeats fewer than one row per block (29,791 rows in blocks of 16,384
    would repeat 2,977 of them; in two of 14,896, one)."""
    n_blocks = -(-count // max(min(block, count), 1))
    return -(-count // n_blocks), n_blocks


def capacity(neighbors) -> int:
    """Slots per particle (dense) or in total (sparse)."""
    return int(neighbors.idx.shape[-1])


class Pairs(NamedTuple):
    """Gathered neighbour pairs (a = receiving particle, b = neighbour).

    a, b: index arrays, shape (R, K) for dense or (E,) for sparse.
    mask: True for real pairs.  x_ab: (..., d) displacement x_a - x_b.  r: |x_ab|.
    rows: dense only, the particle of each row, shape (R,) (None for sparse).
    Read per-particle values at a pair's ends with ``take_a`` and ``take_b``.
    """

    a: jax.Array
    b: jax.Array
    mask: jax.Array
    x_ab: jax.Array
    r: jax.Array
    rows: jax.Array | None = None


def gather_pairs(idx, position, displacement, dense: bool = True, rows=None) -> Pairs:
    """Pairs from a neighbour index array: dense (R, K) or sparse (2, E), padding = N.

    rows (dense only): the particle of each row of ``idx``, shape (R,); default
    0 .. R-1, i.e. ``idx`` is the whole list. Rows of a subset (a slice of the list, or
    rows gathered by index) give per-row sums of shape (R, ...). A row index >= N is a
    padding row: all its pairs are masked.

    Padded slots get b = a (so r = 0) and mask False; every per-pair value computed
    from them must be multiplied by (or selected with) the mask.
    """
    n = position.shape[0]

    def take(i):  # indices >= 0 (N reads the last row): no negative-index wrap
        return position.at[i].get(mode="clip", wrap_negative_indices=False)

    if dense:
        rows = jnp.arange(idx.shape[0]) if rows is None else rows
        mask = (idx < n) & (rows < n)[:, None]
        rows = jnp.minimum(rows, n - 1)
        a = jnp.broadcast_to(rows[:, None], idx.shape)
        b = jnp.where(mask, idx, a)
        # the receiving side of a dense row is a broadcast, not a gather
        x_ab = displacement(take(rows)[:, None, :], take(b))
    else:
        a, b = idx[0], idx[1]
        mask = (a < n) & (b < n)
        a = jnp.where(mask, a, 0)
        b = jnp.where(mask, b, a)
        x_ab = displacement(take(a), take(b))
        rows = None
    r = safe_norm(x_ab)  # self and padded slots have r = 0, where sqrt' is infinite
    return Pairs(a, b, mask, x_ab, r, rows)


def is_dense(pairs: Pairs) -> bool:
    return pairs.rows is not None


def take_a(pairs: Pairs, values):
    """Per-particle ``values`` (N, ...) at the receiving end of each pair: shape
    (R, 1, ...) for a dense list (a broadcast along the row), (E, ...) for sparse."""
    if is_dense(pairs):
        return values[pairs.rows][:, None]
    return values[pairs.a]


def take_b(pairs: Pairs, *values):
    """Per-particle arrays (N, ...) at the neighbour end of each pair, shape
    pairs.shape + trailing. All are gathered in one pass over stacked columns (one
    gather of F columns is several times cheaper than F gathers on a CPU); integer
    arrays travel as floats of the first array's dtype, exact for small integers such
    as ``Particles.kind``. A padding index N (a masked slot) reads the last particle."""
    dtype = next(v.dtype for v in values if jnp.issubdtype(v.dtype, jnp.floating))
    n = values[0].shape[0]
    cols = [v.reshape(n, -1).astype(dtype) for v in values]
    # XLA's gather clamps its indices itself ("clip"), so there is no negative-index wrap
    # or bounds handling per element
    got = jnp.concatenate(cols, axis=1).at[pairs.b].get(mode="clip",
                                                        wrap_negative_indices=False)
    out, start = [], 0
    for v, c in zip(values, cols, strict=True):
        part = got[..., start:start + c.shape[1]].reshape(pairs.b.shape + v.shape[1:])
        out.append(part.astype(v.dtype) if v.dtype != dtype else part)
        start += c.shape[1]
    return out


def pair_sum(values, pairs: Pairs, n: int):
    """Sum per-pair ``values`` (shape pairs.shape + trailing) onto the receiving particle."""
    if is_dense(pairs):  # dense (N, K): row i is particle i
        return jnp.sum(values, axis=1)
    return jax.ops.segment_sum(values, pairs.a, num_segments=n)


def pair_max(values, pairs: Pairs, n: int):
    """Maximum of non-negative per-pair ``values`` over each particle's neighbours."""
    if is_dense(pairs):
        return jnp.max(values, axis=1, initial=0.0)
    return jnp.maximum(jax.ops.segment_max(values, pairs.a, num_segments=n), 0.0)


def all_pairs_idx(n: int):
    """Dense index array listing every other particle: the brute-force reference."""
    full = jnp.broadcast_to(jnp.arange(n)[None, :], (n, n))
    keep = ~jnp.eye(n, dtype=bool)
    return full[keep].reshape(n, n - 1).astype(jnp.int32)
