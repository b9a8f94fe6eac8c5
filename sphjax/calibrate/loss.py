"""The differentiable loss of the calibration, on device.

* ``mean_profiles`` / ``profile_rmse``: the time-averaged streamwise velocity along both
  diameters of every station straight from the running sums (``diagnostics.Accumulators``,
  on device, differentiable) and the RMSE of v/v_B at the data points (linear
  interpolation in r/D).
* ``Problem`` / ``make_loss``: the loss as a function of the ``Params`` pytree, through
  ``sphjax.simulate`` with the station observer and checkpointed chunks. ``Problem`` is
  immutable (``dataclasses.replace`` makes a changed one).

Stations: the bend scene brings its own (``Scene.stations``); a periodic box gets one
plane "mid" through the box centre normal to x (``box_stations``), used by the small
shear-wave scene of the tests (``configs/shear_les.toml``).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from sphjax import diagnostics, neighbors, rollout, sharding
from sphjax.calibrate.data import ProfileData, data_from_profiles
from sphjax.calibrate.loop import NO_DATA, _check_aux, from_theta, to_theta
from sphjax.diagnostics import Accumulators, StationSpec
from sphjax.state import Params

# ------------------------------------------------------------------- profiles on device

def mean_profiles(st: StationSpec, acc: Accumulators, v_bulk):
    """(S, 2, M) time-averaged streamwise velocity / v_B along the horizontal (index 0,
    inner -> outer) and vertical (1, bottom -> top) diameter of every station (jnp,
    differentiable). Nodes no fluid reached read 0."""
    c = st.grid // 2
    mean = acc.velocity[:, 0] / jnp.maximum(acc.count, 1.0) / v_bulk  # (S, M, M)
    return jnp.stack([mean[:, :, c], mean[:, c, :]], axis=1)


def rms_profiles(st: StationSpec, acc: Accumulators, v_bulk):
    """(S, 2, M) streamwise v'_rms / v_B along both diameters (jnp)."""
    c = st.grid // 2
    n = jnp.maximum(acc.count, 1.0)
    var = jnp.maximum(acc.streamwise_sq / n - (acc.velocity[:, 0] / n) ** 2, 0.0)
    rms = jnp.sqrt(var + 1e-30) / v_bulk
    return jnp.stack([rms[:, :, c], rms[:, c, :]], axis=1)


def at_data(st: StationSpec, profiles, data: ProfileData):
    """Model profiles ``(S, 2, M)`` interpolated linearly in r/D to the K data points."""
    rows = profiles[jnp.asarray(data.station), jnp.asarray(data.direction)]  # (K, M)
    nodes = jnp.asarray(st.nodes, rows.dtype)
    return jax.vmap(lambda x, f: jnp.interp(x, nodes, f))(jnp.asarray(data.r, rows.dtype),
                                                            rows)


def profile_rmse(st: StationSpec, acc: Accumulators, v_bulk, data: ProfileData,
                 rms_weight: float = 0.0, target=None):
    """RMSE of v/v_B at the data points (the paper's metric), plus ``rms_weight`` times
    the RMSE of v_rms/v_B when the data carry it. Dimensionless. ``target`` (K,)
    replaces ``data.v`` (a traced argument, so one compiled loss serves any values)."""
    model = at_data(st, mean_profiles(st, acc, v_bulk), data)
    target = jnp.asarray(data.v if target is None else target, model.dtype)
    loss = jnp.sqrt(jnp.mean((model - target) ** 2))
    if rms_weight and data.vrms is not None:
        m_rms = at_data(st, rms_profiles(st, acc, v_bulk), data)
        loss = loss + rms_weight * jnp.sqrt(
            jnp.mean((m_rms - jnp.asarray(data.vrms, model.dtype)) ** 2))
    return loss


# --------------------------------------------------------------------------- the problem

def box_stations(scene, sample_every: int | None = None) -> StationSpec:
    """One station "mid" for a periodic box: the plane x = L_x / 2, streamwise x,
    horizontal diameter along y (0 .. L_y), vertical along z; "diameter" L_y."""
    box = scene.spec.domain.box
    d = scene.config["diagnostics"]
    grid = d["grid"] or scene.config["geometry"]["resolution"] + 1
    grid += 1 - grid % 2
    return StationSpec(("mid",), (tuple(0.5 * b for b in box),), ((1.0, 0.0, 0.0),),
                       ((0.0, 1.0, 0.0),), float(box[1]), int(grid), float(scene.spec.h),
                       float(0.5 * box[1]), float(d["spinup"]),
                       int(sample_every or d["sample_every"]))


