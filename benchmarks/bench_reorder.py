"""Per-step time with the particles in cell order (``neighbors.reorder``) against the
same run without, as paired ratios in one process (a benchmark, not a test).

    python benchmarks/bench_reorder.py [--cases box box-shuffled bend bend-shuffled]
        [--rounds 3] [--steps N] [--side 31]
    python benchmarks/bench_reorder.py --memory 36

Runs as users run: float32 with x64 off. For each case two ``Runner``s, reorder off and
on, start from the same state; the first chunk of each compiles (its compile time is
reported apart, in CPU seconds: the first chunk's minus the median timed chunk's), then
``--rounds`` timed chunks alternate off, on, each continuing its own run (the two runs
are the same to round-off), so drift of the machine cancels in the per-round ratio.
Printed: s/step of each (wall clock, and the process's CPU seconds, which other jobs on
a shared machine inflate less), the median on/off ratios and their ranges, and the same
for one rates pass (``jit(make_rates(spec))``) on the start state as it is against the
state in cell order with its own list: the locality alone, without what
``neighbors.reorder`` costs (a sort and a gather of the state at every rebuild, a gather
of the list at the start and the end of each chunk).

Cases: ``box`` is the 3D periodic Taylor-Green box of ``bench_paired._box`` (``--side``^3
particles, support 3 dx, viscosity + summation_density + periodic, fixed dt), generated
lattice order (nearly cell order already); ``bend`` is ``configs/bend_re43000_cpu.toml``
from its initial state. ``-shuffled``: the same with the mobile slots randomly permuted
before the run (walls stay last), as the reservoir leaves a long open run's slots.
Chunks are ``--steps`` long (default: 60 for the box as in ``bench_paired``, the
config's ``run.chunk_steps`` = 50 for the bend). ``--memory RESOLUTION`` prints instead
the device memory per particle of a compiled chunk of the paper's bend, off and on (on:
as ``Runner`` compiles it, on a carry already in cell order), and of the runner's entry
into the cell order (once a run: its permutation of the list holds a second N x K index
array).
"""

from __future__ import annotations

import os

os.environ["JAX_ENABLE_X64"] = "0"

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import sphjax  # noqa: E402
from sphjax import reorder  # noqa: E402
from sphjax.physics.rates import make_rates  # noqa: E402

CASES = ("box", "box-shuffled", "bend", "bend-shuffled")


def start(case: str, side: int):
    """(scene, start state) of a case."""
    if case.startswith("box"):
        from bench_paired import _box

        scene, state = _box(sphjax, side)
    else:
        scene = sphjax.load(ROOT / "configs" / "bend_re43000_cpu.toml")
        state = scene.initial_state()
    if case.endswith("-shuffled"):
        n = state.particles.n
        m = n - scene.spec.wall_rows
        perm = np.r_[np.random.default_rng(0).permutation(m), np.arange(m, n)]
        state = reorder.permute(state, jnp.asarray(perm, jnp.int32))
    return scene, state


def with_reorder(spec, on: bool):
    return dataclasses.replace(spec, neighbors=dataclasses.replace(spec.neighbors,
                                                                   reorder=on))


def _timed(fn, *args, cpu: bool = False):
    """(result, wall seconds), or (result, (wall, CPU) seconds) with ``cpu``: the CPU
    time of this process (all its threads), which a machine shared with other jobs
    inflates less than the wall time."""
    t0, c0 = time.perf_counter(), time.process_time()
    out = jax.block_until_ready(fn(*args))
    wall, used = time.perf_counter() - t0, time.process_time() - c0
    return out, ((wall, used) if cpu else wall)


def rates_pass(scene, state, repeats: int):
    """Median (as-is / cell order) time of one rates pass, its range, and the times."""
    spec = scene.spec
    nf = sphjax.neighbors.neighbor_fn(spec.domain, spec.neighbors)
    perm = reorder.cell_permutation(reorder.cell_key_fn(spec), state.particles.position,
                                    state.particles.n - spec.wall_rows)
    args = {}
    for name, s in (("as_is", state), ("sorted", reorder.permute(state, perm))):
        nbrs = nf.allocate(s.particles.position)
        args[name] = (scene.params, s.particles, nbrs.idx)
    wall_k = sphjax.neighbors.wall_columns(nbrs)  # the wall rows' columns, as a step has
    rates = jax.jit(lambda p, x, idx: make_rates(spec)(p, x, idx, wall_k).acceleration)
    for name in args:
        _timed(rates, *args[name])  # compile
    t = {"as_is": [], "sorted": []}
    for _ in range(repeats):
        for name in t:
            t[name].append(_timed(rates, *args[name])[1])
    ratios = [b / a for a, b in zip(t["as_is"], t["sorted"], strict=True)]
    return (statistics.median(ratios), min(ratios), max(ratios),
            statistics.median(t["as_is"]), statistics.median(t["sorted"]))


