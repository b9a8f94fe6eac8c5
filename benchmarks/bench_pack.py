"""Four ways to pack a block's listed candidates into its rows (issue 27's rebuild bound).

    python benchmarks/bench_pack.py [--side 31] [--rounds 5] [--calls 20]

The sorted-cell build (``sphjax.cell_list``) tests ``width`` candidate slots a row and
packs those within reach into the row's K slots, in their order: its "place" stage,
measured at 0.85 of a rates pass on the 31^3 box (``bench_build_stages.py``). This
times that packing alone, on one block of ``neighbors.block_rows`` rows (the CPU's
default, 1,024) of ``bench_paired``'s box with each pair once: the block's K, candidate
slots and the number each row lists are the box's own list's (its first rows), the
listed slots' places among the candidates random. Each way's result is checked equal
to the build's before it is timed.

- ``scatter``: the build's way, ``cell_list.pack_rows`` (an inclusive cumulative sum of
  the mask, ``cell_list.row_cumsum``, and one flat scatter of the kept slots);
- ``search``: the same cumulative sum, then a binary search of it for each of the K
  places (log2(width) gathers of (rows, K));
- ``top_k``: ``lax.top_k`` of the listed slots' reversed places;
- ``sort``: a stable sort of each row by (not listed, place).

Float32 with x64 off. Jitted, compiled and run once before timing; the ways alternate
``--rounds`` times, each timing ``--calls`` calls; printed: ms a block (the median over
the rounds), and the median over the rounds of each round's ratio to ``scatter``, with
its range. The block is 1,024 rows, the CPU's default, on any device.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("JAX_ENABLE_X64", "0")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
sys.path.insert(0, str(ROOT))


def block_of_the_box(side: int):
    """(rows, width, K, listed per row, particle count) of the first block of the box's
    once list."""
    import numpy as np
    from bench_paired import _box

    import sphjax
    from sphjax.config import AUTO_BLOCK_ROWS_CPU

    scene, state = _box(sphjax, side)
    nf = sphjax.neighbors.neighbor_fn(scene.spec.domain, scene.spec.neighbors)
    nbrs = nf.allocate(state.particles.position)
    idx = np.asarray(nbrs.idx)
    n, k = idx.shape
    rows = min(AUTO_BLOCK_ROWS_CPU, n)
    width = int(nbrs.cell_list_capacity)
    return rows, width, k, (idx[:rows] < n).sum(axis=1), n


def ways(rows: int, width: int, k: int, n: int):
    import jax
    import jax.numpy as jnp
    import numpy as np

    from sphjax.cell_list import pack_rows, row_cumsum

    b_ix = jnp.arange(rows)[:, None]
    t = jnp.arange(width, dtype=jnp.int32)[None, :]

    def scatter(near, j, order):
        return pack_rows(near, j, order, k)

    def search(near, j, order):
        c = row_cumsum(near.astype(jnp.int32))  # the first slot whose count reaches q + 1
        want = jnp.arange(1, k + 1, dtype=jnp.int32)[None, :]
        lo = jnp.zeros((rows, k), jnp.int32)
        hi = jnp.full((rows, k), width, jnp.int32)
        flat_c = c.reshape(-1)
        for _ in range(int(np.ceil(np.log2(width + 1)))):
            mid = (lo + hi) // 2
            below = flat_c[b_ix * width + jnp.minimum(mid, width - 1)] < want
            lo, hi = jnp.where(below, mid + 1, lo), jnp.where(below, hi, mid)
        got = j.reshape(-1)[b_ix * width + jnp.minimum(lo, width - 1)]
        return jnp.where(lo < width, order[got], n)

    def top_k(near, j, order):
        key = jnp.where(near, width - t, 0).astype(jnp.float32)
        value, at = jax.lax.top_k(key, k)
        return jnp.where(value > 0, order[j.reshape(-1)[b_ix * width + at]], n)

    def sort(near, j, order):
        key = jnp.where(near, t, width + t)
        key, got = jax.lax.sort((key, j), dimension=1, num_keys=1, is_stable=True)
        return jnp.where(key[:, :k] < width, order[got[:, :k]], n)

    return {name: jax.jit(f) for name, f in
            dict(scatter=scatter, search=search, top_k=top_k, sort=sort).items()}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--side", type=int, default=31)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--calls", type=int, default=20)
    a = ap.parse_args(argv)
    import jax
    import jax.numpy as jnp
    import numpy as np

    rows, width, k, listed, n = block_of_the_box(a.side)
    rng = np.random.default_rng(0)
    near = np.zeros((rows, width), bool)
    for r, c in enumerate(listed):
        near[r, rng.choice(width, size=int(c), replace=False)] = True
    near = jnp.asarray(near)
    j = jnp.asarray(rng.integers(0, n, (rows, width)).astype(np.int32))
    order = jnp.asarray(rng.permutation(n).astype(np.int32))
    fns = ways(rows, width, k, n)
    expect = np.asarray(fns["scatter"](near, j, order))
    for name, f in fns.items():
        if not np.array_equal(np.asarray(f(near, j, order)), expect):
            raise SystemExit(f"{name}: a different packing from the build's")
    print(f"devices: {jax.devices()}, x64 {jax.config.jax_enable_x64}; the {a.side}^3 box's "
          f"first block: {rows} rows, {width} candidate slots, K {k}, "
          f"{listed.mean():.1f} listed a row (most {listed.max()})", flush=True)
    times = {name: [] for name in fns}
    for _ in range(a.rounds):
        for name, f in fns.items():
            t0 = time.perf_counter()
            for _ in range(a.calls):
                out = f(near, j, order)
            out.block_until_ready()
            times[name].append((time.perf_counter() - t0) / a.calls)
    print("| packing | ms a block, median | against scatter: median of the rounds' ratios "
          "(range) |")
    print("| --- | --- | --- |")
    for name, ts in times.items():
        ratio = [x / s for x, s in zip(ts, times["scatter"], strict=True)]
        print(f"| {name} | {1e3 * statistics.median(ts):.2f} | "
              f"{statistics.median(ratio):.2f} ({min(ratio):.2f}-{max(ratio):.2f}) |")


if __name__ == "__main__":
    main()
