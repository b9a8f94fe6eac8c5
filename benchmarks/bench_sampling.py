"""The bend's station sampling: device memory and time of one sample (a benchmark, not a
test).

    python benchmarks/bench_sampling.py [--resolution 24] [--repeats 5]

Runs as users run: float32 with x64 off. ``configs/bend_re43000.toml`` at
``geometry.resolution`` is laid out, its particles given random velocities and slightly
perturbed densities, and ``sphjax.diagnostics.sample`` (every station's velocity grid
and wall taps, what a run adds to its running sums every ``diagnostics.sample_every``
steps) compiled and timed with its default blocks (``STATION_BLOCK`` particles at a
time), the same with the particle slots in a random order, and with one block of every
particle (each particle's deposit onto its 81 nodes held at once, as the sampling did
before it was blocked). Printed: XLA's temporaries per particle, the compile time and
the median time of a sample over ``--repeats``, the variants alternated; and the largest
difference from the one-block sample, relative to each output's scale.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--resolution", type=int, default=24)
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args(argv)

    import jax
    import jax.numpy as jnp
    import numpy as np

    from sphjax import diagnostics
    from sphjax.scene import load

    sc = load(ROOT / "configs" / "bend_re43000.toml",
              [f"geometry.resolution={a.resolution}", 'run.dtype="float32"'])
    st, params, p = sc.stations, sc.params, sc.particles
    n = p.n
    rng = np.random.default_rng(0)
    p = p._replace(
        velocity=jnp.asarray(rng.normal(size=p.velocity.shape), p.velocity.dtype),
        density=p.density * jnp.asarray(1 + 0.01 * rng.normal(size=n), p.density.dtype))
    # in the laid-out order each block of slots lies along a short piece of the pipe, so
    # most blocks are near no station; in a random order (as recycling and mixing
    # spread the slots over a long run) every block is near every station
    perm = rng.permutation(n)
    shuffled = jax.tree.map(lambda x: x[perm], p)
    variants = {f"blocks of {diagnostics.STATION_BLOCK:,}": (diagnostics.STATION_BLOCK, p),
                f"blocks of {diagnostics.STATION_BLOCK:,}, slots in a random order":
                    (diagnostics.STATION_BLOCK, shuffled),
                "one block (every particle at once)": (n, p)}
    print(f"bend at resolution {a.resolution}: N = {n:,}, {len(st.names)} stations, "
          f"{st.grid} x {st.grid} nodes, jax {jax.__version__}, x64 "
          f"{jax.config.jax_enable_x64}")
    fns, rows, out = {}, {}, {}
    for name, (block, q) in variants.items():
        fn = jax.jit(lambda r, s, block=block: diagnostics.sample(st, r, s, block))
        t0 = time.perf_counter()
        exe = fn.lower(params, q).compile()
        rows[name] = {"compile": time.perf_counter() - t0,
                      "temp": exe.memory_analysis().temp_size_in_bytes / n, "times": []}
        out[name] = jax.block_until_ready(fn(params, q))  # warm-up
        fns[name] = (fn, q)
    for _ in range(a.repeats):  # alternated: the host's drift falls on each alike
        for name, (fn, q) in fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn(params, q))
            rows[name]["times"].append(time.perf_counter() - t0)
    print("| sampling | temporaries (B a particle) | compile (s) | s a sample |")
    print("| --- | --- | --- | --- |")
    for name, r in rows.items():
        print(f"| {name} | {r['temp']:,.0f} | {r['compile']:.1f} | "
              f"{statistics.median(r['times']):.4f} |")
    *blocked, whole = out.values()
    diff = max(float(np.max(np.abs(np.asarray(x) - np.asarray(y)))
                   / max(float(np.max(np.abs(np.asarray(y)))), 1e-30))
               for b in blocked for x, y in zip(b, whole, strict=True))
    print(f"largest difference from the one-block sample, relative to each output's "
          f"scale: {diff:.2e}")


if __name__ == "__main__":
    main()
