"""Throughput of the full bend physics in 3D, float32 (a benchmark, not a test).

    python benchmarks/bench_throughput.py --resolutions 6 10 14 --steps 2 --repeats 3 \
        --cost-model --profile-resolution 6 --json benchmarks/throughput.json

Scene: the 90-degree pipe bend (``geometry = "pipe_bend"``, ``bend_config``) at CPU size:
D = 48 mm, Rc = 2.8 D, 1 D upstream, 6 D downstream, with every effect the turbulent bend
uses: viscosity, walls, no_slip, les, summation_density and open boundaries (inflow zone,
characteristic outflow zone, parked reservoir), symplectic stepping (two rates passes a
step). ``--resolutions`` (particles across D) set the size: 6, 14, 24 give 9,056, 55,280
and 207,824 particle slots (fluid + 3 wall layers + open zones + reservoir). Station
diagnostics (sampled every 10 steps in a production run) are not part of the timed step.

Each size runs in its own subprocess (clean peak RSS). Per size: compile time of the
scanned chunk (ahead of time, apart), the median over ``--repeats`` timed chunks of
``--steps`` steps, particle-steps/s (all slots, parked included), pair interactions/s
(each pair within the support h counted once per step, however many passes the step
makes), h/dx0, mean neighbours within h per particle (all slots, and non-parked), XLA's
``memory_analysis`` of the compiled chunk per particle (arguments + outputs + temporaries:
the device memory a step needs) and the growth of the process's max RSS per particle
(compiler included).

``--profile`` (default on) times jitted parts at ``--profile-resolution``: the neighbour
update without and with a rebuild, one rates pass (all pair terms), the pass without LES,
no_slip or summation density, and the whole step. ``--layouts`` (default on) tries there:
the jax-md sparse format, particles sorted by cell, and the blocked list and rates.
``--cost-model`` fits
t_step / N = a + b n_nb on every size but the largest plus the smallest at h/dx0 =
``--fit-h``, checks it on the largest, and extrapolates to the paper's 4,042,185 and
16,056,513 particles. ``--memory`` reports XLA's memory analysis of one rates pass, of
the pass with each of those effects removed and of a list update with its rebuild branch
(compile only). ``--json FILE`` writes every measurement.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # this checkout's sphjax, not another installed copy
    sys.path.insert(0, str(ROOT))

EFFECTS = ["viscosity", "walls", "no_slip", "les", "summation_density", "open_boundaries"]
PAPER_SIZES = (4_042_185, 16_056_513)


def bend_config(resolution: int, h_over_dx: float = 3.0, fmt: str = "dense",
                effects=EFFECTS) -> dict:
    """A CPU-sized 90-degree bend (``geometry = "pipe_bend"``): D = 48 mm, Rc = 2.8 D,
    1 D upstream, 6 D downstream, water (nu = 1.005e-6 m^2/s), bulk inflow 10.5 mm/s,
    c0 = 0.25 m/s; ``resolution`` particles across D (even). ``fmt``: 'dense', 'sparse'
    or 'blocked' (dense, ``neighbors.blocked``: list and rates in blocks of 4096 rows)."""
    return {
        "scene": {"name": "bend_bench", "geometry": "pipe_bend", "dimension": 3,
                  "effects": list(effects)},
        "fluid": {"rho0": 1000.0, "nu": 1.005e-6, "c0": 0.25, "v_max": 0.025},
        "geometry": {"diameter": 0.048, "upstream": 0.048, "downstream": 0.288,
                     "resolution": resolution,
                     "wall_layers": max(3, math.ceil(h_over_dx))},
        "open": {"inlet_velocity": 0.0105, "outflow": "characteristic"},
        "initial": {"velocity": "uniform", "amplitude": 0.0105},
        "time": {"end_time": 1e9, "scheme": "symplectic"},
        "kernel": {"h_over_dx": h_over_dx},
        "neighbors": ({"format": "dense", "blocked": True, "block_rows": 4096}
                      if fmt == "blocked" else {"format": fmt}),
        "run": {"dtype": "float32"},
    }


def scene_for(resolution: int, h_over_dx: float = 3.0, fmt: str = "dense", effects=EFFECTS):
    from sphjax.scene import from_dict

    return from_dict(bend_config(resolution, h_over_dx, fmt, effects))


def sort_by_cell(scene, cell: float):
    """Permute the particle slots into cell order (lexicographic, x slowest): neighbours
    in space become neighbours in memory. The physics does not depend on slot order,
    except that walls stay the last ``spec.wall_rows`` slots: each group is sorted apart."""
    import jax
    import numpy as np

    from sphjax.state import Kind

    pos = np.asarray(scene.particles.position)
    cells = np.floor(pos / cell).astype(np.int64)
    wall = np.asarray(scene.particles.kind) == Kind.WALL
    keys = tuple(cells[:, k] for k in reversed(range(pos.shape[1]))) + (wall,)
    order = np.lexsort(keys)  # the last key (wall) is the primary one
    scene.particles = jax.tree.map(lambda a: a[order], scene.particles)
    return scene


def measure(resolution: int, h_over_dx: float, fmt: str, sort: bool, steps: int,
            repeats: int) -> dict:
    """One size in this process: the row of the table."""
    import jax
    import jax.numpy as jnp

    from sphjax.profiling import max_rss_bytes, neighbour_stats, time_chunks, timed_runner
    from sphjax.state import Kind

    rss0 = max_rss_bytes()
    scene = scene_for(resolution, h_over_dx, fmt)
    if sort:
        sort_by_cell(scene, scene.spec.neighbors.cutoff + scene.spec.neighbors.skin)
    runner = timed_runner(scene.spec, steps)
    state = scene.initial_state()
    runner.allocate(state)
    state = runner.advance(scene.params, state, 1e9)  # compiles (timed apart) + warm-up
    jax.block_until_ready(state)
    state, times = time_chunks(runner, scene.params, state, repeats)
    run = statistics.median(times)
    n = scene.particles.n
    nb = neighbour_stats(scene.spec, state.particles, runner.neighbors, runner.order)
    mem = runner._chunk.memory
    row = dict(resolution=resolution, h_over_dx=h_over_dx, format=fmt, sorted=sort, n=n,
               n_active=int(jnp.sum(state.particles.kind != Kind.PARKED)), steps=steps,
               repeats=repeats, compile_s=runner._chunk.compile_s, run_s=run,
               step_s=run / steps, times=times, reallocations=runner.reallocations,
               capacity=int(runner.neighbors.idx.shape[-1]),
               mean_neighbours=nb["mean_neighbours"],
               mean_neighbours_active=nb["mean_neighbours_active"],
               particle_steps_per_s=n * steps / run, pairs_per_s=nb["pairs"] * steps / run,
               us_per_particle_step=run / steps / n * 1e6,
               xla_bytes_per_particle=mem["total"] / n if mem else float("nan"),
               xla_temp_bytes_per_particle=mem["temp"] / n if mem else float("nan"),
               rss_bytes_per_particle=(max_rss_bytes() - rss0) / n)
    return row


def memory_breakdown(resolution: int) -> dict:
    """XLA ``memory_analysis`` (bytes per particle) of one rates pass with every effect and
    with one effect removed, of a neighbour-list rebuild, and of the scanned chunk: where
    the device memory goes (compile only, nothing runs)."""
    import jax

    from sphjax.profiling import memory_of
    from sphjax.rollout import Runner

    scene = scene_for(resolution)
    runner = Runner(scene.spec, chunk_steps=2)
    state = scene.initial_state()
    nbrs = runner.allocate(state)
    p, n = state.particles, state.particles.n

    def per_particle(fn, *args):
        mem = memory_of(jax.jit(fn).lower(*args).compile())
        return {k: v / n for k, v in mem.items()} if mem else None

    out = dict(resolution=resolution, n=n, capacity=int(nbrs.idx.shape[-1]),
               rates=per_particle(rates_on(scene.spec, nbrs), scene.params, p, nbrs.idx),
               rebuild=per_particle(runner.neighbor_fn.update, p.position, nbrs))
    for effect in ("les", "no_slip", "summation_density"):
        fewer = scene_for(resolution, effects=[e for e in EFFECTS if e != effect])
        out[f"rates_without_{effect}"] = per_particle(rates_on(fewer.spec, nbrs), fewer.params,
                                                      p, nbrs.idx)
    return out


def rates_on(spec, nbrs):
    """``make_rates(spec)`` walking the list's wall rows as a step does (their own
    columns, ``neighbors.wall_columns``)."""
    from sphjax.neighbors import wall_columns
    from sphjax.physics.rates import make_rates

    rates, wall_k = make_rates(spec), wall_columns(nbrs)
    return lambda params, particles, idx: rates(params, particles, idx, wall_k)


def profile(resolution: int, repeats: int) -> dict:
    """Median times of jitted parts of one step at one size (dense, float32)."""
    import jax

    from sphjax.rollout import Runner, make_chunk

    scene = scene_for(resolution)
    runner = Runner(scene.spec, chunk_steps=10)
    state = scene.initial_state()
    state = runner.advance(scene.params, state, 1e9)  # a developed list and state
    nbrs, p = runner.neighbors, state.particles
    update = jax.jit(runner.neighbor_fn.update)
    rates = jax.jit(rates_on(scene.spec, nbrs))
    far = nbrs.set(reference_position=p.position + 1e3)  # every particle "moved": rebuild

    def timed(fn, *args):
        jax.block_until_ready(fn(*args))  # compile
        ts = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(fn(*args))
            ts.append(time.perf_counter() - t0)
        return statistics.median(ts)

    out = dict(resolution=resolution, n=p.n,
               update_check_s=timed(update, p.position,
                                    nbrs.set(reference_position=p.position)),
               rebuild_s=timed(update, p.position, far),
               rates_s=timed(rates, scene.params, p, nbrs.idx))
    for effect in ("les", "no_slip", "summation_density"):  # the same state, one term fewer
        fewer = scene_for(resolution, effects=[e for e in EFFECTS if e != effect])
        out[f"rates_without_{effect}_s"] = timed(jax.jit(rates_on(fewer.spec, nbrs)),
                                                 fewer.params, p, nbrs.idx)
    t_end = jax.numpy.asarray(1e9, state.time.dtype)
    chunk = make_chunk(scene.spec, runner.neighbor_fn, 10)  # Runner's donates its list
    out["step_s"] = timed(chunk, scene.params, state, nbrs, (), t_end) / 10
    moved = abs(state.particles.position - scene.particles.position).max()
    out["max_move_over_dx_10_steps"] = float(moved) / scene.spec.dx
    return out


TASKS = {"measure": measure, "profile": profile, "memory": memory_breakdown}


def in_subprocess(kind: str, **kwargs) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
    out = subprocess.run([sys.executable, __file__, "--one", json.dumps([kind, kwargs])],
                         capture_output=True, text=True, env=env, check=False)
    if out.returncode != 0:
        raise RuntimeError(f"{kind} {kwargs} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def fit_cost_model(rows):
    """Least squares of the cost per particle-step, t_step / N = a + b n_nb (s), relative
    residuals (every point weighs the same). Returns (a, b): a in s per particle-step, b in
    s per neighbour slot within the support per particle-step."""
    import numpy as np

    n = np.array([r["n"] for r in rows], float)
    nb = np.array([r["mean_neighbours"] for r in rows], float)
    cost = np.array([r["step_s"] for r in rows], float) / n
    design = np.column_stack([np.ones_like(nb), nb]) / cost[:, None]
    coef, *_ = np.linalg.lstsq(design, np.ones_like(cost), rcond=None)
    return tuple(float(c) for c in coef)


def predict(coef, n, n_nb):
    """Predicted seconds per step for N particles at n_nb neighbours each."""
    a, b = coef
    return n * (a + b * n_nb)


def row_line(r):
    return (f"| {r['n']:,} | {r['n_active']:,} | {r['h_over_dx']:g} | {r['format']} | "
            f"{'yes' if r['sorted'] else 'no'} | {r['mean_neighbours']:.1f} / "
            f"{r['mean_neighbours_active']:.1f} | {r['capacity']} | {r['compile_s']:.1f} | "
            f"{r['step_s']:.3f} | {r['particle_steps_per_s']:.3g} | {r['pairs_per_s']:.3g} | "
            f"{r['us_per_particle_step']:.2f} | {r['xla_bytes_per_particle']:.0f} | "
            f"{r['rss_bytes_per_particle']:.0f} |")


HEADER = ("| N slots | non-parked | h/dx0 | list | cell-sorted | nbrs all / non-parked | "
          "capacity | compile s | s/step | particle-steps/s | pair interactions/s | "
          "µs / particle-step | XLA B/particle | RSS B/particle |\n" + "| --- " * 14 + "|")


#: Assumed sustained memory bandwidth (bytes/s) of this CPU (2 cores, measured STREAM-like
#: figures are not available here) and of an H100 SXM (HBM3, ~3.35e12 peak, ~2.5e12
#: sustained). The GPU estimate scales the measured CPU cost by their ratio: an
#: extrapolation, not a measurement.
CPU_BANDWIDTH = 1.5e10
GPU_BANDWIDTH = 2.5e12


def cost_model_report(args, result, run, common):
    """Fit t_step / N = a + b n_nb on every size but the largest plus the smallest size at
    h/dx0 = ``--fit-h``; check on the largest; extrapolate to the paper's sizes."""
    held = result["sizes"][-1]
    fit_rows = list(result["sizes"][:-1])
    print(f"\ncost-model points at h/dx0 = {args.fit_h}:\n{HEADER}")
    for h in args.fit_h:
        row = run("measure", resolution=args.resolutions[0], h_over_dx=h, fmt="dense",
                  sort=False, **common)
        fit_rows.append(row)
        print(row_line(row), flush=True)
    coef = fit_cost_model(fit_rows)
    pred = predict(coef, held["n"], held["mean_neighbours"])
    result["cost_fit"] = fit_rows
    result["cost_model"] = dict(a=coef[0], b=coef[1], held_out_n=held["n"],
                                held_out_neighbours=held["mean_neighbours"],
                                predicted_step_s=pred, measured_step_s=held["step_s"],
                                paper={})
    print(f"\nt_step = N (a + b n_nb): a = {coef[0] * 1e6:.3g} µs, "
          f"b = {coef[1] * 1e9:.3g} ns per neighbour")
    for r in fit_rows:
        p = predict(coef, r["n"], r["mean_neighbours"])
        print(f"  fit point N = {r['n']:,}, n_nb = {r['mean_neighbours']:.1f}: predicted "
              f"{p:.3f} s, measured {r['step_s']:.3f} s ({p / r['step_s'] - 1:+.0%})")
    print(f"held out N = {held['n']:,}, n_nb = {held['mean_neighbours']:.1f}: predicted "
          f"{pred:.3f} s/step, measured {held['step_s']:.3f} s/step "
          f"({pred / held['step_s'] - 1:+.0%})")
    bpp = held["xla_bytes_per_particle"]
    for n in PAPER_SIZES:
        t = predict(coef, n, held["mean_neighbours"])
        t_gpu = t * CPU_BANDWIDTH / GPU_BANDWIDTH
        result["cost_model"]["paper"][n] = dict(cpu_step_s=t, gpu_step_s_extrapolated=t_gpu,
                                                xla_gib=bpp * n / 2**30)
        print(f"paper size N = {n:,} at n_nb = {held['mean_neighbours']:.0f}: {t:.0f} s/step "
              f"on this CPU; GPU (bandwidth-ratio extrapolation, not measured) "
              f"{t_gpu:.2f} s/step; XLA memory {bpp * n / 2**30:.0f} GiB at "
              f"{bpp:.0f} B/particle")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--resolutions", type=int, nargs="+", default=[6, 14, 24])
    ap.add_argument("--steps", type=int, default=6)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-profile", dest="profile", action="store_false")
    ap.add_argument("--no-layouts", dest="layouts", action="store_false")
    ap.add_argument("--memory", action="store_true",
                    help="memory_analysis of the rates pass per effect (compile only)")
    ap.add_argument("--cost-model", action="store_true")
    ap.add_argument("--fit-h", type=float, nargs="+", default=[2.5],
                    help="extra cost-model points (h/dx0) at the smallest size")
    ap.add_argument("--profile-resolution", type=int,
                    help="size of the profile and layout runs (default: middle)")
    ap.add_argument("--inprocess", action="store_true", help="no subprocess per size")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--one", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.one:
        kind, kwargs = json.loads(args.one)
        print(json.dumps(TASKS[kind](**kwargs)))
        return None

    def run(kind, **kwargs):
        if args.inprocess:
            return TASKS[kind](**kwargs)
        return in_subprocess(kind, **kwargs)

    import jax

    print(f"devices: {jax.devices()} ({os.cpu_count()} CPU cores); pipe bend, float32, "
          f"symplectic (2 rates passes a step), effects {'+'.join(EFFECTS)}; "
          f"{args.steps} steps a chunk, median of {args.repeats}", flush=True)
    common = dict(steps=args.steps, repeats=args.repeats)
    result = {"sizes": [], "layouts": [], "cost_fit": [], "profile": None}
    print(HEADER, flush=True)
    for r in args.resolutions:
        row = run("measure", resolution=r, h_over_dx=3.0, fmt="dense", sort=False, **common)
        result["sizes"].append(row)
        print(row_line(row), flush=True)
    mid = args.profile_resolution or args.resolutions[len(args.resolutions) // 2]
    if args.layouts:
        print(f"\nlayout changes at resolution {mid}:\n{HEADER}", flush=True)
        for fmt, sort in (("sparse", False), ("dense", True), ("blocked", False)):
            row = run("measure", resolution=mid, h_over_dx=3.0, fmt=fmt, sort=sort, **common)
            result["layouts"].append(row)
            print(row_line(row), flush=True)
    if args.profile:
        prof = run("profile", resolution=mid, repeats=args.repeats)
        result["profile"] = prof
        rest = prof["step_s"] - 2 * prof["rates_s"] - prof["update_check_s"]
        print(f"\nprofile at N = {prof['n']:,} (medians, s): full step {prof['step_s']:.3f}; "
              f"rates pass {prof['rates_s']:.3f}, two a step "
              f"({2 * prof['rates_s'] / prof['step_s']:.0%}); "
              f"neighbour update, no rebuild {prof['update_check_s']:.4f}; forced rebuild "
              f"{prof['rebuild_s']:.3f}; rest (integrate, guards, open boundaries, amortised "
              f"rebuilds) {rest:.3f}; max move in 10 steps {prof['max_move_over_dx_10_steps']:.3f}"
              f" dx (rebuild beyond half the skin, 0.25 dx)", flush=True)
        for effect in ("les", "no_slip", "summation_density"):
            t = prof[f"rates_without_{effect}_s"]
            print(f"  rates pass without {effect}: {t:.3f} s (the term costs "
                  f"{1 - t / prof['rates_s']:.0%} of the pass)", flush=True)
    if args.memory:
        mem = run("memory", resolution=mid)
        result["memory"] = mem
        print(f"\nXLA memory per particle at N = {mem['n']:,}, {mem['capacity']} slots "
              "(arguments / outputs / temporaries, bytes):")
        for key in [k for k in mem if k.startswith(("rates", "rebuild"))]:
            m = mem[key]
            print(f"  {key}: {m['argument']:.0f} / {m['output']:.0f} / {m['temp']:.0f} "
                  f"({m['temp'] / mem['capacity']:.0f} B of temporaries per slot)")
    if args.cost_model:
        cost_model_report(args, result, run, common)
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    main()
