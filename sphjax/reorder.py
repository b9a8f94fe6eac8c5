"""Particles in cell order (``neighbors.reorder``).

A row of the neighbour list gathers its neighbours' values by slot. Open boundaries
recycle slots through the reservoir, so after a while a slot's neighbours lie anywhere in
memory. With ``NeighborSpec.reorder`` the state is permuted into the cell order of the
sorted-cell build (row-major cells of a third of cut-off + skin, the last axis fastest)
every time the list is rebuilt, so that consecutive slots are neighbours in space and a
row's neighbours are a few contiguous stretches of memory:

* ``enter`` puts the state and the list in the cell order of the positions at the
  start of a scan (a jitted chunk, ``rollout.make_chunk``, or a ``rollout.simulate``
  scan); at every rebuild the step (``sphjax.step``) calls ``resort``, which permutes the
  mobile slots ``0 .. N - Spec.wall_rows - 1`` (the wall rows stay last, in place) and
  every per-particle array of the state before the list is rebuilt on the permuted
  positions; ``leave`` puts the state and the list back in the original slot order. The
  carry holds ``order`` (N,) int32, the original slot of each current slot. A
  ``rollout.Runner`` enters once and keeps the carry between its chunks
  (``make_chunk(carry_order=True)``), handing out each chunk's state by ``restore``:
  the list stays in cell order, and a checkpoint writes it by original slot
  (``list_to_original_slots``);
* whatever depends on the order of the slots uses the original one: the reservoir's
  "k-th crossing particle, k-th parked slot" (``open_boundary.recycle``), the guards'
  ``fail_particle``, the state an ``observe`` function sees. Sums (the rates, the station
  sums, the mass bookings) change only in round-off, and the list rebuilds at the same
  steps as without (its reference positions travel with the slots).

The cost: one ``argsort`` of the mobile slots and a gather of the state per rebuild, and
a gather of the list (rows and indices) where a scan enters and leaves the cell order
(once a run in a ``Runner``; each ``simulate``), which holds a second N x K index array
for that moment. On several devices (a mesh) the list is rebuilt there instead
(``rebuilt``): a permutation moves rows between the devices, and XLA gathers the whole
list on each for it; the list then rebuilds at other steps than without the reordering
(the sums are the same pairs', to round-off).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from sphjax import cell_list
from sphjax.neighbors import make_space, row_order
from sphjax.sharding import row_devices
from sphjax.spec import Spec
from sphjax.state import SimState


def cell_key_fn(spec: Spec):
    """``key(position) -> (N,) int32``: the row-major cell of each position (N, d), on the
    grid of the sorted-cell build before its last axis's refinement (``cell_list.grid_for``
    without a particle count; cells of cut-off + skin where that build does not apply),
    coarsened until the ids fit int32: the order only has to keep neighbours near."""
    return key_for(spec.domain, spec.neighbors)


def key_for(domain, nspec):
    """``cell_key_fn`` of a domain and its ``NeighborSpec``."""
    box = np.asarray(domain.box, float)
    reach = nspec.cutoff + nspec.skin
    found = cell_list.grid_for(domain, reach)
    grid = found[0] if found is not None else np.maximum(np.floor(box / reach), 1)
    grid = np.asarray(grid, np.int64)
    while np.prod(grid) >= 2**31:
        grid = np.maximum(grid // 2, 1)
    cells_of = cell_list.cell_index(box, grid)
    return lambda position: cells_of(position)[1]


def cell_permutation(key, position, n_mobile: int):
    """(N,) int32: the slots in cell order, ``key`` from ``cell_key_fn``. The first
    ``n_mobile`` slots are sorted by cell (a stable sort: slots of one cell keep their
    order); the others (the wall rows) stay where they are."""
    n = position.shape[0]
    head = jnp.argsort(key(position[:n_mobile]), stable=True).astype(jnp.int32)
    return jnp.concatenate([head, jnp.arange(n_mobile, n, dtype=jnp.int32)])


def inverse(perm):
    """The inverse permutation (N,) int32: ``inverse(p)[p[i]] = i``."""
    n = perm.shape[0]
    return jnp.zeros(n, jnp.int32).at[perm].set(jnp.arange(n, dtype=jnp.int32))


def permute(state: SimState, perm) -> SimState:
    """The state with slot ``i`` taking slot ``perm[i]``'s values: every array whose
    leading axis is the particles' (``particles.*``, ``velocity_prev``,
    ``density_prev``, ...); the scalars stay."""
    n = state.particles.n
    return jax.tree.map(lambda a: a[perm] if a.ndim and a.shape[0] == n else a, state)


def restore(state: SimState, order) -> SimState:
    """A permuted state back in the original slot order (``order``: the original slot
    of each current slot)."""
    return permute(state, inverse(order))


def stale_reference(spec: Spec, position):
    """A reference position (N, d) half a box away from ``position`` on every axis
    (inside the box): any list ``update`` (the sorted-cell build's or jax-md's) sees every
    particle moved by more than half its skin and rebuilds."""
    box = jnp.asarray(spec.domain.box, position.dtype)
    return jax.lax.stop_gradient(jnp.mod(position + 0.5 * box, box))


def needs_rebuild(spec: Spec, position, reference):
    """The rebuild criterion of the list updates: a particle moved more than half the
    skin since ``reference``."""
    displacement, _ = make_space(spec.domain)
    moved = displacement(position, reference)
    return jnp.max(jnp.sum(moved**2, axis=-1)) > (0.5 * spec.neighbors.skin) ** 2


def permute_neighbors(neighbors, perm, inv):
    """The list of the state ``permute(state, perm)`` (``inv = inverse(perm)``): row ``i``
    is row ``perm[i]`` with every index ``j`` read as ``inv[j]`` (padding N stays N), the
    reference positions permuted; dense (N, K) or sparse (2, E) lists. A dense list
    whose rows are laid out over devices (``neighbors.row_order``) keeps that layout."""
    from sphjax._jax_md import partition

    layout = row_order(neighbors)

    n = perm.shape[0]
    new_index = jnp.concatenate([inv, jnp.full((1,), n, jnp.int32)])
    idx = neighbors.idx
    if neighbors.format is partition.Dense:
        rows = perm if layout is None else layout.row_of_slot(
            perm[layout.slot_of_row(jnp.arange(n, dtype=jnp.int32), jnp)], jnp)
        idx = new_index[idx[rows]]
    elif neighbors.format is partition.Sparse:
        idx = new_index[idx]
    else:
        raise ValueError(f"neighbors.reorder: no reordering of a {neighbors.format} list")
    return neighbors.set(idx=idx.astype(neighbors.idx.dtype),
                         reference_position=neighbors.reference_position[perm])


def rebuilt(spec: Spec, neighbor_fn, position, neighbors):
    """``neighbors`` rebuilt on ``position`` by its own ``update`` (the reference set
    stale), in place, whatever the particles' order: how a reordered scan on several
    devices (``sharding.row_devices``) puts its list in a new order. Permuting it
    (``permute_neighbors``) moves rows between the devices holding them, and XLA
    gathers the whole list on every device for that (1,464 against 148 B a particle a
    device on the 64^3 box's 8-device chunk, ``benchmarks/bench_halo.py --reorder``,
    before this); a rebuild has each device build its own rows."""
    return neighbor_fn.update(position, neighbors.set(
        reference_position=stale_reference(spec, position)))


def enter(spec: Spec, state: SimState, neighbors, neighbor_fn=None):
    """The carry ``(state, neighbors, order)`` of a reordered scan: the state and its list
    in the cell order of the start positions, ``order`` that permutation. The list is
    permuted, or, on several devices with ``neighbor_fn`` given, rebuilt (``rebuilt``).
    A list with a halo (``cell_list.OnceWidths``, several devices) overflows where the
    new order puts a neighbour beyond it."""
    position = state.particles.position
    order = cell_permutation(cell_key_fn(spec), position, position.shape[0] - spec.wall_rows)
    state = permute(state, order)
    if neighbor_fn is not None and row_devices() > 1:
        return state, rebuilt(spec, neighbor_fn, state.particles.position, neighbors), order
    neighbors = cell_list.check_halo(permute_neighbors(neighbors, order, inverse(order)))
    return state, neighbors, order


def leave(state: SimState, neighbors, order, spec: Spec | None = None, neighbor_fn=None):
    """(state, list) of a reordered carry back in the original slot order: the list
    permuted, or, on several devices with ``spec`` and ``neighbor_fn`` given, rebuilt
    (``rebuilt``). That rebuilt list is not held to its halo (``cell_list.OnceWidths``)
    in the original order: the next reordered scan's ``enter`` rebuilds it before a
    pass reads it; a caller stepping it directly rebuilds it first (``rebuilt``), or a
    pair beyond its halo makes the rates NaN."""
    inv = inverse(order)
    state = permute(state, inv)
    if neighbor_fn is not None and row_devices() > 1:
        # not held to its halo in the original order: the next scan rebuilds it in cell
        # order before a pass reads it, and checks the halo there
        cap = neighbors.cell_list_capacity
        plain = neighbors.set(cell_list_capacity=int(cap)) if hasattr(cap, "halo") else neighbors
        back = rebuilt(spec, neighbor_fn, state.particles.position, plain)
        return state, back.set(cell_list_capacity=cap)
    return state, permute_neighbors(neighbors, inv, order)


def make_resort(spec: Spec):
    """``resort(state, neighbors, order) -> (state, neighbors, order)``, run at the top of
    a step before the list's ``update``: where the list is due for a rebuild (the
    update's own criterion), the mobile slots are put in cell order and the reference is
    set so that the update rebuilds on the permuted positions (whatever its own
    rounding); otherwise nothing changes."""
    key = cell_key_fn(spec)
    n_wall = spec.wall_rows

    def sort(operands):
        state, order = operands
        position = state.particles.position
        perm = cell_permutation(key, position, position.shape[0] - n_wall)
        state = permute(state, perm)
        return state, order[perm], stale_reference(spec, state.particles.position)

    def resort(state: SimState, neighbors, order):
        stale = needs_rebuild(spec, state.particles.position, neighbors.reference_position)
        state, order, ref = jax.lax.cond(
            stale, sort, lambda ops: (*ops, neighbors.reference_position), (state, order))
        return state, neighbors.set(reference_position=ref), order

    return resort


def to_original_slots(values, order):
    """A host array (N, ...) by current slot put by original slot (``order``: the
    original slot of each current slot, as ``Runner.order``): ``out[order[i]] =
    values[i]``."""
    values = np.asarray(values)
    out = np.empty_like(values)
    out[np.asarray(order)] = values
    return out


def list_to_original_slots(idx, reference_position, order, dense: bool = True):
    """A list's host arrays by current slot (``dense``: (N, K) rows by slot, as
    ``neighbors.rows_by_slot`` gives them; otherwise sparse (2, E) pairs) and its
    reference positions (N, d), in the original slot order (``order`` as in
    ``to_original_slots``): each index ``j`` reads ``order[j]`` (the padding N stays N)
    and each row moves to its original slot. What ``checkpoint.save`` writes of a list
    that ``Runner`` holds in cell order."""
    return (idx_to_original_slots(idx, order, dense),
            to_original_slots(reference_position, order))


def idx_to_original_slots(idx, order, dense: bool = True):
    """A list's host index array by current slot in the original slot order, as in
    ``list_to_original_slots``."""
    order = np.asarray(order)
    n = order.shape[0]
    idx = np.asarray(idx)
    idx = np.concatenate([order, [n]]).astype(idx.dtype)[idx]
    return to_original_slots(idx, order) if dense else idx


def first_in_order(mask, order):
    """The original slot of the first True slot of ``mask`` in the original order
    (``argmax(mask)`` of the unpermuted state), N where none; ``order`` None: unpermuted."""
    if order is None:
        return jnp.where(jnp.any(mask), jnp.argmax(mask), mask.shape[0])
    return jnp.min(jnp.where(mask, order, mask.shape[0]))
