"""The default neighbour build: particles sorted by cell, candidates from trimmed runs.

jax-md's dense build (``neighbors.build = "jax_md"``) tests every particle against the
3^d neighbouring cells times the cell capacity and packs the result through an
N x candidates array: at h = 3 dx in 3D that is ~2,300 candidates per particle for ~180
pairs, and its temporaries (~100 KB per particle) set the memory of a whole step. This
build finds the same pairs with a bounded, linear cost:

1. cells of side >= (cut-off + skin) / s (``SUBDIVISION``) on a row-major grid, finer
   along the last axis where that adds few cells (``LAST_AXIS_REFINEMENT``); one
   ``argsort`` of the cell ids puts the particles in cell order, and a cell's first
   particle in that order is a cumulative count (one array the size of the grid);
2. along the grid's last axis consecutive cells have consecutive ids, so each row of the
   (2s + 1)^(d - 1) rows of the stencil is one contiguous stretch of the sorted order
   (two where a periodic axis wraps). Each stretch is trimmed, per particle, to the
   cells that the sphere of radius cut-off + skin reaches in that row: rows whose nearest
   face is beyond the reach are dropped, and the others keep the cells within
   sqrt(reach^2 - gap^2) along the last axis;
3. with ``neighbors.pairs = "once"`` (``NeighborSpec.once``) a pair is listed in one of
   its rows only, that of the particle behind (``ahead``: the separation's projection on
   a fixed direction decides), so each row holds a half sphere of neighbours; where the
   row axes are periodic the stencil drops the rows and the stretch ends that can hold
   nothing ahead;
4. a particle's stretches are laid end to end in ``width`` candidate slots (the list's
   ``cell_list_capacity``, sized from the most candidates any particle has at
   allocation), distances tested, and the pairs within reach packed into the K slots of
   its row; blocks of ``neighbors.block_rows`` particles at a time (``lax.map``), in
   cell order, so no temporary grows with N x candidates. At h = 3 dx and a skin of
   0.5 dx in 3D that is ~340 candidates for ~180 pairs (s = 3, the last axis's cells
   4 times finer), ~200 for ~90 with each pair once.

5. with wall rows of their own (``NeighborSpec.wall_rows``: the last slots are walls
   whose terms read only mobile neighbours) a wall row's candidates come from a second
   sort, of the mobile particles alone (the walls keyed past the last cell), and its
   pairs fill the first ``wall_k`` of its K columns; the two groups of rows have their
   own candidate slots and row widths (``Widths``, the list's ``cell_list_capacity``).

6. on several devices, a list with each pair once and a halo (``OnceWidths``) in cell
   order (``NeighborSpec.reorder``) is rebuilt by each device from its window alone
   (``fill_windows``): the steps above on the window's particles, sorted over the grid
   columns the window occupies, with a check that no particle outside a window can be
   within the reach of that window's own particles (``missed_pairs``).

The result is jax-md's ``NeighborList`` (dense format, padding index N) with its
``NeighborListFns`` interface: the rest of the engine (rebuild when a particle has moved
half the skin, overflow flags, re-allocation with extra capacity, checkpoints) uses it
unchanged, and rows are sized as jax-md sizes them. A row lists its neighbours in cell
order, not jax-md's: sums agree to round-off, not bit for bit. Overflow of the rows
(NEIGHBOR_LIST_OVERFLOW) or of the candidate slots (CELL_LIST_OVERFLOW) is flagged and
recovered as jax-md's is: the host re-allocates with ``extra_capacity`` more slots
(rows and candidates) and re-runs the chunk.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np

from sphjax._jax_md import partition
from sphjax.neighbors import Domain, NeighborSpec, even_blocks, make_space
from sphjax.safe import small_sum
from sphjax.sharding import (
    AXIS,
    RowLayout,
    SlotRows,
    halo_fits,
    map_rows,
    row_devices,
    row_layout,
    slot_reach,
    split_rows,
)

PEC = partition.PartitionErrorCode

#: cells per cut-off + skin along each axis (s); candidates per particle at h = 3 dx,
#: skin 0.5 dx in 3D (volume estimate): 451 at s = 2, 345 at 3, 297 at 4, for 180 pairs
SUBDIVISION = 3

#: headroom of the candidate slots over the most any particle had at allocation (the
#: count over the trimmed stencil, ~2x the reach sphere's volume, varies less than a row's)
CANDIDATE_MARGIN = 1.1
#: the same for a list with each pair once, whose stretches are also trimmed to the
#: half space ahead, so vary more with a particle's place in its cell: the 31^3
#: Taylor-Green box needed 1.13x its lattice's candidates by step 40 on the grid and
#: split before the last axis's refinement (with these, checked by hand, its lattice had
#: about the most)
CANDIDATE_MARGIN_ONCE = 1.25

#: finer cells along the last axis (cut-off + skin over s times these): a stretch of the
#: sorted order is trimmed to whole cells along that axis, so finer cells there test
#: fewer candidates (at no cost in stencil rows). On the 31^3 Taylor-Green box
#: (``benchmarks/bench_neighbors.py``), each pair once: 340 candidate slots unrefined
#: with the split before, 252 at 4 with the split below; both ends: 432 and 374
LAST_AXIS_REFINEMENT = (1, 2, 4)
#: the most cells a particle the refinement may add up to (one int32 array a cell per
#: sorted order): a filled box has about 2.4 at 4; the bends' bounding boxes, mostly
#: empty, have more than this already and keep the last axis unrefined
MAX_CELLS_PER_PARTICLE = 4

#: headroom of the grid columns a list with wall rows of its own holds over the occupied
#: columns at allocation (``Widths.columns``): a column is the cells along the last
#: axis at one place of the others. A bend's bounding box is mostly empty (the paper's
#: 4.06 M bend occupies 20 % of its 327,362 columns), so its sorts keep their cells'
#: first places for the occupied columns only; more occupied columns than this at a
#: rebuild overflow (CELL_LIST_OVERFLOW) and re-allocate, as too many candidates do,
#: which also widens the rows (the extra capacity is one number), so the headroom is
#: wide: walled scenes keep their fluid inside the columns their walls span
COLUMN_MARGIN = 1.5
#: and at least this many columns more
COLUMN_EXTRA = 64

#: the direction that splits each pair's two ends in a list with each pair once
#: (``ahead``): close to the last axis, so that the half space ahead trims a stretch
#: along it to about half; irrational ratios (1 : phi : 20), so that no lattice vector
#: shorter than 20 spacings is perpendicular to it and a near-lattice row splits about
#: evenly. Every component must be positive: the trimming to the half space ahead
#: bounds a projection from the cells' upper edges.
SPLIT = (1.0, 1.618034, 20.0)
assert min(SPLIT) > 0


def pack_rows(near, j, order, k: int):
    """(B, K) rows of a list: each row's slots of sorted order ``j`` (B, W) where
    ``near``, in their order, as particle ids (``order``, (N,): the sorted order's
    particles; N for an empty slot), beyond K dropped (the build counts them apart). One
    cumulative sum and one flat scatter of sorted slots; the ids are read for the K kept
    ones only (``benchmarks/bench_pack.py`` times it against other ways)."""
    b, n = near.shape[0], order.shape[0]
    place = row_cumsum(near.astype(jnp.int32)) - 1
    keep = near & (place < k)
    flat = jnp.where(keep, jnp.arange(b)[:, None] * k + place, b * k)
    got = jnp.full(b * k, n, jnp.int32).at[flat.reshape(-1)].set(
        j.reshape(-1), mode="drop").reshape(b, k)
    return jnp.where(got < n, order[jnp.minimum(got, n - 1)], n)


def row_cumsum(x):
    """Inclusive cumulative sum along axis 1 of a non-negative integer (B, W) array whose
    row totals are below 2^24, exact. As float32 products with triangular matrices of
    ones over chunks of about sqrt(W) slots and then over the chunks' totals: XLA's
    cumulative sum (a reduce-window) is several times slower on a CPU, and a rebuild of
    the 31^3 box with both of a block's cumulative sums so took 0.82 of the time
    (0.79-0.88, 7 alternations in one process). The products add in an order of XLA's
    choosing; with non-negative terms every partial sum in any order is at most the
    row's total, so below 2^24 float32 holds each exactly (mixed signs could cancel
    large partial sums and round)."""
    b, w = x.shape
    c = max(int(np.ceil(np.sqrt(w))), 1)
    chunks = -(-w // c)
    xp = jnp.pad(x, ((0, 0), (0, chunks * c - w))).reshape(b, chunks, c)
    xp = xp.astype(jnp.float32)
    high = jax.lax.Precision.HIGHEST  # no reduced-precision products (TF32 on a GPU)
    inner = jnp.matmul(xp, jnp.triu(jnp.ones((c, c), jnp.float32)), precision=high)
    before = jnp.matmul(inner[:, :, -1], jnp.triu(jnp.ones((chunks, chunks),
                                                           jnp.float32), 1),
                        precision=high)  # the totals of the chunks before
    out = (inner + before[:, :, None]).reshape(b, chunks * c)[:, :w]
    return out.astype(jnp.int32)


@dataclasses.dataclass(frozen=True)
class Widths:
    """A list's static sizes besides its K columns (``NeighborList.cell_list_capacity``)
    when its wall rows list only the mobile particles (``NeighborSpec.wall_rows``): the
    candidate slots of a mobile row and of a wall row, and the columns a wall row fills
    (its first ``wall_k``; the rest hold the padding N), and the order of its rows over
    the devices. ``int()`` of it is the mobile rows' candidate slots, what the capacity
    is for a list without wall rows."""

    candidates: int
    wall_candidates: int
    wall_k: int
    #: the order of the list's rows over the devices it was allocated on (where rows are
    #: walked by each device in blocks: ``sharding.row_layout``); None: by slot
    layout: RowLayout | None = None
    #: the grid columns the sorts hold cells for (``COLUMN_MARGIN``); None: every column
    columns: int | None = None

    def __int__(self) -> int:
        return self.candidates


#: headroom of a list's halo (``OnceWidths.halo``) over the farthest slot any row read
#: at allocation; doubled at each re-allocation for a halo that overflowed (``halo_for``)
HALO_MARGIN = 1.25
#: the error bit of a halo's overflow, set with CELL_LIST_OVERFLOW (so that
#: ``did_buffer_overflow`` sees it): the host widens the halo
HALO_OVERFLOW = 1 << 4
#: the error bit this build sets with CELL_LIST_OVERFLOW for its own sizes (candidate
#: slots, grid columns), so that a halo's overflow is told apart from theirs: the host
#: widens the rows (``rows_overflowed``)
ROWS_OVERFLOW = 1 << 5


@dataclasses.dataclass(frozen=True)
class OnceWidths:
    """A list with each pair once, allocated on several devices that divide its rows
    (in slot order): its candidate slots and its ``halo``, the slots a device reads from
    each neighbouring device's end of the slots (``sharding.halo_fits``,
    ``strategy.by_local_blocks_once``). No row lists a neighbour farther from its own
    slot than the halo, around the ring of slots (``sharding.slot_reach``): a rebuild,
    or the reordering at a chunk's start (``sphjax.reorder``), that would list one
    farther overflows (CELL_LIST_OVERFLOW with ``HALO_OVERFLOW``), and the host
    re-allocates with the halo doubled. ``int()`` of it is the candidate slots, what
    the capacity is for a list without."""

    candidates: int
    halo: int
    #: the grid columns a device's window sort holds cells for (``COLUMN_MARGIN`` over
    #: the most any window occupied at allocation); None: every column
    columns: int | None = None

    def __int__(self) -> int:
        return self.candidates


def halo_for(reach: int, doublings: int = 0) -> int:
    """The halo of a list whose rows reached ``reach`` slots at allocation, after
    ``doublings`` overflows of its halo: ``HALO_MARGIN`` more, doubled for each."""
    return int(np.ceil(reach * HALO_MARGIN * 2**doublings))


def halo_overflowed(error) -> bool:
    """Whether a list's ``error`` says its halo overflowed (``HALO_OVERFLOW``)."""
    return bool(int(np.asarray(error.code)) & HALO_OVERFLOW)


