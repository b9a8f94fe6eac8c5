"""A dense neighbour list built from a cell list in blocks of rows (bounded memory).

jax-md's dense build tests, for every particle at once, all 3^d neighbouring cells times
the cell capacity: at h = 3 dx in 3D that is ~2,300 candidates per particle for ~180
within the cut-off plus skin, and its temporaries (388 B per list slot, ~100 KB per
particle) set the device memory of a whole step. This builder does the same test with
the same cells, but ``lax.map``s it over blocks of ``block_rows`` rows, so the candidate
temporaries are those of one block whatever N is; the list itself is (N, K) int32.

The result is the jax-md ``NeighborList`` dataclass (dense format), so the rest of the
engine (rebuild when a particle has moved more than half the skin, overflow flags,
re-allocation with extra capacity, checkpoints) uses it unchanged. Neighbours in a row are
in cell order, not jax-md's order: sums agree with jax-md's to round-off, not bit for bit.

    neighbors.blocked = true selects it (``neighbors.block_rows`` rows a block).
"""

from __future__ import annotations

import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np
from jax_md import partition

from sphjax.neighbors import Domain, NeighborSpec, make_space

PEC = partition.PartitionErrorCode


def blocked_neighbor_fn(domain: Domain, spec: NeighborSpec) -> partition.NeighborListFns:
    """``NeighborListFns`` (allocate, update) of the blocked dense builder."""
    dim = domain.dim
    box = np.asarray(domain.box, float)
    reach = spec.cutoff + spec.skin
    grid = np.maximum(np.floor(box / reach).astype(np.int64), 1)  # cells per axis, >= reach
    periodic = np.asarray(domain.periodic, bool)
    if np.any(periodic & (grid < 3)):
        raise ValueError(f"neighbors.blocked needs at least 3 cells along each periodic "
                         f"axis (box {tuple(box)} m, cut-off + skin {reach:g} m); set "
                         "neighbors.blocked = false")
    cell_size = box / grid
    strides = np.cumprod(np.r_[1, grid[::-1][:-1]])[::-1]  # row-major flat index
    n_cells = int(np.prod(grid))
    # cells beyond a non-periodic edge are masked; periodic axes have >= 3 distinct cells
    offsets = np.array(list(itertools.product((-1, 0, 1), repeat=dim)), np.int32)
    displacement, _ = make_space(domain)
    block = int(spec.block_rows)
    reach2 = reach**2

    def cells_of(position):
        c = jnp.floor(position / jnp.asarray(cell_size, position.dtype)).astype(jnp.int32)
        c = jnp.clip(c, 0, jnp.asarray(grid - 1, jnp.int32))
        return c, c @ jnp.asarray(strides, jnp.int32)

    def build(position, max_neighbors: int, cell_capacity: int, count_only: bool = False):
        """(idx (N, K), most neighbours of a row, most particles in a cell); with
        ``count_only`` idx is None (the allocation's sizing pass)."""
        n = position.shape[0]
        c3, cid = cells_of(position)
        order = jnp.argsort(cid).astype(jnp.int32)
        counts = jnp.zeros(n_cells, jnp.int32).at[cid].add(1)
        start = jnp.cumsum(counts) - counts
        g = jnp.asarray(grid, jnp.int32)
        per = jnp.asarray(periodic)
        k = jnp.arange(cell_capacity, dtype=jnp.int32)
        n_blocks = -(-n // block)
        rows = jnp.arange(n_blocks * block, dtype=jnp.int32).reshape(n_blocks, block)

        def one_block(r):
            real = r < n
            r = jnp.minimum(r, n - 1)
            nc = c3[r][:, None, :] + jnp.asarray(offsets)  # (B, 3^d, d)
            nc = jnp.where(per, nc % g, nc)
            inside = jnp.all((nc >= 0) & (nc < g), axis=-1)
            ncid = jnp.clip(nc, 0, g - 1) @ jnp.asarray(strides, jnp.int32)
            slot = start[ncid][..., None] + k  # (B, 3^d, cap)
            ok = inside[..., None] & (k < counts[ncid][..., None])
            j = order[jnp.minimum(slot, n - 1)].reshape(r.shape[0], -1)
            ok = ok.reshape(r.shape[0], -1)
            d = displacement(position[r][:, None, :], position[j])
            near = ok & (jnp.sum(d**2, axis=-1) < reach2) & (j != r[:, None]) & real[:, None]
            most = jnp.max(jnp.sum(near, axis=1))
            if count_only:
                return most
            place = jnp.cumsum(near, axis=1) - 1
            place = jnp.where(near & (place < max_neighbors), place, max_neighbors)
            out = jnp.full((r.shape[0], max_neighbors), n, jnp.int32)
            out = out.at[jnp.arange(r.shape[0])[:, None], place].set(j, mode="drop")
            return out, most

        if count_only:
            return None, jnp.max(jax.lax.map(one_block, rows)), jnp.max(counts)
        idx, most = jax.lax.map(one_block, rows)
        return idx.reshape(-1, max_neighbors)[:n], jnp.max(most), jnp.max(counts)

    build_jit = jax.jit(build, static_argnums=(1, 2, 3))  # one compile per capacity

    def flags(error_code, most, fullest, max_neighbors, cell_capacity):
        err = partition.PartitionError(error_code)
        err = err.update(PEC.NEIGHBOR_LIST_OVERFLOW, most > max_neighbors)
        return err.update(PEC.CELL_LIST_OVERFLOW, fullest > cell_capacity)

    def allocate(position, extra_capacity: int = 0, **_):
        position = jnp.asarray(position)
        _, cid = cells_of(position)
        fullest = int(np.max(np.bincount(np.asarray(cid), minlength=n_cells)))
        cell_capacity = int(math.ceil(fullest * spec.capacity_multiplier))
        # a counting pass sizes the rows
        _, most, _ = build_jit(position, 1, cell_capacity, True)
        max_neighbors = int(math.ceil(int(most) * spec.capacity_multiplier)) + extra_capacity
        max_neighbors = max(max_neighbors, 1)
        idx, most, fullest = build_jit(position, max_neighbors, cell_capacity)
        return partition.NeighborList(
            idx=idx, reference_position=position,
            error=flags(jnp.zeros((), jnp.uint8), most, fullest, max_neighbors, cell_capacity),
            cell_list_capacity=cell_capacity, max_occupancy=max_neighbors,
            format=partition.Dense, cell_size=float(np.min(cell_size)), cell_list_fn=None,
            update_fn=update)

    def update(position, nbrs, **_):
        moved = displacement(position, nbrs.reference_position)
        stale = jnp.max(jnp.sum(moved**2, axis=-1)) > (0.5 * spec.skin) ** 2

        def rebuild(_):
            k, cap = nbrs.max_occupancy, nbrs.cell_list_capacity
            idx, most, fullest = build(position, k, cap)
            return nbrs.set(idx=idx, reference_position=position,
                            error=flags(nbrs.error.code, most, fullest, k, cap))

        return jax.lax.cond(stale, rebuild, lambda _: nbrs, None)

    return partition.NeighborListFns(allocate, update)