def scene_stations(scene) -> StationSpec:
    """The scene's stations (pipe_bend) or ``box_stations`` (periodic_box)."""
    if scene.stations is not None:
        return scene.stations
    if scene.config["scene"]["geometry"] == "periodic_box" and scene.spec.dim == 3:
        return box_stations(scene)
    raise ValueError(f"scene geometry '{scene.config['scene']['geometry']}' has no measuring "
                     "stations; calibrate a pipe_bend or a 3D periodic_box scene")


def reference_velocity(scene) -> float:
    """v_B (m/s): open.inlet_velocity, or initial.amplitude for closed scenes."""
    v = scene.config["open"]["inlet_velocity"] or scene.config["initial"]["amplitude"]
    if not v:
        raise ValueError("no bulk velocity: set open.inlet_velocity or initial.amplitude")
    return float(v)


@dataclasses.dataclass(frozen=True)
class Problem:
    """Everything a loss evaluation needs besides the parameters.

    n_steps: differentiated horizon (steps).  checkpoint_every: steps per checkpointed
    chunk (None: one plain scan).  extra_capacity: neighbour slots added per particle.

    Attributes
    ----------
    scene : Scene
        The scene to differentiate (``sphjax.load``): a ``pipe_bend`` or a 3D
        ``periodic_box``.
    stations : StationSpec
        Where the profiles are sampled (``scene_stations(scene)``).
    data : ProfileData or None
        The measured points (``read_profiles``); None for a twin experiment, whose data
        ``synthetic_data`` makes: ``dataclasses.replace(problem, data=synthetic_data(
        problem, truth))``.
    n_steps : int
        Differentiated horizon (steps from ``state``).
    checkpoint_every : int or None
        Steps per checkpointed chunk (reverse-mode memory ~ n/k + k states); None: one
        plain scan.
    state : SimState
        Start of the horizon (default: the scene's initial state; ``spin_up`` gives a
        later one).
    extra_capacity : int
        Neighbour slots per particle added to the allocation: the list must not
        overflow inside the differentiated horizon.
    rms_weight : float
        Weight of the v_rms/v_B RMSE in the loss (when the data carry it).
    neighbor_fn, neighbors
        The neighbour-list function and the list the horizon starts with (default: made
        for the scene and allocated from ``state`` with ``extra_capacity``).
    v_ref : float
        v_B of the scene (``reference_velocity``), derived.
    open : bool
        Whether the scene has open boundaries (then v_B is ``Params.inlet_velocity``),
        derived.

    Notes
    -----
    A problem is immutable (a frozen dataclass): ``dataclasses.replace(problem, ...)``
    makes a changed one. ``state``, ``neighbor_fn`` and ``neighbors`` are filled in at
    construction and carried over by ``replace``: pass ``neighbors=None`` with a new
    ``state`` or ``extra_capacity`` to allocate the list afresh. The compiled
    value-and-grad functions are shared with the problems ``replace`` makes and reused
    where all they bake in is the same (the data points' positions, the horizon, the
    start state and list): new data values alone do not compile again.

    Examples
    --------
    >>> import sphjax
    >>> from sphjax import calibrate as cal
    >>> scene = sphjax.load("configs/pipe_bend_coarse.toml", ["geometry.resolution=4"])
    >>> st = cal.scene_stations(scene)
    >>> data = cal.read_profiles("data/sample_profiles_pipe_bend_coarse.csv", st.names)
    >>> problem = cal.Problem(scene, st, data, n_steps=20, checkpoint_every=4)
    >>> result = cal.calibrate(problem, start=dict(les_cs=0.2, les_ci=0.002),
    ...                        iterations=2, out="runs/cal")
    """

    scene: object
    stations: StationSpec
    data: ProfileData | None
    n_steps: int
    checkpoint_every: int | None = None
    state: object = None
    extra_capacity: int = 4
    rms_weight: float = 0.0
    neighbor_fn: object = None
    neighbors: object = None
    v_ref: float = dataclasses.field(init=False, repr=False, compare=False)
    open: bool = dataclasses.field(init=False, repr=False, compare=False)
    #: compiled value-and-grad functions, shared by the problems ``replace`` makes
    _compiled: dict | None = dataclasses.field(default=None, kw_only=True, repr=False,
                                               compare=False)

    def __post_init__(self):
        def put(name, value):
            object.__setattr__(self, name, value)  # frozen: set once, at construction

        if self.state is None:
            put("state", self.scene.initial_state())
        if self.neighbor_fn is None:
            put("neighbor_fn", neighbors.neighbor_fn(self.scene.spec.domain,
                                                     self.scene.spec.neighbors))
        if self.neighbors is None:
            put("neighbors", self.neighbor_fn.allocate(self.state.particles.position,
                                                       extra_capacity=self.extra_capacity))
        put("v_ref", reference_velocity(self.scene))
        put("open", self.scene.spec.open is not None)
        if self._compiled is None:
            put("_compiled", {})

    def value_and_grad(self, names: Sequence[str]):
        """Jitted ``(theta, base, target) -> ((loss, aux), d loss / d theta)`` for theta
        = log of the fields ``names`` of ``base`` and the data values ``target`` (K,);
        compiled once per problem and names (the data points' positions are baked in),
        and reused by the problems ``dataclasses.replace`` makes with the same positions
        and horizon. A theta or target of another shape is refused (ValueError) before
        anything is compiled, and so is a problem without data."""
        names = (names,) if isinstance(names, str) else tuple(names)
        if self.data is None:
            raise ValueError(NO_DATA)
        key = self._baked(names)
        if key not in self._compiled:
            loss = make_loss(self)
            self._compiled[key] = on_devices(self.scene, jax.jit(jax.value_and_grad(
                lambda th, base, target: loss(from_theta(th, base, names), target),
                has_aux=True)))
        fn, k = self._compiled[key], len(self.data)

        def checked(theta, base, target):
            # shapes are static; JAX's clamped indexing would set the wrong fields
            if jnp.shape(theta) != (len(names),):
                raise ValueError(f"theta has shape {jnp.shape(theta)}, expected "
                                 f"{(len(names),)} for names {names}")
            if jnp.shape(target) != (k,):
                raise ValueError(f"target has shape {jnp.shape(target)}, expected {(k,)} "
                                 f"for the {k} points of problem.data")
            return fn(theta, base, target)

        return checked

    def _baked(self, names: tuple) -> tuple:
        """What the value-and-grad of ``names`` holds as constants: all but the data
        values (a traced argument). Objects by identity: the cached function keeps the
        problem that compiled it, and so them, alive."""
        d = self.data
        arrays = () if d is None else (d.station, d.direction, d.r, d.vrms)
        points = None if d is None else (tuple(d.names), *(
            None if a is None else (np.asarray(a).dtype.str, np.shape(a),
                                    np.asarray(a).tobytes()) for a in arrays))
        return (names, points, self.n_steps, self.checkpoint_every, self.rms_weight,
                *map(id, (self.scene, self.stations, self.state, self.neighbor_fn,
                          self.neighbors)))


