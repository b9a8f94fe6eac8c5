"""A run over several processes against the same devices in one process.

    python benchmarks/bench_processes.py [--case box:24] [--steps 10] [--repeats 3]
        [--rounds 3]

Runs in the mode users run (float32, x64 off).
Each round launches, in turn (in alternating order), one process of 4 forced CPU
devices and two processes of 2 each, joined through a local coordinator as ``sphjax run
--distributed`` joins them (``sphjax.sharding.initialize``; Gloo collectives between the
processes), on the same scene and the same step. Each launch compiles the chunk ahead
of time (``lower().compile()``, timed alone), runs one warm-up chunk, then times
``--repeats`` chunks of ``--steps`` steps; the first process prints its times. The
two-process s/step over the one-process s/step is taken in each round, and the median
and the range over the rounds are printed.

Every process shares this machine's cores, so the ratio shows what moving the step's
collectives between processes costs here (Gloo over local TCP), not a speed-up; between
GPUs of several hosts the collectives are NCCL's and this says nothing of them.
Cases: those of ``bench_devices.py`` (``box:SIDE``, ``bend``, ``bend:blocked``).
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
sys.path.insert(0, str(ROOT))

DEVICES = 4


def worker(a) -> None:
    """One process of a launch: the chunk compiled, warmed up and timed."""
    from sphjax import sharding

    if a.processes > 1:
        sharding.initialize(a.coordinator, a.processes, a.process_id)
    import jax
    from bench_devices import scene_for

    import sphjax

    scene, state = scene_for(a.case, devices=jax.device_count())
    runner = sphjax.Runner(scene.spec, chunk_steps=a.steps, devices="all")
    runner.allocate(state)
    state = runner.place(state)
    t0 = time.perf_counter()
    runner.compile(scene.params, state)
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(runner.advance(scene.params, state, 1e9))  # warm-up
    times = []
    for _ in range(a.repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(runner.advance(scene.params, state, 1e9))
        times.append((time.perf_counter() - t0) / a.steps)
    if sharding.is_lead():
        print(json.dumps({"n": int(state.particles.n), "devices": jax.device_count(),
                          "processes": jax.process_count(), "compile_s": compile_s,
                          "s_per_step": times}), flush=True)


def launch(a, processes: int) -> dict:
    """``processes`` processes of DEVICES / processes CPU devices each; the first's times."""
    with socket.socket() as s:
        s.bind(("localhost", 0))
        port = s.getsockname()[1]
    env = dict(os.environ, JAX_ENABLE_X64="0", JAX_PLATFORMS="cpu",
               XLA_FLAGS=f"--xla_force_host_platform_device_count={DEVICES // processes}")
    args = [sys.executable, __file__, "--worker", "--case", a.case, "--steps", str(a.steps),
            "--repeats", str(a.repeats), "--processes", str(processes),
            "--coordinator", f"localhost:{port}"]
    procs = [subprocess.Popen([*args, "--process-id", str(i)], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, env=env)
             for i in range(processes)]
    outs = [p.communicate(timeout=1800) for p in procs]
    for p, (_, err) in zip(procs, outs, strict=True):
        if p.returncode:
            raise SystemExit(f"a worker failed ({processes} processes):\n{err[-3000:]}")
    return json.loads(outs[0][0].strip().splitlines()[-1])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--case", default="box:24")
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--processes", type=int, default=1, help=argparse.SUPPRESS)
    ap.add_argument("--process-id", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--coordinator", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.worker:
        return worker(a)
    print(f"{a.case}, {DEVICES} CPU devices in 1 process against 2 processes of "
          f"{DEVICES // 2}; float32, x64 off; {a.steps} steps a chunk, {a.repeats} chunks a "
          f"launch, {a.rounds} rounds")
    print("| round | processes | N | compile (s) | s/step (median of the chunks) |")
    print("| --- | --- | --- | --- | --- |")
    ratios = []
    for r in range(a.rounds):
        order = (1, 2) if r % 2 == 0 else (2, 1)  # alternated against the host's drift
        got = {p: launch(a, p) for p in order}
        for p, g in sorted(got.items()):
            print(f"| {r + 1} | {p} | {g['n']:,} | {g['compile_s']:.1f} | "
                  f"{statistics.median(g['s_per_step']):.4f} |", flush=True)
        ratios.append(statistics.median(got[2]["s_per_step"])
                      / statistics.median(got[1]["s_per_step"]))
    print(f"two processes / one: {statistics.median(ratios):.2f} "
          f"({min(ratios):.2f}-{max(ratios):.2f}) over {a.rounds} rounds")


if __name__ == "__main__":
    main()
