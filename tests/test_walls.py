"""Walls and wall-bounded layouts: the no-slip extrapolation (``sphjax.physics.walls``)
against a field it must reproduce exactly, and the pipe section's balanced volumes."""

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import load

import sphjax
from sphjax import eos, geometry, kernels
from sphjax.neighbors import all_pairs_idx, gather_pairs, make_space, take_b
from sphjax.physics import walls
from sphjax.physics.rates import make_rates
from sphjax.state import Kind


def extrapolated(scene, shear, surface):
    """Wall velocities of the viscous term for fluid moving at u_x = shear x depth, with
    all pairs (brute force); returns (wall depth, wall u_x)."""
    spec = scene.spec
    p = scene.particles
    depth_of = scene.spec.wall_surface.depth
    depth = np.asarray(depth_of(p.position))
    vel = np.zeros(p.velocity.shape, np.float32)
    fluid = np.asarray(p.kind) == Kind.FLUID
    vel[fluid, 0] = shear * depth[fluid]
    p = p._replace(velocity=jnp.asarray(vel))
    disp, _ = make_space(spec.domain)
    pairs = gather_pairs(all_pairs_idx(p.n), p.position, disp, dense=True)
    kind_b, vel_b = take_b(pairs, p.kind, p.velocity)
    out = walls.viscous_velocity(p, pairs, kind_b.astype(jnp.int32), vel_b, spec.h, spec.dim,
                                 surface=surface, dx=spec.dx)
    wall = np.asarray(p.kind) == Kind.WALL
    return depth[wall], np.asarray(out)[wall, 0]


@pytest.mark.parametrize("name,overrides", [
    ("pipe_periodic", ("geometry.length=0.6",)),                     # curved: a tube, 3D
    ("poiseuille", ("geometry.resolution=10", "geometry.length=0.6")),  # flat: two planes
])
def test_distance_extrapolation_is_exact_for_a_linear_profile(name, overrides):
    """u = G d (d the distance from the no-slip surface) continues antisymmetrically into
    the wall, u_w* = -G d_w, on every wall particle that sees fluid, to float32
    round-off (1e-5 of G dx); the Shepard form misses by a sizeable fraction of G dx on
    the deeper layers, which is why ``walls.extrapolation = "distance"`` is the default."""
    scene = load(name, *overrides)
    shear, dx = 2.0, scene.spec.dx
    d, u = extrapolated(scene, shear, scene.spec.wall_surface)
    seen = -d + 0.5 * dx < 0.99 * scene.spec.h  # fluid inside their kernel support
    assert seen.sum() > 0.3 * len(d)
    np.testing.assert_allclose(u[seen], shear * d[seen], atol=1e-5 * shear * dx, rtol=0)
    # the wall depth is negative, so the exact ghost is shear * d < 0
    _, u_shepard = extrapolated(scene, shear, None)
    assert np.max(np.abs(u_shepard[seen] - shear * d[seen])) > 0.3 * shear * dx