def rows_overflowed(error) -> bool:
    """Whether a list's ``error`` says its rows, candidate slots or grid columns
    overflowed: ``NEIGHBOR_LIST_OVERFLOW``, ``ROWS_OVERFLOW``, or a
    ``CELL_LIST_OVERFLOW`` that is not the halo's alone (jax-md's build sets it
    without either bit)."""
    code = int(np.asarray(error.code))
    if code & (PEC.NEIGHBOR_LIST_OVERFLOW | ROWS_OVERFLOW):
        return True
    return bool(code & PEC.CELL_LIST_OVERFLOW) and not code & HALO_OVERFLOW


def check_halo(nbrs, when=True):
    """``nbrs`` with its halo's overflow set where ``when`` and a row lists a neighbour
    beyond its halo (``OnceWidths``); unchanged for a list without one."""
    halo = getattr(nbrs.cell_list_capacity, "halo", None)
    if halo is None:
        return nbrs
    far = jax.lax.cond(when, slot_reach, lambda idx: jnp.zeros((), jnp.int32), nbrs.idx) > halo
    return nbrs.set(error=partition.PartitionError(nbrs.error.code).update(
        PEC.CELL_LIST_OVERFLOW | HALO_OVERFLOW, far))


def _own(a):
    """``a`` typed as each device's own inside ``shard_map`` ("varying" over ``AXIS``),
    cast only where it is not already."""
    typed = jax.typeof(a)
    mat = getattr(typed, "manual_axis_type", None)
    varying = getattr(mat, "varying", None) if mat is not None else getattr(typed, "vma", ())
    return a if AXIS in (varying or ()) else jax.lax.pcast(a, (AXIS,), to="varying")


