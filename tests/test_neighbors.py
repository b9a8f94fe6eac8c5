"""Neighbour-list sums equal brute-force all-pairs sums (2D/3D, periodic or not)."""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax_md import partition

from sphjax import Kind, Particles, neighbors
from sphjax.neighbors import Domain, NeighborSpec
from sphjax.physics.rates import make_rates
from sphjax.spec import Spec, TimeSpec
from sphjax.state import Params

PEC = partition.PartitionErrorCode


def random_scene(dim, periodic, fmt, n_side=None):
    """``fmt``: 'dense', 'sparse' or 'blocked' (dense, built by ``sphjax.cells``)."""
    n_side = n_side or (12 if dim == 2 else 8)
    dx = 0.1
    side = n_side * dx
    margin = 0.0 if periodic else 0.6
    box = (side + 2 * margin,) * dim
    rng = np.random.default_rng(0)
    from sphjax.geometry import lattice

    pos = lattice((n_side,) * dim, dx) + margin + rng.uniform(-0.3, 0.3, (n_side**dim, dim)) * dx
    if periodic:
        pos = np.mod(pos, side)
    n = len(pos)
    domain = Domain(box, (periodic,) * dim, (0.0,) * dim, box)
    h = 2.5 * dx
    spec = Spec(dim=dim, dx=dx, h=h, effects=frozenset({"viscosity", "shifting", "body_force"} |
                ({"periodic"} if periodic else set())), domain=domain,
                neighbors=NeighborSpec(cutoff=h, skin=0.05,
                                       format="sparse" if fmt == "sparse" else "dense",
                                       blocked=fmt == "blocked",
                                       block_rows=100),
                time=TimeSpec(), dtype="float64")
    particles = Particles(
        position=jnp.asarray(pos),
        velocity=jnp.asarray(rng.normal(size=(n, dim))),
        density=jnp.asarray(1000 * (1 + 0.01 * rng.normal(size=n))),
        mass=jnp.full(n, 1000 * dx**dim),
        kind=jnp.full(n, Kind.FLUID, jnp.int32),
    )
    params = Params.create(dim=dim, dtype=jnp.float64, rho0=1000.0, c0=20.0, nu=1e-2,
                           body_force=[0.0] * (dim - 1) + [-9.81])
    return spec, params, particles


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("periodic", [True, False])
@pytest.mark.parametrize("fmt", ["dense", "sparse", "blocked"])
def test_neighbor_sums_equal_brute_force(dim, periodic, fmt):
    # the blocked builder needs 3 cells along a periodic axis: 10 spacings in 3D
    n_side = 10 if (fmt == "blocked" and dim == 3) else None
    spec, params, particles = random_scene(dim, periodic, fmt, n_side)
    nbr_fn = neighbors.neighbor_fn(spec.domain, spec.neighbors)
    nbrs = nbr_fn.allocate(particles.position)
    rates = make_rates(spec)
    fast = rates(params, particles, nbrs.idx)
    dense_spec = Spec(**{**spec.__dict__, "neighbors": NeighborSpec(spec.h, 0.05, format="dense")})
    brute = make_rates(dense_spec)(params, particles, neighbors.all_pairs_idx(particles.n))
    # float64 round-off only (summation order differs): 1e-10 relative to the scale
    for a, b in [(fast.density_rate, brute.density_rate), (fast.acceleration, brute.acceleration),
                 (fast.shift_velocity, brute.shift_velocity)]:
        scale = float(jnp.max(jnp.abs(b)))
        assert scale > 0
        np.testing.assert_allclose(a, b, atol=1e-10 * scale)
    # the list really is a subset: a too-small cutoff would drop pairs and fail above
    assert int(jnp.sum(nbrs.idx < particles.n)) < particles.n * (particles.n - 1)


def test_gradient_through_padded_neighbour_slots_is_finite():
    # padded slots have r = 0 (b = a); the double-where must keep their gradient finite
    spec, params, particles = random_scene(2, True, "dense")
    nbrs = neighbors.neighbor_fn(spec.domain, spec.neighbors).allocate(particles.position)
    rates = make_rates(spec)
    g = jax.grad(lambda x: jnp.sum(rates(params, particles._replace(position=x), nbrs.idx)
                                   .acceleration ** 2))(particles.position)
    assert bool(jnp.all(jnp.isfinite(g)))


def neighbour_sets(idx, n):
    idx = np.asarray(idx)
    return [frozenset(row[row < n].tolist()) for row in idx]


