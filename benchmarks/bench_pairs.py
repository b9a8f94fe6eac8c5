"""Each pair once against both ends, in the engine (``neighbors.pairs``, issue 27).

    python benchmarks/bench_pairs.py [--side 31] [--steps 60] [--rounds 3]
        [--layouts once both once:blocked both:blocked] [--block-rows 16384]

On ``bench_paired``'s periodic Taylor-Green box (viscosity + summation_density +
periodic, support 3 dx, fixed dt; float32, x64 off, as users run), one process:

1. ``--steps``-step chunks from the lattice, list rebuilds included, with each of the
   ``--layouts`` (``neighbors.pairs = "once"`` or ``"both"``, ``:blocked`` for the rates
   in blocks of ``--block-rows`` rows; default: once and both, whole-list) alternated
   ``--rounds`` times (compile and the first chunk timed apart): s/step and the median
   ratio of each layout to the first with its range;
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


def with_pairs(spec, once: bool, blocked: bool = False, block_rows: int = 16384):
    return dataclasses.replace(spec, neighbors=dataclasses.replace(
        spec.neighbors, once=once, blocked=blocked, block_rows=block_rows))


def layout(spec, name: str, block_rows: int):
    """The spec of a layout name: "once" or "both", optionally ":blocked"."""
    pairs, _, blocked = name.partition(":")
    if pairs not in ("once", "both") or blocked not in ("", "blocked"):
        raise SystemExit(f"--layouts: {name!r}; accepted: once, both, once:blocked, "
                         "both:blocked")
    return with_pairs(spec, pairs == "once", blocked == "blocked", block_rows)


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
    ap.add_argument("--layouts", nargs="+", default=["once", "both"])
    ap.add_argument("--block-rows", type=int, default=16384)
    a = ap.parse_args(argv)
    scene, state = _box(sphjax, a.side)
    params = scene.params
    kinds = {name: layout(scene.spec, name, a.block_rows) for name in a.layouts}
    first_kind = a.layouts[0]
    runners, last = {}, None
    for name, spec in kinds.items():
        runner = sphjax.Runner(spec, chunk_steps=a.steps)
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
    print(f"\n{state.particles.n:,} particles, {a.steps}-step chunks with their rebuilds")
    for name, t in per_step.items():
        print(f"{name}: median {statistics.median(t):.4f} s/step "
              f"({', '.join(f'{x:.4f}' for x in t)})")
    for name in kinds:
        if name != first_kind:
            ratios = [o / b for o, b in zip(per_step[name], per_step[first_kind],
                                            strict=True)]
            print(f"{name} / {first_kind} per step: {statistics.median(ratios):.3f} "
                  f"({min(ratios):.3f}-{max(ratios):.3f})")

    p = last.particles  # the disordered state after the first chunk
    n = p.n
    passes = {}
    print("\n| pairs | K | fullest row | mean row | candidate slots |")
    print("| --- | --- | --- | --- | --- |")
    for name, spec in kinds.items():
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
    for name in kinds:
        if name != first_kind:
            r = [o / b for o, b in zip(t[(name, "rates")], t[(first_kind, "rates")],
                                       strict=True)]
            print(f"{name} / {first_kind} rates pass: {statistics.median(r):.3f} "
                  f"({min(r):.3f}-{max(r):.3f})")


if __name__ == "__main__":
    main()
