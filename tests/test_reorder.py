"""Particles in cell order (``neighbors.reorder``, ``sphjax.reorder``): the same run as
the unordered one to float64 round-off, returned in the original slot order.

The scenes start from a state whose mobile slots are shuffled (the walls stay last), as a
long open run leaves them once the reservoir has recycled its slots: then the cell order
differs from the slot order everywhere, and whatever depends on the order of the slots
(which parked slot refills which crossing particle, which free spot a leaving particle
takes, the guards' particle) would differ if it followed the permuted order.

Tolerance: the reordered run adds the same terms in another order (a row lists its
neighbours in the cell order of the permuted slots), so each sum differs by a few ulps and
the differences grow over the steps. Measured on the res-6 bend after 16 steps: 1e-15
relative in density, 1e-14 m/s in velocity, the same masses booked; asserted: 1e-9
relative (and 1e-12 of the largest value absolute), far below any physical difference and
far above round-off.
"""

import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sphjax
from sphjax import open_boundary, reorder
from sphjax.state import Kind, SimState, Status
from sphjax.step import make_step

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
BEND = ("geometry.resolution=6", "geometry.upstream=0.048", "geometry.downstream=0.288",
        "diagnostics.spinup=0.0", 'run.dtype="float64"')


def _load(name, *overrides):
    return sphjax.load(CONFIGS / f"{name}.toml", list(overrides))


def _with(scene, value: bool):
    """The scene's spec with ``neighbors.reorder = value``."""
    import dataclasses

    nb = dataclasses.replace(scene.spec.neighbors, reorder=value)
    return dataclasses.replace(scene.spec, neighbors=nb)


def shuffled(spec, state: SimState, seed: int = 0) -> SimState:
    """The state with its mobile slots (all but the last ``spec.wall_rows``) shuffled."""
    n = state.particles.n
    m = n - spec.wall_rows
    perm = np.r_[np.random.default_rng(seed).permutation(m), np.arange(m, n)]
    return reorder.permute(state, jnp.asarray(perm, jnp.int32))


def assert_same_run(a: SimState, b: SimState, rtol=1e-9):
    """Every slot holds the same kind, and the same fields to round-off (see the module
    docstring for the tolerance)."""
    np.testing.assert_array_equal(a.particles.kind, b.particles.kind)
    np.testing.assert_array_equal(a.particles.mass, b.particles.mass)
    for x, y in [(a.particles.position, b.particles.position),
                 (a.particles.velocity, b.particles.velocity),
                 (a.particles.density, b.particles.density),
                 (a.velocity_prev, b.velocity_prev), (a.density_prev, b.density_prev),
                 (a.mass_in, b.mass_in), (a.mass_out, b.mass_out), (a.time, b.time)]:
        x, y = np.asarray(x), np.asarray(y)
        np.testing.assert_allclose(y, x, rtol=rtol, atol=1e-12 * np.nanmax(np.abs(x)))
    assert int(a.step) == int(b.step) and int(a.status) == int(b.status) == 0


def _box(side=12):
    """A periodic Taylor-Green box (``benchmarks/bench_paired._box`` in float64, smaller)."""
    scene = sphjax.from_dict({
        "scene": {"geometry": "periodic_box", "dimension": 3,
                  "effects": ["viscosity", "summation_density", "periodic"]},
        "fluid": {"rho0": 1.0, "nu": 0.02, "c0": 10.0, "v_max": 1.0},
        "geometry": {"size": [2 * math.pi] * 3, "resolution": side},
        "initial": {"jitter": 0.0},
        "kernel": {"h_over_dx": 3.0},
        "time": {"end_time": 1e9, "dt": 0.0045 * 31 / side},
        "run": {"dtype": "float64"},
    })
    state = scene.initial_state()
    x = state.particles.position
    s, c = jnp.sin(x), jnp.cos(x)
    v = jnp.stack([s[:, 0] * c[:, 1] * c[:, 2], -c[:, 0] * s[:, 1] * c[:, 2],
                   jnp.zeros_like(x[:, 0])], axis=-1)
    return scene, state._replace(particles=state.particles._replace(velocity=v),
                                 velocity_prev=v)