def _same_pairs_as_jax_md(domain, nspec, pos, moved):
    """The sorted-cell build lists the same neighbours in every row as jax-md's, with the
    same row capacity, at allocation and after a rebuild inside ``update``."""
    import dataclasses

    n = pos.shape[0]
    ref = neighbors.neighbor_fn(domain, dataclasses.replace(nspec, build="jax_md"))
    new = neighbors.neighbor_fn(domain, dataclasses.replace(nspec, build="cells"))
    assert ref is not new and "cell_list" in new.allocate.__module__
    a, b = ref.allocate(pos), new.allocate(pos)
    assert b.idx.shape == a.idx.shape and not bool(b.did_buffer_overflow)
    assert neighbour_sets(b.idx, n) == neighbour_sets(a.idx, n)
    a2, b2 = jax.jit(ref.update)(moved, a), jax.jit(new.update)(moved, b)
    assert not bool(b2.did_buffer_overflow)
    assert np.array_equal(np.asarray(b2.reference_position), np.asarray(moved))  # rebuilt
    assert neighbour_sets(b2.idx, n) == neighbour_sets(a2.idx, n)
    return new, b


def test_sorted_cell_build_lists_the_same_pairs_as_jax_md_on_the_bend():
    """A bend (walls, inflow, outflow, a parked reservoir; non-periodic 3D) with blocks
    of rows not dividing N."""
    import dataclasses

    from helpers import load

    sc = load("bend_re500_cpu", "geometry.resolution=4")
    pos = sc.particles.position
    rng = np.random.default_rng(3)
    skin = sc.spec.neighbors.skin
    moved = pos + jnp.asarray(rng.uniform(-0.4, 0.4, pos.shape) * skin, pos.dtype)
    nspec = dataclasses.replace(sc.spec.neighbors, block_rows=333, wall_rows=0)
    new, b = _same_pairs_as_jax_md(sc.spec.domain, nspec, pos, moved)
    # below half the skin nothing is rebuilt
    still = jax.jit(new.update)(pos + 0.1 * skin, b)
    assert np.array_equal(np.asarray(still.reference_position), np.asarray(pos))


