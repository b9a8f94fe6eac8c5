"""Each pair once against both ends, in the engine (``neighbors.pairs``, issue 27).

    python benchmarks/bench_pairs.py [--side 31] [--steps 60] [--rounds 3]

On ``bench_paired``'s periodic Taylor-Green box (viscosity + summation_density +
periodic, support 3 dx, fixed dt; float32, x64 off, as users run), one process:

1. ``--steps``-step chunks from the lattice, list rebuilds included, with
   ``neighbors.pairs = "once"`` and ``"both"`` alternated ``--rounds`` times (compile and
   the first chunk timed apart): s/step and the median once / both ratio with its range;
2. on the state those steps reach (disordered, as a run is), a fresh list of each kind:
   its row width K, the fullest and the mean row, the candidate slots, and the median
   time of one rates pass and of one forced rebuild, alternated.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("JAX_ENABLE_X64", "0")
sys.path.insert(0, str(Path(__file__).resolve().parent))


def with_pairs(spec, once: bool):
    return dataclasses.replace(spec, neighbors=dataclasses.replace(spec.neighbors,
                                                                   once=once))


def timed(fn, *args):
    import jax

    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    return time.perf_counter() - t0


def main(argv=None):
    import jax
    import jax.numpy as jnp
    from bench_paired import _box

    import sphjax
    from sphjax.neighbors import neighbor_fn
    from sphjax.physics.rates import make_rates

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--side", type=int, default=31)
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--rounds", type=int, default=3)
    a = ap.parse_args(argv)
    scene, state = _box(sphjax, a.side)
    params = scene.params
    kinds = {"once": True, "both": False}
    runners, last = {}, None
    for name, once in kinds.items():
        runner = sphjax.Runner(with_pairs(scene.spec, once), chunk_steps=a.steps)
        t0 = time.perf_counter()
        last = runner.advance(params, state, 1e9)
        jax.block_until_ready(last)
        print(f"{name}: compile + first chunk {time.perf_counter() - t0:.1f} s, "
              f"K = {runner.neighbors.idx.shape[1]}, re-allocations {runner.reallocations}")
        runners[name] = runner
    per_step = {name: [] for name in kinds}
    for _ in range(a.rounds):
        for name, runner in runners.items():
            per_step[name].append(timed(runner.advance, params, state, 1e9) / a.steps)
    ratios = [o / b for o, b in zip(per_step["once"], per_step["both"], strict=True)]
    print(f"\n{state.particles.n:,} particles, {a.steps}-step chunks with their rebuilds")
    for name, t in per_step.items():
        print(f"{name}: median {statistics.median(t):.4f} s/step "
              f"({', '.join(f'{x:.4f}' for x in t)})")
    print(f"once / both per step: {statistics.median(ratios):.3f} "
          f"({min(ratios):.3f}-{max(ratios):.3f})")

    p = last.particles  # the disordered state after the first chunk
    n = p.n
    passes = {}
    print("\n| pairs | K | fullest row | mean row | candidate slots |")
    print("| --- | --- | --- | --- | --- |")
    for name, once in kinds.items():
        spec = with_pairs(scene.spec, once)
        fns = neighbor_fn(spec.domain, spec.neighbors)
        nbrs = fns.allocate(p.position)
        counts = jnp.sum(nbrs.idx < n, axis=1)
        print(f"| {name} | {nbrs.idx.shape[1]} | {int(counts.max())} | "
              f"{float(counts.mean()):.1f} | {nbrs.cell_list_capacity} |")
        rates = jax.jit(make_rates(spec))
        update = jax.jit(fns.update)
        stale = nbrs.set(reference_position=p.position + 1.0)  # forces a rebuild
        timed(rates, params, p, nbrs.idx)
        timed(update, p.position, stale)
        passes[name] = (rates, nbrs.idx, update, stale)
    t = {(name, what): [] for name in kinds for what in ("rates", "rebuild")}
    for _ in range(5):
        for name, (rates, idx, update, stale) in passes.items():
            t[(name, "rates")].append(timed(rates, params, p, idx))
            t[(name, "rebuild")].append(timed(update, p.position, stale))
    print("\n| pairs | rates pass (s) | rebuild (s) | rebuild / rates |")
    print("| --- | --- | --- | --- |")
    for name in kinds:
        r, b = (statistics.median(t[(name, w)]) for w in ("rates", "rebuild"))
        print(f"| {name} | {r:.4f} | {b:.4f} | {b / r:.2f} |")
    r = [o / b for o, b in zip(t[("once", "rates")], t[("both", "rates")], strict=True)]
    print(f"once / both rates pass: {statistics.median(r):.3f} ({min(r):.3f}-{max(r):.3f})")


if __name__ == "__main__":
    main()
