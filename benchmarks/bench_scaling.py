"""Cost per particle-step against the particle count (issue 27's linear scaling).

    python benchmarks/bench_scaling.py [--sides 20 31 48 64 100] [--steps 44] [--rounds 3]

The 3D periodic Taylor-Green box of ``bench_paired.py`` (support 3 dx, viscosity +
summation_density + periodic, the defaults otherwise) at ``--sides``^3 particles, float32
with x64 off, as users run. Its time step scales with the spacing, so a particle moves
the same fraction of the skin a step at every size and the list is rebuilt every ~11
steps at each: every size runs the same ``--steps`` a chunk (the default, 44, holds about
four rebuilds), so the timed chunks hold the rebuilds in the same proportion. A chunk
that holds fewer steps than a rebuild interval may hold none, and reads cheaper.

Every size's chunk is compiled ahead of time (``lower().compile()``, timed apart) and
run one chunk to warm up; then ``--rounds``
rounds time one chunk of every size in turn, so that the host's drift falls on every
size alike. Printed per size: the median s/step and us per particle-step with their
spread over the rounds, and each round's cost against the same round's smallest size,
whose median over the rounds is the scaling figure (1 = linear).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
sys.path.insert(0, str(ROOT))


def prepared(side: int, steps: int):
    """(n, compile s, advance) for the box at ``side``^3: ``advance()`` runs one chunk of
    ``steps`` steps from the state the last left and returns its wall time."""
    import jax
    from bench_paired import _box

    import sphjax

    scene, state = _box(sphjax, side)
    runner = sphjax.Runner(scene.spec, chunk_steps=steps)
    runner.allocate(state)
    t0 = time.perf_counter()
    runner.compile(scene.params, state)  # the chunk's compile alone, as bench_gpu.py
    compile_s = time.perf_counter() - t0
    state = runner.advance(scene.params, state, 1e9)  # the warm-up chunk
    jax.block_until_ready(state)
    box = {"state": state}

    def advance():
        t0 = time.perf_counter()
        box["state"] = runner.advance(scene.params, box["state"], 1e9)
        jax.block_until_ready(box["state"])
        return time.perf_counter() - t0

    return scene.particles.n, compile_s, advance, runner


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--sides", type=int, nargs="+", default=[20, 31, 48, 64, 100])
    ap.add_argument("--steps", type=int, default=44)
    ap.add_argument("--rounds", type=int, default=3)
    a = ap.parse_args(argv)
    if a.steps < 1 or a.rounds < 1 or min(a.sides) < 1:
        ap.error("--sides, --steps and --rounds must be positive")
    import jax

    print(f"devices: {jax.devices()}, x64 {jax.config.jax_enable_x64}; float32; "
          f"{a.steps} steps a chunk, {a.rounds} rounds", flush=True)
    sides = sorted(set(a.sides))
    cases = {}
    for side in sides:
        n, compile_s, advance, runner = prepared(side, a.steps)
        cases[side] = dict(n=n, compile_s=compile_s, advance=advance, runner=runner, us=[])
        print(f"prepared {side}^3 = {n:,}: compile {compile_s:.1f} s", flush=True)
    for r in range(a.rounds):
        for side in sides:
            c = cases[side]
            c["us"].append(c["advance"]() / (a.steps * c["n"]) * 1e6)
        print(f"round {r + 1}: " + ", ".join(f"{s}^3 {cases[s]['us'][-1]:.2f} us"
                                           for s in sides), flush=True)
    small = cases[sides[0]]["us"]
    print("| N | compile (s) | s/step | us per particle-step (min-max) | against the "
          f"{cases[sides[0]]['n']:,} box, per round (min-max) | reallocations |")
    print("| --- | --- | --- | --- | --- | --- |")
    for side in sides:
        c = cases[side]
        us = c["us"]
        against = [u / s for u, s in zip(us, small, strict=True)]
        print(f"| {c['n']:,} | {c['compile_s']:.1f} | {statistics.median(us) * c['n'] / 1e6:.4f}"
              f" | {statistics.median(us):.2f} ({min(us):.2f}-{max(us):.2f}) | "
              f"{statistics.median(against):.2f} ({min(against):.2f}-{max(against):.2f}) | "
              f"{c['runner'].reallocations} |", flush=True)


if __name__ == "__main__":
    main()
