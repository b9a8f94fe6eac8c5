"""Differentiable calibration of the LES constants (C_s, C_I, ...) against station profiles.

Pieces, each a small function:

* ``read_profiles`` / ``write_profiles``: the profile CSV of the bend diagnostics,
  columns ``station,direction,r_over_D,v_over_vB[,vrms_over_vB]``; ``direction`` is
  ``horizontal`` (inner -> outer wall) or ``vertical`` (bottom -> top), r/D in
  [-0.5, 0.5], velocities normalised by the bulk speed v_B.
* ``mean_profiles`` / ``profile_rmse``: the time-averaged streamwise velocity along both
  diameters of every station straight from the running sums (``diagnostics.Accumulators``,
  on device, differentiable) and the RMSE of v/v_B at the data points (linear
  interpolation in r/D).
* ``Problem`` / ``make_loss``: the loss as a function of the ``Params`` pytree, through
  ``sphjax.simulate`` with the station observer and checkpointed chunks.
* ``calibrate``: optax (Adam by default) on log-parameters clipped to bounds, a tqdm bar,
  an atomic ``calibration.npz`` checkpoint (resume), ``history.csv`` and ``history.png``.

Stations: the bend scene brings its own (``Scene.stations``); a periodic box gets one
plane "mid" through the box centre normal to x (``box_stations``), used by the small
shear-wave scene of the tests (``configs/shear_les.toml``).
"""

from __future__ import annotations

import csv
import dataclasses
import math
import os
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from sphjax import diagnostics, neighbors, rollout
from sphjax.diagnostics import Accumulators, StationSpec, Statistics
from sphjax.state import Params

DIRECTIONS = ("horizontal", "vertical")
REQUIRED_COLUMNS = ("station", "direction", "r_over_D", "v_over_vB")
RMS_COLUMN = "vrms_over_vB"
#: default bounds (lower, upper) of the calibrated parameters, in their own units
DEFAULT_BOUNDS = {"les_cs": (0.01, 0.5), "les_ci": (1e-5, 0.05), "nu": (1e-8, 1e-3),
                  "inlet_velocity": (1e-4, 10.0), "les_filter": (0.1, 4.0)}


class DataError(ValueError):
    """A profile data file is malformed; the message names the file and the line."""


@dataclasses.dataclass(frozen=True)
class ProfileData:
    """Measured profile points (numpy). station: (K,) index into ``names``; direction:
    (K,) 0 horizontal, 1 vertical; r: (K,) r/D; v: (K,) v/v_B; vrms: (K,) v_rms/v_B or
    None; names: the station names of the scene the indices refer to."""

    station: np.ndarray
    direction: np.ndarray
    r: np.ndarray
    v: np.ndarray
    vrms: np.ndarray | None
    names: tuple[str, ...]
    source: str = ""

    def __len__(self) -> int:
        return len(self.r)


# ----------------------------------------------------------------------------- data files

