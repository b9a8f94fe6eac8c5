"""Device memory per particle of the full bend step, whole-list vs blocked (compile only).

Runs as users run: float32 with x64 off. The list is the default build
(``sphjax.cell_list``) in both variants; ``neighbors.blocked`` chooses whole-list or
blocked rates.

    python benchmarks/bench_memory.py --resolutions 6 14 24 36 60 --block-rows 4096
    python benchmarks/bench_memory.py --config configs/bend_re43000.toml --resolutions 60 \
        --block-rows 65536

For each size the bend of ``bench_throughput.bend_config`` (every effect of the Re 43,000
scene, float32, symplectic) is laid out on the host and a chunk of 2 steps is compiled
with abstract arguments (``jax.ShapeDtypeStruct``): nothing of size N is allocated on the
device, so the paper's 4 M particles (resolution 60) can be analysed on a laptop. Printed:
XLA's ``memory_analysis`` of the compiled chunk per particle (arguments, outputs,
temporaries, the donated list buffers that outputs reuse, and the total, arguments +
outputs + temporaries - aliased) for ``neighbors.blocked`` = false (whole-list rates) and
true (rates in blocks of ``--block-rows`` rows).

The list capacity K (slots per row) and the cell capacity are taken from a real
allocation at ``--capacity-resolution`` (default 14: K = 272, as measured at 10 and 14),
assumed not to grow with resolution. The whole-list variant needs jax-md's update
function, which is taken from an allocation on the first ``--jaxmd-sample`` particles.
This is memory, not time: see ``bench_throughput.py`` for throughput.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
for p in (ROOT, ROOT / "benchmarks"):
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))


def abstract(x):
    import jax

    return jax.ShapeDtypeStruct(x.shape, x.dtype)


def chunk_memory(scene, nbrs_like, n: int, k: int, steps: int) -> dict:
    """memory_analysis of a ``steps``-step chunk at N = n with a K = k list."""
    import jax
    import jax.numpy as jnp

    from sphjax.profiling import memory_of
    from sphjax.rollout import make_chunk

    spec = scene.spec
    fns, nbrs = nbrs_like
    nbrs = nbrs.set(idx=jax.ShapeDtypeStruct((n, k), jnp.int32),
                    reference_position=jax.ShapeDtypeStruct((n, spec.dim),
                                                            scene.particles.position.dtype))
    state = jax.tree.map(abstract, scene.initial_state())
    params = jax.tree.map(abstract, scene.params)
    acc = None
    chunk = make_chunk(spec, fns, steps, donate_neighbors=True)  # as Runner compiles it
    exe = chunk.lower(params, state, nbrs, acc, jnp.asarray(1e9, state.time.dtype)).compile()
    return memory_of(exe)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--resolutions", type=int, nargs="+", default=[6, 14, 24, 36, 60])
    ap.add_argument("--block-rows", type=int, default=4096)
    ap.add_argument("--capacity-resolution", type=int, default=14)
    ap.add_argument("--jaxmd-sample", type=int, default=20000)
    ap.add_argument("--steps", type=int, default=2)
    ap.add_argument("--config", help="a scene TOML instead of the benchmark bend (its "
                    "geometry.resolution set from --resolutions)")
    a = ap.parse_args(argv)

    from bench_throughput import bend_config

    from sphjax.neighbors import neighbor_fn
    from sphjax.scene import from_dict

    def scene(res, blocked):
        if a.config:
            from sphjax.scene import load

            return load(a.config, [f"geometry.resolution={res}", 'run.dtype="float32"',
                                   f"neighbors.blocked={str(blocked).lower()}",
                                   f"neighbors.block_rows={a.block_rows}"])
        cfg = bend_config(res)
        cfg["neighbors"] = {**cfg["neighbors"], "blocked": blocked,
                            "block_rows": a.block_rows}
        return from_dict(cfg)

    ref = scene(a.capacity_resolution, True)
    ref_list = neighbor_fn(ref.spec.domain, ref.spec.neighbors).allocate(ref.particles.position)
    k, cap = int(ref_list.idx.shape[1]), int(ref_list.cell_list_capacity)
    print(f"capacity from resolution {a.capacity_resolution}: K = {k} slots a row, "
          f"cell capacity {cap}; chunk of {a.steps} steps, float32; bytes per particle")
    print("| resolution | N | blocked | arguments | outputs | temporaries | aliased | total | "
          "total GiB |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for res in a.resolutions:
        for blocked in (False, True):
            sc = scene(res, blocked)
            n = sc.particles.n
            fns = neighbor_fn(sc.spec.domain, sc.spec.neighbors)
            if blocked or sc.spec.neighbors.build == "cells":
                small = ref_list.set(update_fn=fns.update)
            else:  # jax-md's static functions, from an allocation on a sample
                m = min(n, a.jaxmd_sample)
                small = fns.allocate(sc.particles.position[:m])
                small = small.set(cell_list_capacity=cap, max_occupancy=k)
            mem = chunk_memory(sc, (fns, small), n, k, a.steps)
            if mem is None:
                print(f"| {res} | {n:,} | {blocked} | (no memory analysis) |")
                continue
            per = {key: v / n for key, v in mem.items()}
            print(f"| {res} | {n:,} | {str(blocked).lower()} | {per['argument']:,.0f} | "
                  f"{per['output']:,.0f} | {per['temp']:,.0f} | {per['alias']:,.0f} | "
                  f"{per['total']:,.0f} | "
                  f"{mem['total'] / 2**30:.2f} |", flush=True)


if __name__ == "__main__":
    main()