def grid_for(domain: Domain, reach: float, subdivision: int = SUBDIVISION,
             n: int | None = None):
    """(cells per axis, subdivision s) for a box, or None when a periodic axis is shorter
    than 2s + 1 cells, the distinct cells a stencil needs (then jax-md's build is used:
    a periodic axis under 2.5 cut-offs + skins long). Cells have side >= reach / s; for
    ``n`` particles the last axis's are refined (``LAST_AXIS_REFINEMENT``) as far as the
    grid keeps at most ``MAX_CELLS_PER_PARTICLE`` cells a particle."""
    box = np.asarray(domain.box, float)
    grid = np.maximum(np.floor(box * subdivision / reach).astype(np.int64), 1)
    if np.any(np.asarray(domain.periodic, bool) & (grid < 2 * subdivision + 1)):
        return None
    if n is not None:
        for r in LAST_AXIS_REFINEMENT[1:]:
            finer = grid.copy()
            finer[-1] = max(int(np.floor(box[-1] * subdivision * r / reach)), 1)
            if np.prod(finer) > MAX_CELLS_PER_PARTICLE * n:
                break
            grid = finer
    return grid, subdivision


def cell_index(box, grid):
    """``cells_of(position) -> (cells, ids)`` on a grid of ``grid`` (d,) cells across
    ``box`` (d,) m: each particle's cell (N, d) int32, positions outside clipped to the
    edge cells, and its row-major id (N,) int32 (the last axis fastest)."""
    grid = np.asarray(grid, np.int64)
    cell_size = np.asarray(box, float) / grid
    strides = np.cumprod(np.r_[1, grid[::-1][:-1]])[::-1].astype(np.int64)
    g = grid.astype(np.int32)

    def cells_of(position):
        c = jnp.floor(position / jnp.asarray(cell_size, position.dtype)).astype(jnp.int32)
        c = jnp.clip(c, 0, jnp.asarray(g - 1))
        return c, c @ jnp.asarray(strides, jnp.int32)

    return cells_of


def sorted_neighbor_fn(domain: Domain, spec: NeighborSpec) -> partition.NeighborListFns:
    """``NeighborListFns`` (allocate, update) of the sorted-cell build (dense format).
    The grid depends on the particle count (``grid_for``'s refinement), so the build is
    made once per count."""
    reach = spec.cutoff + spec.skin
    if grid_for(domain, reach) is None:
        raise ValueError(f"box {domain.box} is too short along a periodic axis for the "
                         f"sorted-cell build (cut-off + skin {reach:g} m)")

    @functools.cache
    def for_count(n: int) -> partition.NeighborListFns:
        return _sorted_fns(domain, spec, grid_for(domain, reach, n=n), update)

    def allocate(position, extra_capacity: int = 0, halo_doublings: int = 0, **_):
        return for_count(int(np.shape(position)[0])).allocate(position, extra_capacity,
                                                              halo_doublings)

    def update(position, nbrs, **_):
        return for_count(int(np.shape(position)[0])).update(position, nbrs)

    return partition.NeighborListFns(allocate, update)


