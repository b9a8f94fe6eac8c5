"""Measuring what a run costs: compile time apart from run time, memory, neighbour counts.

* ``CompiledChunk`` wraps a runner's jitted chunk: it compiles ahead of time (``lower`` /
  ``compile``) once per argument shape, so compile time is measured on its own instead of
  being subtracted from a first call, and it keeps XLA's ``memory_analysis`` of the
  compiled chunk (bytes of arguments, outputs and temporaries: the device memory the
  step needs, whatever the backend).
* ``timed_runner(spec, chunk_steps)`` is a ``Runner`` using it.
* ``neighbour_stats`` counts pairs within the kernel support (each pair once).
* ``time_chunks`` times repeated chunks (wall seconds each, device work included).
* ``max_rss_bytes`` is the process's peak resident set (Linux ``ru_maxrss``), which on the
  CPU backend includes the compiler's own memory.
"""

from __future__ import annotations

import resource
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from sphjax.neighbors import even_blocks, gather_pairs, make_space, rows_by_slot
from sphjax.reorder import idx_to_original_slots
from sphjax.rollout import Runner
from sphjax.spec import Spec
from sphjax.state import Kind


def _shape_key(args):
    leaves, treedef = jax.tree.flatten(args)
    return treedef, tuple((np.shape(x), str(jnp.result_type(x))) for x in leaves)


class CompiledChunk:
    """Drop-in for a jitted chunk: compiles per argument shape, timing each compile.

    compile_s: total seconds spent compiling.  compiles: how many executables were built
    (more than one after a neighbour-list re-allocation).  memory: ``memory_analysis`` of
    the last executable as a dict of bytes (None where the backend does not report it).
    """

    def __init__(self, jitted):
        self.jitted = jitted
        self.executables = {}
        self.compile_s = 0.0
        self.compiles = 0
        self.memory = None

    def __call__(self, *args):
        key = _shape_key(args)
        exe = self.executables.get(key)
        if exe is None:
            t0 = time.perf_counter()
            exe = self.jitted.lower(*args).compile()
            self.compile_s += time.perf_counter() - t0
            self.compiles += 1
            self.executables[key] = exe
            self.memory = memory_of(exe)
        return exe(*args)

    def lower(self, *args):
        """The jitted chunk's ``lower`` (``Runner.compile``), not counted here."""
        return self.jitted.lower(*args)


def memory_of(executable) -> dict | None:
    """Bytes of arguments, outputs, temporaries and their total (aliased buffers once)."""
    try:
        m = executable.memory_analysis()
    except Exception:  # noqa: BLE001 - a backend without the analysis
        return None
    if m is None:
        return None
    out = {
        "argument": int(m.argument_size_in_bytes),
        "output": int(m.output_size_in_bytes),
        "temp": int(m.temp_size_in_bytes),
        "alias": int(getattr(m, "alias_size_in_bytes", 0)),
    }
    out["total"] = out["argument"] + out["output"] + out["temp"] - out["alias"]
    return out


def timed_runner(spec: Spec, chunk_steps: int, neighbor_fn=None) -> Runner:
    runner = Runner(spec, chunk_steps=chunk_steps, neighbor_fn=neighbor_fn)
    runner._chunk = CompiledChunk(runner._chunk)
    return runner


def neighbour_stats(spec: Spec, particles, idx, order=None) -> dict:
    """Neighbours within the support h per particle (mean over all and over non-parked
    particles) and the number of distinct pairs (each pair once): the pairs the rates
    evaluate, so where wall rows list mobile neighbours only (``NeighborSpec.wall_rows``)
    the pairs of two walls, never evaluated, are not counted. ``idx``: the list's rows
    by slot (``neighbors.rows_by_slot`` of a list laid out over devices), or the list
    itself; ``order``: where the list is in cell order (``Runner.order`` between a
    reordered runner's chunks), the original slot of each of its slots."""
    if hasattr(idx, "idx"):  # a NeighborList: its rows by slot
        idx = rows_by_slot(idx) if spec.neighbors.format == "dense" else idx.idx
    if order is not None:
        idx = idx_to_original_slots(idx, order, spec.neighbors.format == "dense")
    idx = jnp.asarray(idx)
    displacement, _ = make_space(spec.domain)
    dense = spec.neighbors.format == "dense"
    n = particles.n
    if dense:  # in blocks of rows: the paper's 4 M particles' whole pairs need ~20 GB
        rows_a_block, n_blocks = even_blocks(n, spec.neighbors.block_rows)
        once = spec.neighbors.once

        def body(i, acc):
            own, other = acc
            first = jnp.minimum(i * rows_a_block, n - rows_a_block)
            rows = first + jnp.arange(rows_a_block)
            ib = jax.lax.dynamic_slice_in_dim(idx, first, rows_a_block, axis=0)
            pairs = gather_pairs(ib, particles.position, displacement, True, rows)
            # the last block is shifted back to end at the last row: count a row once
            fresh = (rows >= i * rows_a_block)[:, None]
            within = (pairs.mask & (pairs.r < spec.h) & fresh).astype(jnp.int32)
            own = own.at[rows].add(within.sum(axis=1, dtype=jnp.int32))
            if once:  # each pair in one row: count it at its other end
                other = other.at[ib.ravel()].add(within.ravel(), mode="drop")
            return own, other

        zero = jnp.zeros(n, jnp.int32)
        own, other = jax.jit(lambda: jax.lax.fori_loop(0, n_blocks, body, (zero, zero)))()
        per_particle = own + other
    else:
        pairs = gather_pairs(idx, particles.position, displacement, dense)
        within = pairs.mask & (pairs.r < spec.h)
        per_particle = jax.ops.segment_sum(within.astype(jnp.int32), pairs.a,
                                           num_segments=n)
    per_particle = np.asarray(per_particle)
    active = np.asarray(particles.kind) != Kind.PARKED
    return {
        "mean_neighbours": float(per_particle.mean()),
        "mean_neighbours_active": float(per_particle[active].mean()),
        "pairs": 0.5 * float(per_particle.sum()),
    }


def max_rss_bytes() -> int:
    """Peak resident set size of this process so far (bytes)."""
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return int(rss if sys.platform == "darwin" else rss * 1024)


def time_chunks(runner: Runner, params, state, repeats: int):
    """(state after ``repeats`` more chunks, wall seconds of each); every chunk waits for
    the device (``block_until_ready``)."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        state = runner.advance(params, state, 1e9)
        jax.block_until_ready(state)
        times.append(time.perf_counter() - t0)
    return state, times
