"""Where a rebuild and a rates pass spend their time, op by op (a profile, not a test).

    python benchmarks/bench_ops.py [--side 31] [--pairs auto|both] [--top 15]

On ``bench_paired``'s 31^3 periodic Taylor-Green box (float32, x64 off, as users run):
the median of 5 forced rebuilds and of 5 rates passes, then one JAX profiler trace of
two of each, and the XLA ops (fusions) that took the most time, per call, with the
source operation each fusion was named after (XLA's ``op_name`` metadata). The trace
is written under ``runs/bench_ops/`` (Perfetto JSON; open it at ui.perfetto.dev).
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import glob
import gzip
import json
import os
import re
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("JAX_ENABLE_X64", "0")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
sys.path.insert(0, str(ROOT))


def timed(fn, *args):
    import jax

    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    return time.perf_counter() - t0


def op_times(out: Path) -> collections.Counter:
    """Microseconds per XLA op (name) in the newest profiler trace under ``out``."""
    trace = sorted(glob.glob(f"{out}/**/perfetto_trace.json.gz", recursive=True),
                   key=os.path.getmtime)[-1]
    events = json.load(gzip.open(trace))
    events = events["traceEvents"] if isinstance(events, dict) else events
    total = collections.Counter()
    for e in events:
        if e.get("ph") == "X" and not e["name"].startswith(
                ("$", "ThunkExecutor", "Pjit", "np.asarray")):
            total[e["name"]] += e.get("dur", 0)
    return total


def top_ops(fn, args, hlo: str, out: Path, calls: int, top: int):
    """(name, ms per call, op_name) of the ``top`` slowest XLA ops of ``fn(*args)``."""
    import jax

    with jax.profiler.trace(str(out), create_perfetto_trace=True):
        for _ in range(calls):
            jax.block_until_ready(fn(*args))
    total = op_times(out)
    source = {}
    for line in hlo.splitlines():
        m = re.match(r"\s*(?:ROOT )?%?([\w.\-]+) = .*?op_name=\"([^\"]+)\"", line)
        if m:
            source.setdefault(m.group(1), m.group(2))
    return [(name, us / calls / 1e3, source.get(name, "")) for name, us in
            total.most_common(top)]


def main(argv=None):
    import jax
    from bench_paired import _box

    import sphjax
    from sphjax.neighbors import neighbor_fn
    from sphjax.physics.rates import make_rates

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--side", type=int, default=31)
    ap.add_argument("--pairs", choices=("auto", "both"), default="auto")
    ap.add_argument("--top", type=int, default=15)
    a = ap.parse_args(argv)
    scene, state = _box(sphjax, a.side)
    spec = scene.spec
    if a.pairs == "both":
        spec = dataclasses.replace(spec, neighbors=dataclasses.replace(spec.neighbors,
                                                                       once=False))
    fns = neighbor_fn(spec.domain, spec.neighbors)
    p = state.particles
    nbrs = fns.allocate(p.position)
    rates = jax.jit(make_rates(spec))
    update = jax.jit(fns.update)
    stale = nbrs.set(reference_position=p.position + 1.0)  # forces a rebuild
    cases = {"rebuild": (update, (p.position, stale)),
             "rates pass": (rates, (scene.params, p, nbrs.idx))}
    for fn, args in cases.values():
        timed(fn, *args)  # compile
    t = {name: [] for name in cases}
    for _ in range(5):
        for name, (fn, args) in cases.items():
            t[name].append(timed(fn, *args))
    print(f"{p.n:,} particles, each pair once: {spec.neighbors.once}, "
          f"K = {nbrs.idx.shape[1]}, candidate slots {nbrs.cell_list_capacity}")
    for name, (fn, args) in cases.items():
        hlo = fn.lower(*args).compile().as_text()
        rows = top_ops(fn, args, hlo, ROOT / "runs" / "bench_ops" / name.replace(" ", "_"),
                       2, a.top)
        print(f"\n{name}: median {statistics.median(t[name]) * 1e3:.1f} ms of 5")
        print("| XLA op | ms per call | from |")
        print("| --- | --- | --- |")
        for op, ms, src in rows:
            src = src.removeprefix("jit(update)/").removeprefix("jit(rates)/")
            print(f"| {op} | {ms:.1f} | {src} |")


if __name__ == "__main__":
    main()