def measure(case: str, rounds: int, steps: int | None, side: int) -> dict:
    scene, state = start(case, side)
    steps = steps or (60 if case.startswith("box") else scene.config["run"]["chunk_steps"])
    runners = {on: sphjax.Runner(with_reorder(scene.spec, on), chunk_steps=steps)
               for on in (False, True)}
    states, first, times, cpus = {}, {}, {False: [], True: []}, {False: [], True: []}
    for on, runner in runners.items():  # compile + the first chunk (CPU seconds)
        states[on], (_, first[on]) = _timed(runner.advance, scene.params, state, 1e9,
                                            cpu=True)
    ratios, cpu_ratios = [], []
    for _ in range(rounds):
        for on, runner in runners.items():
            step0 = int(states[on].step)
            states[on], (wall, used) = _timed(runner.advance, scene.params, states[on], 1e9,
                                              cpu=True)
            times[on].append(wall / (int(states[on].step) - step0))
            cpus[on].append(used / (int(states[on].step) - step0))
        ratios.append(times[True][-1] / times[False][-1])
        cpu_ratios.append(cpus[True][-1] / cpus[False][-1])
    drift = np.max(np.abs(np.asarray(states[True].particles.position)
                          - np.asarray(states[False].particles.position)))
    rp = rates_pass(scene, state, max(rounds, 3))
    med = {on: statistics.median(t) for on, t in times.items()}
    cpu = {on: statistics.median(t) for on, t in cpus.items()}
    return dict(case=case, n=state.particles.n, steps=steps, off=med[False], on=med[True],
                cpu_off=cpu[False], cpu_on=cpu[True], cpu_ratio=statistics.median(cpu_ratios),
                cpu_lo=min(cpu_ratios), cpu_hi=max(cpu_ratios),
                compile_off=first[False] - cpu[False] * steps,
                compile_on=first[True] - cpu[True] * steps,
                ratio=statistics.median(ratios), lo=min(ratios), hi=max(ratios),
                rates=rp, drift=float(drift), rounds=rounds,
                slots=int(runners[True].neighbors.idx.shape[1]))


def memory(resolution: int):
    """XLA's memory analysis (bytes per particle) of a 2-step chunk of the paper's bend
    (``configs/bend_re43000.toml`` at ``resolution``, blocked rates, 16,384-row blocks)
    with abstract arguments, reorder off and on (``bench_memory.chunk_memory``; K from an
    allocation at resolution 14)."""
    from bench_memory import chunk_memory

    def scene(res, on):
        return sphjax.load(ROOT / "configs" / "bend_re43000.toml", [
            f"geometry.resolution={res}", 'run.dtype="float32"', "neighbors.blocked=true",
            "neighbors.block_rows=16384", f"neighbors.reorder={str(on).lower()}"])

    ref = scene(14, False)
    ref_list = sphjax.neighbors.neighbor_fn(ref.spec.domain, ref.spec.neighbors).allocate(
        ref.particles.position)
    k = int(ref_list.idx.shape[1])
    print("| reorder | N | K | arguments | outputs | temporaries | aliased | total |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for on in (False, True):
        sc = scene(resolution, on)
        n = sc.particles.n
        fns = sphjax.neighbors.neighbor_fn(sc.spec.domain, sc.spec.neighbors)
        like = (fns, ref_list.set(update_fn=fns.update))
        for what, entry in [("", False), (", entering", True)][:1 + on]:
            mem = chunk_memory(sc, like, n, k, 2, entry=entry)
            per = {key: v / n for key, v in mem.items()}
            print(f"| {str(on).lower()}{what} | {n:,} | {k} | {per['argument']:,.0f} | "
                  f"{per['output']:,.0f} | {per['temp']:,.0f} | {per['alias']:,.0f} | "
                  f"{per['total']:,.0f} |", flush=True)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--cases", nargs="+", default=list(CASES), choices=CASES)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--steps", type=int, default=None, help="steps per chunk")
    ap.add_argument("--side", type=int, default=31)
    ap.add_argument("--memory", type=int, metavar="RESOLUTION",
                    help="instead: device memory per particle of the paper's bend at this "
                    "resolution, reorder off and on (compile only)")
    a = ap.parse_args(argv)
    print(f"devices: {jax.devices()}, x64 {jax.config.jax_enable_x64}; float32")
    if a.memory:
        memory(a.memory)
        return
    print("| case | N | steps/chunk | off s/step | on s/step | on/off per step (min-max) "
          "| compile off / on (CPU s) | rates pass as is / in cell order (s) | sorted/as is "
          "(min-max) |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for case in a.cases:
        r = measure(case, a.rounds, a.steps, a.side)
        q = r["rates"]
        print(f"| {case} | {r['n']} | {r['steps']} | {r['off']:.3f} | {r['on']:.3f} | "
              f"{r['ratio']:.3f} ({r['lo']:.3f}-{r['hi']:.3f}) | {r['compile_off']:.1f} / "
              f"{r['compile_on']:.1f} | {q[3]:.3f} / {q[4]:.3f} | {q[0]:.3f} "
              f"({q[1]:.3f}-{q[2]:.3f}) |", flush=True)
        print(f"|   {r['rounds']} rounds; CPU s/step off {r['cpu_off']:.3f}, on "
              f"{r['cpu_on']:.3f}, on/off {r['cpu_ratio']:.3f} ({r['cpu_lo']:.3f}-"
              f"{r['cpu_hi']:.3f}); K {r['slots']}; the two runs' positions differ by at "
              f"most {r['drift']:.1e} m at the end |", flush=True)


if __name__ == "__main__":
    main()
