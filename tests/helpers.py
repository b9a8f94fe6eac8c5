"""Shared helpers for the tests (analytic references live in sphjax.analytic), and the
hard-case harness of issue 7: ``run_case`` runs a scene measuring a ``Record`` after every
chunk, ``assert_stable`` and ``assert_density`` check the criteria (tests/test_hard_cases.py,
tests/test_bend.py)."""

from __future__ import annotations

import contextlib
import dataclasses
import importlib.util
import logging
from pathlib import Path

import jax
import numpy as np

import sphjax
from sphjax import open_boundary
from sphjax.state import Kind, flowing

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"


def load_script(relative: str):
    """Import a script of the repository (e.g. ``benchmarks/bench_throughput.py``) as a module."""
    path = ROOT / relative
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@contextlib.contextmanager
def compile_log():
    """XLA's compile log inside the block (``jax.log_compiles``): yields a list that fills
    with a message ("Finished XLA compilation of jit(NAME) ...") for each program
    compiled."""
    finished = []
    handler = logging.Handler()
    handler.emit = lambda record: (finished.append(record.getMessage())
                                   if record.getMessage().startswith("Finished XLA compilation")
                                   else None)
    logger = logging.getLogger("jax")
    level = logger.level
    logger.addHandler(handler)
    logger.setLevel(logging.WARNING)
    try:
        with jax.log_compiles():
            yield finished
    finally:
        logger.removeHandler(handler)
        logger.setLevel(level)


def load(name: str, *overrides: str) -> sphjax.Scene:
    return sphjax.load(CONFIGS / f"{name}.toml", list(overrides))


def fluid(state):
    p = state.particles
    f = np.asarray(p.kind) == Kind.FLUID
    return {k: np.asarray(getattr(p, k))[f] for k in ("position", "velocity", "density", "mass")}


def assert_open_counts(counts):
    """Particle counts of an open scene, one row per measurement (``np.bincount`` of the
    kinds, the start first): walls and the inflow zone keep theirs, and fluid + outflow +
    parked slots stay constant (the reservoir only moves particles between them)."""
    counts = np.asarray(counts)
    for k in (Kind.WALL, Kind.INFLOW):
        assert np.all(counts[:, k] == counts[0, k]), Kind(k).name
    moving = counts[:, Kind.FLUID] + counts[:, Kind.OUTFLOW] + counts[:, Kind.PARKED]
    assert np.all(moving == moving[0])


# --- the hard-case harness ---------------------------------------------------------------

DENSITY_TOL = 0.01  # |rho - rho0| / rho0
DENSITY_FRACTION = 0.999  # of the fluid particles


@dataclasses.dataclass
class Record:
    """Per-chunk measurements of a run (one entry per chunk end, the start included)."""

    step: list = dataclasses.field(default_factory=list)
    time: list = dataclasses.field(default_factory=list)
    finite: list = dataclasses.field(default_factory=list)  # every leaf of the state
    density_ok: list = dataclasses.field(default_factory=list)  # fraction within 1 %
    density_dev: list = dataclasses.field(default_factory=list)  # max |rho/rho0 - 1|
    kinetic: list = dataclasses.field(default_factory=list)  # fluid kinetic energy (J)
    counts: list = dataclasses.field(default_factory=list)  # particles of each Kind
    through_wall: list = dataclasses.field(default_factory=list)  # fluid beyond a wall
    fluid_mass: list = dataclasses.field(default_factory=list)  # kg, FLUID kind only
    booked: list = dataclasses.field(default_factory=list)  # M0 + mass_in - mass_out
    mass_out: list = dataclasses.field(default_factory=list)  # net kg out of the outlet
    extra: list = dataclasses.field(default_factory=list)  # the test's own probe

    def arrays(self, name):
        return np.asarray(getattr(self, name))


def outside_walls(scene, state) -> int:
    """Fluid particles beyond a wall plane: the tank's walls (left, right, bottom, lid) or
    the region the open boundaries allow; 0 for periodic boxes, which have no walls."""
    p = state.particles
    moving = np.asarray(flowing(p.kind))
    if scene.spec.open is not None:
        inside = np.asarray(open_boundary.contained(scene.spec, p.position))
        return int(np.sum(moving & ~inside))
    planes = scene.layout.wall_plane
    x = np.asarray(p.position)
    if "left" in planes:
        beyond = (x[:, 0] <= planes["left"]) | (x[:, 0] >= planes["right"])
        beyond |= x[:, 1] <= planes["bottom"]
        if "top" in planes:
            beyond |= x[:, 1] >= planes["top"]
        return int(np.sum(moving & beyond))
    if "bottom" in planes:  # periodic channel
        return int(np.sum(moving & ((x[:, 1] <= planes["bottom"])
                                    | (x[:, 1] >= planes["top"]))))
    return 0


