"""Marginal peak RSS per particle between two 3D periodic boxes (issue 27's host bound).

    python benchmarks/bench_rss.py [--sides 31 48] [--blocked auto true false]

Each run is a fresh process (float32, x64 off): the box of ``bench_paired`` at SIDE^3
particles, one chunk of 10 steps (compile included), then its peak resident set size.
The marginal cost is (RSS_b - RSS_a) / (N_b - N_a), which leaves out the fixed cost of
the interpreter, JAX and the compiled programs. Also prints the s/step of a second chunk,
so the time cost of blocked rates is seen beside their memory.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def one(side: int, blocked: str) -> dict:
    import jax

    sys.path.insert(0, str(ROOT / "benchmarks"))
    sys.path.insert(0, str(ROOT))
    import bench_paired

    import sphjax

    scene, state = bench_paired._box(sphjax, side, {"true": True, "false": False}.get(
        blocked, blocked))
    runner = sphjax.Runner(scene.spec, chunk_steps=10)
    state = runner.advance(scene.params, state, 1e9)
    jax.block_until_ready(state)
    t0 = time.perf_counter()
    state = runner.advance(scene.params, state, 1e9)
    jax.block_until_ready(state)
    return dict(side=side, n=scene.particles.n, blocked=scene.spec.neighbors.blocked,
                s_per_step=(time.perf_counter() - t0) / 10,
                rss=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--sides", type=int, nargs=2, default=[31, 48])
    ap.add_argument("--blocked", nargs="+", default=["auto", "true"])
    ap.add_argument("--one", nargs=2, metavar=("SIDE", "BLOCKED"))
    a = ap.parse_args(argv)
    if a.one:
        print(json.dumps(one(int(a.one[0]), a.one[1])))
        return
    env = dict(os.environ, JAX_ENABLE_X64="0")
    print("| neighbors.blocked | N | peak RSS (GB) | s/step | marginal B/particle |")
    print("| --- | --- | --- | --- | --- |")
    for blocked in a.blocked:
        rows = []
        for side in a.sides:
            out = subprocess.run([sys.executable, __file__, "--one", str(side), blocked],
                                 env=env, capture_output=True, text=True, check=True)
            rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
        lo, hi = rows
        marginal = (hi["rss"] - lo["rss"]) / (hi["n"] - lo["n"])
        for r in rows:
            print(f"| {blocked} ({r['blocked']}) | {r['n']:,} | {r['rss'] / 1e9:.2f} | "
                  f"{r['s_per_step']:.3f} | {marginal:,.0f} |", flush=True)


if __name__ == "__main__":
    main()