def test_bend_reordered_equals_unordered_and_returns_the_original_slot_order():
    """Res-6 bend (Re 43,000 scene: LES, summation density, characteristic outlet, no-slip
    walls), shuffled start, 16 steps in chunks of 8: the list rebuilds about every 6
    steps, and from step 12 on slots move INFLOW -> FLUID, PARKED -> INFLOW, FLUID ->
    OUTFLOW and OUTFLOW -> PARKED. The reordered run's chunks return the same kind in
    every slot and the same fields to round-off, and book the same masses."""
    scene = _load("bend_re43000_cpu", *BEND)
    start = shuffled(scene.spec, scene.initial_state())
    ends, kinds = {}, {}
    for on in (False, True):
        runner = sphjax.Runner(_with(scene, on), chunk_steps=8)
        seen = [np.asarray(start.particles.kind)]
        ends[on] = runner.run(scene.params, start, 1e9, max_steps=16,
                              on_chunk=lambda s, seen=seen: seen.append(
                                  np.asarray(s.particles.kind)))
        kinds[on] = np.array(seen)
    np.testing.assert_array_equal(kinds[True], kinds[False])  # after every chunk
    moved = kinds[False][-1] != kinds[False][0]
    k0 = kinds[False][0]
    for before in (Kind.INFLOW, Kind.PARKED, Kind.FLUID, Kind.OUTFLOW):
        assert np.sum(moved & (k0 == before)) >= 16, Kind(before).name  # recycling happened
    assert float(ends[False].mass_in) > 0 and float(ends[False].mass_out) > 0
    assert_same_run(ends[False], ends[True])


def test_cell_permutation_sorts_the_mobile_slots_and_leaves_the_walls():
    scene = _load("bend_re43000_cpu", *BEND)
    spec = scene.spec
    state = shuffled(spec, scene.initial_state())
    n, m = state.particles.n, state.particles.n - spec.wall_rows
    key = reorder.cell_key_fn(spec)
    perm = reorder.cell_permutation(key, state.particles.position, m)
    assert sorted(np.asarray(perm).tolist()) == list(range(n))
    np.testing.assert_array_equal(perm[m:], np.arange(m, n))  # walls never move
    sorted_state = reorder.permute(state, perm)
    keys = np.asarray(key(sorted_state.particles.position[:m]))
    assert np.all(np.diff(keys) >= 0)  # mobile slots in cell order
    assert np.mean(np.diff(np.asarray(key(state.particles.position[:m]))) < 0) > 0.3
    back = reorder.restore(sorted_state, perm)
    for a, b in zip(jax.tree.leaves(back), jax.tree.leaves(state), strict=True):
        np.testing.assert_array_equal(a, b)


def test_match_by_rank_counts_in_the_original_slot_order():
    rng = np.random.default_rng(1)
    n = 50
    src, dst = rng.random(n) < 0.3, rng.random(n) < 0.2
    want = np.asarray(open_boundary.match_by_rank(jnp.asarray(src), jnp.asarray(dst)))
    order = rng.permutation(n)  # slot i of the permuted state is original slot order[i]
    inv = np.argsort(order)
    got = np.asarray(open_boundary.match_by_rank(jnp.asarray(src[order]),
                                                 jnp.asarray(dst[order]),
                                                 jnp.asarray(order), jnp.asarray(order)))
    # got[i] is a current slot; in original slots it is order[got[i]]
    mapped = np.where(got < n, order[np.minimum(got, n - 1)], n)
    np.testing.assert_array_equal(mapped, want[order])
    assert np.sum(want < n) >= 5 and not np.array_equal(inv, np.arange(n))


def test_one_reordered_step_is_the_permuted_unordered_step():
    """Inside the scan the particles are in cell order: from the start of a chunk
    (``reorder.enter``) and from a rebuild (the step's ``resort``, here forced by a stale
    reference with the identity order). After one step ``order`` is not the identity,
    the start positions in that order are in cell order, and the state equals the
    unordered step's permuted by ``order``."""
    scene, state = _box()
    state = shuffled(scene.spec, state)
    n = state.particles.n
    spec_on = _with(scene, True)
    nf = sphjax.neighbors.neighbor_fn(spec_on.domain, spec_on.neighbors)
    nbrs = nf.allocate(state.particles.position)
    t_end = jnp.asarray(1e9, state.time.dtype)
    off, _ = jax.jit(make_step(scene.spec, nf))(scene.params, (state, nbrs), t_end)
    stale = nbrs.set(reference_position=reorder.stale_reference(spec_on,
                                                                state.particles.position))
    key = reorder.cell_key_fn(spec_on)
    step_on = jax.jit(make_step(spec_on, nf))
    for carry in (reorder.enter(spec_on, state, nbrs),
                  (state, stale, jnp.arange(n, dtype=jnp.int32))):
        on, on_nbrs, order = step_on(scene.params, carry, t_end)
        assert not np.array_equal(order, np.arange(n))
        assert np.all(np.diff(np.asarray(key(state.particles.position[order]))) >= 0)
        assert_same_run(reorder.permute(off, order), on, rtol=1e-12)
        _, back = reorder.leave(on, on_nbrs, order)  # the list in the original order
        np.testing.assert_array_equal(np.sort(np.asarray(back.idx), 1),
                                      np.sort(np.asarray(nbrs.idx), 1))