def test_wall_rows_list_the_mobile_neighbours_of_jax_mds_rows_in_their_own_columns():
    """``NeighborSpec.wall_rows`` (the bend's default): a mobile row lists what jax-md's
    does, a wall row what jax-md's does less the walls, within its first ``wall_k``
    columns (the rest padding), at allocation and after a rebuild; a wall row or its
    candidates beyond their own sizes are flagged as overflow, each alone. The sorts hold
    the occupied grid columns with headroom (``cell_list.COLUMN_MARGIN``): a particle
    moved into an empty column is listed as jax-md lists it, with no headroom the
    rebuild overflows, and the lists equal those of sorts over every column bit for
    bit."""
    import dataclasses

    from helpers import load

    from sphjax import cell_list

    sc = load("bend_re500_cpu", "geometry.resolution=4")
    n, n_wall = sc.particles.n, sc.spec.wall_rows
    m = n - n_wall
    assert sc.spec.neighbors.wall_rows == n_wall > 0
    pos = sc.particles.position
    rng = np.random.default_rng(4)
    skin = sc.spec.neighbors.skin
    mobile = jnp.asarray(np.arange(n) < m)[:, None]
    moved = pos + mobile * jnp.asarray(rng.uniform(-0.4, 0.4, pos.shape) * skin, pos.dtype)
    nspec = dataclasses.replace(sc.spec.neighbors, block_rows=333)
    ref = neighbors.neighbor_fn(sc.spec.domain, dataclasses.replace(nspec, build="jax_md"))
    new = neighbors.neighbor_fn(sc.spec.domain, nspec)
    for a, b in ((ref.allocate(pos), new.allocate(pos)),):
        for x in (pos, moved):
            if x is moved:
                a, b = jax.jit(ref.update)(x, a), jax.jit(new.update)(x, b)
            assert not bool(b.did_buffer_overflow)
            cap = b.cell_list_capacity
            k_w = neighbors.wall_columns(b)
            assert isinstance(cap, cell_list.Widths) and k_w == cap.wall_k
            assert k_w < b.idx.shape[1] / 2 and cap.wall_candidates < cap.candidates / 2
            want, got = neighbour_sets(a.idx, n), neighbour_sets(b.idx, n)
            assert got[:m] == want[:m]
            assert got[m:] == [frozenset(j for j in row if j < m) for row in want[m:]]
            assert np.all(np.asarray(b.idx)[m:, k_w:] == n)
            assert max(len(r) for r in got[m:]) > 0.6 * k_w  # the columns are sized to fit
    # the build marks its own candidate overflows (cell_list.ROWS_OVERFLOW), apart from a
    # halo's, so that the host widens the rows
    rows_over = PEC.CELL_LIST_OVERFLOW | cell_list.ROWS_OVERFLOW
    for small, flag in ((dataclasses.replace(cap, wall_k=8), PEC.NEIGHBOR_LIST_OVERFLOW),
                        (dataclasses.replace(cap, wall_candidates=8), rows_over)):
        over = jax.jit(new.update)(pos, b.set(cell_list_capacity=small))
        assert int(over.error.code) == int(flag), flag

    # the sorts hold the occupied grid columns only (the bend's box is mostly empty): a
    # particle moved into a column no particle was in takes one of the headroom's
    # columns; with none to spare the rebuild overflows
    grid, _ = cell_list.grid_for(sc.spec.domain, nspec.cutoff + nspec.skin, n=n)
    size = np.asarray(sc.spec.domain.box) / grid
    cols = np.floor(np.asarray(pos)[:, :-1] / size[:-1]).astype(int)
    held = {tuple(c) for c in cols}
    assert cap.columns is not None and cap.columns < 0.5 * np.prod(grid[:-1])
    assert len(held) < cap.columns
    empty = next((i, j) for i in range(grid[0]) for j in range(grid[1])
                 if (i, j) not in held)
    away = np.asarray(pos).copy()
    away[0, :-1] = (np.asarray(empty) + 0.5) * size[:-1]  # a fluid particle (slot 0)
    away = jnp.asarray(away, pos.dtype)
    assert sc.particles.kind[0] == Kind.FLUID
    fine = jax.jit(new.update)(away, new.allocate(pos))
    assert not bool(fine.did_buffer_overflow)
    assert neighbour_sets(fine.idx, n)[1:m] == neighbour_sets(
        jax.jit(ref.update)(away, ref.allocate(pos)).idx, n)[1:m]
    tight = new.allocate(pos)
    tight = tight.set(cell_list_capacity=dataclasses.replace(tight.cell_list_capacity,
                                                             columns=len(held)))
    assert int(jax.jit(new.update)(away, tight).error.code) == int(rows_over)
    # the occupied columns in the grid's order keep the sorted order: the same list, bit
    # for bit, as the sorts over every column of the grid
    every = tight.set(cell_list_capacity=dataclasses.replace(cap, columns=None))
    for x in (moved, away):
        got = jax.jit(new.update)(x, new.allocate(pos))
        assert not bool(got.did_buffer_overflow)
        np.testing.assert_array_equal(np.asarray(got.idx),
                                      np.asarray(jax.jit(new.update)(x, every).idx))


@pytest.mark.parametrize("dim, n_side", [(2, 12), (3, 8)])
def test_sorted_cell_build_wraps_periodic_axes(dim, n_side):
    """Periodic boxes, particles on every seam: the stretches along the last axis wrap
    in two parts (the 3D box is 2s + 2 cells wide, so a row of the stencil nearly spans
    it and most particles' rows wrap; its last axis's cells are refined, so a stretch
    there spans many more cells than 2s + 1)."""
    from sphjax import cell_list

    spec, params, particles = random_scene(dim, True, "dense", n_side)
    reach = spec.neighbors.cutoff + spec.neighbors.skin
    grid, s = cell_list.grid_for(spec.domain, reach)
    assert grid.min() >= 2 * s + 1 and (dim == 2 or grid.max() == 2 * s + 2)
    built, _ = cell_list.grid_for(spec.domain, reach, n=particles.n)  # the build's grid
    assert np.all(built[:-1] == grid[:-1]) and built[-1] >= 2 * grid[-1]
    pos = particles.position
    rng = np.random.default_rng(5)
    side = np.asarray(spec.domain.box)
    moved = jnp.asarray(np.mod(np.asarray(pos) + rng.uniform(-0.02, 0.02, pos.shape), side))
    _same_pairs_as_jax_md(spec.domain, spec.neighbors, pos, moved)


def test_a_periodic_box_too_short_for_the_stencil_uses_jax_md():
    spec, params, particles = random_scene(3, True, "dense", 6)  # 2 cut-offs + skins
    fn = neighbors.neighbor_fn(spec.domain, spec.neighbors)
    assert "cell_list" not in fn.allocate.__module__


