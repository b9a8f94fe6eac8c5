"""Skin and row capacity chosen by measurement (issue 27, "no wasted slots").

    python benchmarks/bench_skin.py [--cases box bend] [--rounds 3]
        [--settings 0.5:1.25 0.3:1.25 0.3:1.1 0.2:1.1]

For each case (``bench_paired``'s 31^3 periodic Taylor-Green box, 60 steps, and
``configs/bend_re43000_cpu.toml``, 30 steps) and each setting ``skin_over_dx:
capacity_multiplier``, in one process (float32, x64 off, as users run): the pairs within
h and within h + skin per particle, the row capacity K, the neighbour rebuilds counted
inside the scan, whether the list overflowed, the compile time (the first run's time less
a timed run's) and the per-step time. The settings are alternated ``--rounds`` times from
the same warmed state; the per-step time of each is quoted as a ratio to the first
setting's in the same round (median and range), since this machine's absolute times drift.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("JAX_ENABLE_X64", "0")
sys.path.insert(0, str(Path(__file__).resolve().parent))

STEPS = {"box": 60, "bend": 30}


def scene_for(case: str, skin: float, mult: float):
    from bench_paired import ROOT, _box

    import sphjax

    over = {"neighbors": {"skin_over_dx": skin, "capacity_multiplier": mult}}
    if case == "box":
        import dataclasses

        scene, state = _box(sphjax)
        nb = dataclasses.replace(scene.spec.neighbors, skin=skin * scene.spec.dx,
                                 capacity_multiplier=mult)
        return dataclasses.replace(scene.spec, neighbors=nb), scene.params, state
    scene = sphjax.load(ROOT / "configs" / "bend_re43000_cpu.toml",
                        [f"neighbors.{k}={v}" for k, v in over["neighbors"].items()])
    return scene.spec, scene.params, scene.initial_state()


def counted_chunk(spec, nf, steps: int):
    """Jitted ``steps`` steps that also count the rebuilds (the reference positions
    change exactly when the list is rebuilt)."""
    import jax
    import jax.numpy as jnp

    from sphjax.step import make_step

    step = make_step(spec, nf)

    def chunk(params, state, nbrs):
        def body(carry, _):
            s, nb, count = carry
            s, new = step(params, (s, nb), jnp.inf)
            moved = jnp.any(new.reference_position != nb.reference_position)
            return (s, new, count + moved.astype(jnp.int32)), None

        (state, nbrs, count), _ = jax.lax.scan(body, (state, nbrs, jnp.int32(0)), None,
                                               length=steps)
        return state, nbrs, count

    return jax.jit(chunk)


def pair_counts(spec, position, nbrs):
    """(pairs within h, pairs within h + skin) per particle, and K."""
    import numpy as np

    from sphjax.neighbors import gather_pairs, make_space

    disp, _ = make_space(spec.domain)
    pairs = gather_pairs(nbrs.idx, position, disp)
    r = np.asarray(pairs.r)[np.asarray(pairs.mask)]
    n = position.shape[0]
    return (np.count_nonzero(r < spec.h) / n,
            np.count_nonzero(r < spec.h + spec.neighbors.skin) / n, nbrs.idx.shape[1])


def prepare(case: str, setting: str) -> dict:
    import jax

    from sphjax.neighbors import neighbor_fn

    skin, mult = (float(v) for v in setting.split(":"))
    spec, params, state = scene_for(case, skin, mult)
    nf = neighbor_fn(spec.domain, spec.neighbors)
    nbrs = nf.allocate(state.particles.position)
    chunk = counted_chunk(spec, nf, STEPS[case])
    t0 = time.perf_counter()
    warm, nbrs_w, _ = jax.block_until_ready(chunk(params, state, nbrs))
    first = time.perf_counter() - t0
    within_h, within_skin, k = pair_counts(spec, warm.particles.position, nbrs_w)
    return dict(setting=setting, chunk=chunk, params=params, state=warm, nbrs=nbrs_w,
                first=first, within_h=within_h, within_skin=within_skin, k=k, times=[],
                rebuilds=None, overflow=False, n=state.particles.n)


def timed(p: dict, steps: int) -> float:
    import jax

    t0 = time.perf_counter()
    state, nbrs, count = jax.block_until_ready(p["chunk"](p["params"], p["state"], p["nbrs"]))
    run = time.perf_counter() - t0
    p["rebuilds"] = int(count)
    p["overflow"] = p["overflow"] or bool(nbrs.did_buffer_overflow)
    p["status"] = int(state.status)
    return run / steps


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--cases", nargs="+", default=["box", "bend"], choices=list(STEPS))
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--settings", nargs="+",
                    default=["0.5:1.25", "0.3:1.25", "0.3:1.1", "0.2:1.1"])
    a = ap.parse_args(argv)
    for case in a.cases:
        runs = [prepare(case, s) for s in a.settings]
        steps = STEPS[case]
        for _ in range(a.rounds):
            for p in runs:
                p["times"].append(timed(p, steps))
        base = runs[0]["times"]
        print(f"{case}: N {runs[0]['n']}, {steps} steps a run, {a.rounds} rounds")
        print("| skin / dx : capacity | pairs within h | within h + skin | K | rebuilds "
              "| overflow | compile (s) | s/step (median) | vs first, median "
              "(range) |")
        print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
        for p in runs:
            ratios = [t / b for t, b in zip(p["times"], base, strict=True)]
            print(f"| {p['setting']} | {p['within_h']:.1f} | {p['within_skin']:.1f} | "
                  f"{p['k']} | {p['rebuilds']} / {steps} | {p['overflow']} | "
                  f"{p['first'] - steps * statistics.median(p['times']):.1f} | "
                  f"{statistics.median(p['times']):.3f} | "
                  f"{statistics.median(ratios):.3f} ({min(ratios):.3f}-{max(ratios):.3f}) |",
                  flush=True)


if __name__ == "__main__":
    main()