def spin_up(scene, steps: int, state=None):
    """State after ``steps`` undifferentiated steps from ``state`` (default: the
    scene's initial state), run by ``Runner`` in chunks of ``run.chunk_steps``."""
    state = scene.initial_state() if state is None else state
    if steps <= 0:
        return state
    chunk = math.gcd(int(steps), int(scene.config["run"]["chunk_steps"]))
    runner = rollout.Runner(scene.spec, chunk_steps=chunk,
                            devices=scene.config["run"]["devices"])
    return runner.run(scene.params, state, float("inf"), max_steps=int(steps))


def run_statistics(problem: Problem, params: Params, state=None, nbrs=None):
    """(end state, end neighbour list, accumulators) of one horizon (differentiable),
    from ``state`` / ``nbrs`` (default: the problem's)."""
    st = problem.stations
    state = problem.state if state is None else state
    nbrs = problem.neighbors if nbrs is None else nbrs
    acc0 = diagnostics.Accumulators.zeros(st, state.particles.position.dtype)
    return rollout.simulate(problem.scene.spec, problem.neighbor_fn, params, state,
                            nbrs, problem.n_steps,
                            checkpoint_every=problem.checkpoint_every,
                            observe=diagnostics.make_observer(st), acc=acc0,
                            sample_every=st.sample_every)