def _number(text: str, where: str, column: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise DataError(f"{where}: column {column}: {text!r} is not a number") from None
    if not math.isfinite(value):
        raise DataError(f"{where}: column {column}: {text!r} is not finite (NaN or inf)")
    return value


def read_profiles(path: str | Path, station_names: Sequence[str]) -> ProfileData:
    """Read a profile CSV; every row must name a station of ``station_names``.

    Parameters
    ----------
    path : str or Path
        A CSV with the header ``station,direction,r_over_D,v_over_vB`` and optionally
        ``vrms_over_vB``; lines starting with ``#`` are comments. ``direction`` is
        ``horizontal`` (inner -> outer wall) or ``vertical`` (bottom -> top), r/D in
        [-0.5, 0.5], velocities divided by the bulk velocity v_B.
    station_names : sequence of str
        The scene's station names (``scene_stations(scene).names``).

    Returns
    -------
    ProfileData
        The points, with station indices into ``station_names``.

    Raises
    ------
    DataError
        A missing column, an unknown station, a bad direction, a value that is not a
        finite number or r/D outside the pipe; the message names the file and line.

    Examples
    --------
    >>> import sphjax
    >>> from sphjax import calibrate as cal
    >>> scene = sphjax.load("configs/pipe_bend_coarse.toml", ["geometry.resolution=4"])
    >>> data = cal.read_profiles("data/sample_profiles_pipe_bend_coarse.csv",
    ...                          cal.scene_stations(scene).names)
    """
    path = Path(path)
    names = tuple(station_names)
    try:
        text = path.read_text()
    except OSError as exc:
        raise DataError(f"{path}: cannot read ({exc.strerror})") from None
    rows = csv.reader(line for line in text.splitlines() if not line.lstrip().startswith("#"))
    header = next(rows, None)
    if header is None:
        raise DataError(f"{path}: empty file (expected the header "
                        f"{','.join(REQUIRED_COLUMNS)}[,{RMS_COLUMN}])")
    header = [h.strip() for h in header]
    missing = [c for c in REQUIRED_COLUMNS if c not in header]
    if missing:
        raise DataError(f"{path}: line 1: missing column(s) {', '.join(missing)}; the header "
                        f"must hold {','.join(REQUIRED_COLUMNS)}[,{RMS_COLUMN}], got "
                        f"{','.join(header)}")
    col = {c: header.index(c) for c in header}
    has_rms = RMS_COLUMN in col
    lines = [i + 1 for i, line in enumerate(text.splitlines())
             if not line.lstrip().startswith("#")][1:]
    st, dr, r, v, rms = [], [], [], [], []
    for line_no, row in zip(lines, rows, strict=False):
        if not row or all(not c.strip() for c in row):
            continue
        where = f"{path}: line {line_no}"
        if len(row) != len(header):
            raise DataError(f"{where}: {len(row)} fields, the header has {len(header)}")
        name = row[col["station"]].strip()
        if name not in names:
            raise DataError(f"{where}: unknown station {name!r}; the scene has "
                            f"{', '.join(names)}")
        direction = row[col["direction"]].strip()
        if direction not in DIRECTIONS:
            raise DataError(f"{where}: direction {direction!r} must be 'horizontal' or "
                            "'vertical'")
        x = _number(row[col["r_over_D"]], where, "r_over_D")
        if abs(x) > 0.5 + 1e-9:
            raise DataError(f"{where}: r_over_D = {x:g} lies outside the pipe [-0.5, 0.5]")
        st.append(names.index(name))
        dr.append(DIRECTIONS.index(direction))
        r.append(x)
        v.append(_number(row[col["v_over_vB"]], where, "v_over_vB"))
        if has_rms:
            rms.append(_number(row[col[RMS_COLUMN]], where, RMS_COLUMN))
    if not r:
        raise DataError(f"{path}: no data rows after the header")
    return ProfileData(np.asarray(st, np.int32), np.asarray(dr, np.int32), np.asarray(r),
                       np.asarray(v), np.asarray(rms) if has_rms else None, names, str(path))


def write_profiles(path: str | Path, stats: Statistics, stations: Sequence[str] | None = None,
                   directions: Sequence[str] = DIRECTIONS) -> Path:
    """Write the mean (and rms) profiles of ``stats`` in the format ``read_profiles``
    reads; nodes outside the fluid (NaN) are left out.

    Parameters
    ----------
    path : str or Path
        The CSV to write.
    stats : Statistics
        Station statistics (``diagnostics.statistics``, or ``report.load`` of a run).
    stations : sequence of str, optional
        Stations to write (default: all of them).
    directions : sequence of str
        Diameters to write (default both, ``horizontal`` and ``vertical``).

    Returns
    -------
    Path
        ``path``.
    """
    path = Path(path)
    stations = stats.names if stations is None else stations
    with path.open("w", newline="") as f:
        out = csv.writer(f)
        out.writerow([*REQUIRED_COLUMNS, RMS_COLUMN])
        for name in stations:
            for direction in directions:
                r, v, rms = stats.profile(name, direction)
                for x, a, b in zip(r, v, rms, strict=True):
                    if np.isfinite(a) and np.isfinite(b):
                        out.writerow([name, direction, f"{x:.6f}", f"{a:.10g}", f"{b:.10g}"])
    return path


def data_from_profiles(st: StationSpec, profiles, stations: Sequence[str] | None = None,
                       directions: Sequence[str] = DIRECTIONS) -> ProfileData:
    """ProfileData at the station nodes from model profiles ``(S, 2, M)`` (synthetic data
    for twin experiments, no file round trip)."""
    prof = np.asarray(profiles)
    stations = st.names if stations is None else stations
    s, d, r, v = [], [], [], []
    for name in stations:
        for direction in directions:
            k, j = st.index(name), DIRECTIONS.index(direction)
            for x, a in zip(st.nodes, prof[k, j], strict=True):
                s.append(k)
                d.append(j)
                r.append(x)
                v.append(a)
    return ProfileData(np.asarray(s, np.int32), np.asarray(d, np.int32), np.asarray(r),
                       np.asarray(v), None, tuple(st.names), "synthetic")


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


@dataclasses.dataclass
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
        The measured points (``read_profiles``); None until ``synthetic_data`` sets it.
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
    data: ProfileData
    n_steps: int
    checkpoint_every: int | None = None
    state: object = None
    extra_capacity: int = 4
    rms_weight: float = 0.0
    neighbor_fn: object = None
    neighbors: object = None

    def __post_init__(self):
        if self.state is None:
            self.state = self.scene.initial_state()
        if self.neighbor_fn is None:
            self.neighbor_fn = neighbors.neighbor_fn(self.scene.spec.domain,
                                                     self.scene.spec.neighbors)
        if self.neighbors is None:
            self.neighbors = self.neighbor_fn.allocate(self.state.particles.position,
                                                       extra_capacity=self.extra_capacity)
        self.v_ref = reference_velocity(self.scene)
        self.open = self.scene.spec.open is not None
        self._compiled = {}

    def value_and_grad(self, names: Sequence[str]):
        """Jitted ``(theta, base, target) -> ((loss, aux), d loss / d theta)`` for theta
        = log of the fields ``names`` of ``base`` and the data values ``target`` (K,);
        compiled once per problem and names (the data points' positions are baked in)."""
        names = tuple(names)
        if names not in self._compiled:
            loss = make_loss(self)
            self._compiled[names] = jax.jit(jax.value_and_grad(
                lambda th, base, target: loss(from_theta(th, base, names), target),
                has_aux=True))
        return self._compiled[names]


def spin_up(scene, steps: int, state=None):
    """State after ``steps`` undifferentiated steps from ``state`` (default: the
    scene's initial state), run by ``Runner`` in chunks of ``run.chunk_steps``."""
    state = scene.initial_state() if state is None else state
    if steps <= 0:
        return state
    chunk = math.gcd(int(steps), int(scene.config["run"]["chunk_steps"]))
    runner = rollout.Runner(scene.spec, chunk_steps=chunk)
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
    return jax.jit(jax.value_and_grad(
        lambda th, base, target, state, nbrs: loss(from_theta(th, base, names), target,
                                                    state, nbrs), has_aux=True))


def synthetic_data(problem: Problem, params: Params, names=("les_cs", "les_ci")):
    """Twin-experiment data: the model's own v/v_B at every station node (both
    diameters) at ``params``; sets and returns ``problem.data``. Uses the problem's
    compiled value-and-grad (no extra compilation).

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
        The synthetic points, also stored in ``problem.data``.
    """
    if problem.data is None:
        n = len(problem.stations.names)
        problem.data = data_from_profiles(problem.stations,
                                          np.zeros((n, 2, problem.stations.grid)))
    (_, aux), _ = problem.value_and_grad(names)(to_theta(params, names), params,
                                                jnp.asarray(problem.data.v))
    _check_aux(aux, 0)
    prof = np.asarray(aux["profiles"])
    v = prof[problem.data.station, problem.data.direction]
    problem.data = dataclasses.replace(
        problem.data, v=np.asarray([np.interp(x, problem.stations.nodes, row)
                                    for x, row in zip(problem.data.r, v, strict=True)]))
    return problem.data


# ------------------------------------------------------------------ log-space parameters

def to_theta(params: Params, names: Sequence[str]):
    """log of the calibrated fields, (P,)."""
    return jnp.log(jnp.stack([jnp.asarray(getattr(params, n)) for n in names]))


def from_theta(theta, params: Params, names: Sequence[str]) -> Params:
    """``params`` with the calibrated fields set to exp(theta) (same dtype)."""
    return params._replace(**{n: jnp.exp(theta[i]).astype(getattr(params, n).dtype)
                              for i, n in enumerate(names)})


def log_bounds(names: Sequence[str], bounds: dict | None = None):
    """(lower, upper) of theta, (P,) each, from ``DEFAULT_BOUNDS`` updated by ``bounds``."""
    b = dict(DEFAULT_BOUNDS, **(bounds or {}))
    missing = [n for n in names if n not in b]
    if missing:
        raise ValueError(f"no bounds for {missing}; pass bounds={{name: (lo, hi)}}")
    lo = np.log([b[n][0] for n in names])
    hi = np.log([b[n][1] for n in names])
    return lo, hi


# ---------------------------------------------------------------------- the optimiser loop

CHECKPOINT = "calibration.npz"
HISTORY = "history.csv"
PLOT = "history.png"


@dataclasses.dataclass
class Result:
    """What ``calibrate`` returns.

    Attributes
    ----------
    params : Params
        The scene's parameters with the fitted fields at their final values.
    history : list of dict
        One dict per evaluated iteration, resumed ones included: ``iteration``,
        ``loss``, each fitted field's value, ``grad_<name>`` (d loss / d value) and
        ``wall_s``.
    theta : numpy.ndarray
        The final values of the fitted fields, in the order of ``names`` (the values
        themselves, not their logarithms).
    """

    params: Params
    history: list
    theta: np.ndarray


def save_state(path: Path, theta, opt_state, history: list, names: Sequence[str]):
    """Atomic npz with theta, the optax state leaves and the history (write, then
    rename in the same directory)."""
    leaves = jax.tree.leaves(opt_state)
    arrays = {f"opt_{i}": np.asarray(x) for i, x in enumerate(leaves)}
    keys = sorted({k for row in history for k in row}) if history else []
    table = np.asarray([[row.get(k, np.nan) for k in keys] for row in history], float)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".calibration-", suffix=".npz")
    os.close(fd)
    try:
        np.savez(tmp, theta=np.asarray(theta), names=np.asarray(list(names)),
                 history=table.reshape(len(history), len(keys)),
                 history_keys=np.asarray(keys), n_leaves=len(leaves), **arrays)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def load_state(path: Path, names: Sequence[str], opt_state_like):
    """(theta, opt_state, history) from ``save_state``; the names must match."""
    with np.load(path) as z:
        saved = tuple(str(n) for n in z["names"])
        if saved != tuple(names):
            raise ValueError(f"{path}: calibrates {saved}, this run {tuple(names)}")
        leaves = [z[f"opt_{i}"] for i in range(int(z["n_leaves"]))]
        keys = [str(k) for k in z["history_keys"]]
        history = [dict(zip(keys, map(float, row), strict=True)) for row in z["history"]]
        for row in history:
            row["iteration"] = int(row["iteration"])
        theta = z["theta"]
    treedef = jax.tree.structure(opt_state_like)
    like = jax.tree.leaves(opt_state_like)
    opt_state = jax.tree.unflatten(treedef, [jnp.asarray(a, b.dtype)
                                             for a, b in zip(leaves, like, strict=True)])
    return jnp.asarray(theta), opt_state, history


