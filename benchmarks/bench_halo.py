"""A list with each pair once on several devices: through its halo against every particle.

    python benchmarks/bench_halo.py [--side 32] [--devices 4] [--steps 10] [--rounds 6]
        [--window-share S] [--reorder]

The 3D periodic Taylor-Green box of ``bench_paired`` (SIDE^3 particles, the default
blocked rates on a list holding each pair once), its list allocated on ``--devices``
forced CPU devices as a run allocates it, so with a halo (``cell_list.OnceWidths``:
each device reads its own slots and a window of its neighbours'), and the same list
with the halo taken off (every device reads every particle's columns and sums into
accumulators of every particle, added over the devices): the same chunk of ``--steps``
steps compiled for each, in one process. Prints the halo, the window a device reads,
XLA's compile-time memory of each chunk on one device, compiled as a run compiles it
(the list donated; as ``bench_devices``: arguments + outputs + temporaries - aliased, in
bytes a particle of the whole scene), the compile times apart, and the chunks' s/step
alternated ``--rounds`` times (two chunks each), with the median ratio halo / every
particle and its range. ``--window-share`` sets
``sharding.WINDOW_SHARE`` (the largest share of the particles a device's window may be
for the halo to be used) for this run, to measure where the rule draws its line.
``--reorder``: the particles in cell order (``neighbors.reorder``), kept between chunks
as a ``Runner`` keeps them (``make_chunk(carry_order=True)``), and, for comparison, a
third chunk that puts the state and the list in cell order at its start and back at its
end (``reorder.enter`` / ``leave``: each rebuilds the list on several devices), as
chunks ran before the runner carried the order.

Runs as users run (float32, x64 off). The forced devices share this machine's cores,
so the times show the overheads of each way, not a speed-up.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
sys.path.insert(0, str(ROOT))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--side", type=int, default=32)
    ap.add_argument("--devices", type=int, default=4)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--window-share", type=float, default=None)
    ap.add_argument("--reorder", action="store_true")
    a = ap.parse_args(argv)
    if a.devices < 2 or a.steps < 1 or a.rounds < 1:
        ap.error("--devices must be at least 2, --steps and --rounds positive")
    os.environ.setdefault("JAX_ENABLE_X64", "0")
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +
                               f" --xla_force_host_platform_device_count={a.devices}")
    import jax
    import jax.numpy as jnp
    from bench_paired import _box

    import sphjax
    from sphjax import rollout, sharding
    from sphjax.profiling import memory_of

    if a.window_share is not None:
        sharding.WINDOW_SHARE = a.window_share
    scene, state = _box(sphjax, a.side)
    spec = scene.spec
    if a.reorder:
        import dataclasses

        spec = dataclasses.replace(spec, neighbors=dataclasses.replace(spec.neighbors,
                                                                       reorder=True))
    runner = sphjax.Runner(spec, chunk_steps=a.steps, devices=a.devices)
    runner.allocate(state)
    state = runner.place(state)
    nbrs = runner.neighbors
    n = state.particles.n
    halo = sphjax.neighbors.slot_halo(nbrs)
    if halo is None:
        raise SystemExit(f"bench_halo: the {n:,}-particle box's list on {a.devices} devices "
                         "has no halo (sharding.halo_fits): try more devices, a larger "
                         "--side or a larger --window-share")
    lists = {"halo": nbrs,
             "every particle": nbrs.set(cell_list_capacity=int(nbrs.cell_list_capacity))}
    t_end = jnp.asarray(1e9, state.time.dtype)
    fn = runner.neighbor_fn

    def chunks(carry: bool):
        # the memory as a run compiles it: the list donated (outputs aliased to it)
        return (rollout.make_chunk(spec, fn, a.steps, carry_order=carry),
                rollout.make_chunk(spec, fn, a.steps, donate_neighbors=True,
                                   carry_order=carry))

    made = {name: chunks(a.reorder) for name in lists}
    args = {name: (scene.params, state, listed, runner.acc, t_end)
            for name, listed in lists.items()}
    if a.reorder:  # the carried chunks start from a state and its list in cell order
        enter = rollout.make_enter(spec, fn)
        with sharding.using(runner.mesh):
            for name, listed in lists.items():
                ordered, entered, order = enter(state, listed)
                args[name] = (scene.params, ordered, entered, runner.acc, t_end, order)
        lists["halo, entered and left"] = nbrs
        made["halo, entered and left"] = chunks(False)
        args["halo, entered and left"] = (scene.params, state, nbrs, runner.acc, t_end)
    print(f"{jax.device_count()} {jax.default_backend()} devices; float32, x64 "
          f"{'on' if jax.config.jax_enable_x64 else 'off'}; {n:,} particles, K = "
          f"{nbrs.idx.shape[1]}, halo {halo:,} slots: a device reads {n // a.devices + 2 * halo:,}"
          f" of {n:,}")
    timed = {}
    with sharding.using(runner.mesh):
        for name in lists:
            chunk, donated = made[name]
            t0 = time.perf_counter()
            exe = chunk.lower(*args[name]).compile()
            compile_s = time.perf_counter() - t0
            mem = memory_of(donated.lower(*args[name]).compile())
            out = exe(*args[name])
            jax.block_until_ready(out)
            if bool(out[1].did_buffer_overflow):
                raise SystemExit(f"bench_halo: the {name} chunk overflowed its list")
            timed[name] = exe
            print(f"{name}: compile {compile_s:.1f} s, XLA {mem['total'] / n:,.0f} B a "
                  f"particle a device (temporaries {mem['temp'] / n:,.0f})", flush=True)
        ratios = {"halo / every particle": []}
        if a.reorder:
            ratios["halo, entered and left / halo"] = []
        for r in range(a.rounds):
            t = {}
            for name, exe in timed.items():
                t0 = time.perf_counter()
                for _ in range(2):
                    jax.block_until_ready(exe(*args[name]))
                t[name] = (time.perf_counter() - t0) / (2 * a.steps)
            for pair, got in ratios.items():
                top, bottom = pair.split(" / ")
                got.append(t[top] / t[bottom])
            print(f"round {r + 1}: s/step " + ", ".join(f"{k} {v:.4f}" for k, v in t.items())
                  + "; " + ", ".join(f"{k} {v[-1]:.3f}" for k, v in ratios.items()),
                  flush=True)
    for pair, got in ratios.items():
        print(f"{pair}: median {statistics.median(got):.3f} "
              f"({min(got):.3f}-{max(got):.3f}, {a.rounds} rounds)")


if __name__ == "__main__":
    main()