def measure(scene, state, rec: Record, m0: float, probe=None):
    """Append the criteria of ``state`` to ``rec``."""
    p = state.particles
    kind = np.asarray(p.kind)
    fluid = kind == Kind.FLUID
    rho0 = float(scene.params.rho0)
    dev = np.abs(np.asarray(p.density)[fluid] / rho0 - 1.0)
    v = np.asarray(p.velocity)[fluid]
    m = np.asarray(p.mass)
    rec.step.append(int(state.step))
    rec.time.append(float(state.time))
    rec.finite.append(all(bool(np.isfinite(np.asarray(a)).all())
                          for a in jax.tree.leaves(state)))
    rec.density_ok.append(float(np.mean(dev < DENSITY_TOL)))
    rec.density_dev.append(float(dev.max()))
    rec.kinetic.append(float(0.5 * np.sum(m[fluid] * np.sum(v**2, axis=-1))))
    rec.counts.append(np.bincount(kind, minlength=len(Kind)))
    rec.through_wall.append(outside_walls(scene, state))
    rec.fluid_mass.append(float(np.sum(m[fluid])))
    rec.booked.append(m0 + float(state.mass_in) - float(state.mass_out))
    rec.mass_out.append(float(state.mass_out))
    if probe is not None:
        rec.extra.append(probe(scene, state))


def run_case(scene, steps: int, chunk: int = 50, probe=None, phases=None, t_end=None,
             runner=None):
    """Run ``scene`` for ``steps`` steps (whole chunks) or to ``t_end`` (default its
    ``time.end_time``), whichever comes first, measuring after every chunk.

    phases: [(steps, params), ...] to change ``Params`` during the run (one compiled
    runner for all of them); default one phase of ``steps`` with the scene's params.
    runner: a ``sphjax.Runner`` to use (e.g. one that samples stations); default one of
    ``chunk`` steps per chunk for the scene.
    Returns (state, record, error): ``error`` is the ``SimulationError`` if a guard
    stopped the run (its last good state is then measured too), else None."""
    phases = [(steps, scene.params)] if phases is None else phases
    state = scene.initial_state()
    p0 = scene.particles
    m0 = float(np.sum(np.asarray(p0.mass)[np.asarray(p0.kind) == Kind.FLUID]))
    rec = Record()
    measure(scene, state, rec, m0, probe)
    runner = sphjax.Runner(scene.spec, chunk_steps=chunk) if runner is None else runner
    t_end = scene.end_time if t_end is None else t_end
    for n, params in phases:
        try:
            state = runner.run(params, state, t_end, max_steps=n,
                               on_chunk=lambda s: measure(scene, s, rec, m0, probe))
        except sphjax.SimulationError as err:
            measure(scene, err.state, rec, m0, probe)
            return err.state, rec, err
    return state, rec, None


def assert_stable(rec: Record, steps: int, closed: bool = True):
    """No NaN/inf, nobody through a wall, particle count conserved, ``steps`` steps run.

    closed: the number of FLUID particles itself is constant (no open boundaries);
    otherwise every slot keeps a valid kind, walls and the inflow zone keep their counts
    and the fluid mass equals the start plus the inlet minus the outlet bookings."""
    assert all(rec.finite), "NaN/inf"
    assert max(rec.through_wall) == 0, f"through a wall: {max(rec.through_wall)}"
    counts = rec.arrays("counts")
    # a slot with a kind outside the enum would add a column to the bincount
    assert counts.shape[1] == len(Kind), f"invalid kinds: {counts.shape[1]} columns"
    if closed:
        assert np.all(counts[:, Kind.FLUID] == counts[0, Kind.FLUID])
    else:
        assert_open_counts(counts)
        np.testing.assert_allclose(rec.fluid_mass, rec.booked, rtol=1e-5)
    assert rec.step[-1] >= steps, f"ran {rec.step[-1]} of {steps} steps"


def density_summary(rec: Record) -> str:
    i = int(np.argmin(rec.density_ok))
    return (f"worst fraction within 1 %: {rec.density_ok[i]:.4f} at step {rec.step[i]}; "
            f"max |rho/rho0 - 1| {max(rec.density_dev):.4f}")


def assert_density(rec: Record):
    assert min(rec.density_ok) >= DENSITY_FRACTION, density_summary(rec)
