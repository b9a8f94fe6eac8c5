"""How the terms' pair sums are evaluated: the one place that knows rows and blocks.

The terms (``sphjax.physics.terms``) say *what* is summed over each particle's
neighbours; a ``Strategy`` says *how* the list is walked:

* the list's format: dense (N, K) rows, or sparse (2, E) pairs;
* row groups (dense only): the mobile rows ``0 .. N - wall_rows - 1``, the wall rows
  (the last ``Spec.wall_rows`` slots, which get only the walls' terms; where the list
  holds only their mobile neighbours, ``NeighborSpec.wall_rows``, only the columns those
  fill are walked) and the outflow particles' rows, gathered by kind into
  ``open.outflow_capacity`` rows (padded with row N, all pairs masked). Without them
  every group is every row, and the outflow terms' results are selected by kind;
* blocked evaluation (``neighbors.blocked``): each pass runs over blocks of
  ``block_rows`` rows (``by_rows``), so no pair temporary spans the whole list;
  otherwise a group's pairs are gathered once and shared by its passes;
* each pair once (``NeighborSpec.once``, scenes without row groups whose terms all
  allow it): the list holds a pair in one of its rows, and the terms' ``sum_of`` add
  its share to the other end from the same gathered values (``PairContext.mirror``).
  Blocked, the blocks only sum (into whole-list accumulators) and the terms' row-level
  steps run once on the totals (``by_blocks_once``).

* several devices (``run.devices``, ``sphjax.sharding``): the rows a pass walks are
  split over the device mesh the step is traced under and XLA's partitioner does the
  rest, except for blocked rates, where each device walks the rows of the list it holds
  (``by_local_rows`` with both ends, ``by_local_blocks_once`` with each pair once, its
  sums added over the devices once a pass, through a halo of neighbouring devices'
  slots where the list has one; each a ``shard_map``).

Whatever the strategy, the rates are the same to round-off
(tests/test_strategy.py).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from sphjax import kernels
from sphjax.neighbors import Pairs, even_blocks, gather_pairs, make_space, take_a, take_b
from sphjax.physics.context import PairContext, Tape, _ops_like
from sphjax.physics.terms import Contribution, Fields, Group, every_term_once
from sphjax.safe import safe_norm
from sphjax.sharding import SlotRows, row_devices, split_rows
from sphjax.state import Kind, Particles


def by_rows(fn, idx, lo: int, count: int, block: int, columns: int | None = None):
    """``fn(idx_block, rows_block)`` -> per-row results (a pytree of (B, ...)) for the
    rows ``lo .. lo + count - 1`` of ``idx`` (their first ``columns``; all by
    default), evaluated over blocks of ``block`` rows and
    written into (count, ...) results: the pair temporaries are those of one block. The
    blocks are sliced from ``idx`` as it is (no padded or sliced copy of the N x K list);
    the blocks are of equal size (``even_blocks``) and the last is shifted back to end
    at the last row, so it recomputes a few rows of the one before (the same values)."""
    rows_a_block, n_blocks = even_blocks(count, block)

    def first_of(i):  # row offset of block i within the group
        return jnp.minimum(i * rows_a_block, count - rows_a_block).astype(jnp.int32)

    def block_out(i):
        rel = first_of(i)
        ib = jax.lax.dynamic_slice(idx, (lo + rel, jnp.int32(0)),
                                   (rows_a_block, idx.shape[1] if columns is None else columns))
        return fn(ib, lo + rel + jnp.arange(rows_a_block, dtype=jnp.int32))

    shapes = jax.eval_shape(block_out, jnp.int32(0))
    init = jax.tree.map(lambda a: jnp.zeros((count,) + a.shape[1:], a.dtype), shapes)

    def body(i, outs):
        rel = first_of(i)
        return jax.tree.map(lambda buf, v: jax.lax.dynamic_update_slice_in_dim(
            buf, v, rel, axis=0), outs, block_out(i))

    return jax.lax.fori_loop(0, n_blocks, body, init)


def by_local_rows(fn, idx, lo: int, count: int, block: int, columns: int | None,
                  shared: tuple, layout=None):
    """``by_rows`` of ``fn(idx_block, rows_block, *shared)`` where the list's rows are
    split over the devices of the mesh (``sharding.row_devices``; D divides N): each
    device walks, in blocks, the rows of ``lo .. lo + count - 1`` it holds
    (``jax.shard_map``), so no device reads another's part of the list, and every
    device reads all of ``shared`` (the per-particle columns, gathered by XLA). A
    device's blocks are of ``block`` / D rows (``block`` rows over all the devices, so
    a device's pair temporaries fall as 1 / D), as many on every device, set by the
    device holding most of the group's rows; a device holding fewer skips the blocks
    beyond its rows (``lax.cond``). Off a mesh, or where
    D does not divide N, it is ``by_rows``.

    ``layout`` (``sharding.RowLayout``): the list's rows are each device's share of the
    mobile rows and then of the wall rows, and the group (the mobile or the wall rows)
    is one share on every device, so each walks as many of its rows as any other."""
    from sphjax.sharding import AXIS, row_devices

    d, n = row_devices(), idx.shape[0]
    if d == 1 or n % d:
        return by_rows(lambda ib, rb: fn(ib, rb, *shared), idx, lo, count, block, columns)
    local_n = n // d
    if layout is None:  # contiguous slots: device k holds rows k N / D .. (k + 1) N / D - 1
        begin, end, base = SlotRows(n, d).rows_of(lo, count)
    elif (lo, count) not in ((0, layout.m), (layout.m, n - layout.m)):
        raise ValueError(f"rows {lo} .. {lo + count - 1} are neither the mobile nor the "
                         f"wall rows of the list's layout ({layout})")
    else:  # each device's mobile rows, then its wall rows
        begin, end, base = layout.rows_of(lo)
    held = [int(h) for h in end - begin]
    # a block's rows over all the devices, as where each device takes a share of each
    rows_a_block, n_blocks = even_blocks(max(max(held), 1), -(-block // d))
    width = idx.shape[1] if columns is None else columns

    def local(idx_l, *shared):
        # the shared columns made per device here, outside the blocks' conds, so that
        # a gradient's sum over the devices (the transpose of this cast) runs on every
        # device, not inside a branch only some take (a collective some skip hangs)
        shared = jax.tree.map(lambda a: jax.lax.pcast(a, (AXIS,), to="varying"), shared)
        k = jax.lax.axis_index(AXIS)
        first = jnp.asarray(begin, jnp.int32)[k]  # the group's rows on this device
        last = jnp.asarray(end, jnp.int32)[k]
        slot0 = jnp.asarray(base, jnp.int32)[k]

        def start_of(i):  # the last block is shifted back to end at the last own row
            return jnp.clip(jnp.minimum(first + i * rows_a_block, last - rows_a_block), 0,
                            local_n - rows_a_block).astype(jnp.int32)

        def block_out(i):
            start = start_of(i)
            ib = jax.lax.dynamic_slice(idx_l, (start, jnp.int32(0)), (rows_a_block, width))
            rows = (slot0 + start + jnp.arange(rows_a_block)).astype(jnp.int32)
            return fn(ib, rows, *shared)

        def zeros(rows):  # per-device values: "varying" over the devices, as the
            return jax.tree.map(lambda a: jax.lax.pcast(  # loop's outputs are
                jnp.zeros((rows,) + a.shape[1:], a.dtype), (AXIS,), to="varying"), shapes)

        shapes = jax.eval_shape(block_out, jnp.int32(0))
        init = zeros(local_n)

        def body(i, outs):
            start = start_of(i)
            at = start + jnp.arange(rows_a_block)
            # a device holding fewer of the group's rows than the most skips its blocks
            # beyond them (they would only repeat rows)
            fresh = i * rows_a_block < last - first
            own = (at >= first) & (at < last) & fresh  # its rows of the group, new here

            def put(buf, v):
                old = jax.lax.dynamic_slice_in_dim(buf, start, rows_a_block, axis=0)
                keep = own.reshape(own.shape + (1,) * (v.ndim - 1))
                return jax.lax.dynamic_update_slice_in_dim(buf, jnp.where(keep, v, old),
                                                           start, axis=0)

            return jax.tree.map(put, outs, jax.lax.cond(
                fresh, block_out, lambda _: zeros(rows_a_block), i))

        return jax.lax.fori_loop(0, n_blocks, body, init)

    from jax.sharding import PartitionSpec

    split, whole = PartitionSpec(AXIS), PartitionSpec()
    out = jax.shard_map(local, in_specs=(split,) + jax.tree.map(lambda _: whole, shared),
                        out_specs=split)(idx, *shared)
    if layout is None:
        return jax.tree.map(lambda a: a[lo:lo + count], out)
    at = layout.row_of_slot(jnp.arange(lo, lo + count, dtype=jnp.int32), jnp)
    return jax.tree.map(lambda a: a[at], out)  # the group's rows in slot order


def pair_context(spec, pairs, particles: Particles, fields: Fields, with_kind: bool,
                 n: int, final: bool = True, once: bool = False,
                 tape: Tape | None = None) -> PairContext:
    """Per-pair quantities of ``pairs``; the neighbour-side values are gathered together
    (one gather), kinds only where ``with_kind``. ``final``: the density, pressure and
    viscous velocity are final (stages from ``Stage.GRADIENT`` on), so they are gathered
    too; before that rho_a, rho_b, p_a, p_b are None and v_ab_viscous is v_ab. Pairs with
    a parked end are masked under open boundaries: parked particles neither receive nor
    give anything."""
    got = take_b(pairs, *_columns(particles, fields, final, with_kind))
    rows = slice(None) if pairs.rows is None else pairs.rows
    return _from_columns(spec, pairs, got, particles, fields, with_kind, n, final, once,
                         tape, rows)


def block_pair_context(spec, idx, rows, particles: Particles, fields: Fields,
                       displacement, with_kind: bool, n: int, final: bool,
                       tape: Tape) -> PairContext:
    """``pair_context`` of one block of a list that holds each pair once (no walls, no
    open boundaries: ``why_not_once``), ``idx`` its (B, K) slice and ``rows`` its
    particles (``n`` for a padding row), built for the blocks' loop, where XLA would
    otherwise recompute the neighbour indices inside every gather and scatter that
    reads them: the pairs' other ends are ``idx`` itself, padding N included (a padded
    slot reads the last particle, is masked, and its shares are dropped by the tape's
    scatters), and every neighbour-side column, positions included, comes in one
    gather. Every unmasked value equals ``pair_context``'s, and masked ones are
    finite, so the sums are the same."""
    mask = (idx < n) & (rows < n)[:, None]
    own = jnp.minimum(rows, n - 1)
    cols = _columns(particles, fields, final, with_kind)  # velocity, mass, ...
    pairs = Pairs(jnp.broadcast_to(own[:, None], idx.shape), idx, mask, None, None, own)
    if final:
        x_b, *got = take_b(pairs, particles.position, *cols)
    else:  # the velocities apart: a kernel sum reads none, and XLA drops their gather
        x_b, *rest = take_b(pairs, particles.position, *cols[1:])
        got = take_b(pairs, cols[0]) + rest
    x_ab = displacement(take_a(pairs, particles.position), x_b)
    r = safe_norm(x_ab)  # the last row's padded slots have r = 0, where sqrt' is infinite
    return _from_columns(spec, pairs._replace(x_ab=x_ab, r=r), got, particles, fields,
                         with_kind, n, final, True, tape, own)


def _columns(particles: Particles, fields: Fields, final: bool, with_kind: bool) -> list:
    """The per-particle columns a pass reads at the neighbour end, in the order
    ``_from_columns`` takes them."""
    cols = [particles.velocity, particles.mass]
    if final:
        cols += [fields.density, fields.pressure]
        if fields.viscous_velocity is not None:
            cols.append(fields.viscous_velocity)
    if with_kind:
        cols.append(particles.kind)
    return cols


def _from_columns(spec, pairs, got, particles: Particles, fields: Fields, with_kind: bool,
                  n: int, final: bool, once: bool, tape, rows) -> PairContext:
    """The ``PairContext`` of ``pairs`` from the neighbour-end columns ``got``
    (``_columns``' order)."""
    v_visc = fields.viscous_velocity if final else None
    v_b, m_b = got[:2]
    rho_b, p_b = got[2:4] if final else (None, None)
    kind_b = got[-1] if with_kind else None
    kind_a = take_a(pairs, particles.kind) if with_kind else None
    mask = pairs.mask
    if spec.has("open_boundaries"):
        mask = mask & (kind_a != Kind.PARKED) & (kind_b != Kind.PARKED)
        pairs = pairs._replace(mask=mask)
    v_ab = take_a(pairs, particles.velocity) - v_b
    v_ab_viscous = v_ab if v_visc is None else take_a(pairs, v_visc) - got[4]
    return PairContext(
        mask=mask, within=mask & (pairs.r < spec.h), x_ab=pairs.x_ab, r=pairs.r,
        grad_f=kernels.grad_factor(pairs.r, spec.h, spec.dim), m_b=m_b,
        rho_a=take_a(pairs, fields.density) if final else None, rho_b=rho_b,
        p_a=take_a(pairs, fields.pressure) if final else None, p_b=p_b, v_ab=v_ab,
        v_ab_viscous=v_ab_viscous, kind_a=kind_a, kind_b=kind_b,
        h_smooth=spec.smoothing_length, eps_factor=spec.eps_factor, v_b=v_b, pairs=pairs,
        n=n, rows=rows, particles=particles, fields=fields, once=once, tape=tape)


def by_blocks_once(fn, block_context, n: int, block: int, replay_context):
    """``fn(ctx)`` (a term fold) on every row of a list that holds each pair once,
    evaluated over blocks of ``block`` rows: a pair's share to its other end may fall in
    any block, so the blocks only sum (``Tape``, recording), and ``fn`` runs on the
    totals once every block is done (replaying; its row-level steps see whole-list
    sums). ``block_context(first_row, rows, tape)``: the ``PairContext`` of a block;
    ``replay_context(tape)``: one with every row and no pairs. The pair temporaries
    are those of one block; the accumulators are (N, ...) per sum."""
    rows_a_block, n_blocks = even_blocks(n, block)

    def record(i, given):
        done = (i * rows_a_block).astype(jnp.int32)  # rows of the blocks before
        first = jnp.minimum(done, n - rows_a_block).astype(jnp.int32)
        rows = first + jnp.arange(rows_a_block, dtype=jnp.int32)
        # the last block is shifted back to end at the last row: rows an earlier block
        # summed are padding here (all their pairs masked, their sums dropped)
        rows = jnp.where(rows < done, n, rows)
        tape = Tape(given, rows, n)
        fn(block_context(first, rows, tape))
        return tape.taken

    shapes = jax.eval_shape(lambda: record(jnp.int32(0), None))
    init = jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype), shapes)
    totals = jax.lax.fori_loop(0, n_blocks, record, init)
    return _replay(fn, replay_context, totals)


