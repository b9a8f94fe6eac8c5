"""Chaotic horizons remedy: many short differentiated windows started from the states of
one spin-up run; per-window gradients of the window-averaged profile loss, then their
mean, standard deviation and signal-to-noise ratio |mean| / (std / sqrt(n)).

Each window k starts at step k * stride of an undifferentiated run and is differentiated
over ``--steps`` steps only, so no gradient goes through more than that horizon (the
gradient through a long chaotic horizon grows like exp(lambda T) and is useless); the
average over windows estimates the gradient of the long-time statistics. The data are
synthetic profiles (C_s = 0.12, C_I = 0.00066) from the first window. A user reads the
table: if |mean| is not several standard errors, the gradient is not informative at this
horizon / number of windows.

    python experiments/windows.py [--scene ...] [--windows 6] [--stride 20] [--steps 6]
        [--out FILE] [--overwrite]
Writes runs/experiments/windows[_<scene>].md (or --out).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np
from _out import RUNS, options, target

import sphjax
from sphjax import calibrate as cal

ROOT = Path(__file__).resolve().parents[1]
NAMES = ("les_cs", "les_ci")
TRUTH = dict(les_cs=0.12, les_ci=0.00066)
POINT = (0.16, 0.001)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scene", default=str(ROOT / "configs" / "shear_les.toml"))
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--windows", type=int, default=6)
    ap.add_argument("--stride", type=int, default=20)
    ap.add_argument("--steps", type=int, default=6)
    options(ap, "windows[_<scene>].md")
    argv = sys.argv[1:] if argv is None else argv
    a = ap.parse_args(argv)
    scene = sphjax.load(a.scene, a.set)
    tag = "" if scene.name == "shear_les" else f"_{scene.name}"
    out = target(a.out or RUNS / f"windows{tag}.md", a.overwrite)
    st = cal.scene_stations(scene)
    t0 = time.perf_counter()
    states = [scene.initial_state()]
    for _ in range(a.windows - 1):
        states.append(cal.spin_up(scene, a.stride, states[-1]))
    prob = cal.Problem(scene, st, None, a.steps, state=states[0])
    dt = scene.params.les_cs.dtype
    prob = dataclasses.replace(prob, data=cal.synthetic_data(prob, scene.params._replace(
        **{k: jnp.asarray(v, dt) for k, v in TRUTH.items()})))
    vg = cal.window_value_and_grad(prob, NAMES)
    theta = jnp.log(jnp.asarray(POINT))
    data = jnp.asarray(prob.data.v)
    rows = []
    for k, s in enumerate(states):
        nbrs = prob.neighbors.update(s.particles.position)
        (value, aux), g = vg(theta, scene.params, data, s, nbrs)
        assert not bool(aux["overflow"]), "neighbour overflow in a window"
        rows.append((k, float(s.time), float(value), float(g[0]), float(g[1])))
        print(rows[-1], flush=True)
    g = np.asarray([r[3:] for r in rows])
    finite = np.all(np.isfinite(g), axis=1)  # a non-finite window is reported, not averaged
    g = g[finite]
    mean, std = g.mean(0), g.std(0, ddof=1)
    snr = np.abs(mean) / (std / np.sqrt(len(g)))
    lines = [f"# Gradient across windows ({scene.name}, {scene.particles.n} particles, "
             f"{scene.spec.dtype})", "",
             f"`python experiments/windows.py {' '.join(argv or [])}`: {a.windows} windows "
             f"of {a.steps} differentiated steps, one every {a.stride} steps of a spin-up "
             f"run; d loss / d log C at C_s = {POINT[0]}, C_I = {POINT[1]}; "
             f"{time.perf_counter() - t0:.0f} s wall.", "",
             "| window | t start (s) | loss | dL/dlogC_s | dL/dlogC_I |", "|---|---|---|---|---|"]
    lines += [f"| {k} | {t:.3g} | {v:.4g} | {a_:.4g} | {b:.4g} |" for k, t, v, a_, b in rows]
    lines += ["", f"Statistics over the {int(finite.sum())} windows of {len(finite)} whose "
              "gradient is finite" + ("." if finite.all() else
                                      f" (non-finite: windows "
                                      f"{', '.join(str(k) for k in np.flatnonzero(~finite))})."),
              "", "| | dL/dlogC_s | dL/dlogC_I |", "|---|---|---|",
              f"| mean | {mean[0]:.4g} | {mean[1]:.4g} |",
              f"| std across windows | {std[0]:.3g} | {std[1]:.3g} |",
              f"| SNR = mean / std err | {snr[0]:.3g} | {snr[1]:.3g} |"]
    out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
