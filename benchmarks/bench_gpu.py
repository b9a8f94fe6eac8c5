"""Paper-scale throughput on one accelerator (issue 27): the box and the bend at ~1 M and
the paper's 4 M particles, in about 10 minutes on an H100.

    python benchmarks/bench_gpu.py                 # on the GPU machine
    python benchmarks/bench_gpu.py --quick         # a smoke run at small sizes (any CPU)
    python benchmarks/bench_gpu.py --cases box:100 bend:38 --steps 20
    python benchmarks/bench_gpu.py --reorder both  # each case unordered, then in cell order

Float32 with x64 off. Each case is laid out on the host, its chunk compiled (timed
apart), one chunk run to warm up, then ``--repeats`` chunks of ``--steps`` steps timed
(rebuilds included). Printed per case: N, compile s, s/step, particle-steps/s, pair
interactions/s (each pair within the support once a step), XLA's memory analysis of the
chunk per particle, and the device's peak bytes in use where the backend reports it.
Cases: ``box:SIDE`` (3D periodic Taylor-Green box, SIDE^3 particles, support 3 dx,
viscosity + summation_density), ``bend:RES`` (``configs/bend_re43000.toml`` at
``geometry.resolution = RES``: 60 is the paper's 4.06 M-particle run, 38 about 1 M; the
full bend physics, blocked rates, and the station sampling after every 10 steps as
``sphjax run`` compiles it: the memory includes it; the time does not, as sampling
starts after the spin-up, t = 1 s).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
sys.path.insert(0, str(ROOT))

DEFAULT = ["box:100", "bend:38", "box:159", "bend:60"]
QUICK = ["box:20", "bend:6"]


def scene_of(case: str, reorder: bool = False):
    import sphjax

    kind, size = case.split(":")
    size = int(size)
    if kind == "box":
        from bench_paired import _box

        return _box(sphjax, size, reorder=reorder)
    if kind == "bend":
        scene = sphjax.load(ROOT / "configs" / "bend_re43000.toml", [
            f"geometry.resolution={size}", 'run.dtype="float32"', "time.end_time=1e9",
            "neighbors.block_rows=16384", f"neighbors.reorder={str(reorder).lower()}"])
        return scene, scene.initial_state()
    raise SystemExit(f"--cases: {case!r}; accepted: box:SIDE, bend:RESOLUTION")


def run_case(case: str, steps: int, repeats: int, reorder: bool = False) -> dict:
    import jax

    import sphjax
    from sphjax.profiling import neighbour_stats

    t0 = time.perf_counter()
    scene, state = scene_of(case, reorder)
    layout_s = time.perf_counter() - t0
    observed = {}
    if scene.stations is not None:  # a bend samples its stations, as `sphjax run` does
        from sphjax import diagnostics

        st = scene.stations
        whole = -(-steps // st.sample_every) * st.sample_every  # whole sampling intervals
        if whole != steps:
            print(f"{case}: --steps {steps} rounded up to {whole}, whole intervals of the "
                  f"station sampling (every {st.sample_every} steps)", flush=True)
        steps = whole
        observed = dict(observe=diagnostics.make_observer(st), sample_every=st.sample_every,
                        acc=diagnostics.Accumulators.zeros(st, state.particles.position.dtype))
    runner = sphjax.Runner(scene.spec, chunk_steps=steps, **observed)
    runner.allocate(state)
    t0 = time.perf_counter()
    exe = runner.compile(scene.params, state)
    compile_s = time.perf_counter() - t0
    mem = exe.memory_analysis()
    state = runner.advance(scene.params, state, 1e9)  # warm-up (it reuses the compiled chunk)
    jax.block_until_ready(state)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        state = runner.advance(scene.params, state, 1e9)
        jax.block_until_ready(state)
        times.append(time.perf_counter() - t0)
    run = statistics.median(times)
    n = scene.particles.n
    pairs = neighbour_stats(scene.spec, state.particles, runner.neighbors.idx,
                            runner.order)["pairs"]
    dev = jax.devices()[0]
    stats = dev.memory_stats() or {}
    total = None if mem is None else (mem.argument_size_in_bytes + mem.output_size_in_bytes
                                      + mem.temp_size_in_bytes
                                      - getattr(mem, "alias_size_in_bytes", 0))
    return dict(case=case, reorder=reorder, device=str(dev.device_kind), n=n, layout_s=layout_s,
                compile_s=compile_s, s_per_step=run / steps, steps=steps,
                particle_steps_per_s=n * steps / run, pairs_per_s=pairs * steps / run,
                xla_bytes_per_particle=None if total is None else total / n,
                peak_bytes_in_use=stats.get("peak_bytes_in_use"),
                slots=int(runner.neighbors.idx.shape[1]), reallocations=runner.reallocations)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--cases", nargs="+", default=None)
    ap.add_argument("--quick", action="store_true", help=f"cases {' '.join(QUICK)}")
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--json", type=Path, default=None,
                    help="also write the rows here (rewritten after each case)")
    ap.add_argument("--reorder", choices=("off", "on", "both"), default="off",
                    help="neighbors.reorder (particles in cell order between chunks): "
                    "off (the default path), on, or both, each case run both ways in turn")
    a = ap.parse_args(argv)
    import jax

    cases = a.cases or (QUICK if a.quick else DEFAULT)
    orders = {"off": (False,), "on": (True,), "both": (False, True)}[a.reorder]
    print(f"devices: {jax.devices()}, x64 {jax.config.jax_enable_x64}", flush=True)
    print("| case | reorder | N | compile (s) | s/step | particle-steps/s | pair interactions/s | "
          "XLA B/particle | peak device GB | K |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |", flush=True)
    rows = []
    for case, reorder in ((c, o) for c in cases for o in orders):
        r = run_case(case, a.steps, a.repeats, reorder)
        rows.append(r)
        peak = "n/a" if r["peak_bytes_in_use"] is None else f"{r['peak_bytes_in_use'] / 1e9:.1f}"
        xla = "n/a" if r["xla_bytes_per_particle"] is None else \
            f"{r['xla_bytes_per_particle']:,.0f}"
        print(f"| {case} | {'on' if reorder else 'off'} | {r['n']:,} | {r['compile_s']:.1f} | "
              f"{r['s_per_step']:.4f} | "
              f"{r['particle_steps_per_s']:.3g} | {r['pairs_per_s']:.3g} | {xla} | {peak} | "
              f"{r['slots']} |", flush=True)
        if a.json:  # after each case: a run stopped at a time limit keeps the rows so far
            a.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