def make_loss(problem: Problem) -> Callable:
    """``loss(params, target=None) -> (rmse, aux)``; aux = dict(overflow, samples, status,
    profiles (S, 2, M) of v/v_B). ``target`` (K,) overrides ``problem.data.v``."""

    def loss(params: Params, target=None, state=None, nbrs=None):
        end, nbrs, acc = run_statistics(problem, params, state, nbrs)
        v_b = params.inlet_velocity if problem.open else problem.v_ref
        value = profile_rmse(problem.stations, acc, v_b, problem.data, problem.rms_weight,
                             target)
        return value, dict(overflow=nbrs.did_buffer_overflow, samples=acc.count,
                           status=end.status,
                           profiles=mean_profiles(problem.stations, acc, v_b))

    return loss


def window_value_and_grad(problem: Problem, names: Sequence[str]):
    """Jitted ``(theta, base, target, state, nbrs) -> ((loss, aux), grad)``: the horizon
    starts from a traced ``state`` (e.g. a spin-up snapshot), so one compilation serves
    every window. ``nbrs`` must have the problem's capacity (``problem.neighbors.update``).
    """
    loss = make_loss(problem)
    names = tuple(names)
    return on_devices(problem.scene, jax.jit(jax.value_and_grad(
        lambda th, base, target, state, nbrs: loss(from_theta(th, base, names), target,
                                                    state, nbrs), has_aux=True)))


def on_devices(scene, fn):
    """``fn`` traced and run on the scene's ``run.devices`` (the list's rows split over
    them, ``sphjax.sharding``); ``fn`` itself on one device."""
    mesh = sharding.mesh_for(scene.config["run"]["devices"])
    if mesh is None:
        return fn

    def on_mesh(*args):
        with sharding.using(mesh):
            return fn(*args)

    return on_mesh


def synthetic_data(problem: Problem, params: Params, names=("les_cs", "les_ci")):
    """Twin-experiment data: the model's own v/v_B at every station node (both
    diameters) at ``params``, or at the points of ``problem.data`` when it has data.
    Returns them (a problem is immutable): ``problem = dataclasses.replace(problem,
    data=synthetic_data(problem, truth))``. Uses the problem's compiled value-and-grad,
    which that problem reuses (no extra compilation).

    Parameters
    ----------
    problem : Problem
        The problem whose horizon makes the data (its ``data`` may be None).
    params : Params
        The "true" parameters, e.g. ``scene.params._replace(les_cs=0.12)``.
    names : sequence of str
        The fields the problem's value-and-grad is compiled for (the ones to fit).

    Returns
    -------
    ProfileData
        The synthetic points.
    """
    if problem.data is None:
        n = len(problem.stations.names)
        problem = dataclasses.replace(problem, data=data_from_profiles(
            problem.stations, np.zeros((n, 2, problem.stations.grid))))
    (_, aux), _ = problem.value_and_grad(names)(to_theta(params, names), params,
                                                jnp.asarray(problem.data.v))
    _check_aux(aux, 0)
    prof = np.asarray(aux["profiles"])
    v = prof[problem.data.station, problem.data.direction]
    return dataclasses.replace(
        problem.data, v=np.asarray([np.interp(x, problem.stations.nodes, row)
                                    for x, row in zip(problem.data.r, v, strict=True)]))


def compiled_memory(problem: Problem, names: Sequence[str] = ("les_cs", "les_ci"),
                    grad: bool = True) -> dict:
    """XLA's memory accounting (bytes) of the compiled loss (``grad=False``) or its
    value-and-grad: temp (scratch: the reverse pass's residuals), args, out, peak = sum.
    Compiles, does not run; on one device (``run.devices`` is not applied)."""
    loss = make_loss(problem)
    base = problem.scene.params

    def f(th, tg):
        return loss(from_theta(th, base, names), tg)[0]

    fn = jax.jit(jax.value_and_grad(f) if grad else f)
    m = fn.lower(to_theta(base, names), jnp.asarray(problem.data.v)).compile() \
        .memory_analysis()
    t, a, o = m.temp_size_in_bytes, m.argument_size_in_bytes, m.output_size_in_bytes
    return dict(temp=t, args=a, out=o, peak=t + a + o)
