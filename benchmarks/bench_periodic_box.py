"""Throughput of the core step on a 3D periodic box (a benchmark, not a test).

    python benchmarks/bench_periodic_box.py [--sizes 8000 32000 128000] [--repeats 3]

Float32 runs with x64 off, as users run it (``--dtypes float32 float64`` adds float64
rows, with x64 turned on after the float32 ones). For each size and dtype: compile time
(first call of a jitted chunk) apart from run time,
median over ``--repeats`` timed chunks of particle-steps/s and pair interactions/s (each
pair within the support counted once per step). Then the cost of each effect at the
middle size, float32: the step with all effects against the step without that one, and
with the artificial_stress remedy added (a negative share: what adding it costs).
"""

from __future__ import annotations

import argparse
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

import sphjax
from sphjax.profiling import time_chunks


def box_scene(n_target: int, dtype: str, effects=("viscosity", "shifting", "periodic")):
    side = max(8, round(n_target ** (1 / 3)))
    return sphjax.from_dict({
        "scene": {"geometry": "periodic_box", "dimension": 3, "effects": list(effects)},
        "fluid": {"rho0": 1000.0, "nu": 1e-3, "c0": 20.0, "v_max": 1.0},
        "geometry": {"size": [1.0, 1.0, 1.0], "resolution": side},
        "initial": {"jitter": 0.1},
        "time": {"end_time": 1e9},
        "run": {"dtype": dtype},
    })


def measure(scene, steps: int, repeats: int):
    runner = sphjax.Runner(scene.spec, chunk_steps=steps)
    state = scene.initial_state()
    rng = np.random.default_rng(0)
    state = state._replace(particles=state.particles._replace(velocity=jnp.asarray(
        rng.normal(scale=0.05, size=state.particles.velocity.shape), state.time.dtype)))
    t0 = time.perf_counter()
    state = runner.advance(scene.params, state, 1e9)
    jax.block_until_ready(state)
    first = time.perf_counter() - t0
    state, times = time_chunks(runner, scene.params, state, repeats)
    run = statistics.median(times)
    p = state.particles.position
    nbr = runner.neighbors.idx
    d = p[jnp.arange(p.shape[0])[:, None]] - p[jnp.minimum(nbr, p.shape[0] - 1)]
    d = d - jnp.round(d)  # unit periodic box
    within = (jnp.sum(d**2, -1) < scene.spec.h**2) & (nbr < p.shape[0])
    mean_nbrs = float(jnp.sum(within)) / p.shape[0]
    n = scene.particles.n
    return dict(n=n, compile=first - run, run=run, steps=steps,
                psps=n * steps / run, pairs=0.5 * mean_nbrs * n * steps / run,
                neighbors=mean_nbrs, capacity=int(nbr.shape[1]))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[8000, 32000, 128000])
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--dtypes", nargs="+", default=["float32"], choices=["float32", "float64"],
                    help="float64 rows turn x64 on (after the float32 rows)")
    args = ap.parse_args()
    print(f"devices: {jax.devices()}; h = 3 dx (Wendland C2 support), dense jax-md list, "
          f"Verlet, effects viscosity+shifting+periodic")
    print("| N | dtype | mean neighbours | compile (s) | s/step | particle-steps/s | "
          "pair interactions/s |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for dtype in args.dtypes:  # float32 first, with x64 off as users run it
        if dtype == "float64":
            jax.config.update("jax_enable_x64", True)
        for n in args.sizes:
            r = measure(box_scene(n, dtype), args.steps, args.repeats)
            print(f"| {r['n']} | {dtype} | {r['neighbors']:.1f} | {r['compile']:.1f} | "
                  f"{r['run'] / r['steps']:.4f} | {r['psps']:.3g} | {r['pairs']:.3g} |",
                  flush=True)
    n = args.sizes[len(args.sizes) // 2]
    full = ("viscosity", "shifting", "periodic")
    base = measure(box_scene(n, "float32", full), args.steps, args.repeats)["run"]
    print(f"\ncost of each effect at N ~ {n}, float32 (all effects: "
          f"{base / args.steps * 1e3:.1f} ms/step)")
    print("| effect removed | ms/step | share of the full step |")
    print("| --- | --- | --- |")
    for effect in ("viscosity", "shifting"):
        rest = tuple(e for e in full if e != effect)
        t = measure(box_scene(n, "float32", rest), args.steps, args.repeats)["run"]
        print(f"| {effect} | {t / args.steps * 1e3:.1f} | {(base - t) / base * 100:.0f} % |",
              flush=True)
    for effect in ("artificial_stress",):  # a remedy, off unless named: the cost of adding it
        t = measure(box_scene(n, "float32", full + (effect,)), args.steps, args.repeats)["run"]
        print(f"| {effect} (added) | {t / args.steps * 1e3:.1f} | "
              f"{(base - t) / base * 100:.0f} % |", flush=True)


if __name__ == "__main__":
    main()