def test_periodic_box_reordered_equals_unordered_and_names_the_same_failing_particle():
    """12^3 periodic Taylor-Green box, shuffled, 30 steps in chunks of 10: the same run.
    Then a NaN in one slot stops both runs at once, naming the same (original) slot."""
    scene, state = _box()
    state = shuffled(scene.spec, state)
    runners = {on: sphjax.Runner(_with(scene, on), chunk_steps=10) for on in (False, True)}
    ends = {on: r.run(scene.params, state, 1e9, max_steps=30) for on, r in runners.items()}
    assert_same_run(ends[False], ends[True])

    bad = state.particles.velocity.at[123, 0].set(jnp.nan)
    broken = state._replace(particles=state.particles._replace(velocity=bad))
    failed = {}
    for on, runner in runners.items():
        runner.neighbors = None  # a list for the new start state
        with pytest.raises(sphjax.SimulationError) as info:
            runner.run(scene.params, broken, 1e9, max_steps=10)
        failed[on] = info.value.state
    assert Status(int(failed[True].status)) & Status.NONFINITE
    assert int(failed[True].fail_step) == 0
    assert int(failed[True].fail_particle) == int(failed[False].fail_particle) >= 0
    for a, b in zip(jax.tree.leaves(failed[False]), jax.tree.leaves(failed[True]),
                    strict=True):
        # the last good state: the start, as given, but for the kernel-sum density of
        # its first step: each pair is listed once here (neighbors.pairs = "auto"), and
        # the order of the other ends' scatter-add follows the slots (1e-16 measured)
        np.testing.assert_allclose(a, b, rtol=1e-13, atol=0)


def _pairs(idx) -> set:
    """The unordered pairs {i, j} of a dense (N, K) list by slot (padding N)."""
    idx = np.asarray(idx)
    n = idx.shape[0]
    i, j = np.nonzero(idx < n)
    a, b = i, idx[i, j]
    return set(zip(np.minimum(a, b).tolist(), np.maximum(a, b).tolist(), strict=True))


def test_chunks_in_a_row_keep_the_cell_order_and_checkpoint_by_original_slot(tmp_path):
    """The runner enters the cell order once for chunks in a row (the list stays in cell
    order between them, ``Runner.order``), returns every chunk's state in the original
    slot order, and saves the list by original slot: the unordered run's pairs, which
    ``profiling.neighbour_stats`` counts given ``Runner.order``. A state it did not
    return enters again."""
    from sphjax import checkpoint
    from sphjax.profiling import neighbour_stats

    scene, state = _box()
    state = shuffled(scene.spec, state)
    runners = {on: sphjax.Runner(_with(scene, on), chunk_steps=10) for on in (False, True)}
    ordered = runners[True]
    entries = []
    enter = ordered._enter
    ordered._enter = lambda *a: entries.append(1) or enter(*a)
    ends = {on: r.run(scene.params, state, 1e9, max_steps=30) for on, r in runners.items()}
    assert_same_run(ends[False], ends[True])
    assert len(entries) == 1  # three chunks, one entry
    order = np.asarray(ordered.order)
    n = state.particles.n
    assert sorted(order.tolist()) == list(range(n)) and np.any(order != np.arange(n))
    # the carried state is the returned one in cell order
    carried = ordered._carry.state
    np.testing.assert_array_equal(np.asarray(carried.particles.position),
                                  np.asarray(ends[True].particles.position)[order])

    # the list's pairs within h, by original slot as the states are (the unordered
    # run's, exactly: the same pairs at round-off distances from h are unlikely)
    stats = {on: neighbour_stats(scene.spec, ends[on].particles, r.neighbors, r.order)
             for on, r in runners.items()}
    assert stats[True] == stats[False] and stats[False]["pairs"] > 10 * n
    assert neighbour_stats(scene.spec, ends[True].particles, ordered.neighbors) != \
        stats[False]  # the list read as if by slot: other counts

    saved = {}
    for on, runner in runners.items():
        checkpoint.save(tmp_path / str(on), ends[on], runner, scene.config)
        saved[on] = checkpoint.load(tmp_path / str(on)).neighbors
    assert _pairs(saved[True]["idx"]) == _pairs(saved[False]["idx"])
    assert len(_pairs(saved[False]["idx"])) > 20 * n  # a real list, not an empty one
    np.testing.assert_allclose(saved[True]["reference_position"],
                               saved[False]["reference_position"], rtol=0, atol=1e-9)

    # the start state again (not the one returned): entered afresh, the same run
    again = ordered.run(scene.params, state, 1e9, max_steps=10)
    assert len(entries) == 2
    assert_same_run(runners[False].run(scene.params, state, 1e9, max_steps=10), again)


