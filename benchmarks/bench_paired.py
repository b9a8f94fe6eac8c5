"""Per-step time against a baseline commit, as paired ratios in one run (issue 27).

    python benchmarks/bench_paired.py [--baseline c0b0568] [--cases box bend]
        [--rounds 3]

Makes a ``git worktree`` of the baseline under ``runs/`` (once), then alternates the
baseline and the working tree ``--rounds`` times per case, each in a fresh process
(float32, x64 off, as users run), and prints each run's compile time (apart), s/step and
the median new/old ratio with its spread. Cases:

* ``box``: 3D periodic Taylor-Green box, 31^3 particles, support 3 dx, effects viscosity
  + summation_density + periodic, fixed dt 0.0045, 60 steps including their rebuilds;
* ``bend``: ``configs/bend_re43000_cpu.toml``, 30 steps.

``python benchmarks/bench_paired.py --one box`` runs a single case with whatever sphjax
is importable and prints one JSON line (what the pairs run).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

L = 2 * math.pi  # the box side: JAX-SPH's 3D Taylor-Green box, where dt 0.0045 is stable
ROOT = Path(__file__).resolve().parents[1]
STEPS = {"box": 60, "bend": 30}


def _box(sphjax, side: int = 31, blocked="auto", block_rows="auto", reorder=False):
    import jax.numpy as jnp

    given = {"blocked": blocked, "block_rows": block_rows, "reorder": reorder or "auto"}
    given = {k: v for k, v in given.items() if v != "auto"}  # "auto": the default, unset
    extra = {"neighbors": given} if given else {}
    scene = sphjax.from_dict({**extra,
        "scene": {"geometry": "periodic_box", "dimension": 3,
                  "effects": ["viscosity", "summation_density", "periodic"]},
        "fluid": {"rho0": 1.0, "nu": 0.02, "c0": 10.0, "v_max": 1.0},
        "geometry": {"size": [L, L, L], "resolution": side},
        "initial": {"jitter": 0.0},
        "kernel": {"h_over_dx": 3.0},
        "time": {"end_time": 1e9, "dt": 0.0045 * 31 / side},
        "run": {"dtype": "float32"},
    })
    state = scene.initial_state()
    x = state.particles.position  # Taylor-Green, U = 1
    s, c = jnp.sin(x), jnp.cos(x)
    v = jnp.stack([s[:, 0] * c[:, 1] * c[:, 2], -c[:, 0] * s[:, 1] * c[:, 2],
                   jnp.zeros_like(x[:, 0])], axis=-1)
    return scene, state._replace(particles=state.particles._replace(velocity=v))


def _bend(sphjax):
    scene = sphjax.load(ROOT / "configs" / "bend_re43000_cpu.toml")
    return scene, scene.initial_state()


def one(case: str) -> dict:
    """Compile + one chunk, then the timed chunk of the same length."""
    import jax

    import sphjax

    scene, state = {"box": _box, "bend": _bend}[case](sphjax)
    steps = STEPS[case]
    runner = sphjax.Runner(scene.spec, chunk_steps=steps)
    t0 = time.perf_counter()
    state = runner.advance(scene.params, state, 1e9)
    jax.block_until_ready(state)
    first = time.perf_counter() - t0
    step0 = int(state.step)
    t0 = time.perf_counter()
    state = runner.advance(scene.params, state, 1e9)
    jax.block_until_ready(state)
    run = time.perf_counter() - t0
    steps_done = int(state.step) - step0
    return dict(case=case, n=scene.particles.n, compile=first - run, s_per_step=run / steps_done,
                steps=steps_done, slots=int(runner.neighbors.idx.shape[1]),
                x64=bool(jax.config.jax_enable_x64), sphjax=sphjax.__file__)


def _run(tree: Path, case: str) -> dict:
    env = dict(os.environ, PYTHONPATH=str(tree), JAX_ENABLE_X64="0")
    out = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--one", case],
                         cwd=tree, env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--baseline", default="c0b0568")
    ap.add_argument("--cases", nargs="+", default=["box", "bend"], choices=list(STEPS))
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--one", choices=list(STEPS))
    a = ap.parse_args(argv)
    if a.one:
        print(json.dumps(one(a.one)))
        return
    old = ROOT / "runs" / f"baseline-{a.baseline}"
    if not old.exists():
        subprocess.run(["git", "worktree", "add", "--detach", str(old), a.baseline],
                       cwd=ROOT, check=True, capture_output=True)
    for case in a.cases:
        ratios = []
        for k in range(a.rounds):
            r_old, r_new = _run(old, case), _run(ROOT, case)
            assert r_old["sphjax"].startswith(str(old)) and not r_new["x64"]
            ratios.append(r_new["s_per_step"] / r_old["s_per_step"])
            print(f"{case} round {k}: N {r_new['n']}, old {r_old['s_per_step']:.3f} s/step "
                  f"(compile {r_old['compile']:.1f} s, K {r_old['slots']}), new "
                  f"{r_new['s_per_step']:.3f} s/step (compile {r_new['compile']:.1f} s, "
                  f"K {r_new['slots']}), ratio {ratios[-1]:.3f}", flush=True)
        print(f"{case}: new/old per-step time, median {statistics.median(ratios):.3f} "
              f"(min {min(ratios):.3f}, max {max(ratios):.3f}) over {a.rounds} pairs",
              flush=True)


if __name__ == "__main__":
    main()
