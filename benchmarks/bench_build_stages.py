"""Where a rebuild of the sorted-cell build spends its time (a benchmark, not a test).

    python benchmarks/bench_build_stages.py [--scene box|bend] [--side 31] [--rounds 7]
        [--pairs once|both]

Runs as users run: float32 with x64 off. The build's source (``sphjax/cell_list.py``)
is loaded a few times, each copy cut short after one of its stages: a copy returns,
from every block of rows, a sum of what the stage made and of the sorted order's
arrays (so XLA keeps that work and the sorts') in place of the packed rows. The
stages, in the order a block runs them:

1. ``sort``: the particles sorted by cell, and a block's positions read;
2. ``stretches``: each row's stretches of the sorted order (first slot, length);
3. ``layout``: the stretches laid end to end in the candidate slots (a scatter of the
   stretches' starts, a cumulative sum, a gather of each slot's stretch);
4. ``gather``: the candidates' positions read from the sorted order;
5. ``test``: separations, distances, the own row and (each pair once) the half space;
6. ``place``: each pair's place in its row (a cumulative sum);
7. ``pack``: the pairs scattered into the K columns (the whole build).

Each copy's forced rebuild is timed as ``bench_neighbors.py`` times it (``--inner`` calls
in one jitted loop), the copies alternated ``--rounds`` times in one process, and the
medians printed with each stage's increment over the one before, against one rates
pass on the same list. The increments are what a stage adds to a build that stops
there; XLA fuses across stages, so they are not the stages' times inside the whole.
The cut points are lines of the source: if the build's code changes, this script says
which line it no longer finds.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import statistics
import sys
import time
from pathlib import Path

import jax

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_neighbors import bend_state, box_state, forced_rebuild, looped, rates_call  # noqa: E402

#: what every copy sums per row to keep the sorts' work (the order, its positions and
#: the ranks, which a later stage reads only in the whole build)
SORTED = "start[rows] + order[rows] + rank[rows] + jnp.sum(pos_s[rows], -1)"
#: (stage, the source line it ends after, what the copy sums per row, besides
#: ``SORTED``, to keep that stage's work)
CUTS = (
    ("sort", "            x = position[rows]\n", "jnp.sum(x, -1)"),
    ("stretches", "            most_candidates = jnp.max(jnp.where(real, total, 0))\n",
     "jnp.sum(first, -1) + total"),
    ("layout", "            j = t + (first - offset).reshape(-1)[b_ix * n_q + q_t]\n",
     "jnp.sum(j, -1)"),
    ("gather", "            xj = pos_s[j]\n", "jnp.sum(xj, (-1, -2))"),
    ("test", "            most = jnp.max(jnp.sum(near, axis=1, dtype=jnp.int32))\n",
     "jnp.sum(near, -1)"),
    ("place", "            place = row_cumsum(near.astype(jnp.int32)) - 1\n",
     "jnp.sum(place, -1)"),
)


def cut_build(stage: int | None):
    """The build's module, cut after stage ``stage`` (an index of ``CUTS``; None: whole)."""
    path = ROOT / "sphjax" / "cell_list.py"
    source = path.read_text()
    if stage is not None:
        name, line, kept = CUTS[stage]
        if source.count(line) != 1:
            raise SystemExit(f"bench_build_stages: stage {name!r}: {path} no longer has "
                             f"the line {line.strip()!r} once; update CUTS")
        source = source.replace(line, line + (
            "            if mode == \"full\":\n"
            f"                keep = ({kept} + {SORTED}).astype(jnp.int32)[:, None]\n"
            "                return (jnp.zeros((rows.shape[0], k), jnp.int32) + keep,\n"
            "                        jnp.int32(0), jnp.int32(0))\n"))
    spec = importlib.util.spec_from_loader(f"cut_build_{stage}", loader=None)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # for the dataclasses it defines
    exec(compile(source, str(path), "exec"), module.__dict__)
    return module


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scene", choices=("box", "bend"), default="box")
    ap.add_argument("--side", type=int, default=31)
    ap.add_argument("--pairs", choices=("once", "both"), default=None,
                    help="the box's list (default: the scene's, each pair once on the box)")
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--inner", type=int, default=5)
    a = ap.parse_args(argv)
    if a.rounds < 1 or a.inner < 1:
        ap.error("--rounds and --inner must be positive")
    scene, state = box_state(a.side) if a.scene == "box" else bend_state()
    nb = scene.spec.neighbors
    if a.pairs is not None:
        nb = dataclasses.replace(nb, once=a.pairs == "once")
    if nb.build != "cells":
        raise SystemExit(f"bench_build_stages: the scene's build is {nb.build!r}, not the "
                         "sorted-cell build")
    spec = dataclasses.replace(scene.spec, neighbors=nb)
    p = state.particles
    timed = {}  # name: (looped function, its arguments)
    for stage in [*range(len(CUTS)), None]:
        fns = cut_build(stage).sorted_neighbor_fn(spec.domain, nb)
        whole = fns.allocate(p.position)  # the last: the whole build's list
        name = "pack (whole build)" if stage is None else CUTS[stage][0]
        timed[name] = (looped(forced_rebuild(fns, p.position), a.inner),
                       ((p.position, whole),))
    timed["rates pass"] = (looped(rates_call(spec, whole), a.inner),
                           (p, scene.params, whole.idx))
    for fn, args in timed.values():
        jax.block_until_ready(fn(*args))  # compile
    times = {name: [] for name in timed}
    for _ in range(a.rounds):
        for name, (fn, args) in timed.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn(*args))
            times[name].append((time.perf_counter() - t0) / a.inner)
    med = {name: statistics.median(v) * 1e3 for name, v in times.items()}
    rates_ms = med.pop("rates pass")
    print(f"devices: {jax.devices()}, x64 {jax.config.jax_enable_x64}; float32; "
          f"{a.scene}, N {p.n}, {'each pair once' if nb.once else 'both ends'}, K "
          f"{whole.idx.shape[1]}, candidate slots {int(whole.cell_list_capacity)}")
    print("| stage | build cut after it (ms) | increment (ms) | increment / rates pass |")
    print("| --- | --- | --- | --- |")
    before = 0.0
    for name, ms in med.items():
        print(f"| {name} | {ms:.1f} | {ms - before:.1f} | {(ms - before) / rates_ms:.2f} |")
        before = ms
    print(f"| one rates pass | {rates_ms:.1f} | | 1 |")
    print(f"whole build / rates pass: {med['pack (whole build)'] / rates_ms:.2f} "
          f"(medians of {a.rounds} rounds)")


if __name__ == "__main__":
    main()