def _replay(fn, replay_context, totals):
    """``fn`` (a term fold) on the once sums' ``totals``, every row at once: the
    replay that ends ``by_blocks_once`` and ``by_local_blocks_once``."""
    tape = Tape(totals, replaying=True)
    out = fn(replay_context(tape))
    if len(tape.taken) != len(totals):  # a term summed outside sum_of / max_of
        raise ValueError(f"a once term's sums were recorded {len(totals)} times and "
                         f"replayed {len(tape.taken)} times")
    return out


def by_local_blocks_once(fn, block_context, idx, block: int, replay_context,
                         columns: tuple, shared: tuple = (), halo: int | None = None):
    """``by_blocks_once`` over the devices of the mesh (``sharding.row_devices``), the
    list's rows split over them: each device records the blocks of the rows it holds
    (``jax.shard_map``) into accumulators of the particles its pairs reach, which are
    added over the devices once before the one replay. So the list is never gathered
    (each device holds N / D of its rows), a device's pair temporaries are those of
    ``block`` / D rows, and the collectives are one exchange of each sum a pass, not
    one a block.

    ``columns``: the per-particle arrays the pairs read (pytrees of (N, ...) arrays);
    ``shared``: what every device reads whole (the parameters). ``fn(ctx, *columns,
    *shared)`` (a term fold); ``block_context(idx_block, rows, tape, n, *columns,
    *shared)``: the ``PairContext`` of a block of the list's rows (their slots ``rows``
    among the ``n`` particles of ``columns``, ``n`` for a row an earlier block did);
    ``replay_context(tape)``: as ``by_blocks_once``'s.

    With a ``halo`` that fits (``sharding.halo_fits``; ``cell_list.OnceWidths``: the
    list's own check, at each rebuild, that no row lists a neighbour farther than
    ``halo`` slots from its own), device k reads only a window of the particles: its
    own N / D and the ``halo`` slots at the near end of each neighbouring device's (a
    collective permute each way for each dtype, around the ring of devices), and sums
    into the window; the sums at the halo slots go back to their devices (the reverse
    permutes) and are added to theirs there. A device then holds (N / D + 2 halo) of
    each column and sum, not N, and its totals are its own slots'. A pair beyond the
    window (a list whose overflow was not read) makes every sum NaN, which the guards
    report, rather than be lost.
    Otherwise every device reads every particle's columns (gathered by XLA) and sums
    into accumulators of every particle, added over the devices (``psum``; a maximum as
    a sum of each entry from the first device that holds it, as ``pmax`` has no
    derivative). Where D does not divide N the list is whole on every device and each
    walks ceil(N / D) of its rows (the last fewer); off a mesh it is
    ``by_blocks_once``."""
    from jax.sharding import PartitionSpec

    from sphjax.sharding import AXIS, halo_fits

    d, n = row_devices(), idx.shape[0]
    if d == 1:
        def context(first, rows, tape):
            ib = jax.lax.dynamic_slice_in_dim(idx, first, rows.shape[0], axis=0)
            return block_context(ib, rows, tape, n, *columns, *shared)

        return by_blocks_once(lambda ctx: fn(ctx, *columns, *shared), context, n, block,
                              replay_context)
    # where D does not divide N the list is whole on every device (JAX places even
    # splits only) and device k walks its rows k c .. (k + 1) c - 1, c = ceil(N / D),
    # the last device fewer
    even = n % d == 0
    local_n = -(-n // d)
    window = halo_fits(n, d, halo)
    w = int(halo) if window else 0
    held = local_n + 2 * w if window else n  # the particles a device's pairs read
    rows_a_block, n_blocks = even_blocks(local_n, -(-block // d))
    ops = []  # each accumulator's ops, found when the loop's body is traced
    ahead = [(i, (i + 1) % d) for i in range(d)]  # to the next device around the ring
    behind = [(i, (i - 1) % d) for i in range(d)]

    def with_halos(tree):
        """Own slots (N / D, ...) -> the window (N / D + 2 w, ...) of each array of
        ``tree``: the previous device's last w slots, these, the next device's first w."""
        leaves, treedef = jax.tree.flatten(tree)
        before = _permute_packed([a[local_n - w:] for a in leaves], ahead)
        after = _permute_packed([a[:w] for a in leaves], behind)
        return treedef.unflatten([jnp.concatenate(parts) for parts in
                                  zip(before, leaves, after, strict=True)])

    def to_owners(ops, totals):
        """The window's sums (N / D + 2 w, ...) -> this device's slots', its halo sums
        added (or the maxima taken) on the devices they belong to."""
        ops, totals = jax.tree.leaves(ops), jax.tree.leaves(totals)
        from_before = _permute_packed([t[w + local_n:] for t in totals], ahead)
        from_after = _permute_packed([t[:w] for t in totals], behind)
        out = []
        for o, t, head, tail in zip(ops, totals, from_before, from_after, strict=True):
            join = jnp.add if o == "sum" else jnp.maximum
            own = t[w:w + local_n]
            own = own.at[:w].set(join(own[:w], head))
            out.append(own.at[local_n - w:].set(join(own[local_n - w:], tail)))
        return out

    def local(idx_l, *args):
        k = jax.lax.axis_index(AXIS)
        slot0 = k.astype(jnp.int32) * local_n
        cols, shr = args[:len(columns)], args[len(columns):]
        # made per device outside the loop, so that a gradient's sum over the devices
        # (this cast's transpose) runs once, on every device
        shr = jax.tree.map(lambda a: jax.lax.pcast(a, (AXIS,), to="varying"), shr)
        if window:
            cols = with_halos(cols)
            origin = slot0 - w  # the window's first slot (mod N)
        else:
            cols = jax.tree.map(lambda a: jax.lax.pcast(a, (AXIS,), to="varying"), cols)
            origin = jnp.int32(0)

        def record(i, carry):
            given, beyond = carry
            done = (i * rows_a_block).astype(jnp.int32)  # own rows of the blocks before
            first = jnp.minimum(done, local_n - rows_a_block).astype(jnp.int32)
            at = first + jnp.arange(rows_a_block, dtype=jnp.int32)
            # an earlier block's rows, and rows past the last (uneven shares): padding
            pad = (at < done) | (slot0 + at >= n)
            if even:
                ib = jax.lax.dynamic_slice_in_dim(idx_l, first, rows_a_block, axis=0)
            else:  # the device's rows of the whole list (a padding row reads the last)
                ib = idx_l[jnp.minimum(slot0 + at, n - 1)]
            if window:  # slots as places in the window
                rel = ib - origin  # around the ring: in -N .. 2N - 1, once wrapped
                rel = jnp.where(rel < 0, rel + n, jnp.where(rel >= n, rel - n, rel))
                # a neighbour beyond the halo (a list whose overflow went unread)
                beyond = beyond | jnp.any((ib < n) & (rel >= held) & ~pad[:, None])
                # computed once a block, not inside every gather and scatter reading it
                ib = jax.lax.optimization_barrier(
                    jnp.where((ib < n) & (rel < held), rel, held))
                rows = jnp.where(pad, held, w + at)
            else:
                rows = jnp.where(pad, n, slot0 + at)
            tape = Tape(given, rows, held)
            fn(block_context(ib, rows, tape, held, *cols, *shr), *cols, *shr)
            if not ops:
                ops.extend(tape.ops)
            return tape.taken, beyond

        def varying_zeros(a):
            return jax.lax.pcast(jnp.zeros(a.shape, a.dtype), (AXIS,), to="varying")

        shapes = jax.eval_shape(lambda: record(jnp.int32(0), (None, jnp.bool_(False))))
        totals, beyond = jax.lax.fori_loop(0, n_blocks, record,
                                           jax.tree.map(varying_zeros, shapes))
        if window:
            flat_ops = [_ops_like(o, a) for o, a in zip(ops, totals, strict=True)]
            owned = iter(to_owners(flat_ops, totals))
            # a pair past the window would be lost: every sum is NaN instead, which the
            # guards report (a run's list flags it first: the chunk is re-run)
            lost = jax.lax.pmax(beyond.astype(jnp.int32), AXIS) > 0
            return [jax.tree.map(lambda _: _poisoned(next(owned), lost), a) for a in totals]

        def over_devices(o, a):
            if o == "sum":
                return jax.lax.psum(a, AXIS)
            # the maximum as a sum: each entry from the first device that holds it (a
            # gradient flows to that one, not shared among tied devices as one device's
            # maximum shares it; pmax itself has no derivative); a NaN is held as the
            # maximum, so it reaches the guards as on one device
            seen = jax.lax.stop_gradient(a)
            top = jax.lax.pmax(seen, AXIS)
            holds = (seen == top) | jnp.isnan(seen)
            holder = jax.lax.pmin(jnp.where(holds, k, d), AXIS)
            return jax.lax.psum(jnp.where(holder == k, a, jnp.zeros_like(a)), AXIS)

        return [jax.tree.map(over_devices, o, a) for o, a in zip(ops, totals, strict=True)]

    split, whole = PartitionSpec(AXIS), PartitionSpec()
    by_device = split if window else whole
    totals = jax.shard_map(local, in_specs=(split if even else whole,)
                           + jax.tree.map(lambda _: by_device, columns)
                           + jax.tree.map(lambda _: whole, shared),
                           out_specs=by_device)(idx, *columns, *shared)
    return _replay(lambda ctx: fn(ctx, *columns, *shared), replay_context, totals)


def _poisoned(a, lost):
    """``a`` with NaN everywhere where ``lost`` (floating point; others as they are)."""
    if not jnp.issubdtype(a.dtype, jnp.floating):
        return a
    return jnp.where(lost, jnp.asarray(jnp.nan, a.dtype), a)


def _permute_packed(arrays: list, perm) -> list:
    """``jax.lax.ppermute`` of each of ``arrays`` (each (R, ...), R alike) over the mesh's
    ``AXIS`` by ``perm``, one collective for each dtype: the arrays of a dtype are laid
    side by side as (R, columns) and split again after."""
    from sphjax.sharding import AXIS

    out = [None] * len(arrays)
    by_dtype = {}
    for i, a in enumerate(arrays):
        by_dtype.setdefault(jnp.dtype(a.dtype), []).append(i)
    for ids in by_dtype.values():
        rows = arrays[ids[0]].shape[0]
        moved = jax.lax.ppermute(jnp.concatenate(
            [arrays[i].reshape(rows, -1) for i in ids], axis=1), AXIS, perm)
        at = 0
        for i in ids:
            width = math.prod(arrays[i].shape[1:])
            out[i] = moved[:, at:at + width].reshape(arrays[i].shape)
            at += width
    return out


def why_not_once(spec) -> str | None:
    """Why this scene's list cannot hold each pair once (``neighbors.pairs``), or None."""
    from sphjax import cell_list

    nb = spec.neighbors
    if nb.format != "dense" or nb.build != "cells":
        return "it needs the sorted-cell build of a dense list"
    if cell_list.grid_for(spec.domain, nb.cutoff + nb.skin) is None:
        return "the periodic box is too short for the sorted-cell build"
    if spec.wall_rows or spec.has("open_boundaries"):
        return "walls and open boundaries have rows of their own"
    if not every_term_once(spec.terms):
        return "a term of the scene sums both ends itself (LES, gradient correction, walls, ...)"
    return None


@dataclasses.dataclass(frozen=True)
class Strategy:
    """Static evaluation layout of a scene (module docstring). n_wall: wall rows (0 =
    none); outflow_rows: outflow rows gathered by kind (0 = select by kind on every
    row); with_kind: gather the neighbours' kinds; once: the list holds each pair once
    (whole-list rows, no row groups)."""

    spec: object
    dense: bool
    blocked: bool
    block_rows: int
    n_wall: int
    outflow_rows: int
    with_kind: bool
    once: bool = False

    @classmethod
    def for_spec(cls, spec, terms) -> Strategy:
        dense = spec.neighbors.format == "dense"
        open_ = spec.has("open_boundaries")
        once = bool(spec.neighbors.once)
        why = why_not_once(spec) if once else None
        if why is not None:
            raise ValueError(f"neighbors.pairs = \"once\" is not possible here: {why}; "
                             "set neighbors.pairs = \"both\"")
        return cls(spec=spec, dense=dense, blocked=dense and bool(spec.neighbors.blocked),
                   block_rows=spec.neighbors.block_rows,
                   n_wall=spec.wall_rows if dense else 0,
                   outflow_rows=spec.open.outflow_capacity if (open_ and dense) else 0,
                   with_kind=open_ or any(t.reads_kind for t in terms), once=once)

    def bind(self, particles: Particles, idx, wall_k: int | None = None,
             layout=None, halo: int | None = None) -> Evaluation:
        return Evaluation(self, particles, idx, wall_k, layout, halo)


class Evaluation:
    """A strategy applied to one state and list, inside the trace: runs a fold over the
    rows of a group (``run``) and writes per-row results back to particles. ``wall_k``: the
    columns the wall rows fill (``neighbors.wall_columns``; None: all). ``layout``: the
    order of the list's rows over the devices (``neighbors.row_order``; None: by slot),
    which blocked rates walk on as many devices as it was laid out for. ``halo``: the
    slots of a list with each pair once that a device reads from each neighbouring
    device (``neighbors.slot_halo``; None: every particle's)."""

    def __init__(self, strategy: Strategy, particles: Particles, idx,
                 wall_k: int | None = None, layout=None, halo: int | None = None):
        self.s = strategy
        self.particles = particles
        self.idx = idx
        self.wall_k = wall_k
        self.halo = halo
        self.n = particles.n
        self.m = self.n - strategy.n_wall  # mobile rows: 0 .. m - 1
        self.displacement, _ = make_space(strategy.spec.domain)
        # on several devices the list's rows may be each device's mobile and wall rows
        self.layout = layout if strategy.dense else None
        if layout is not None and (row_devices() != layout.d or not strategy.blocked):
            raise ValueError(
                f"the neighbour list's rows are laid out for {layout.d} devices "
                f"(sharding.RowLayout) and blocked rates; evaluate it with blocked rates "
                f"under a mesh of {layout.d} (sharding.on({layout.d})), or allocate it "
                "afresh here")
        self.cache = {}
        self.outflow = None
        if strategy.outflow_rows:  # fixed size, padded with row N (all pairs masked)
            is_out = particles.kind[:self.m] == Kind.OUTFLOW
            self.outflow = jnp.nonzero(is_out, size=strategy.outflow_rows,
                                       fill_value=self.n)[0]

    def _pairs(self, idx, rows, key=None):
        if key is not None and key in self.cache:
            return self.cache[key]
        if self.s.dense:  # a run over several devices splits the rows between them
            idx = split_rows(idx)
            rows = None if rows is None else split_rows(rows)
        pairs = gather_pairs(idx, self.particles.position, self.displacement, self.s.dense,
                             rows)
        if key is not None:
            self.cache[key] = pairs
        return pairs

    def run(self, group: Group, fn, fields: Fields, final: bool = True,
            params=None) -> Contribution:
        """``fn(ctx, params) -> Contribution`` on every row of ``group``: per-row results,
        (R, ...) with R the group's rows (N for a sparse list). ``final``: as
        ``pair_context``."""
        s, n = self.s, self.n

        def on(pairs, particles=self.particles, fields=fields, params=params):
            return fn(pair_context(s.spec, pairs, particles, fields, s.with_kind, n,
                                   final, s.once), params)

        if not s.dense:  # one set of pairs for every group
            return on(self._pairs(self.idx, None, key=Group.MOBILE))
        if group == Group.OUTFLOW and self.outflow is not None:
            rows = self.outflow
            at = jnp.minimum(rows, n - 1)
            at = at if self.layout is None else self.layout.row_of_slot(at, jnp)
            return on(self._pairs(self.idx[at], rows, key=group))
        lo, count = (self.m, s.n_wall) if group == Group.WALL else (0, self.m)
        if s.blocked and s.once:  # no row groups: the group is every row
            return self._blocks_once(fn, fields, final, params)
        columns = self.wall_k if group == Group.WALL else None
        if s.blocked:  # on several devices each walks the rows it holds

            def block(ib, rb, particles, fields, params):
                pairs = gather_pairs(ib, particles.position, self.displacement, True, rb)
                return on(pairs, particles, fields, params)

            return by_local_rows(block, self.idx, lo, count, s.block_rows, columns,
                                 (self.particles, fields, params), self.layout)
        key = Group.MOBILE if group == Group.OUTFLOW else group
        return on(self._pairs(self.idx[lo:lo + count, :columns], jnp.arange(lo, lo + count),
                              key=key))

    def _blocks_once(self, fn, fields: Fields, final: bool, params) -> Contribution:
        s, n, p = self.s, self.n, self.particles

        def block_context(ib, rows, tape, held, particles, fields, params):
            return block_pair_context(s.spec, ib, rows, particles, fields,
                                      self.displacement, s.with_kind, held, final, tape)

        def replay_context(tape):
            none = jnp.zeros((n, 0), p.position.dtype)  # no pairs: the sums are taped
            return PairContext(
                mask=none.astype(bool), within=none.astype(bool), x_ab=none[..., None],
                r=none, grad_f=none, m_b=none, rho_a=None, rho_b=None, p_a=None,
                p_b=None, v_ab=none[..., None], v_ab_viscous=none[..., None],
                kind_a=None, kind_b=None, h_smooth=s.spec.smoothing_length,
                eps_factor=s.spec.eps_factor, n=n, particles=p, fields=fields,
                once=True, tape=tape)

        # on several devices each walks the rows of the list it holds
        return by_local_blocks_once(lambda ctx, _p, _f, prm: fn(ctx, prm), block_context,
                                    self.idx, s.block_rows, replay_context, (p, fields),
                                    (params,), self.halo)

    def _put(self, group: Group, base, values):
        """``base`` with the rows of ``group`` set to ``values`` (R, ...)."""
        if group == Group.OUTFLOW:
            if self.outflow is None:  # every row was evaluated: select by kind
                return jnp.where(self._is_outflow(base.shape[0], values.ndim), values, base)
            return base.at[self.outflow].set(values, mode="drop")
        if not self.s.dense or (group == Group.MOBILE and not self.s.n_wall):
            return values
        if group == Group.WALL:
            return base.at[self.m:].set(values)
        return base.at[:self.m].set(values)

    def _is_outflow(self, rows: int, ndim: int):
        is_out = self.particles.kind[:rows] == Kind.OUTFLOW
        return is_out.reshape(is_out.shape + (1,) * (ndim - 1))

    def set_fields(self, group: Group, fields: Fields, c: Contribution, eos_pressure):
        """Fields with the group's rows set from ``c``; a new density without a pressure
        gets the pressure ``eos_pressure(density)`` (every particle)."""
        new = {}
        for name in Fields._fields:
            value = getattr(c, name, None)  # fields no stage sets (depth) stay as they are
            if value is not None:
                base = getattr(fields, name)
                new[name] = self._put(group, self._unset(name) if base is None else base,
                                      value)
        fields = fields._replace(**new)
        if c.density is not None and c.pressure is None:
            fields = fields._replace(pressure=eos_pressure(fields.density))
        return fields

    def _unset(self, name: str):
        """A field's value on rows no term sets: the velocity for the viscous velocity,
        zero stress (walls, inflow and outflow particles carry none)."""
        p = self.particles
        if name == "viscous_velocity":
            return p.velocity
        d = p.position.shape[1]
        return jnp.zeros((self.n, d, d), p.position.dtype)

    def replace_outflow(self, mobile: Contribution, outflow: Contribution) -> Contribution:
        """The mobile rows' rates with the outflow particles' replaced by ``outflow``'s."""
        out = {}
        for name in ("density_rate", "acceleration"):
            value = getattr(outflow, name)
            if value is not None:
                out[name] = self._put(Group.OUTFLOW, getattr(mobile, name), value)
        return mobile._replace(**out)

    def mobile_rows(self) -> Particles:
        """The particles of the mobile rows."""
        return jax.tree.map(lambda a: a[:self.m], self.particles)

    def with_wall_rows(self, c: Contribution, walls: Contribution | None) -> Contribution:
        """Rates of every particle: the mobile rows' then the wall rows' (eq. 9 only:
        zero acceleration, shift and signal speed; walls have prescribed motion)."""
        if not self.s.n_wall:
            return c
        k = self.s.n_wall
        dtype = self.particles.position.dtype
        d = self.particles.position.shape[1]
        drho_wall = jnp.zeros(k, dtype) if walls is None or walls.density_rate is None \
            else walls.density_rate

        def pad(a, fill):
            return None if a is None else jnp.concatenate([a, fill])

        return c._replace(
            density_rate=jnp.concatenate([c.density_rate, drho_wall]),
            acceleration=pad(c.acceleration, jnp.zeros((k, d), dtype)),
            shift_velocity=pad(c.shift_velocity, jnp.zeros((k, d), dtype)),
            signal_speed=pad(c.signal_speed, jnp.zeros(k, dtype)))
