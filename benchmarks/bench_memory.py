"""Device memory per particle of the full bend step, whole-list vs blocked (compile only).

Runs as users run: float32 with x64 off. The list is the default build
(``sphjax.cell_list``) in both variants; ``neighbors.blocked`` chooses whole-list or
blocked rates.

    python benchmarks/bench_memory.py --resolutions 6 14 24 36 60 --block-rows 4096
    python benchmarks/bench_memory.py --config configs/bend_re43000.toml --resolutions 60 \
        --block-rows 65536

For each size the bend of ``bench_throughput.bend_config`` (every effect of the Re
43,000 scene, float32, symplectic) is laid out on the host and a chunk of 2 steps is
compiled (rounded up to whole sampling intervals, each followed by the station sampling,
as ``sphjax run`` compiles a bend's chunk) with abstract arguments
(``jax.ShapeDtypeStruct``): nothing of size N is allocated on the device, so the paper's
4 M particles (resolution 60) can be analysed on a laptop. Printed: XLA's
``memory_analysis`` of the compiled chunk per particle (arguments, outputs, temporaries,
the donated list buffers that outputs reuse, and the total, arguments + outputs +
temporaries - aliased) for ``neighbors.blocked`` = false (whole-list rates) and true
(rates in blocks of ``--block-rows`` rows).

For a scene with wall rows of their own (the bends) it also prints how many of the
sorted-cell grid's columns the particles occupy, those its sorts keep cells for.

The list capacity K (slots per row) and the cell capacity are taken from a real
allocation at ``--capacity-resolution`` (default 14: K = 272, as measured at 10 and 14),
assumed not to grow with resolution. The whole-list variant needs jax-md's update
function, which is taken from an allocation on the first ``--jaxmd-sample`` particles.
This is memory, not time: see ``bench_throughput.py`` for throughput.

``--devices D``: the chunk compiled for D devices (forced CPU devices on a machine with
fewer), the state and list split by rows as a run places them and the list's rows laid
out as an allocation on D devices lays them (``sharding.row_layout``); the figures are
then one device's, per particle of the whole scene:

    python benchmarks/bench_memory.py --config configs/bend_re43000.toml --resolutions 60 \
        --block-rows 16384 --devices 4

The measured scenes have ``run.devices = D``, as a run over D devices has, so an open
scene's default reservoir takes the parked slots that make the devices divide its
particle count (``scene.even_reservoir``). ``--set KEY=VALUE`` overrides the measured
scenes' config (not the capacity's allocation; no ``neighbors.*`` keys), as ``sphjax run
--set`` does: ``--set open.reservoir=R`` sets the reservoir (then the devices may not
divide the count, and the state and list are held whole on each device).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
for p in (ROOT, ROOT / "benchmarks"):
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))


def abstract(x):
    import jax

    return jax.ShapeDtypeStruct(x.shape, x.dtype)


def occupied_columns(scene) -> str:
    """How many of the sorted-cell grid's columns (the cells along its last axis at one
    place of the others) the scene's particles occupy: a list with wall rows of its own
    keeps its sorts' cells for those only (``cell_list.Widths.columns``)."""
    import numpy as np

    from sphjax import cell_list

    nb = scene.spec.neighbors
    pos = np.asarray(scene.particles.position)
    found = cell_list.grid_for(scene.spec.domain, nb.cutoff + nb.skin, n=len(pos))
    if found is None:
        return "no sorted-cell grid"
    grid = found[0]
    ids = np.asarray(cell_list.cell_index(scene.spec.domain.box, grid)(pos)[1])
    held = len(np.unique(ids // int(grid[-1])))  # the build's own cell ids, by column
    total = int(np.prod(grid[:-1]))
    return (f"{held:,} of the grid's {total:,} columns occupied ({held / total:.0%}), "
            f"{int(np.prod(grid)) / len(pos):.1f} cells a particle")


def chunk_memory(scene, nbrs_like, n: int, k: int, steps: int, devices: int = 1,
                 entry: bool = False) -> dict:
    """memory_analysis of a ``steps``-step chunk at N = n with a K = k list (on one of
    ``devices`` devices); ``entry`` (with ``neighbors.reorder``): of the runner's entry
    into the cell order instead (``rollout.make_enter``, once a run, the list donated)."""
    import dataclasses

    import jax
    import jax.numpy as jnp
    from jax.sharding import NamedSharding, PartitionSpec

    from sphjax import sharding
    from sphjax.profiling import memory_of
    from sphjax.rollout import make_chunk, make_enter

    spec = scene.spec
    fns, nbrs = nbrs_like
    mesh = sharding.mesh_for(devices)

    def like(shape, dtype):  # split by rows as Runner.place splits them
        if mesh is None:
            return jax.ShapeDtypeStruct(shape, dtype)
        rows = len(shape) >= 1 and shape[0] == n and n % devices == 0
        where = NamedSharding(mesh, PartitionSpec(sharding.AXIS) if rows else PartitionSpec())
        return jax.ShapeDtypeStruct(shape, dtype, sharding=where)

    cap = nbrs.cell_list_capacity
    if mesh is not None and hasattr(cap, "layout"):  # as an allocation on the mesh lays it
        cap = dataclasses.replace(cap, layout=sharding.row_layout(spec.neighbors, n, devices))
    nbrs = nbrs.set(idx=like((n, k), jnp.int32),
                    reference_position=like((n, spec.dim), scene.particles.position.dtype),
                    cell_list_capacity=cap)
    state = jax.tree.map(lambda x: like(x.shape, x.dtype), scene.initial_state())
    params = jax.tree.map(lambda x: like(x.shape, x.dtype), scene.params)
    observe, every, acc = None, 1, None
    if scene.stations is not None:  # a bend samples its stations, as `sphjax run` does
        from sphjax import diagnostics

        st = scene.stations
        observe, every = diagnostics.make_observer(st), st.sample_every
        acc = jax.tree.map(lambda x: like(x.shape, x.dtype), diagnostics.Accumulators.zeros(
            st, scene.particles.position.dtype))
    steps = -(-steps // every) * every  # whole sampling intervals
    # as Runner compiles it: with neighbors.reorder, on a carry already in cell order
    ordered = bool(spec.neighbors.reorder)
    if entry:
        chunk, args = make_enter(spec, fns, donate_neighbors=True), (state, nbrs)
    else:
        chunk = make_chunk(spec, fns, steps, observe, every, donate_neighbors=True,
                           carry_order=ordered)
        args = (params, state, nbrs, acc, jnp.asarray(1e9, state.time.dtype))
        if ordered:
            args += (like((n,), jnp.int32),)
    with sharding.using(mesh):
        exe = chunk.lower(*args).compile()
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
    ap.add_argument("--devices", type=int, default=1,
                    help="compile for this many devices and report one device's memory")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a config override of the measured scenes (with --config; not of "
                    "the capacity's allocation), e.g. open.reservoir=R")
    a = ap.parse_args(argv)
    os.environ.setdefault("JAX_ENABLE_X64", "0")
    if a.devices > 1 and "host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +  # before JAX starts
                                   f" --xla_force_host_platform_device_count={a.devices}")

    from bench_throughput import bend_config

    from sphjax.neighbors import neighbor_fn
    from sphjax.scene import from_dict

    if a.set and not a.config:
        raise SystemExit("bench_memory: --set needs --config")
    for kv in a.set:
        if kv.split("=", 1)[0].strip().startswith("neighbors."):
            raise SystemExit(f"bench_memory: --set {kv}: the list's capacity comes from an "
                             "allocation without --set; neighbors.* keys are not accepted")

    def scene(res, blocked, measured=True):
        if a.config:
            from sphjax.scene import load

            # run.devices as a run over them has it: an open scene's default reservoir
            # takes the parked slots that make the devices divide its particles
            return load(a.config, [f"geometry.resolution={res}", 'run.dtype="float32"',
                                   f"neighbors.blocked={str(blocked).lower()}",
                                   f"neighbors.block_rows={a.block_rows}"]
                        + ([f"run.devices={a.devices}", *a.set] if measured else []))
        cfg = bend_config(res)
        cfg["neighbors"] = {**cfg["neighbors"], "blocked": blocked,
                            "block_rows": a.block_rows}
        cfg["run"] = {**cfg.get("run", {}), "devices": a.devices if measured else 1}
        return from_dict(cfg)

    ref = scene(a.capacity_resolution, True, measured=False)
    ref_list = neighbor_fn(ref.spec.domain, ref.spec.neighbors).allocate(ref.particles.position)
    k, cap = int(ref_list.idx.shape[1]), int(ref_list.cell_list_capacity)
    print(f"capacity from resolution {a.capacity_resolution}: K = {k} slots a row, "
          f"cell capacity {cap}; chunk of {a.steps} steps, float32; bytes per particle"
          + (f", on one of {a.devices} devices" if a.devices > 1 else ""))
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
            mem = chunk_memory(sc, (fns, small), n, k, a.steps, a.devices)
            if mem is None:
                print(f"| {res} | {n:,} | {blocked} | (no memory analysis) |")
                continue
            if blocked and sc.spec.neighbors.wall_rows:  # the grid columns the sorts hold
                print(f"(resolution {res}: {occupied_columns(sc)})", flush=True)
            per = {key: v / n for key, v in mem.items()}
            print(f"| {res} | {n:,} | {str(blocked).lower()} | {per['argument']:,.0f} | "
                  f"{per['output']:,.0f} | {per['temp']:,.0f} | {per['alias']:,.0f} | "
                  f"{per['total']:,.0f} | "
                  f"{mem['total'] / 2**30:.2f} |", flush=True)


if __name__ == "__main__":
    main()
