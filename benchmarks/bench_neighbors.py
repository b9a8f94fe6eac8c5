"""The neighbour build against one rates pass (a benchmark, not a test).

    python benchmarks/bench_neighbors.py [--scene box|bend|both] [--side 31] [--repeats 5]
        [--inner 5] [--block-rows N] [--builds cells cells:both cells:all-walls jax_md]

Runs as users run: float32 with x64 off. For each build: the compile time of a forced
rebuild (apart), the median of ``--repeats`` forced rebuilds and of as many rates passes
(``make_rates(spec)`` on the same list), their ratio, and the list's shape: pairs
within the support h, slots per particle (K) and the width of a candidate run. The box
is issue 27's: a 3D periodic Taylor-Green box, ``--side``^3 particles, support 3 dx,
effects viscosity + summation_density + periodic. The bend is
``configs/bend_re43000_cpu.toml``. Builds: ``cells`` (the sorted-cell build with the
scene's own ``neighbors.pairs``: each pair once on the box, both ends on the bend),
``cells:both`` (both ends, with the rates neighbors.pairs = "both" gets: whole-list on
the box), ``cells:all-walls`` (wall rows listing every neighbour,
not only the mobile ones: ``neighbors.wall_neighbors = "all"``) and ``jax_md``
(jax-md's build, both ends). The yardstick (a bare density + pressure + viscosity pass
written on the list) runs on lists with both ends only: on a once list a bare row sum
would do half the physics.

Each timing is of ``--inner`` calls inside one jitted ``fori_loop``, each on the
particles (or list) the last returned, divided by ``--inner``, as a chunk's scan runs
them; ``--inner 1`` times a single call, as this script did before 2026-12-23.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import sphjax  # noqa: E402
from sphjax.physics.rates import make_rates  # noqa: E402


def box_state(side: int):
    """(scene, state) of the 3D periodic Taylor-Green box (``bench_paired._box``)."""
    from bench_paired import _box

    return _box(sphjax, side)


def bend_state():
    scene = sphjax.load(ROOT / "configs" / "bend_re43000_cpu.toml", ["neighbors.blocked=false"])
    return scene, scene.initial_state()


def _once(fn, *args):
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    return time.perf_counter() - t0


def looped(fn, inner: int):
    """``fn(carry, *rest) -> carry`` called ``inner`` times in one jitted loop, each call
    on the carry the last returned. The carry holds every per-particle input a call reads
    that a step changes (positions, velocities, densities), so that XLA cannot lift any
    of its work out of the loop, as it could the density pass of a loop that carried
    only velocities."""

    def run(carry, *rest):
        return jax.lax.fori_loop(0, inner, lambda _, c: fn(c, *rest), carry)

    return jax.jit(run)


def nudged(p, acceleration, density_rate=None):
    """Particles ``p`` moved by a tiny fraction of their rates (about a float32 ulp of a
    position, so the list stays valid): the next call of a loop depends on this one."""
    p = p._replace(position=p.position + 1e-9 * acceleration,
                   velocity=p.velocity + 1e-6 * acceleration)
    if density_rate is not None:
        p = p._replace(density=p.density + 1e-9 * density_rate)
    return p


def forced_rebuild(nf, position):
    """``rebuild((position, nbrs)) -> (position, nbrs)`` for ``looped``: ``nf.update`` with
    a reference far away, so it must rebuild, in place as a step does; the positions move
    by nothing that changes the list but depend on it."""
    far = jnp.full_like(position, 1e3)

    def rebuild(carry):
        position, nbrs = carry
        nbrs = nf.update(position, nbrs.set(reference_position=far))
        return position + 1e-9 * (nbrs.idx[:, :1] % 2), nbrs

    return rebuild


def rates_call(spec, nbrs):
    """``rates(p, params, idx) -> p`` for ``looped``: the scene's rates pass on the list
    (with its wall rows' columns, as a step has), the particles nudged by the result."""
    wall_k = sphjax.neighbors.wall_columns(nbrs)
    make = make_rates(spec)

    def rates(p, params, idx):
        r = make(params, p, idx, wall_k)
        return nudged(p, r.acceleration, r.density_rate)

    return rates


def paired(build_fn, build_args, rates_fn, rates_args, repeats: int):
    """Compile times, then ``repeats`` alternating (rebuild, rates) timings: medians and
    the median ratio with its spread (min, max), paired so that drift cancels."""
    c_build, c_rates = _once(build_fn, *build_args), _once(rates_fn, *rates_args)
    tb, tr = [], []
    for _ in range(repeats):
        tb.append(_once(build_fn, *build_args))
        tr.append(_once(rates_fn, *rates_args))
    ratios = [b / r for b, r in zip(tb, tr, strict=True)]
    med_b, med_r = statistics.median(tb), statistics.median(tr)
    return dict(compile_build=c_build - med_b, compile_rates=c_rates - med_r, build_s=med_b,
                rates_s=med_r, ratio=statistics.median(ratios), ratio_lo=min(ratios),
                ratio_hi=max(ratios))


def bare_rates(spec, params):
    """The yardstick: density (kernel sum), Tait pressure, symmetric pressure gradient and
    Morris viscosity written plainly on jax-md's dense list (the same (N, K) index array),
    two passes like the engine's; the least the libraries allow for the box's physics."""
    from jax_md import space

    h, eps2 = spec.h, (0.01 * spec.h) ** 2  # 3D normalisation below
    box = jnp.asarray(spec.domain.box, jnp.float32)

    def disp(xa, xb):  # (N, d), (N, K, d) -> (N, K, d)
        return space.periodic_displacement(box, xa[:, None, :] - xb)

    def rates(p, idx):
        n = p.position.shape[0]
        mask = idx < n
        j = jnp.where(mask, idx, jnp.arange(n)[:, None])
        x = disp(p.position, p.position[j])
        r2 = jnp.sum(x**2, -1)
        r = jnp.sqrt(jnp.maximum(r2, 1e-30))
        q = jnp.clip(r / h, 0.0, 1.0)
        norm = 21.0 / (2.0 * jnp.pi * h**3)
        w = jnp.where(mask, norm * (1 - q) ** 4 * (1 + 4 * q), 0.0)
        m_j = p.mass[j]
        rho = jnp.sum(m_j * w, 1) + p.mass * norm
        pr = params.rho0 * params.c0**2 / 7.0 * ((rho / params.rho0) ** 7 - 1.0)
        f = jnp.where(mask, -20.0 * norm * (1 - q) ** 3 / h**2, 0.0)  # grad W = f x
        rho_j, p_j, v_j = rho[j], pr[j], p.velocity[j]
        coef = -m_j * (pr[:, None] / rho[:, None] ** 2 + p_j / rho_j**2) * f
        v_ij = p.velocity[:, None, :] - v_j
        visc = m_j * 2 * params.nu * f * r2 / (rho_j * (r2 + eps2))
        return jnp.sum(coef[..., None] * x + visc[..., None] * v_ij, 1)

    return jax.jit(rates)


def measure(scene, state, build: str, repeats: int, inner: int,
            block_rows: int | None = None) -> dict:
    build, _, variant = build.partition(":")
    once = scene.spec.neighbors.once and build == "cells" and variant != "both"
    wall_rows = 0 if variant == "all-walls" else scene.spec.neighbors.wall_rows
    # both ends on the box: the rates "auto" gives neighbors.pairs = "both" (whole-list
    # at 29,791 particles), not the blocked rates it gives the once list
    blocked = scene.spec.neighbors.blocked if once or not scene.spec.neighbors.once else \
        scene.particles.n > sphjax.config.AUTO_BLOCKED_ABOVE
    spec = dataclasses.replace(scene.spec, neighbors=dataclasses.replace(
        scene.spec.neighbors, build=build, once=once, wall_rows=wall_rows, blocked=blocked,
        block_rows=block_rows or scene.spec.neighbors.block_rows))
    nf = sphjax.neighbors.neighbor_fn(spec.domain, spec.neighbors)
    p = state.particles
    nbrs = nf.allocate(p.position)
    wall_k = sphjax.neighbors.wall_columns(nbrs)
    rebuild = looped(forced_rebuild(nf, p.position), inner)
    rates = looped(rates_call(spec, nbrs), inner)
    timing = paired(rebuild, ((p.position, nbrs),), rates, (p, scene.params, nbrs.idx),
                    repeats)
    timing.update(build_s=timing["build_s"] / inner, rates_s=timing["rates_s"] / inner)
    if spec.domain.periodic[0] and not once:  # the yardstick, paired with the rates
        bare_fn = bare_rates(spec, scene.params)
        bare = looped(lambda p, idx: nudged(p, bare_fn(p, idx)), inner)
        yard = paired(rates, (p, scene.params, nbrs.idx), bare, (p, nbrs.idx), repeats)
        yard["rates_s"] /= inner
        timing.update(bare_s=yard["rates_s"], rates_over_bare=yard["ratio"],
                      rates_over_bare_lo=yard["ratio_lo"], rates_over_bare_hi=yard["ratio_hi"])
    idx = np.asarray(nbrs.idx)
    n = p.n
    pos = np.asarray(p.position, np.float64)
    real = idx < n
    d = pos[:, None, :] - pos[np.minimum(idx, n - 1)]
    box = np.asarray(spec.domain.box)
    per = np.asarray(spec.domain.periodic)
    d = np.where(per, d - box * np.round(d / box), d)
    within = real & (np.sum(d**2, -1) < spec.h**2)
    if once:  # a pair's other end is in the other row
        within_h, listed = 2 * within.sum(), 2 * real.sum()
    else:
        within_h, listed = within.sum(), real.sum()
    label = spec.neighbors.build + (" (once)" if once else "") + (
        " (wall rows: mobile neighbours)" if wall_k else "")
    cap = nbrs.cell_list_capacity
    width = f"{int(cap)}" + (f"; walls {cap.wall_candidates}, K {wall_k}" if wall_k else "")
    return dict(n=n, build=label, **timing, pairs_h=float(within_h) / n,
                listed=float(listed) / n, slots=idx.shape[1], width=width)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scene", choices=("box", "bend", "both"), default="both")
    ap.add_argument("--side", type=int, default=31)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--inner", type=int, default=5, help="calls a timed loop (1: a loop of one "
                    "call, which XLA inlines: an isolated call)")
    ap.add_argument("--block-rows", type=int, default=None,
                    help="rows a block of the build and blocked rates (default: the "
                    "scene's, neighbors.block_rows = \"auto\")")
    ap.add_argument("--builds", nargs="+", default=["cells", "cells:both", "jax_md"])
    a = ap.parse_args(argv)
    if a.inner < 1 or (a.block_rows is not None and a.block_rows < 1):
        ap.error("--inner and --block-rows must be positive")
    print(f"devices: {jax.devices()}, x64 {jax.config.jax_enable_x64}; float32")
    print("| scene | build | N | pairs within h | listed | slots K | run width | compile "
          "rebuild (s) | rebuild (s) | rates pass (s) | rebuild / rates (min-max) |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    scenes = {"box": lambda: box_state(a.side), "bend": bend_state}
    for name in (("box", "bend") if a.scene == "both" else (a.scene,)):
        for build in a.builds:
            r = measure(*scenes[name](), build, a.repeats, a.inner, a.block_rows)
            print(f"| {name} | {r['build']} | {r['n']} | {r['pairs_h']:.1f} | {r['listed']:.1f} | "
                  f"{r['slots']} | {r['width']} | {r['compile_build']:.1f} | "
                  f"{r['build_s']:.3f} | {r['rates_s']:.3f} | {r['ratio']:.2f} "
                  f"({r['ratio_lo']:.2f}-{r['ratio_hi']:.2f}) |", flush=True)
            if "bare_s" in r:
                print(f"|   yardstick: a bare jax-md density + pressure + viscosity pass "
                      f"on the same list {r['bare_s']:.3f} s; the engine's rates / bare "
                      f"{r['rates_over_bare']:.2f} ({r['rates_over_bare_lo']:.2f}-"
                      f"{r['rates_over_bare_hi']:.2f}) |", flush=True)


if __name__ == "__main__":
    main()
