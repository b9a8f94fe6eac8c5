"""Memory per device and time per step against the device count (``run.devices``).

    python benchmarks/bench_devices.py [--devices 1 2 4] [--cases box:31 bend]
        [--weak box:20] [--steps 10] [--repeats 3] [--reorder]

Runs in the mode users run (float32, x64 off). On a machine with one device the script
forces ``max(--devices)`` CPU devices (``XLA_FLAGS=--xla_force_host_platform_device_count``)
before JAX starts; those share the machine's cores, so the times show the overheads of a
split (the collectives, the parts XLA does not divide), not a speed-up. On several GPUs
the same command measures the real thing.

For each case and device count: XLA's compile-time memory analysis of the compiled
chunk on one device (arguments + outputs + temporaries - aliased, as
``benchmarks/bench_memory.py``) in bytes per particle of the whole scene, the compile
time, s/step of ``--steps``-step chunks (median of ``--repeats``, after one warm-up
chunk), and the share of the step's device time in collectives (all-gather, all-reduce,
collective-permute, all-to-all; from one profiled chunk). ``--weak``: the same box with
about ``devices`` times the particles on ``devices`` devices. ``--reorder``: every case
with ``neighbors.reorder = true`` (the particles in cell order, kept between chunks), its
timed chunks each going on from the state the last returned, as a run's do (without it,
each timed chunk starts from the warm-up's start state).
Cases: ``box:SIDE`` (the 3D periodic Taylor-Green box of ``bench_paired``, SIDE^3
particles), ``bend`` (``configs/bend_re43000_cpu.toml``) and ``bend:blocked`` (the same
with its rates in blocks of 4,096 rows, the layout ``neighbors.blocked = "auto"`` takes
for the paper's 4 M particles). The bend is built with ``run.devices`` as a run over
them is: on D devices its default reservoir takes the parked slots that make D divide
its 26,260 particles (none for 1, 2 and 4; 4 more for 8).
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

COLLECTIVES = ("all-gather", "all-reduce", "collective-permute", "all-to-all",
               "reduce-scatter", "allgather", "allreduce")


def _force_devices(argv) -> None:
    ap = argparse.ArgumentParser(add_help=False)
    ap.add_argument("--devices", type=int, nargs="+", default=[1, 2, 4])
    a, _ = ap.parse_known_args(argv)
    os.environ.setdefault("JAX_ENABLE_X64", "0")
    if "--xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +
                                   f" --xla_force_host_platform_device_count={max(a.devices)}")


def scene_for(case: str, reorder: bool = False, devices: int = 1):
    """The case's scene and start state, built as a run over ``devices`` builds it (the
    bend's default reservoir raised so that they divide its particles,
    ``scene.even_reservoir``)."""
    from bench_paired import _box

    import sphjax

    name, _, side = case.partition(":")
    if name == "box":
        return _box(sphjax, int(side or 31), reorder=reorder)
    if name == "bend" and side in ("", "blocked"):
        over = [f"run.devices={devices}"] + (["neighbors.reorder=true"] if reorder else [])
        if side:
            over += ["neighbors.blocked=true", "neighbors.block_rows=4096"]
        scene = sphjax.load(ROOT / "configs" / "bend_re43000_cpu.toml", over)
        return scene, scene.initial_state()
    raise SystemExit(f"--cases: {case!r}; accepted: box:SIDE, bend, bend:blocked")


def collective_share(runner, params, state, out: Path) -> float:
    """Fraction of the traced device time of one chunk spent in collectives."""
    import jax
    from bench_ops import op_times

    with jax.profiler.trace(str(out), create_perfetto_trace=True):
        jax.block_until_ready(runner.advance(params, state, 1e9))
    total = op_times(out)
    coll = sum(v for k, v in total.items() if any(c in k for c in COLLECTIVES))
    return coll / max(sum(total.values()), 1)


def measure(case: str, devices: int, steps: int, repeats: int, reorder: bool = False
            ) -> dict:
    import jax

    import sphjax
    from sphjax.profiling import memory_of

    scene, state = scene_for(case, reorder, devices)
    runner = sphjax.Runner(scene.spec, chunk_steps=steps, devices=devices)
    runner.allocate(state)
    n = state.particles.n
    state = runner.place(state)  # laid out as the chunk's outputs
    t0 = time.perf_counter()
    exe = runner.compile(scene.params, state)
    compile_s = time.perf_counter() - t0
    mem = memory_of(exe)
    warm = runner.advance(scene.params, state, 1e9)  # the warm-up chunk
    jax.block_until_ready(warm)
    # reordered, each chunk goes on from the last (a state the runner did not return
    # would leave and enter the cell order again)
    start = warm if reorder else state
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(runner.advance(scene.params, start, 1e9))
        times.append((time.perf_counter() - t0) / steps)
        start = out if reorder else start
    share = collective_share(runner, scene.params, start,
                             ROOT / "runs" / "bench_devices" / f"{case}_{devices}")
    return {"case": case, "n": n, "devices": devices, "compile_s": compile_s,
            "s_per_step": statistics.median(times), "spread": (min(times), max(times)),
            "bytes_per_particle": mem["total"] / n if mem else float("nan"),
            "temp_per_particle": mem["temp"] / n if mem else float("nan"),
            "collectives": share}


def weak_case(case: str, devices: int) -> str:
    name, _, side = case.partition(":")
    if name != "box":
        raise SystemExit("--weak: box:SIDE only")
    return f"box:{round(int(side) * devices ** (1 / 3))}"


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    _force_devices(argv)
    import jax

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--devices", type=int, nargs="+", default=[1, 2, 4])
    ap.add_argument("--cases", nargs="*", default=["box:31", "bend"])
    ap.add_argument("--weak", nargs="*", default=[])
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--reorder", action="store_true", help="neighbors.reorder = true")
    a = ap.parse_args(argv)
    print(f"{jax.device_count()} {jax.default_backend()} devices "
          f"({jax.devices()[0].device_kind}); float32, x64 "
          f"{'on' if jax.config.jax_enable_x64 else 'off'}; neighbors.reorder "
          f"{'on' if a.reorder else 'off'}")
    print("| case | N | devices | XLA B/particle a device | temporaries | compile (s) | "
          "s/step (range) | collectives |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    rows = [(c, d) for c in a.cases for d in a.devices]
    rows += [(weak_case(c, d), d) for c in a.weak for d in a.devices]
    for c, d in rows:
        r = measure(c, d, a.steps, a.repeats, a.reorder)
        lo, hi = r["spread"]
        print(f"| {r['case']} | {r['n']:,} | {d} | {r['bytes_per_particle']:,.0f} | "
              f"{r['temp_per_particle']:,.0f} | {r['compile_s']:.1f} | "
              f"{r['s_per_step']:.4f} ({lo:.4f}-{hi:.4f}) | {100 * r['collectives']:.1f} % |",
              flush=True)


if __name__ == "__main__":
    main()