def test_sorted_cell_build_flags_row_and_run_overflow():
    spec, params, particles = random_scene(2, False, "dense")
    fn = neighbors.neighbor_fn(spec.domain, spec.neighbors)
    nbrs = fn.allocate(particles.position)
    centre = jnp.mean(particles.position, axis=0)
    crowded = centre + 0.5 * (particles.position - centre)  # four times the density
    over = fn.update(crowded, nbrs)
    assert bool(over.did_buffer_overflow)
    code = int(over.error.code)
    assert code & int(PEC.NEIGHBOR_LIST_OVERFLOW) and code & int(PEC.CELL_LIST_OVERFLOW)
    # re-allocation at the new positions has room again
    assert not bool(fn.update(crowded, fn.allocate(crowded)).did_buffer_overflow)


def test_blocked_run_matches_whole_list_run():
    """50 steps of the open channel blocked (list and rates in blocks of 100 rows) and
    not: the same state to float64 round-off (the builders order neighbours differently,
    so sums differ in the last bits only)."""
    from helpers import load

    from sphjax.rollout import Runner

    runs = []
    for blocked in ("false", "true"):
        sc = load("channel_open", "geometry.length=1.0", "geometry.resolution=8",
                  'run.dtype="float64"', f"neighbors.blocked={blocked}",
                  "neighbors.block_rows=100")
        runs.append(Runner(sc.spec, chunk_steps=25).run(sc.params, sc.initial_state(), 1e9,
                                                        max_steps=50))
    a, b = (r.particles for r in runs)
    assert int(runs[0].step) == int(runs[1].step) == 50
    np.testing.assert_array_equal(np.asarray(a.kind), np.asarray(b.kind))
    np.testing.assert_allclose(np.asarray(b.position), np.asarray(a.position), rtol=0,
                               atol=1e-12)
    np.testing.assert_allclose(np.asarray(b.velocity), np.asarray(a.velocity), rtol=0,
                               atol=1e-10 * float(np.max(np.abs(np.asarray(a.velocity)))))


def test_no_slip_walls_sparse_and_dense_lists_agree():
    """The distance no-slip extrapolation on a curved wall (periodic pipe, 3D) gives the
    same rates from jax-md's sparse list as from the dense all-pairs reference (float64
    round-off), random velocities, so that neither list format's pair layout (rows, images
    across the periodic axis) is wrong in the wall terms."""
    from helpers import load

    short = "geometry.length=0.6"
    sparse = load("pipe_periodic", short, 'run.dtype="float64"', 'neighbors.format="sparse"')
    dense = load("pipe_periodic", short, 'run.dtype="float64"')
    assert sparse.spec.wall_surface is not None
    rng = np.random.default_rng(1)
    p = sparse.particles
    p = p._replace(velocity=jnp.asarray(rng.normal(size=p.velocity.shape)))
    nbrs = neighbors.neighbor_fn(sparse.spec.domain, sparse.spec.neighbors).allocate(p.position)
    fast = make_rates(sparse.spec)(sparse.params, p, nbrs.idx)
    brute = make_rates(dense.spec)(dense.params, p, neighbors.all_pairs_idx(p.n))
    fluid = np.asarray(p.kind) == Kind.FLUID
    for a, b in [(fast.density_rate, brute.density_rate),
                 (np.asarray(fast.acceleration)[fluid], np.asarray(brute.acceleration)[fluid])]:
        scale = float(np.max(np.abs(b)))
        assert scale > 0
        np.testing.assert_allclose(a, b, atol=1e-10 * scale)


def test_sorted_cell_build_keeps_a_pair_just_inside_the_reach_at_a_cell_face():
    """Cells exactly reach / s wide and a particle 2e-5 above a cell face: the padded
    trimming reached one cell lower, and a clamp to 2s + 1 cells then cut the far cell
    holding a neighbour 2.99999 away (reach 3): the pair was listed on one side only.
    Non-periodic, float32 (a review's counterexample)."""
    box = (20.0, 20.0)
    domain = Domain(box, (False, False), (0.0, 0.0), box)
    spec = NeighborSpec(cutoff=2.5, skin=0.5)
    pos = jnp.asarray([[10.5, 10.00002], [10.5, 13.00001], [3.0, 3.0]], jnp.float32)
    nbrs = neighbors.neighbor_fn(domain, spec).allocate(pos)
    assert "cell_list" in nbrs.update_fn.__module__
    sets = neighbour_sets(nbrs.idx, 3)
    assert sets[0] == {1} and sets[1] == {0} and sets[2] == set()


