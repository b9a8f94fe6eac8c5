"""Peak memory and time of value-and-grad of the profile loss vs a forward run, for two
horizons differing 4x, with checkpointed chunks of ~sqrt(T) steps.

Memory is XLA's own accounting of the compiled program (``jax.jit(f).lower(...).compile()
.memory_analysis()``): temp (scratch, where the reverse pass keeps its residuals) +
argument + output bytes; no run is needed for it. Times are the median of two runs after
compilation (this shared 2-core CPU is noisy).

    python experiments/memory.py [--scene configs/shear_les.toml] [--short 16] [--out FILE]
        [--overwrite]
Writes runs/experiments/memory.md (or --out).
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from _out import RUNS, options, target

import sphjax
from sphjax import calibrate as cal

ROOT = Path(__file__).resolve().parents[1]
NAMES = ("les_cs", "les_ci")


def chunk_for(n_steps: int, sample_every: int) -> int:
    """Largest multiple of sample_every dividing n_steps and <= ~sqrt(n_steps)."""
    best = sample_every
    for k in range(sample_every, n_steps + 1, sample_every):
        if n_steps % k == 0 and k <= math.sqrt(n_steps) * 1.01:
            best = k
    return best


def compiled(problem, names, grad: bool):
    """(compiled function, its arguments) for the loss or its value-and-grad."""
    loss = cal.make_loss(problem)
    base = problem.scene.params
    theta = cal.to_theta(base, names)
    target = jnp.asarray(problem.data.v)

    def f(th, tg):
        return loss(cal.from_theta(th, base, names), tg)[0]

    fn = jax.jit(jax.value_and_grad(f) if grad else f)
    return fn.lower(theta, target).compile(), (theta, target)


def memory_bytes(c) -> dict:
    m = c.memory_analysis()
    return dict(temp=m.temp_size_in_bytes, args=m.argument_size_in_bytes,
                out=m.output_size_in_bytes,
                peak=m.temp_size_in_bytes + m.argument_size_in_bytes + m.output_size_in_bytes)


def timed(c, args, repeats=2) -> float:
    jax.block_until_ready(c(*args))  # warm
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(c(*args))
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))


def measure(scene, stations, n_steps: int, checkpoint: int | None, run: bool) -> dict:
    data = cal.data_from_profiles(stations, np.zeros((len(stations.names), 2,
                                                      stations.grid)))
    problem = cal.Problem(scene, stations, data, n_steps, checkpoint)
    row = dict(steps=n_steps, chunk=checkpoint or n_steps)
    for kind, grad in (("forward", False), ("value_and_grad", True)):
        t = time.perf_counter()
        c, args = compiled(problem, NAMES, grad)
        row[f"{kind}_compile_s"] = time.perf_counter() - t
        row[f"{kind}_mem"] = memory_bytes(c)
        row[f"{kind}_s"] = timed(c, args) if run else float("nan")
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scene", default=str(ROOT / "configs" / "shear_les.toml"))
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--short", type=int, default=16, help="shorter horizon (steps)")
    ap.add_argument("--no-run", action="store_true", help="memory only (no timing runs)")
    options(ap, "memory.md")
    a = ap.parse_args(argv)
    out = target(a.out or RUNS / "memory.md", a.overwrite)
    scene = sphjax.load(a.scene, a.set)
    st = cal.scene_stations(scene)
    rows = []
    for n in (a.short, 4 * a.short):
        for ck in (chunk_for(n, st.sample_every), None):
            rows.append(measure(scene, st, n, ck, not a.no_run))
            print(rows[-1], flush=True)
    mib = 2.0**20
    lines = [f"# Peak memory and time: value-and-grad vs forward ({scene.name}, "
             f"{scene.particles.n} particles, {scene.spec.dtype})", "",
             "Measured by `python experiments/memory.py " + " ".join(
                 argv or []) + "` on this project's shared 2-core CPU. Memory: XLA "
             "`memory_analysis()` of the compiled program, temp + arguments + outputs.", "",
             "| steps | chunk | forward MiB | forward s | value+grad MiB (temp) | "
             "value+grad s | grad/forward time |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        f, g = r["forward_mem"], r["value_and_grad_mem"]
        lines.append(f"| {r['steps']} | {r['chunk']} | {f['peak'] / mib:.1f} | "
                     f"{r['forward_s']:.2f} | {g['peak'] / mib:.1f} ({g['temp'] / mib:.1f}) | "
                     f"{r['value_and_grad_s']:.2f} | "
                     f"{r['value_and_grad_s'] / r['forward_s']:.2f} |")
    ck = [r for r in rows if r["chunk"] != r["steps"]]
    plain = [r for r in rows if r["chunk"] == r["steps"]]
    for label, pair in (("checkpointed (chunk ~ sqrt T)", ck), ("plain scan", plain)):
        if len(pair) == 2:
            ratio = pair[1]["value_and_grad_mem"]["peak"] / pair[0]["value_and_grad_mem"][
                "peak"]
            lines.append(f"\n{label}: value-and-grad peak at {pair[1]['steps']} steps / at "
                         f"{pair[0]['steps']} steps = **{ratio:.2f}**")
    out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
