"""Each pair once or twice? (issue 27, "no wasted slots"): a measurement, not the engine.

    python benchmarks/bench_pair_once.py [--side 31] [--repeats 7]

On ``bench_paired``'s 31^3 periodic Taylor-Green box (float32, x64 off, the engine's
default cell-list build), a density + pressure + viscosity pass written two ways on the
same list:

* ``both ends``: what the engine does, every pair listed in both rows (a's and b's), each
  row summing its own pairs (gathers only, no scatter);
* ``once``: each pair kept in one of its two rows only (a half list, compacted at rebuild
  time to the fullest half row; ``half_list``), its antisymmetric terms evaluated once and
  added to a's row by a row sum and to b by a scatter-add (``.at[b].add``), with equal
  and opposite momentum (the pair force of eqs. 9-10 is antisymmetric for equal masses).

It prints the compile time apart, the median time of each pass and the median ratio
once / both (with its range) over ``--repeats`` alternations, and checks that both
passes give the same rates (to float32 round-off).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("JAX_ENABLE_X64", "0")
sys.path.insert(0, str(Path(__file__).resolve().parent))


def pair_terms(x_ab, r, v_ab, rho_a, rho_b, p_a, p_b, m_b, h, nu, eps2, dim):
    """Per-pair d rho_a/dt, and the pressure + viscous acceleration of a (m/s^2)."""
    from sphjax import kernels

    f = kernels.grad_factor(r, h, dim)
    drho = m_b * f * (v_ab * x_ab).sum(-1)
    pres = -m_b * (p_a + p_b) * f / (rho_a * rho_b)
    visc = 4.0 * nu * m_b / (rho_a + rho_b) * f * r**2 / (r**2 + eps2)
    return drho, pres[..., None] * x_ab + visc[..., None] * v_ab


def make_passes(spec, params, n):
    import jax
    import jax.numpy as jnp

    from sphjax import eos
    from sphjax.neighbors import make_space

    disp, _ = make_space(spec.domain)
    h, nu, eps2, dim = spec.h, params.nu, (0.1 * spec.smoothing_length) ** 2, spec.dim

    def ends(idx, x, v, rho, m):
        mask = idx < n
        b = jnp.where(mask, idx, jnp.arange(n)[:, None])
        x_ab = disp(x[:, None, :], x[b])
        r = jnp.sqrt(jnp.maximum((x_ab**2).sum(-1), 1e-30))
        mask = mask & (r < h)
        p = eos.pressure(rho, params)
        return b, mask, x_ab, r, v[:, None] - v[b], rho[:, None], rho[b], p[:, None], p[b], m[b]

    @jax.jit
    def both(idx, x, v, rho, m):
        b, mask, x_ab, r, v_ab, ra, rb, pa, pb, mb = ends(idx, x, v, rho, m)
        drho, acc = pair_terms(x_ab, r, v_ab, ra, rb, pa, pb, mb, h, nu, eps2, dim)
        return (jnp.where(mask, drho, 0.0).sum(1),
                jnp.where(mask[..., None], acc, 0.0).sum(1))

    @jax.jit
    def once(half, x, v, rho, m):
        b, mask, x_ab, r, v_ab, ra, rb, pa, pb, mb = ends(half, x, v, rho, m)
        drho, acc = pair_terms(x_ab, r, v_ab, ra, rb, pa, pb, mb, h, nu, eps2, dim)
        drho = jnp.where(mask, drho, 0.0)
        acc = jnp.where(mask[..., None], acc, 0.0)
        # eq. 9 is symmetric in (a, b) for equal masses; the accelerations antisymmetric
        drho_n = drho.sum(1).at[b.ravel()].add(drho.ravel())
        acc_n = acc.sum(1).at[b.ravel()].add(-acc.reshape(-1, dim))
        return drho_n, acc_n

    return both, once


def half_list(idx, n):
    """Each pair in one of its two rows, compacted to the fullest half row (padding n):
    in a's row where b - a (mod n) is below n / 2 (at exactly n / 2, where b > a), which
    splits every row about evenly (keeping b > a would leave the first rows full)."""
    import numpy as np

    idx = np.asarray(idx)
    a = np.arange(n)[:, None]
    ahead = (idx - a) % n
    keep = (idx < n) & (idx != a) & ((2 * ahead < n) | ((2 * ahead == n) & (idx > a)))
    width = int(keep.sum(1).max())
    order = np.argsort(~keep, axis=1, kind="stable")[:, :width]
    half = np.take_along_axis(np.where(keep, idx, n), order, axis=1)
    return half.astype(np.int32), width


def main(argv=None):
    import jax
    import numpy as np
    from bench_paired import _box

    import sphjax
    from sphjax.neighbors import neighbor_fn

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--side", type=int, default=31)
    ap.add_argument("--repeats", type=int, default=7)
    a = ap.parse_args(argv)
    scene, state = _box(sphjax, a.side)
    spec, params, p = scene.spec, scene.params, state.particles
    n = p.n
    nbrs = neighbor_fn(spec.domain, spec.neighbors).allocate(p.position)
    half, width = half_list(nbrs.idx, n)
    half = jax.numpy.asarray(half)
    both, once = make_passes(spec, params, n)
    args = (p.position, p.velocity, p.density, p.mass)
    compile_s = {}
    for name, fn, idx in (("both", both, nbrs.idx), ("once", once, half)):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(idx, *args))
        compile_s[name] = time.perf_counter() - t0
    ref, new = both(nbrs.idx, *args), once(half, *args)
    for r_, n_, what in zip(ref, new, ("density rate", "acceleration"), strict=True):
        scale = float(np.abs(np.asarray(r_)).max())
        err = float(np.abs(np.asarray(r_) - np.asarray(n_)).max())
        print(f"{what}: max |once - both| = {err:.2e} of {scale:.3e}")
    times = {"both": [], "once": []}
    for _ in range(a.repeats):
        for name, fn, idx in (("both", both, nbrs.idx), ("once", once, half)):
            t0 = time.perf_counter()
            jax.block_until_ready(fn(idx, *args))
            times[name].append(time.perf_counter() - t0)
    ratios = [o / b for o, b in zip(times["once"], times["both"], strict=True)]
    for name in times:
        print(f"{name}: compile+first {compile_s[name]:.2f} s, median "
              f"{statistics.median(times[name]):.4f} s")
    print(f"N {n}, K {nbrs.idx.shape[1]} slots (both ends), {width} (once); once / both "
          f"median {statistics.median(ratios):.3f} (range {min(ratios):.3f}-"
          f"{max(ratios):.3f}) over {a.repeats} alternations")


if __name__ == "__main__":
    main()