def test_pipe_section_volumes_balance_the_kernel_sum():
    """The ring section's innermost points crowd (0.87 dx apart): with plain ring areas
    their kernel sum is 6 % above rho0, an over-pressure on the axis of an open pipe
    against the inflow zone's rho0. The balanced volumes make the summed density of the
    layout rho0 at every fluid particle (to 1e-4, the balance's tolerance, plus float32
    round-off), where the plain areas miss by > 5 %."""
    scene = load("pipe_periodic", "geometry.length=0.6")
    spec, p = scene.spec, scene.particles
    disp, _ = make_space(spec.domain)
    pairs = gather_pairs(all_pairs_idx(p.n), p.position, disp, dense=True)
    fluid = np.asarray(p.kind) == Kind.FLUID

    def summed(mass):
        w = jnp.where(pairs.mask & (pairs.r < spec.h), kernels.w(pairs.r, spec.h, 3), 0.0)
        rho = jnp.sum(w * mass[pairs.b], 1) + kernels.w(jnp.zeros(()), spec.h, 3) * mass
        return np.asarray(rho)[fluid] / kernels.lattice_kernel_sum(spec.h / spec.dx, 3)

    rho0 = float(scene.params.rho0)
    assert np.max(np.abs(summed(p.mass) / rho0 - 1)) < 2e-4
    # the same layout with the plain ring areas
    J = scene.config["geometry"]["resolution"] // 2
    _, plain = geometry.pipe_section(J)
    mass = np.asarray(p.mass).copy()
    mass[fluid] = rho0 * np.tile(plain, int(fluid.sum()) // len(plain)) * spec.dx**3
    assert np.max(np.abs(summed(jnp.asarray(mass)) / rho0 - 1)) > 0.05


def wall_pressures(mode, gravity, fluid_pressure):
    """Pressure the rates give every wall particle of the periodic channel
    (``poiseuille``, float64) with the fluid at rest carrying ``fluid_pressure(y)``
    (density by the inverse of eq. 3) and body force (0, -gravity). Returns (wall y,
    wall pressure, whether the wall has a fluid neighbour, the scene)."""
    scene = load("poiseuille", f'walls.pressure="{mode}"', 'run.dtype="float64"',
                 f"fluid.body_force=[0.0, {-gravity}]")
    p, params = scene.particles, scene.params
    kind = np.asarray(p.kind)
    y = np.asarray(p.position)[:, 1]
    fluid = kind == Kind.FLUID
    rho = np.asarray(p.density).copy()
    rho[fluid] = np.asarray(eos.density_from_pressure(
        jnp.asarray(fluid_pressure(y[fluid])), params.rho0, params.c0, params.gamma))
    p = p._replace(density=jnp.asarray(rho))
    idx = sphjax.Runner(scene.spec).allocate(scene.initial_state()).idx
    rates = make_rates(scene.spec)(params, p, idx)
    wall = kind == Kind.WALL
    x = np.asarray(p.position)
    near = np.array([np.any(np.linalg.norm(x[fluid] - xw, axis=1) < scene.spec.h)
                     for xw in x[wall]])
    return y[wall], np.asarray(rates.pressure)[wall], near, scene


def test_extrapolated_wall_pressure_continues_the_hydrostatic_field_into_the_wall():
    # walls.pressure = "extrapolated" (Adami et al. 2012): with p_f = p_ref - rho0 g y in
    # the fluid, each term p_f + rho_f g . (x_w - x_f) is p_ref - rho0 g y_w up to
    # (rho_f - rho0) g dy, |dy| < h: every wall particle next to fluid must carry the
    # fluid's hydrostatic pressure continued to its own height within max |rho_f - rho0|
    # g h, whatever the kernel weights. Measured: the bound itself (to 1e-13), on the
    # outermost wall row, which touches only the last fluid row, a kernel radius away;
    # it is 1.5 % of the head g h across the kernel.
    g, p_ref = 2.0, 1.0

    def hydrostatic(y):
        return p_ref - g * y  # rho0 = 1

    y_w, p_w, near, scene = wall_pressures("extrapolated", g, hydrostatic)
    assert near.sum() > 0
    rho_f = np.asarray(eos.density_from_pressure(
        jnp.asarray(hydrostatic(np.asarray(scene.particles.position)[:, 1])),
        scene.params.rho0, scene.params.c0, scene.params.gamma))
    fluid = np.asarray(scene.particles.kind) == Kind.FLUID
    bound = np.abs(rho_f[fluid] - 1.0).max() * g * scene.spec.h
    err = np.abs(p_w[near] - hydrostatic(y_w[near]))
    assert err.max() <= bound * (1 + 1e-9), (err.max(), bound)
    assert np.all(p_w[~near] == 0.0)  # no fluid in reach: the wall keeps its own (rho0)
    # the paper's dynamic walls carry only what eq. 9 has integrated: here still p(rho0)
    _, p_dyn, _, _ = wall_pressures("dynamic", g, hydrostatic)
    assert np.all(p_dyn == 0.0)


def test_wall_density_floor_lifts_only_walls_below_rho0():
    """The wall_density_floor remedy: walls below rho0 are set to rho0, walls above it and
    every other kind are left exactly as they were."""
    from sphjax import integrate

    scene = load("impulsive_start", "geometry.resolution=8")
    state = scene.initial_state()
    p = state.particles
    rho0 = float(scene.params.rho0)
    rho = rho0 * (1.0 + 0.3 * jnp.sin(jnp.arange(p.density.shape[0], dtype=p.density.dtype)))
    state = state._replace(particles=p._replace(density=rho))
    out = np.asarray(integrate.floor_wall_density(scene.params, state).particles.density)
    wall = np.asarray(p.kind) == Kind.WALL
    rho = np.asarray(rho)
    assert (wall & (rho < rho0)).any() and (wall & (rho > rho0)).any()
    np.testing.assert_array_equal(out, np.where(wall, np.maximum(rho, rho0), rho))


def test_extrapolated_wall_does_not_pull_on_a_lone_fluid_particle():
    """walls.pressure = "extrapolated": the wall particles whose only fluid neighbour is a
    single particle in tension (a splash particle left on a wall) take no negative
    pressure from it (``walls.lone_fluid``; a wall that mirrors it holds the particle
    there, tests/test_hard_cases.py DAM12), while the walls beside the fluid column, in
    the same tension, still carry the fluid's pressure continued into the wall."""
    scene = load("dam_break", "geometry.resolution=8")
    p, params = scene.particles, scene.params
    kind = np.asarray(p.kind)
    fluid = kind == Kind.FLUID
    planes, dx, h = scene.layout.wall_plane, scene.spec.dx, scene.spec.h
    x = np.asarray(p.position).copy()
    lone = int(np.flatnonzero(fluid)[-1])
    x[lone] = [planes["right"] - dx, planes["bottom"] + 4 * dx]  # 4 dx above the floor
    rho = np.where(fluid, 0.99 * float(params.rho0), np.asarray(p.density))
    p = p._replace(position=jnp.asarray(x, p.position.dtype),
                   density=jnp.asarray(rho, p.density.dtype))
    idx = sphjax.Runner(scene.spec).allocate(sphjax.SimState.create(p)).idx
    p_w = np.asarray(make_rates(scene.spec)(params, p, idx).pressure)
    p_f = float(eos.pressure(jnp.asarray(0.99 * params.rho0), params))
    assert p_f < 0
    wall = kind == Kind.WALL
    to_lone = np.linalg.norm(x - x[lone], axis=1)
    r = np.linalg.norm(x[:, None] - x[fluid & (np.arange(len(x)) != lone)], axis=2)
    to_column = r.min(axis=1)
    beside_lone = wall & (to_lone < 0.8 * h) & (to_column > h)
    # walls that see a body of fluid: three or more column particles in reach (a corner
    # wall that sees one column particle is cut as the lone one's are)
    beside_column = wall & (to_column < 0.8 * h) & ((r < h).sum(axis=1) >= 3)
    assert beside_lone.sum() >= 4 and beside_column.sum() > 20
    assert np.all(p_w[beside_lone] == 0.0), p_w[beside_lone]
    assert np.all(p_w[beside_column] < 0.5 * p_f), p_w[beside_column].max()


def test_wall_rows_list_mobile_neighbours_only_where_the_walls_move_alike():
    """``neighbors.wall_neighbors``: "auto" lists a wall row's mobile neighbours only
    where every wall has one velocity (the bend), not in a Couette channel, whose top
    wall moves (a pair of walls of two velocities would add to eq. 9); asking for
    "mobile" there, or on jax-md's build, is a one-line error naming the key, and a
    hand-made state with walls of two velocities is refused before it runs."""
    import dataclasses

    from sphjax.config import ConfigError
    from sphjax.rollout import Runner

    bend = load("bend_re500_cpu", "geometry.resolution=4")
    assert bend.spec.neighbors.wall_rows == bend.spec.wall_rows > 0
    assert load("bend_re500_cpu", "geometry.resolution=4",
                'neighbors.wall_neighbors="all"').spec.neighbors.wall_rows == 0
    couette = load("couette", "geometry.resolution=20")
    assert couette.spec.wall_rows > 0 and couette.spec.neighbors.wall_rows == 0
    for overrides in (("couette", "geometry.resolution=20"),
                      ("bend_re500_cpu", "geometry.resolution=4", 'neighbors.build="jax_md"')):
        with pytest.raises(ConfigError, match=r"^neighbors\.wall_neighbors: 'mobile' is not "
                                              r"possible here: [^\n]*accepted: 'all'"):
            load(*overrides, 'neighbors.wall_neighbors="mobile"')
    spec = dataclasses.replace(couette.spec, neighbors=dataclasses.replace(
        couette.spec.neighbors, wall_rows=couette.spec.wall_rows))
    with pytest.raises(ValueError, match="one velocity"):
        Runner(spec).allocate(couette.initial_state())


def test_no_slip_depths_read_per_particle_equal_those_at_each_pair(monkeypatch):
    """Without periodic axes the distance form reads each neighbour's depth from one
    per-particle evaluation (``Fields.depth``) instead of evaluating it at every pair's
    image of the neighbour: the rates of a bend (curved surface, walls with rows of their
    own, open boundaries) are the same to float64 round-off (the image x_a - x_ab is x_b
    up to the rounding of the two subtractions, exact for particles this close); a
    periodic box keeps the images."""
    import dataclasses

    from sphjax.physics import terms as physics_terms

    scene = load("bend_re500_cpu", "geometry.resolution=4", 'run.dtype="float64"')
    (slip,) = [t for t in scene.spec.terms if isinstance(t, walls.NoSlip)]
    assert slip.depth_per_particle and slip.surface is not None
    (periodic,) = [t for t in load("pipe_periodic", "geometry.length=0.6").spec.terms
                   if isinstance(t, walls.NoSlip)]
    assert not periodic.depth_per_particle
    nf = sphjax.neighbors.neighbor_fn(scene.spec.domain, scene.spec.neighbors)
    p = scene.particles
    nbrs = nf.allocate(p.position)
    wall_k = sphjax.neighbors.wall_columns(nbrs)
    got = {}
    for per_particle in (True, False):
        made = physics_terms.terms_for

        def terms_for(spec, made=made, per_particle=per_particle):
            return tuple(dataclasses.replace(t, depth_per_particle=per_particle)
                         if isinstance(t, walls.NoSlip) else t for t in made(spec))

        monkeypatch.setattr(physics_terms, "terms_for", terms_for)
        assert [t.depth_per_particle for t in scene.spec.terms
                if isinstance(t, walls.NoSlip)] == [per_particle]  # the patch holds
        rates = make_rates(scene.spec)
        monkeypatch.undo()
        got[per_particle] = np.asarray(rates(scene.params, p, nbrs.idx, wall_k).acceleration)
    scale = np.abs(got[False]).max()
    # measured 0; at most float64 round-off of the images, summed over the wall rows'
    # pairs. Reading the row's own depth for the neighbour's gives 1.3e-4 of the scale
    assert scale > 0 and np.abs(got[True] - got[False]).max() <= 1e-12 * scale


def test_bend_distance_has_a_finite_gradient_on_the_centreline_and_at_the_centre():
    """The no-slip term evaluates the bend's surface depth at every particle
    (``Fields.depth``), so a particle on the centreline (distance 0) or at the centre of
    the bend's arc (where the polar angle is undefined) must not make a calibration's
    gradient NaN: a zero cotangent times an infinite derivative would."""
    import jax

    scene = load("bend_re500_cpu", "geometry.resolution=4", 'run.dtype="float64"')
    bend = scene.spec.wall_surface.bend
    rc, a = bend.bend_radius, np.radians(bend.angle)
    centre = np.asarray(bend.centre, np.float64)
    on_line = [(-0.01, -rc), (rc * np.sin(a / 3), -rc * np.cos(a / 3)), (0.0, 0.0)]
    points = jnp.asarray([centre + np.array([x, y, 0.0]) for x, y in on_line])
    np.testing.assert_allclose(np.asarray(bend.distance(points))[:2], 0.0, atol=1e-12)
    grad = np.asarray(jax.grad(lambda x: jnp.sum(bend.distance(x) * jnp.array([0.0, 0.0,
                                                                              1.0])))(points))
    assert np.all(np.isfinite(grad)), grad
    grad = np.asarray(jax.grad(lambda x: jnp.sum(bend.distance(x)))(points))
    assert np.all(np.isfinite(grad)), grad