def _sorted_fns(domain: Domain, spec: NeighborSpec, found, update_fn
                ) -> partition.NeighborListFns:
    """The build on the grid ``found`` (``grid_for``); ``update_fn`` is what the lists it
    makes call to update (the count's dispatch, ``sorted_neighbor_fn``)."""
    dim = domain.dim
    reach = spec.cutoff + spec.skin
    grid, s = found
    box = np.asarray(domain.box, float)
    cell_size = box / grid
    periodic = np.asarray(domain.periodic, bool)
    strides = np.cumprod(np.r_[1, grid[::-1][:-1]])[::-1].astype(np.int64)
    n_cells = int(np.prod(grid))
    if n_cells >= 2**31:
        raise ValueError(f"{n_cells} cells do not fit int32 indices; raise the skin or "
                         "use neighbors.build = \"jax_md\"")
    # the stencil's rows: offsets on every axis but the last, which the stretches cover
    rows_off = np.array(list(itertools.product(range(-s, s + 1), repeat=dim - 1)),
                        np.int32).reshape(-1, dim - 1)
    once = bool(spec.once)
    n_wall = int(spec.wall_rows)
    if once and n_wall:
        raise ValueError("a list with each pair once has no wall rows of its own")
    split = np.array(SPLIT[-dim:]) / np.linalg.norm(SPLIT[-dim:])  # see SPLIT

    # trim the stencil to the half space ahead only where every row axis is periodic: on
    # a closed axis a particle beyond the box is clipped into an edge cell, where the
    # bound on its separation below does not hold (such a particle has escaped anyway)
    trim = once and bool(np.all(periodic[:-1]))
    split_m = split[:-1] * cell_size[:-1]  # the row axes' weights of a cell offset (m)
    if trim:
        # d_k < (o_k + 1) cell_k on the row's axes and |d| < reach along the stretch:
        # a row whose every separation projects below zero holds no neighbour ahead
        rows_off = rows_off[(rows_off + 1) @ split_m + split[-1] * reach > 0]
    displacement, _ = make_space(domain)
    block = int(spec.block_rows)
    last = int(grid[-1])  # cells along the last axis: a column's
    n_cols = n_cells // last
    col_strides = (strides[:-1] // last).astype(np.int64)  # a column's id from its cell
    reach2 = reach**2
    reach2_pad = (reach * (1 + 1e-5)) ** 2  # the trimming errs on the side of keeping
    g = grid.astype(np.int32)
    cells_of = cell_index(box, grid)

    def separation(xi, xj):
        """x_j - x_i per axis (a tuple of d arrays), the nearest periodic image
        (``make_space``'s displacement): the exact negative of the same for (j, i) (a
        negated difference rounds to the negated result), so the distance test and
        ``ahead`` treat both ends of a pair alike."""
        d = displacement(xj, xi)
        return tuple(d[..., k] for k in range(dim))

    def ahead(diff, ri, rj):
        """Whether j is ahead of i, for a list that holds each pair once: the separation
        ``diff`` = x_j - x_i (``separation``) has a positive projection on ``split``, or,
        at zero, j is later in the sorted order. The projection for (j, i) is exactly
        minus that for (i, j) (the rounding of a negated sum is negated), so of any two
        particles exactly one is ahead of the other."""
        u = [float(v) for v in split]
        proj = diff[0] * u[0]
        for k in range(1, dim):
            proj = proj + diff[k] * u[k]
        return (proj > 0) | ((proj == 0) & (rj > ri))

    def stretches(x, c, start, cmap=None):
        """(first, length), each (B, 2R): the stretches of the sorted order a particle at
        ``x`` (B, d) in cell ``c`` must test, two per stencil row (the second is the part
        past the seam of a periodic last axis; (B, R), one a row, where that axis is
        closed); length 0 for rows out of reach or off the grid. ``start`` (cells + 1):
        each cell's first place in the sorted order, and the count of sorted particles
        last. ``cmap`` (columns,): each grid column's place among the columns the sort
        holds, -1 for one it does not (no particle there); None: every column."""
        dtype = x.dtype
        size = jnp.asarray(cell_size, dtype)
        frac = x / size - c  # position inside the own cell, in cells
        off = jnp.asarray(rows_off)  # (R, d - 1)
        f = frac[:, None, :-1]
        gap = jnp.maximum(jnp.maximum(off - f, -off - 1 + f), 0.0) * size[:-1]
        gap2 = small_sum(gap * gap)  # (B, R): squared distance to the row
        half = jnp.sqrt(jnp.maximum(reach2_pad - gap2, 0.0))  # the reach along the row
        slow = c[:, None, :-1] + off
        per = jnp.asarray(periodic[:-1])
        slow = jnp.where(per, slow % jnp.asarray(g[:-1]), slow)
        live = (jnp.all((slow >= 0) & (slow < jnp.asarray(g[:-1])), axis=-1)
                & (gap2 < reach2_pad))
        col = jnp.clip(slow, 0, jnp.asarray(g[:-1] - 1)) @ jnp.asarray(col_strides,
                                                                         jnp.int32)
        if cmap is not None:  # the column's place among those the sort holds
            col = cmap[col]
            live = live & (col >= 0)  # an empty column: no stretch
        base = jnp.maximum(col, 0) * last  # its first cell
        xl = x[:, None, -1]
        lo = jnp.floor((xl - half) / size[-1]).astype(jnp.int32)
        hi = jnp.floor((xl + half) / size[-1]).astype(jnp.int32)
        if trim:
            # ahead needs d . split > 0; on the row's axes d_k is below (o_k + 1 - f_k)
            # cells, so along the stretch d_last > -(that projection) / split_last
            top = small_sum((off + 1 - f) * jnp.asarray(split_m, dtype))  # (B, R) m
            u_last = jnp.asarray(split[-1], dtype)
            # the trimming errs on the side of keeping, by more than the rounding of a
            # position in cells (about eps times the cells along an axis)
            slack = reach * (1e-5 + 8 * float(jnp.finfo(dtype).eps) * float(g.max()))
            back = top / u_last + slack
            lo = jnp.maximum(lo, jnp.floor((xl - back) / size[-1]).astype(jnp.int32))
            live = live & (top + u_last * half + slack > 0)
        if periodic[-1]:
            # the padded reach may span more cells than the axis has: never a cell twice
            hi = jnp.minimum(hi, lo + last - 1)
            a_lo = lo % last
            a_hi = jnp.minimum(a_lo + hi - lo, last - 1)
            b_hi = a_lo + hi - lo - last  # the wrapped part: cells 0 .. b_hi
        else:
            a_lo, a_hi = jnp.maximum(lo, 0), jnp.minimum(hi, last - 1)

        def stretch(first_cell, last_cell, used):
            i0 = base + jnp.clip(first_cell, 0, last - 1)
            i1 = base + jnp.clip(last_cell, 0, last - 1)
            first = start[i0]
            return first, jnp.where(used & live, start[i1 + 1] - first, 0)

        a_first, a_len = stretch(a_lo, a_hi, a_hi >= a_lo)
        if not periodic[-1]:  # no seam along the stretches: one stretch a row
            return a_first, a_len
        b_first, b_len = stretch(jnp.zeros_like(b_hi), b_hi, b_hi >= 0)
        return (jnp.concatenate([a_first, b_first], -1),
                jnp.concatenate([a_len, b_len], -1))

    def block_rows_for(n: int) -> tuple[int, int]:
        """(rows a block, blocks) of a full build of ``n`` rows: ``even_blocks``, the rows
        a block rounded up to a multiple of the devices the rows are split over."""
        rows_a_block, n_blocks = even_blocks(n, block)
        d = row_devices()
        return min(-(-rows_a_block // d) * d, n), n_blocks

    def groups_of(n: int):
        """(first row, rows, walls) of each group of rows: every row, or the mobile rows
        and then the wall rows (``NeighborSpec.wall_rows``), whose candidates are the
        mobile particles only."""
        if not n_wall:
            return ((0, n, False),)
        return ((0, n - n_wall, False), (n - n_wall, n_wall, True))

    def build(position, sizes, mode: str = "full", into=None, layout=None, columns=None):
        """``sizes``: (K, candidate slots) of each group (``groups_of``). mode "size": the
        most candidates of a particle, per group; "count": (None, most pairs of a row,
        most candidates), each per group; "full": (idx (N, K), the same), written block
        by block into ``into`` (the previous list, whose buffer the new one reuses: no
        second N x K array) or a fresh array, its rows in ``layout``
        (``sharding.RowLayout``; None: by slot, each device building its own rows where
        the mesh's devices divide N, ``sharding.SlotRows``); ``columns``: as
        ``sort_by_cell``."""
        return fill(position, sort_by_cell(position, columns), sizes, mode, into,
                    layout=layout)

    def occupancy(cid):
        """(the grid column of each cell id ``cid``, (columns,) 1 where one is, else 0)."""
        col = cid // last
        return col, jnp.zeros(n_cols, jnp.int32).at[col].set(1)

    def occupied_columns(position):
        """The grid columns holding a particle (a scalar)."""
        return jnp.sum(occupancy(cells_of(position)[1])[1])

    def sort_by_cell(position, columns=None):
        """(rank, runs of every particle[, runs of the mobile ones][, (cmap, used)]) of
        a rebuild: a particle's place in the sorted order, and for each sorted order its
        (order, start, sorted positions): ``start`` (cells + 1) each cell's first place,
        the particles sorted into cells last (one array the size of the grid; a cell's
        count is the next cell's start less its own). ``columns`` (static): the sorts
        hold the cells of that many grid columns, those a particle is in, in grid order
        (``cmap``: each column's place among them, -1 for an empty one; ``used``: how
        many are occupied, more than ``columns`` an overflow); None: every column."""
        n = position.shape[0]
        c, cid = cells_of(position)
        n_keys = n_cells if columns is None else int(columns) * last
        cmap = used = None
        key = cid
        if columns is not None:  # the occupied columns' cells only, in the grid's order
            col, occupied = occupancy(cid)
            place = jnp.cumsum(occupied).astype(jnp.int32)
            used = place[-1]
            cmap = jnp.where(occupied > 0, place - 1, -1)
            # past ``columns`` (an overflow, flagged) the last column's cells take them
            key = jnp.minimum(cmap[col], int(columns) - 1) * last + c[:, -1]

        def runs(key):  # a key of n_keys leaves the particle out of every cell
            order = jnp.argsort(key).astype(jnp.int32)
            count = jnp.zeros(n_keys + 1, jnp.int32).at[key].add(1)[:n_keys]
            start = jnp.concatenate([jnp.zeros(1, jnp.int32),
                                     jnp.cumsum(count).astype(jnp.int32)])
            return order, start, position[order]

        every = runs(key)
        rank = jnp.zeros(n, jnp.int32).at[every[0]].set(jnp.arange(n, dtype=jnp.int32))
        out = (rank, every)
        if n_wall:
            mobile = jnp.arange(n) < n - n_wall
            out += (runs(jnp.where(mobile, key, n_keys)),)
        if columns is not None:
            out += ((cmap, used),)
        return out

    def block_fn(n: int, mode: str):
        """The build of one block of rows (``mode`` as ``build``'s) among ``n``
        particles: those of the scene, or of a device's window (``fill_windows``)."""

        def one_block(rows, real, position, sorted_cells, k, width, walls):
            """Rows ``rows`` (slots, (B,)) of the list; ``real`` False for padding. The
            arrays it reads whole are arguments, as ``map_rows`` passes them. ``walls``:
            wall rows, whose candidates are the mobile particles (never the row's own)."""
            # flat indices of a block (its candidate slots, stretches and packed rows)
            # are int32, in every mode
            if rows.shape[0] * max(k, width, 2 * len(rows_off)) >= 2**31:
                raise ValueError(f"neighbors.block_rows: {rows.shape[0]} rows of "
                                 f"{max(k, width, 2 * len(rows_off))} slots exceed int32 "
                                 "indices; lower it")
            rank, every = sorted_cells[:2]
            order, start, pos_s = sorted_cells[2] if walls else every
            at = 3 if n_wall else 2  # (cmap, used) after the runs, where there
            cmap = sorted_cells[at][0] if len(sorted_cells) > at else None
            t = jnp.arange(width, dtype=jnp.int32)
            x = position[rows]
            # its cell again (the sort's arithmetic on the same positions: the same
            # cell), not a whole-scene array kept through the build
            first, length = stretches(x, cells_of(x)[0], start, cmap)  # (B, 2R) or (B, R)
            total = jnp.sum(length, axis=-1)
            most_candidates = jnp.max(jnp.where(real, total, 0))
            if mode == "size":
                return (most_candidates,)
            # lay the stretches end to end: slot t of stretch q holds sorted slot
            # first_q + t - offset_q, q the last stretch starting at or before t (the
            # count of stretch starts up to t, less one: empty stretches start where the
            # next one does, so the last of a tie is the one that holds t)
            offset = jnp.cumsum(length, axis=-1) - length
            b_ix = jnp.arange(rows.shape[0])[:, None]
            starts = jnp.zeros((rows.shape[0], width), jnp.int32).at[b_ix, offset].add(
                1, mode="drop")
            q_t = jnp.maximum(row_cumsum(starts) - 1, 0)
            # a gather from the flat (B x stretches) table: on a CPU, faster than
            # take_along_axis's two-index gather
            n_q = first.shape[1]
            j = t + (first - offset).reshape(-1)[b_ix * n_q + q_t]
            ok = t < total[:, None]
            j = jnp.clip(j, 0, n - 1)  # slots of the sorted order
            xj = pos_s[j]
            diff = separation(x[:, None, :], xj)
            d2 = diff[0] * diff[0]
            for kk in range(1, dim):
                d2 = d2 + diff[kk] * diff[kk]
            near = ok & (d2 < reach2) & real[:, None]
            if not walls:
                own = rank[rows][:, None]
                near = near & (j != own)
                if once:
                    near = near & ahead(diff, own, j)
            most = jnp.max(jnp.sum(near, axis=1, dtype=jnp.int32))
            if mode == "count":
                return most, most_candidates
            return pack_rows(near, j, order, k), most, most_candidates

        return one_block

    def fill(position, sorted_cells, sizes, mode="full", into=None, n_iter=None,
             layout=None):
        """The blocks of ``build``, group by group; ``n_iter`` (traced) set, a full build
        does all of a group's blocks where it is true and none where false (leaving
        ``into`` as it is)."""
        n = position.shape[0]
        one_block = block_fn(n, mode)
        groups = groups_of(n)
        d = row_devices()
        if layout is None and mode == "full" and d > 1 and n % d == 0:
            # rows in slot order, split evenly: each device builds the rows it holds too
            # (writing blocks into a split list from outside would gather it whole)
            layout = SlotRows(n, d)
        if layout is not None:  # each device builds the rows it holds
            if d != layout.d:
                raise ValueError(f"a neighbour list laid out for {layout.d} devices "
                                 "(sharding.RowLayout) is rebuilt off a mesh of as many; "
                                 "allocate it afresh")
            idx = split_rows(jnp.full((n, max(k for k, _ in sizes)), n, jnp.int32)) \
                if into is None else into
            return fill_by_device(one_block, groups, layout, idx, position, sorted_cells,
                                  sizes, n_iter)
        if mode != "full":  # sizing passes: blocks padded past the group's rows
            found = []
            for (lo, count, walls), (k, width) in zip(groups, sizes, strict=True):
                n_blocks = -(-count // block)
                rel = jnp.arange(n_blocks * block, dtype=jnp.int32).reshape(n_blocks, block)
                got = jax.lax.map(lambda r, k=k, width=width, walls=walls, lo=lo,
                                  count=count: one_block(
                                      lo + jnp.minimum(r, count - 1), r < count, position,
                                      sorted_cells, k, width, walls), rel)
                found.append(jax.tree.map(jnp.max, got))
            if mode == "size":
                return tuple(f[0] for f in found)
            return None, tuple(f[0] for f in found), tuple(f[1] for f in found)

        # a fresh list (an allocation) is split by rows on a mesh, as a running one is
        idx = split_rows(jnp.full((n, max(k for k, _ in sizes)), n, jnp.int32)) \
            if into is None else into
        mosts, longests = [], []
        for (lo, count, walls), (k, width) in zip(groups, sizes, strict=True):
            rows_a_block, n_blocks = block_rows_for(count)
            real = jnp.ones(rows_a_block, bool)

            def body(i, carry, lo=lo, count=count, rows_a_block=rows_a_block, real=real,
                     k=k, width=width, walls=walls):
                idx, most, longest = carry
                first = lo + jnp.minimum(i * rows_a_block, count - rows_a_block)
                rows = first.astype(jnp.int32) + jnp.arange(rows_a_block, dtype=jnp.int32)
                # on several devices (``sphjax.sharding``) each builds its share of the rows
                out, m, lng = map_rows(
                    lambda r, re, p, sc: one_block(r, re, p, sc, k, width, walls),
                    (rows, real), (position, sorted_cells), maxima=2)
                idx = jax.lax.dynamic_update_slice(idx, out, (rows[0], jnp.int32(0)))
                return idx, jnp.maximum(most, m), jnp.maximum(longest,
                                                              lng.astype(jnp.int32))

            zero = jnp.zeros((), jnp.int32)
            steps = n_blocks if n_iter is None else jnp.where(n_iter, n_blocks, 0)
            idx, most, longest = jax.lax.fori_loop(0, steps, body, (idx, zero, zero))
            mosts.append(most)
            longests.append(longest)
        return idx, tuple(mosts), tuple(longests)

    def fill_by_device(one_block, groups, layout, idx, position, sorted_cells, sizes,
                       n_iter):
        """A full build of a list whose rows are in ``layout`` (``sharding.RowLayout``, or
        ``sharding.SlotRows``: the slot order): each device builds its own rows of each
        group, in blocks of ``block_rows`` / D rows, and writes them into the rows of the
        list it holds (``jax.shard_map``), so no block moves between devices. A device
        holding fewer of a group's rows than the most skips its blocks beyond them, and
        a block's rows outside the group (a share smaller than a block) are padding, not
        written."""
        from jax.sharding import PartitionSpec

        per_device = max(-(-block // layout.d), 1)
        run = jnp.asarray(True) if n_iter is None else jnp.asarray(n_iter)
        local_n = idx.shape[0] // layout.d

        def local(idx_l, position, sorted_cells, run):
            # the shared arrays made per device here, outside the blocks' conds (as in
            # ``strategy.by_local_rows``)
            position, sorted_cells = jax.tree.map(
                lambda a: jax.lax.pcast(a, (AXIS,), to="varying"), (position, sorted_cells))
            k = jax.lax.axis_index(AXIS)
            mosts, longests = [], []
            for (lo, count, walls), (kk, width) in zip(groups, sizes, strict=True):
                begin, end, base = layout.rows_of(lo, count)  # the group's rows, a device
                rows_t = end - begin
                # blocks of equal size, the last shifted back to end at the share's last
                # row; a share smaller than a block is one block, padded with rows of
                # the other group or of before, which are not written
                b = even_blocks(int(rows_t.max()), per_device)[0]
                n_blocks = -(-int(rows_t.max()) // b)
                held = jnp.asarray(rows_t, jnp.int32)[k]
                at = jnp.asarray(begin, jnp.int32)[k]  # its first local row
                slot0 = jnp.asarray(base, jnp.int32)[k]  # local row o is slot slot0 + o

                def body(i, carry, walls=walls, kk=kk, width=width, b=b, held=held, at=at,
                         slot0=slot0):
                    idx_l, most, longest = carry
                    start = jnp.clip(at + jnp.minimum(i * b, held - b), 0,
                                     local_n - b).astype(jnp.int32)
                    o = start + jnp.arange(b, dtype=jnp.int32)
                    fresh = i * b < held  # a block with rows of the group not yet built
                    own = (o >= at) & (o < at + held)
                    rows = jnp.clip(slot0 + o, 0, position.shape[0] - 1)

                    def build(_):
                        return one_block(rows, own, position, sorted_cells, kk, width,
                                         walls)

                    def skip(_):
                        return jax.tree.map(
                            lambda a: jax.lax.pcast(jnp.zeros(a.shape, a.dtype), (AXIS,),
                                                    to="varying"),
                            jax.eval_shape(build, None))

                    out, m, lng = jax.lax.cond(fresh, build, skip, None)
                    old = jax.lax.dynamic_slice(idx_l, (start, jnp.int32(0)), (b, kk))
                    put = jnp.where((own & fresh)[:, None], out, old)
                    idx_l = jax.lax.dynamic_update_slice(idx_l, put, (start, jnp.int32(0)))
                    return idx_l, jnp.maximum(most, m), jnp.maximum(longest,
                                                                    lng.astype(jnp.int32))

                zero = jax.lax.pcast(jnp.zeros((), jnp.int32), (AXIS,), to="varying")
                steps = jnp.where(run, n_blocks, 0)
                idx_l, most, longest = jax.lax.fori_loop(0, steps, body, (idx_l, zero, zero))
                mosts.append(jax.lax.pmax(most, AXIS))
                longests.append(jax.lax.pmax(longest, AXIS))
            return idx_l, tuple(mosts), tuple(longests)

        split, whole = PartitionSpec(AXIS), PartitionSpec()
        return jax.shard_map(
            local, in_specs=(split, whole, jax.tree.map(lambda _: whole, sorted_cells), whole),
            out_specs=(split, whole, whole))(idx, position, sorted_cells, run)

    def window_slots(k, local: int, d: int, halo: int):
        """The slots of device ``k``'s window: the last ``halo`` of device k - 1, its own
        ``local``, the first ``halo`` of device k + 1, around the ring of slots."""
        n = local * d
        return (k * local - halo + jnp.arange(local + 2 * halo, dtype=jnp.int32)) % n

    def missed_pairs(pos_l, k, local: int, d: int, halo: int):
        """Whether a particle of device ``k`` (``pos_l``, its own) may lie within the
        reach of another device's particles without being in that device's window, so
        that a window build (``fill_windows``) would miss the pair: each device's
        particles are bounded, per axis, by an interval about one of them (an arc
        along a periodic axis), and a particle farther than the reach from a device's
        bounds, in the nearest image, is farther from each of its particles. A (),
        true on the devices that found one."""
        dtype = pos_l.dtype
        ref = pos_l[local // 2]
        rel = displacement(pos_l, ref)
        bounds = jnp.stack([ref, jnp.min(rel, 0), jnp.max(rel, 0)])  # (3, dim)
        every = jax.lax.all_gather(bounds, AXIS)  # (d, 3, dim): tiny
        per = jnp.asarray(periodic)
        side = jnp.asarray(box, dtype)
        # errs on the side of flagging, by more than the rounding of the offsets from
        # each device's reference particle (as the stencil's trimming does)
        pad = reach * (1 + 1e-5 + 8 * float(jnp.finfo(dtype).eps) * float(g.max()))
        n = local * d
        s = k * local + jnp.arange(local, dtype=jnp.int32)  # own slots

        def against(m, found):  # own particles against device m's bounds, (local, dim)
            p = displacement(pos_l, every[m, 0])
            lo, hi = every[m, 1], every[m, 2]
            linear = jnp.maximum(jnp.maximum(lo - p, p - hi), 0.0)
            around = jnp.maximum(side - (hi - lo) - linear, 0.0)  # the other way round
            gap = jnp.where(per, jnp.minimum(linear, around), linear)
            near = small_sum(gap * gap) <= pad * pad
            before = (m * local - s) % n  # slots up to m's first
            after = (s - ((m + 1) * local - 1)) % n  # from m's last
            held = (m == k) | (before <= halo) | (after <= halo)
            return found | jnp.any(near & ~held)

        return jax.lax.fori_loop(0, d, against, _own(jnp.zeros((), bool)))

    def fill_windows(position, nbrs, sizes, stale):
        """The rebuild of a list with a halo (``OnceWidths``) on several devices: each
        device gathers its window (its own slots and ``halo`` of each neighbour's,
        collective permutes), sorts the window's particles alone by cell and builds its
        own rows from them, so that no device sorts or reads every particle. Where a
        particle of another device outside a window may be within the reach of the
        window's own particles (``missed_pairs``), the halo overflows: the host re-runs
        the chunk with it doubled. Returns (idx, most, longest, used, missed)."""
        from jax.sharding import PartitionSpec

        cap = nbrs.cell_list_capacity
        halo, columns = int(cap.halo), cap.columns
        position = jax.lax.stop_gradient(position)  # indices only come of it
        n = position.shape[0]
        d = row_devices()
        local = n // d
        win = local + 2 * halo
        (k_cols, width), = sizes
        one_block = block_fn(win, "full")
        sort = functools.partial(sort_by_cell, columns=columns)
        b = even_blocks(local, max(-(-block // d), 1))[0]
        n_blocks = -(-local // b)

        def per_device(pos_l, idx_l, stale):
            k = jax.lax.axis_index(AXIS)
            to_next = [(i, (i + 1) % d) for i in range(d)]
            to_prev = [(i, (i - 1) % d) for i in range(d)]
            slots = window_slots(k, local, d, halo)

            def gathered(pos_l):  # the window and its sort (where stale only)
                window = jnp.concatenate([
                    jax.lax.ppermute(pos_l[local - halo:], AXIS, to_next),  # k - 1's last
                    pos_l,
                    jax.lax.ppermute(pos_l[:halo], AXIS, to_prev)])  # k + 1's first
                # the sort's order and ranks may come out typed as every device's alike
                # (JAX 0.10.2's sort), though each device sorts its own window
                return jax.tree.map(_own, (window, sort(window)))

            skipped = jax.eval_shape(gathered, pos_l)
            window, sorted_cells = jax.lax.cond(
                stale, gathered, lambda _: jax.tree.map(
                    lambda a: _own(jnp.zeros(a.shape, a.dtype)), skipped), pos_l)

            def body(i, carry):
                idx_l, most, longest = carry
                start = jnp.minimum(i * b, local - b).astype(jnp.int32)
                rows = halo + start + jnp.arange(b, dtype=jnp.int32)  # in the window
                out, m, lng = one_block(rows, jnp.ones(b, bool), window, sorted_cells,
                                        k_cols, width, False)
                out = jnp.where(out < win, slots[jnp.minimum(out, win - 1)], n)
                idx_l = jax.lax.dynamic_update_slice(idx_l, out, (start, jnp.int32(0)))
                return idx_l, jnp.maximum(most, m), jnp.maximum(longest,
                                                                lng.astype(jnp.int32))

            zero = _own(jnp.zeros((), jnp.int32))
            idx_l, most, longest = jax.lax.fori_loop(
                0, jnp.where(stale, n_blocks, 0), body, (idx_l, zero, zero))
            used = sorted_cells[-1][1] if columns is not None else zero
            missed = jax.lax.cond(stale, lambda x: missed_pairs(x, k, local, d, halo),
                                  lambda _: _own(jnp.zeros((), bool)), pos_l)
            return (idx_l, jax.lax.pmax(most, AXIS), jax.lax.pmax(longest, AXIS),
                    jax.lax.pmax(used, AXIS), jax.lax.pmax(missed.astype(jnp.int32), AXIS))

        split, whole = PartitionSpec(AXIS), PartitionSpec()
        return jax.shard_map(per_device, in_specs=(split, split, whole),
                             out_specs=(split, whole, whole, whole, whole))(
            position, nbrs.idx, jnp.asarray(stale))

    # one compile per capacity and layout
    build_jit = jax.jit(build, static_argnames=("sizes", "mode", "layout", "columns"))
    occupied_jit = jax.jit(occupied_columns)

    @jax.jit
    def cell_order_jit(position):
        """The slots in the cell order a reordered chunk holds them (a list with each
        pair once has no wall rows: every slot is sorted)."""
        from sphjax import reorder

        return reorder.cell_permutation(reorder.key_for(domain, spec), position,
                                        position.shape[0])

    @jax.jit
    def reach_jit(idx, order=None):
        """``slot_reach`` of a freshly built list in the order the chunks will hold it:
        ``order`` (``cell_order_jit``) where the state is reordered in a chunk."""
        if order is None:
            return slot_reach(idx)
        from sphjax import reorder

        return slot_reach(idx, reorder.inverse(order))

    def sizes_of(nbrs):
        """(K, candidate slots) of each group of a list's rows."""
        cap = nbrs.cell_list_capacity
        if not n_wall:
            return ((nbrs.max_occupancy, int(cap)),)
        return ((nbrs.max_occupancy, cap.candidates), (cap.wall_k, cap.wall_candidates))

    def flags(error_code, most, longest, sizes, used=None, columns=None):
        err = partition.PartitionError(error_code)
        for m, lng, (k, width) in zip(most, longest, sizes, strict=True):
            err = err.update(PEC.NEIGHBOR_LIST_OVERFLOW, m > k)
            err = err.update(PEC.CELL_LIST_OVERFLOW | ROWS_OVERFLOW, lng > width)
        if columns is not None:  # more occupied grid columns than the sorts hold
            err = err.update(PEC.CELL_LIST_OVERFLOW | ROWS_OVERFLOW, used > columns)
        return err

    def allocate(position, extra_capacity: int = 0, halo_doublings: int = 0, **_):
        position = jnp.asarray(position)
        groups = groups_of(position.shape[0])
        ones = tuple((1, 1) for _ in groups)
        columns = None
        if n_wall:  # a bend's box is mostly empty: the sorts hold the occupied columns
            columns = (int(int(occupied_jit(position)) * COLUMN_MARGIN) + COLUMN_EXTRA
                       + extra_capacity)
            columns = None if columns >= n_cols else columns
        most_candidates = build_jit(position, ones, "size", columns=columns)
        margin = CANDIDATE_MARGIN_ONCE if once else CANDIDATE_MARGIN
        widths = [max(int(int(mc) * margin + extra_capacity), 1) for mc in most_candidates]
        _, most, _ = build_jit(position, tuple((1, w) for w in widths), "count",
                               columns=columns)
        # sized as jax-md sizes its rows, so the two builds give the same shapes
        ks = [max(int(int(m) * spec.capacity_multiplier + extra_capacity), 1) for m in most]
        k_all = max(ks)  # the list's columns; wall rows fill their first ks[1]
        sizes = ((k_all, widths[0]),) + tuple(zip(ks[1:], widths[1:], strict=True))
        # on several devices (a mesh), each builds and holds its share of each group
        layout = row_layout(spec, position.shape[0]) if n_wall else None
        idx, most, longest = build_jit(position, sizes, layout=layout, columns=columns)
        cap = widths[0] if not n_wall else Widths(widths[0], widths[1], ks[1], layout,
                                                  columns)
        d = row_devices()
        if once and d > 1 and position.shape[0] % d == 0:  # each device a window of slots
            order = cell_order_jit(position) if spec.reorder else None
            halo = halo_for(int(reach_jit(idx, order)), halo_doublings)
            if halo_fits(position.shape[0], d, halo):
                cap = OnceWidths(widths[0], halo, window_columns(
                    position[order], d, halo, extra_capacity) if spec.reorder else None)
        return partition.NeighborList(
            idx=idx, reference_position=position,
            error=flags(jnp.zeros((), jnp.uint8), most, longest, sizes),
            cell_list_capacity=cap, max_occupancy=k_all,
            format=partition.Dense, cell_size=float(np.min(cell_size)), cell_list_fn=None,
            update_fn=update_fn)

    def window_columns(position, d: int, halo: int, extra_capacity: int):
        """The grid columns a device's window sort holds (``OnceWidths.columns``): the
        most any device's window occupies (``window_slots``), with ``COLUMN_MARGIN``
        and ``COLUMN_EXTRA`` of headroom and the re-allocations' extra capacity; None
        where that is every column. ``position`` in the order the chunks will hold the
        particles (their cell order: ``fill_windows`` runs in it only); read on the
        host, once an allocation."""
        col = np.asarray(jax.device_get(cells_of(position)[1])) // last
        n = col.shape[0]
        local = n // d
        most = max(np.unique(col[np.asarray(window_slots(k, local, d, halo))]).size
                   for k in range(d))
        columns = int(most * COLUMN_MARGIN) + COLUMN_EXTRA + extra_capacity
        return None if columns >= n_cols else columns

    def update(position, nbrs, **_):
        """Rebuild when a particle has moved more than half the skin. The rows are
        rewritten in place, by loops that run no block when nothing is stale (a
        ``cond`` around the whole build would hold a second N x K list); only the sorts,
        O(N), sit in a ``cond``."""
        moved = displacement(position, nbrs.reference_position)
        stale = jnp.max(jnp.sum(moved**2, axis=-1)) > (0.5 * spec.skin) ** 2
        sizes = sizes_of(nbrs)
        cap = nbrs.cell_list_capacity
        columns = getattr(cap, "columns", None)
        reference = jnp.where(stale, position, nbrs.reference_position)
        d = row_devices()
        if spec.reorder and halo_fits(position.shape[0], d, getattr(cap, "halo", None)):
            # in cell order, where a device's slots are a slab of cells: each device
            # builds its rows from its window (in generation order a flow spreads a
            # device's particles, and the bounds ``fill_windows`` checks grow with them)
            idx, most, longest, used, missed = fill_windows(position, nbrs, sizes, stale)
            err = flags(nbrs.error.code, (most,), (longest,), sizes, used, columns)
            err = err.update(PEC.CELL_LIST_OVERFLOW | HALO_OVERFLOW, missed > 0)
            return nbrs.set(idx=idx, reference_position=reference, error=partition.
                            PartitionError(jnp.where(stale, err.code, nbrs.error.code)))
        if isinstance(cap, OnceWidths):  # its columns are a window's: the sort holds all
            columns = None
        sort = functools.partial(sort_by_cell, columns=columns)
        skipped = jax.eval_shape(sort, position)
        sorted_cells = jax.lax.cond(
            stale, sort,
            lambda _: jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype), skipped), position)
        idx, most, longest = fill(position, sorted_cells, sizes, "full", nbrs.idx, stale,
                                  getattr(nbrs.cell_list_capacity, "layout", None))
        used = sorted_cells[-1][1] if columns is not None else None
        error = jnp.where(stale, flags(nbrs.error.code, most, longest, sizes, used,
                                       columns).code, nbrs.error.code)
        return check_halo(nbrs.set(idx=idx, reference_position=reference,
                                   error=partition.PartitionError(error)), stale)

    return partition.NeighborListFns(allocate, update)