def test_the_particle_setting_a_collapsing_dt_is_named_by_its_original_slot():
    """dt below the floor at the first step: both runs name the same (original) slot as
    the one that sets dt (on the symmetric Taylor-Green lattice many particles share the
    smallest dt: the first in the original order is named)."""
    scene = _load("taylor_green", "geometry.resolution=16", "time.dt_floor=1.0",
                  'run.dtype="float64"', "initial.jitter=0.0")
    state = shuffled(scene.spec, scene.initial_state())
    named = {}
    for on in (False, True):
        with pytest.raises(sphjax.SimulationError) as info:
            sphjax.Runner(_with(scene, on), chunk_steps=2).run(scene.params, state, 1.0)
        assert Status(int(info.value.state.status)) & Status.DT_FLOOR
        named[on] = int(info.value.state.fail_particle)
    assert named[True] == named[False] >= 0


def test_overflow_recovery_with_reorder():
    """A converging 2D flow overflows the list: the reordered run re-allocates and ends
    where the unordered one does."""
    conv = ('run.dtype="float64"', 'initial.velocity="rest"', "geometry.resolution=24",
            'scene.effects=["periodic"]', "time.dt=0.002",
            "neighbors.capacity_multiplier=1.0", "neighbors.skin_over_dx=0.3")
    scene = _load("taylor_green", *conv)
    x = np.asarray(scene.particles.position)
    v = -1.5 * np.sin(2 * np.pi * (x - 0.5)) / (2 * np.pi) * 2
    start = shuffled(scene.spec, SimState.create(scene.particles._replace(
        velocity=jnp.asarray(v))))
    ends, runners = {}, {}
    for on in (False, True):
        runners[on] = sphjax.Runner(_with(scene, on), chunk_steps=20)
        ends[on] = runners[on].run(scene.params, start, 0.12)
    assert runners[True].reallocations >= 1
    assert float(ends[True].particles.density.max()) > 1.05  # the particles piled up
    assert_same_run(ends[False], ends[True])


@pytest.mark.parametrize("build", [("format", "sparse"), ("build", "jax_md")])
def test_jax_md_lists_reordered_equal_unordered(build):
    """jax-md's sparse list (its (2, E) pairs are renumbered, not permuted) and its dense
    build (which rebuilds by its own criterion) with reorder: the same run."""
    key, value = build
    scene = _load("taylor_green", 'run.dtype="float64"', "geometry.resolution=12",
                  "time.dt=0.002", f'neighbors.{key}="{value}"')
    state = shuffled(scene.spec, scene.initial_state())
    ends = {on: sphjax.Runner(_with(scene, on), chunk_steps=10).run(
        scene.params, state, 1e9, max_steps=20) for on in (False, True)}
    assert_same_run(ends[False], ends[True])


def test_gradient_through_the_reordered_scan():
    """``simulate`` (checkpointed) with reorder: d(kinetic energy)/d(nu) equals the
    unordered run's."""
    scene = _load("taylor_green", 'run.dtype="float64"', "geometry.resolution=12",
                  "time.dt=0.002")
    state = shuffled(scene.spec, scene.initial_state())
    grads = {}
    for on in (False, True):
        spec = _with(scene, on)
        nf = sphjax.neighbors.neighbor_fn(spec.domain, spec.neighbors)
        nbrs = nf.allocate(state.particles.position)

        def energy(nu, spec=spec, nf=nf, nbrs=nbrs):
            end, _ = sphjax.simulate(spec, nf, scene.params._replace(nu=nu), state, nbrs,
                                     20, checkpoint_every=5)
            return 0.5 * jnp.sum(end.particles.mass * jnp.sum(end.particles.velocity**2, -1))

        grads[on] = float(jax.grad(energy)(scene.params.nu))
    assert grads[False] < 0
    assert grads[True] == pytest.approx(grads[False], rel=1e-9)


def test_the_config_key_reaches_the_spec():
    assert _load("taylor_green", "neighbors.reorder=true").spec.neighbors.reorder is True
    assert _load("taylor_green").spec.neighbors.reorder is False