def write_history(out: Path, history: list, names: Sequence[str]) -> Path:
    """history.csv: iteration, loss, parameters, gradients (d loss / d parameter)."""
    path = out / HISTORY
    cols = ["iteration", "loss", *names, *(f"grad_{n}" for n in names), "wall_s"]
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for row in history:
            w.writerow([row.get(c, "") for c in cols])
    return path


def plot_history(out: Path, history: list, names: Sequence[str],
                 truth: dict | None = None) -> Path:
    """history.png: loss (log scale) and each parameter against the iteration."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    it = [r["iteration"] for r in history]
    fig, axes = plt.subplots(1, 1 + len(names), figsize=(4 * (1 + len(names)), 3.2))
    axes[0].semilogy(it, [r["loss"] for r in history], "k.-")
    axes[0].set(xlabel="iteration", ylabel="RMSE of v/v_B", title="loss")
    for ax, n in zip(axes[1:], names, strict=True):
        ax.plot(it, [r[n] for r in history], ".-")
        if truth and n in truth:
            ax.axhline(truth[n], color="r", ls="--", label="truth")
            ax.legend()
        ax.set(xlabel="iteration", title=n)
    fig.tight_layout()
    path = out / PLOT
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def default_optimizer(learning_rate: float = 0.15, decay: float = 0.85):
    """optax Adam (b1 = 0.5) with the rate ``learning_rate`` x ``decay``^k, in log space."""
    import optax
    return optax.adam(optax.exponential_decay(learning_rate, 1, decay), b1=0.5)


def calibrate(problem: Problem, names: Sequence[str] = ("les_cs", "les_ci"),
              start: dict | None = None, iterations: int = 50, optimizer=None,
              learning_rate: float = 0.15, bounds: dict | None = None,
              out: str | Path | None = None, resume: bool = True, progress: bool = True,
              stop_after: int | None = None, truth: dict | None = None) -> Result:
    """Fit ``names`` (Params fields) to ``problem.data`` by gradient descent on log values.

    The Python side of ``sphjax calibrate``. The optimiser works on theta = log(value);
    after each update theta is clipped to the log bounds. Each iteration evaluates the
    loss and its gradient at the current parameters and records them, then updates. The
    checkpoint (``out/calibration.npz``) is written atomically after every iteration, so
    a run that was stopped continues where it was when called again with the same
    ``out`` (``resume``). The default optimiser is Adam with b1 = 0.5 and a learning rate
    decaying as ``learning_rate`` x 0.85^k: the RMSE is |theta - theta*|-like near its
    minimum, where plain Adam (b1 = 0.9, constant rate) overshoots and circles for tens
    of iterations.

    Parameters
    ----------
    problem : Problem
        Scene, stations, data and horizon.
    names : sequence of str
        ``Params`` fields to fit (default the LES constants ``les_cs``, ``les_ci``).
    start : dict, optional
        ``{field: value}`` to start from (default: the scene's values).
    iterations : int
        Total iterations, resumed ones included.
    optimizer : optax.GradientTransformation, optional
        Default ``default_optimizer(learning_rate)``.
    learning_rate : float
        Initial rate of the default optimiser, in log space.
    bounds : dict, optional
        ``{field: (low, high)}`` updating ``DEFAULT_BOUNDS``.
    out : str or Path, optional
        Output directory (``calibration.npz``, ``history.csv``, ``history.png``).
    resume : bool
        Continue from ``out``'s checkpoint if there is one.
    progress : bool
        Show a progress bar.
    stop_after : int, optional
        Stop after this many iterations of this call.
    truth : dict, optional
        Known values, drawn as lines in ``history.png`` (twin experiments).

    Returns
    -------
    Result
        Final parameters, values and history.

    Raises
    ------
    NonFiniteGradient
        The loss or a gradient is NaN or inf; nothing was updated with it, and the
        history and checkpoint of the iterations before are kept in ``out``.
    RuntimeError
        The neighbour list overflowed or a guard fired inside the horizon.

    Examples
    --------
    See ``Problem``.
    """
    import optax
    from tqdm import tqdm

    names = tuple(names)
    base = problem.scene.params
    if start:
        base = base._replace(**{k: jnp.asarray(v, getattr(base, k).dtype)
                                for k, v in start.items()})
    lo, hi = log_bounds(names, bounds)
    theta = jnp.clip(to_theta(base, names), lo, hi)
    opt = optimizer or default_optimizer(learning_rate)
    opt_state = opt.init(theta)
    history: list = []
    out = None if out is None else Path(out)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        if resume and (out / CHECKPOINT).exists():
            theta, opt_state, history = load_state(out / CHECKPOINT, names, opt_state)
    value_and_grad = problem.value_and_grad(names)
    target = jnp.asarray(problem.data.v)

    @jax.jit
    def update(th, grads, state):
        updates, state = opt.update(grads, state, th)
        return jnp.clip(optax.apply_updates(th, updates), lo, hi), state

    first = len(history)
    todo = range(first, iterations)
    if stop_after is not None:
        todo = todo[:stop_after]
    bar = tqdm(todo, initial=first, total=iterations, disable=not progress, unit="it",
               desc="calibrate")
    t0 = time.perf_counter()
    for i in bar:
        (value, aux), g = value_and_grad(theta, base, target)
        _check_aux(aux, i)
        values = np.exp(np.asarray(theta))
        _check_finite(i, names, values, float(value), np.asarray(g), history, out)
        # d loss / d p = d loss / d theta / p
        row = dict(iteration=i, loss=float(value), wall_s=time.perf_counter() - t0)
        row.update({n: float(values[k]) for k, n in enumerate(names)})
        row.update({f"grad_{n}": float(g[k] / values[k]) for k, n in enumerate(names)})
        history.append(row)
        bar.set_postfix_str(f"loss={float(value):.4g} " + " ".join(
            f"{n}={values[k]:.5g}" for k, n in enumerate(names)))
        theta, opt_state = update(theta, g, opt_state)
        if out is not None:
            save_state(out / CHECKPOINT, theta, opt_state, history, names)
    bar.close()
    if out is not None and history:
        write_history(out, history, names)
        plot_history(out, history, names, truth)
    return Result(from_theta(theta, base, names), history, np.exp(np.asarray(theta)))


def parse_assignments(text: str | None) -> dict:
    """'les_cs=0.2,les_ci=0.002' -> {'les_cs': 0.2, 'les_ci': 0.002}."""
    out = {}
    for part in (text or "").split(","):
        if part.strip():
            key, _, value = part.partition("=")
            if key.strip() not in Params._fields or not value:
                raise ValueError(f"--start {part!r}: expected FIELD=VALUE with FIELD one of "
                                 f"{', '.join(Params._fields)}")
            out[key.strip()] = float(value)
    return out


def main(args) -> int:
    """``sphjax calibrate`` (arguments from ``sphjax.cli``); exit status."""
    from sphjax import scene as scene_mod
    sc = scene_mod.load(args.config, list(args.set))
    names = tuple(n.strip() for n in args.params.split(",") if n.strip())
    unknown = [n for n in names if n not in Params._fields]
    if unknown:
        raise ValueError(f"--params: {unknown} are not Params fields")
    stations = scene_stations(sc)
    data = read_profiles(args.data, stations.names)
    state = spin_up(sc, args.spinup_steps)
    problem = Problem(sc, stations, data, args.steps, args.checkpoint_every, state=state)
    print(f"{sc.name}: {sc.particles.n} particles, {len(data)} data points at "
          f"{len(set(data.station.tolist()))} station(s), horizon {args.steps} steps "
          f"after {args.spinup_steps} spin-up steps, calibrating {', '.join(names)}")
    res = calibrate(problem, names, start=parse_assignments(args.start),
                    iterations=args.iterations, learning_rate=args.lr, out=args.out,
                    progress=not args.no_progress)
    last = res.history[-1] if res.history else {}
    print("done: " + ", ".join(f"{n} = {v:.6g}" for n, v in zip(names, res.theta,
                                                                  strict=True))
          + (f"; last evaluated loss {last['loss']:.4g}" if last else "")
          + f"; output {args.out}")
    return 0


class NonFiniteGradient(RuntimeError):
    """The loss or a gradient component was NaN or inf; nothing was updated with it."""


def _check_finite(i: int, names, values, loss: float, grad, history: list, out):
    """Stop before a NaN or inf reaches the optimiser (it would make theta NaN for good),
    naming the iteration, the parameters and the last good values; the history so far
    is written and the checkpoint keeps the parameters of this iteration."""
    bad = [n for n, gk in zip(names, grad, strict=True) if not np.isfinite(gk)]
    if np.isfinite(loss) and not bad:
        return
    what = "the loss" if not np.isfinite(loss) else "d loss / d " + ", ".join(bad)
    at = ", ".join(f"{n} = {v:.6g}" for n, v in zip(names, values, strict=True))
    msg = f"iteration {i}: {what} is not finite at {at}; nothing was updated"
    if history:
        last = history[-1]
        msg += (f"; the last finite iteration was {last['iteration']} (loss "
                f"{last['loss']:.6g} at " + ", ".join(f"{n} = {last[n]:.6g}" for n in names)
                + ")")
    if out is not None:
        if history:
            write_history(out, history, names)
        msg += f"; history and checkpoint kept in {out}"
    raise NonFiniteGradient(msg)


def _check_aux(aux, iteration: int):
    if bool(aux["overflow"]):
        raise RuntimeError(f"iteration {iteration}: the neighbour list overflowed inside "
                           "the differentiated horizon; raise Problem.extra_capacity")
    if int(aux["status"]) != 0:
        raise RuntimeError(f"iteration {iteration}: a guard fired in the horizon (status "
                           f"{int(aux['status'])}); the parameters left the stable range")
    if float(aux["samples"]) == 0:
        raise RuntimeError("no station samples in the horizon: n_steps is shorter than "
                           "diagnostics.sample_every or spinup")


def compiled_memory(problem: Problem, names: Sequence[str] = ("les_cs", "les_ci"),
                    grad: bool = True) -> dict:
    """XLA's memory accounting (bytes) of the compiled loss (``grad=False``) or its
    value-and-grad: temp (scratch: the reverse pass's residuals), args, out, peak = sum.
    Compiles, does not run."""
    loss = make_loss(problem)
    base = problem.scene.params

    def f(th, tg):
        return loss(from_theta(th, base, names), tg)[0]

    fn = jax.jit(jax.value_and_grad(f) if grad else f)
    m = fn.lower(to_theta(base, names), jnp.asarray(problem.data.v)).compile() \
        .memory_analysis()
    t, a, o = m.temp_size_in_bytes, m.argument_size_in_bytes, m.output_size_in_bytes
    return dict(temp=t, args=a, out=o, peak=t + a + o)