def test_sparse_list_with_summation_density_gives_the_dense_rates():
    """Under summation_density the eq. 9 sum is skipped; the zero it leaves must have
    the shape of the rows for a sparse list too (pairs, not particles)."""
    from helpers import load

    effects = 'scene.effects=["viscosity", "periodic", "summation_density"]'
    out = []
    for fmt in ("sparse", "dense"):
        sc = load("taylor_green", "geometry.resolution=16", 'run.dtype="float64"', effects,
                  f'neighbors.format="{fmt}"')
        p = sc.particles
        nbrs = neighbors.neighbor_fn(sc.spec.domain, sc.spec.neighbors).allocate(p.position)
        out.append(make_rates(sc.spec)(sc.params, p, nbrs.idx))
    scale = float(jnp.max(jnp.abs(out[1].acceleration)))
    np.testing.assert_allclose(out[0].acceleration, out[1].acceleration, atol=1e-10 * scale)
    np.testing.assert_array_equal(out[0].density_rate, 0.0 * out[1].density_rate)


def test_row_cumsum_is_exact_for_non_negative_rows_up_to_2_to_the_24():
    """The sorted-cell build's cumulative sums (float32 products with triangular
    matrices) equal integer cumulative sums: 0/1 rows as the packing's, small counts as
    the layout's, and rows whose totals reach 2^24 - 1 (every partial sum below it,
    whatever order the products add in)."""
    from sphjax.cell_list import row_cumsum

    rng = np.random.default_rng(5)
    for width, hi in ((340, 2), (463, 4), (1000, 2**24 // 1000)):
        x = rng.integers(0, hi, (64, width))
        x[0] = 0
        x[1, -1] = 2**24 - 1 - x[1, :-1].sum()  # a row total of exactly 2^24 - 1
        got = np.asarray(jax.jit(row_cumsum)(jnp.asarray(x, jnp.int32)))
        np.testing.assert_array_equal(got, np.cumsum(x, axis=1))


@pytest.mark.parametrize("case", ["box_once", "bend"])
def test_neighbour_stats_in_blocks_count_every_listed_pair_within_h_once(case):
    """``profiling.neighbour_stats`` walks the list in blocks of rows (the last shifted
    back over rows already counted): the same counts as the whole list in numpy, a once
    list's pairs counted at both ends, the bend's wall pairs not listed."""
    import dataclasses

    from helpers import load

    from sphjax.profiling import neighbour_stats

    if case == "box_once":
        sc = load("taylor_green", "geometry.resolution=20")
        assert sc.spec.neighbors.once
    else:
        sc = load("bend_re500_cpu", "geometry.resolution=4")
    spec = dataclasses.replace(sc.spec, neighbors=dataclasses.replace(
        sc.spec.neighbors, block_rows=97))  # several blocks, the last shifted back
    p = sc.particles  # off the lattice, where pairs sit at r = h exactly, decided by
    rng = np.random.default_rng(2)  # the last bit (float32 here, float64 in numpy)
    p = p._replace(position=p.position + jnp.asarray(
        1e-2 * spec.dx * rng.standard_normal(p.position.shape), p.position.dtype))
    nbrs = neighbors.neighbor_fn(spec.domain, spec.neighbors).allocate(p.position)
    idx, n = np.asarray(nbrs.idx), p.n
    x = np.asarray(p.position, np.float64)
    box, per = np.asarray(spec.domain.box), np.asarray(spec.domain.periodic)
    d = x[:, None, :] - x[np.minimum(idx, n - 1)]
    d = np.where(per, d - box * np.round(d / box), d)
    r = np.sqrt(np.sum(d**2, -1))
    within = (idx < n) & (r < spec.h)
    count = within.sum(1)
    if spec.neighbors.once:
        np.add.at(count, idx[within], 1)
    # a pair within float32's rounding of r = h may fall either side
    tied = int(np.sum((idx < n) & (np.abs(r - spec.h) < 1e-6 * spec.h)))
    ends = 2 if spec.neighbors.once else 1
    with warnings.catch_warnings():  # x64 is on in the suite: a count summed as int64
        # into the int32 counts warns (JAX's FutureWarning: an error in a later JAX)
        warnings.simplefilter("error", FutureWarning)
        got = neighbour_stats(spec, p, nbrs.idx)
    assert abs(got["mean_neighbours"] * n - count.sum()) <= ends * tied + 1e-6 * n
    assert abs(got["pairs"] - 0.5 * count.sum()) <= 0.5 * ends * tied + 1e-6 * n
    assert count.mean() > 10 and tied < 1e-3 * count.sum()
