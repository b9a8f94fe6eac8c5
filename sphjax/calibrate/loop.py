"""The optimiser loop of the calibration: optax (Adam by default) on log-parameters
clipped to bounds, a tqdm bar, an atomic ``calibration.npz`` checkpoint (resume), and
``history.csv`` / ``history.png`` (``outputs``) at the end; it stops before a non-finite
loss or gradient reaches the optimiser."""

from __future__ import annotations

import dataclasses
import math
import os
import tempfile
import time
import zipfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from sphjax.calibrate.outputs import HISTORY, PLOT, plot_history, write_history
from sphjax.state import Params

if TYPE_CHECKING:
    from sphjax.calibrate.loss import Problem

#: default bounds (lower, upper) of the calibrated parameters, in their own units
DEFAULT_BOUNDS = {"les_cs": (0.01, 0.5), "les_ci": (1e-5, 0.05), "nu": (1e-8, 1e-3),
                  "inlet_velocity": (1e-4, 10.0), "les_filter": (0.1, 4.0)}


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


def save_state(path: Path, theta, opt_state, history: list, names: Sequence[str],
               problem: dict | None = None):
    """Atomic npz with theta, the optax state leaves, the history and ``problem``
    (``problem_digest``) (write, then rename in the same directory)."""
    problem = problem or {}
    leaves = jax.tree.leaves(opt_state)
    arrays = {f"opt_{i}": np.asarray(x) for i, x in enumerate(leaves)}
    keys = sorted({k for row in history for k in row}) if history else []
    table = np.asarray([[row.get(k, np.nan) for k in keys] for row in history], float)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".calibration-", suffix=".npz")
    os.close(fd)
    try:
        np.savez(tmp, theta=np.asarray(theta), names=np.asarray(list(names)),
                 history=table.reshape(len(history), len(keys)),
                 history_keys=np.asarray(keys), n_leaves=len(leaves),
                 problem_keys=np.asarray(list(problem), dtype=str),
                 problem=np.asarray(list(problem.values()), dtype=str), **arrays)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def load_state(path: Path, names: Sequence[str], opt_state_like, problem=None):
    """(theta, opt_state, history) from ``save_state``; the names must match, and so
    must ``problem`` (``problem_digest``) the problem saved, where both are known."""
    from sphjax.checkpoint import why_unreadable

    try:
        with np.load(path, allow_pickle=False) as z:
            saved = tuple(str(n) for n in z["names"])
            leaves = [z[f"opt_{i}"] for i in range(int(z["n_leaves"]))]
            keys = [str(k) for k in z["history_keys"]]
            history = [dict(zip(keys, map(float, row), strict=True)) for row in z["history"]]
            for row in history:
                row["iteration"] = int(row["iteration"])
            theta = z["theta"]
            saved_problem = {str(k): str(v) for k, v in zip(
                z["problem_keys"], z["problem"], strict=True)} \
                if "problem" in z.files else None  # none before they were saved
    except (OSError, KeyError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise ValueError(f"{path}: unreadable calibration checkpoint ("
                         f"{why_unreadable(exc)}); move it away to start afresh") from None
    if saved != tuple(names):
        raise ValueError(f"{path}: calibrates {saved}, this run {tuple(names)}")
    differ = [part for part, value in (problem or {}).items()  # the parts both record
              if part in (saved_problem or {}) and saved_problem[part] != value]
    if differ:
        raise ValueError(f"{path}: the calibration there is of another problem ("
                         f"{', '.join(differ)} differ{'s' if len(differ) == 1 else ''}); "
                         f"give another --out, or move {path.name} away to start afresh")
    treedef = jax.tree.structure(opt_state_like)
    like = jax.tree.leaves(opt_state_like)
    opt_state = jax.tree.unflatten(treedef, [jnp.asarray(a, b.dtype)
                                             for a, b in zip(leaves, like, strict=True)])
    return jnp.asarray(theta), opt_state, history


def problem_digest(problem: Problem, start: dict | None, learning_rate: float,
                   optimizer=None) -> dict[str, str]:
    """What a calibration's checkpoint resumes only into, by part (a short digest each,
    named as ``sphjax calibrate`` sets it): the scene (its config, less where outputs go
    and how the run is split), the data, the horizon, its start state (the step it
    starts at: the spin-up), the start values and the learning rate. Not the iterations
    (more of them continue a calibration) or the checkpointing of the horizon."""
    import hashlib
    import json

    def digest(*parts) -> str:
        h = hashlib.sha256()
        for part in parts:
            h.update(part.encode() if isinstance(part, str) else
                     np.ascontiguousarray(np.asarray(part)).tobytes())
        return h.hexdigest()[:16]

    cfg = {k: v for k, v in problem.scene.config.items() if k != "output"}
    cfg["run"] = {k: v for k, v in cfg.get("run", {}).items()
                  if k not in ("devices", "chunk_steps")}
    d = problem.data
    data = () if d is None else (json.dumps(list(d.names)), d.station, d.direction, d.r,
                                 d.v, *(() if d.vrms is None else (d.vrms,)))
    return {
        "the scene (its file, --set)": digest(json.dumps(cfg, sort_keys=True, default=str)),
        "the data (--data)": digest(*data),
        "the horizon (--steps)": f"{problem.n_steps} steps, rms weight {problem.rms_weight}",
        # its step, not its bits: a spin-up's round-off follows the devices it ran on
        "the start state (--spinup-steps)": f"step {int(problem.state.step)}",
        "the start values (--start)": json.dumps(sorted((start or {}).items()), default=float),
        "the learning rate (--lr)": repr(float(learning_rate)) if optimizer is None
        else "an optimiser of the caller's",
    }


def default_optimizer(learning_rate: float = 0.15, decay: float = 0.85):
    """optax Adam (b1 = 0.5) with the rate ``learning_rate`` x ``decay``^k, in log space."""
    import optax
    return optax.adam(optax.exponential_decay(learning_rate, 1, decay), b1=0.5)


def calibrate(problem: Problem, names: Sequence[str] | str = ("les_cs", "les_ci"),
              start: dict | None = None, iterations: int = 50, optimizer=None,
              learning_rate: float = 0.15, bounds: dict | None = None,
              out: str | Path | None = None, resume: bool = True, progress: bool = True,
              stop_after: int | None = None, truth: dict | None = None,
              overwrite: bool = False) -> Result:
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
        Scene, stations, data and horizon; its ``data`` must be set (``read_profiles``,
        or ``synthetic_data`` for a twin experiment).
    names : sequence of str, or str
        ``Params`` fields to fit (default the LES constants ``les_cs``, ``les_ci``); a
        string is one field. Each needs bounds (``DEFAULT_BOUNDS`` or ``bounds``).
    start : dict, optional
        ``{field: value}`` to start from (default: the scene's values). A fitted field's
        value must be > 0 and within its bounds; other fields are set as given.
    iterations : int
        Total iterations, resumed ones included.
    optimizer : optax.GradientTransformation, optional
        Default ``default_optimizer(learning_rate)``.
    learning_rate : float
        Initial rate of the default optimiser, in log space.
    bounds : dict, optional
        ``{field: (low, high)}`` updating ``DEFAULT_BOUNDS``, 0 < low < high.
    out : str or Path, optional
        Output directory (``calibration.npz``, ``history.csv``, ``history.png``); made
        if missing.
    resume : bool
        Continue from ``out``'s checkpoint if there is one. With False, a checkpoint in
        ``out`` is refused unless ``overwrite``.
    progress : bool
        Show a progress bar.
    stop_after : int, optional
        Stop after this many iterations of this call.
    truth : dict, optional
        Known values, drawn as lines in ``history.png`` (twin experiments).
    overwrite : bool
        Start over in an ``out`` that holds a calibration (whatever ``resume`` says),
        removing its checkpoint, ``history.csv`` and ``history.png`` first; without it,
        ``resume=False`` on such an ``out`` is refused and nothing is written.

    Returns
    -------
    Result
        Final parameters, values and history.

    Raises
    ------
    ValueError
        Before anything is compiled or written: an argument is not one ``calibrate``
        accepts (the message names it and what it accepts), ``problem.data`` is None,
        ``out`` is a file or holds a calibration not to be resumed or overwritten, or
        the checkpoint there is of another problem.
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

    names, start = check_arguments(names, start, bounds, out, resume, overwrite, problem)
    opt = optimizer or default_optimizer(learning_rate)
    out = None if out is None else Path(out)
    digest = problem_digest(problem, start, learning_rate, optimizer)
    base, (lo, hi), theta, opt_state, history = _start(problem, names, start, bounds, opt,
                                                       out, resume, digest, overwrite)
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
            save_state(out / CHECKPOINT, theta, opt_state, history, names, digest)
    bar.close()
    if out is not None and history:
        write_history(out, history, names)
        plot_history(out, history, names, truth)
    return Result(from_theta(theta, base, names), history, np.exp(np.asarray(theta)))


def _start(problem: Problem, names: tuple, start: dict | None, bounds: dict | None, opt,
           out: Path | None, resume: bool, digest: dict | None = None,
           overwrite: bool = False):
    """Where ``calibrate`` starts: (base params, (lower, upper) log bounds, theta,
    optimiser state, history), from the scene's parameters updated by ``start`` or from
    ``out``'s checkpoint (``resume``); creates ``out`` (and empties it of an earlier
    calibration with ``overwrite``)."""
    base = problem.scene.params
    if start:
        base = base._replace(**{k: jnp.asarray(v, getattr(base, k).dtype)
                                for k, v in start.items()})
    lo, hi = log_bounds(names, bounds)
    theta = jnp.clip(to_theta(base, names), lo, hi)
    opt_state = opt.init(theta)
    history: list = []
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        if resume and not overwrite and (out / CHECKPOINT).exists():
            theta, opt_state, history = load_state(out / CHECKPOINT, names, opt_state,
                                                   digest)
        elif overwrite:  # no file of the calibration before stays beside the new one's
            for name in (CHECKPOINT, HISTORY, PLOT):
                (out / name).unlink(missing_ok=True)
    return base, (lo, hi), theta, opt_state, history


#: what ``calibrate`` says of a problem without data
NO_DATA = ("problem.data is None: give measured data (calibrate.read_profiles) or a twin "
           "experiment's (dataclasses.replace(problem, data=calibrate.synthetic_data("
           "problem, truth)))")


def check_arguments(names, start=None, bounds=None, out=None, resume: bool = True,
                    overwrite: bool = False, problem: Problem | None = None,
                    cli: bool = False) -> tuple[tuple, dict]:
    """``calibrate``'s arguments checked before anything is compiled or written, also
    by ``sphjax calibrate`` (``cli``: the messages name its options). Returns (names as
    a tuple, start as a dict); raises ValueError naming the argument and what it
    accepts."""
    opt = dict(names="--params", start="--start", out="--out") if cli else \
        dict(names="names", start="start", out="out")
    fields = ", ".join(Params._fields)
    if problem is not None and problem.data is None:
        raise ValueError(NO_DATA)
    names = (names,) if isinstance(names, str) else tuple(names)  # a name, not its letters
    if not names:
        raise ValueError(f"{opt['names']}: none given; fit one or more of {fields}")
    unknown = [n for n in names if n not in Params._fields]
    if unknown:
        raise ValueError(f"{opt['names']}: {unknown} are not Params fields (one of {fields})")
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise ValueError(f"{opt['names']}: {twice} given more than once")
    bounds = _by_field(bounds, "bounds", "bounds", "(low, high)")
    for k, b in bounds.items():
        try:
            low, high = map(float, b)
        except (TypeError, ValueError):
            low = high = math.nan
        if not 0 < low < high:  # NaN fails too
            raise ValueError(f"bounds {k}={b!r}: expected (low, high) with 0 < low < high")
        bounds[k] = (low, high)
    b = dict(DEFAULT_BOUNDS, **bounds)
    unbounded = [n for n in names if n not in b]
    if unbounded and cli:
        raise ValueError(f"--params: {unbounded} have no bounds to fit within; the command "
                         f"fits {', '.join(DEFAULT_BOUNDS)} (from Python, "
                         "calibrate(..., bounds={name: (low, high)}) fits others)")
    if unbounded:
        raise ValueError(f"names: {unbounded} have no bounds to fit within (defaults: "
                         f"{', '.join(DEFAULT_BOUNDS)}); pass bounds={{name: (low, high)}}")
    start = _by_field(start, "start", opt["start"], "value")
    if problem is not None:  # the scene's values of those not started elsewhere
        for n in names:
            value = np.asarray(getattr(problem.scene.params, n))
            low, high = b[n]
            inside = value.ndim == 0 and _within(float(value), low, high)
            if n not in start and not inside:
                raise ValueError(f"names: the scene's {n} = {value} is outside the bounds "
                                 f"({low:g}, {high:g}) of the fit (it would be clipped to "
                                 f"them); start={{{n!r}: value}} within them, or "
                                 f"bounds={{{n!r}: (low, high)}} around it")
    for n in names:
        if n not in start:
            continue
        try:
            v = float(start[n])
        except (TypeError, ValueError):
            raise ValueError(f"{opt['start']} {n}={start[n]!r}: expected a number") from None
        low, high = b[n]
        if not v > 0:  # the fit is on log(v); 0 became the lower bound, < 0 NaN
            raise ValueError(f"{opt['start']} {n}={v:g}: a fitted value must be > 0 (the "
                             f"fit is on its logarithm, within ({low:g}, {high:g}))")
        if not _within(v, low, high):  # it was clipped to them silently
            wider = f"bounds={{{n!r}: (low, high)}}"
            raise ValueError(f"{opt['start']} {n}={v:g}: outside the bounds ({low:g}, "
                             f"{high:g}) of the fit; " + (
                                 f"from Python, calibrate(..., {wider}) widens them" if cli
                                 else f"{wider} widens them"))
    if out is not None:
        out = Path(out)
        there = next((p for p in (out, *out.parents) if p.exists()), None)
        if there is not None and not there.is_dir():
            if there != out:
                raise ValueError(f"{opt['out']}: {out}: {there} is a file, not a directory")
            raise ValueError(f"--out {out}: File exists, not a directory" if cli
                             else f"out: {out} is a file, not a directory")
        if not resume and not overwrite and (out / CHECKPOINT).exists():
            raise ValueError(f"{out / CHECKPOINT} holds {_what_is(out / CHECKPOINT)}; "
                             f"resume=True continues it, overwrite=True starts over in "
                             f"{out}, or give another out")
    return names, start


def _by_field(given, argument: str, named: str, value: str) -> dict:
    """``given`` (None, or a ``{field: value}`` mapping) as a dict whose keys are
    ``Params`` fields; ``named``: what the messages call the argument."""
    if not isinstance(given or {}, Mapping):
        raise ValueError(f"{argument}: expected a dict {{field: {value}}}, not "
                         f"{type(given).__name__}")
    unknown = [k for k in (given or {}) if k not in Params._fields]
    if unknown:
        raise ValueError(f"{named}: {unknown} are not Params fields (one of "
                         f"{', '.join(Params._fields)})")
    return dict(given or {})


def _within(value: float, low: float, high: float) -> bool:
    """``low <= value <= high`` to float32 round-off (a float32 scene value on a bound,
    0.01 as float32 is 0.0099999998, is on it)."""
    return low * (1 - 1e-6) <= value <= high * (1 + 1e-6)


def _what_is(path: Path) -> str:
    """'a calibration of N iterations', or what else the checkpoint file is."""
    try:
        with np.load(path, allow_pickle=False) as z:
            n = len(z["history"])
    except (OSError, KeyError, ValueError, zipfile.BadZipFile, EOFError):
        return "a file that is no readable calibration checkpoint"
    return f"a calibration of {n} iteration{'' if n == 1 else 's'}"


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
