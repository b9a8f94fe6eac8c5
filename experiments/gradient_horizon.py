"""Where does the adjoint gradient stop agreeing with finite differences as the
differentiated horizon grows?

For each horizon T (steps) the profile RMSE against synthetic data (made at C_s = 0.12,
C_I = 0.00066) is differentiated at C_s = 0.16, C_I = 0.001 with respect to log C_s and
log C_I, and compared with central differences of step 1e-4 in log space (float64).

    python experiments/gradient_horizon.py [--scene configs/shear_les.toml] [--set K=V]
        [--horizons 6,24,96] [--out FILE] [--overwrite]
Writes runs/experiments/gradient_horizon[_<scene>].md (or --out).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from pathlib import Path

import jax.numpy as jnp
from _out import RUNS, options, target

import sphjax
from sphjax import calibrate as cal

ROOT = Path(__file__).resolve().parents[1]
NAMES = ("les_cs", "les_ci")
TRUTH = dict(les_cs=0.12, les_ci=0.00066)
POINT = (0.16, 0.001)
EPS = 1e-4


def chunk(n: int, every: int):
    """A checkpoint chunk ~ sqrt(n), a multiple of ``every`` dividing n (None if n small)."""
    ks = [k for k in range(every, n + 1, every) if n % k == 0 and k <= 1.01 * math.sqrt(n)]
    return ks[-1] if ks and n >= 16 else None


def check(scene, n_steps: int) -> dict:
    st = cal.scene_stations(scene)
    prob = cal.Problem(scene, st, None, n_steps, chunk(n_steps, st.sample_every))
    t0 = time.perf_counter()
    prob = dataclasses.replace(prob, data=cal.synthetic_data(prob, scene.params._replace(
        **{k: jnp.asarray(v, scene.params.les_cs.dtype) for k, v in TRUTH.items()})))
    vg = prob.value_and_grad(NAMES)
    target = jnp.asarray(prob.data.v)
    theta = jnp.log(jnp.asarray(POINT))
    (value, _), grad = vg(theta, scene.params, target)
    row = dict(steps=n_steps, loss=float(value), wall_s=0.0)
    for i, n in enumerate(NAMES):
        e = jnp.zeros(2).at[i].set(EPS)
        fd = (float(vg(theta + e, scene.params, target)[0][0])
              - float(vg(theta - e, scene.params, target)[0][0])) / (2 * EPS)
        row[f"grad_{n}"] = float(grad[i])
        row[f"fd_{n}"] = fd
        row[f"rel_{n}"] = abs(float(grad[i]) / fd - 1) if fd else float("inf")
    row["wall_s"] = time.perf_counter() - t0
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scene", default=str(ROOT / "configs" / "shear_les.toml"))
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--horizons", default="6,24,96")
    options(ap, "gradient_horizon[_<scene>].md")
    argv = sys.argv[1:] if argv is None else argv
    a = ap.parse_args(argv)
    scene = sphjax.load(a.scene, ['run.dtype="float64"', *a.set])
    tag = "" if scene.name == "shear_les" else f"_{scene.name}"
    out = target(a.out or RUNS / f"gradient_horizon{tag}.md", a.overwrite)
    rows = []
    for n in map(int, a.horizons.split(",")):
        rows.append(check(scene, n))
        print(rows[-1], flush=True)
    lines = [f"# Gradient vs central differences as the horizon grows ({scene.name}, "
             f"{scene.particles.n} particles, float64)", "",
             f"`python experiments/gradient_horizon.py {' '.join(argv or [])}` (shared "
             "2-core CPU). d loss / d log C at C_s = 0.16, C_I = 0.001; data from C_s = "
             f"0.12, C_I = 0.00066; central differences, step {EPS} in log C.", "",
             "| steps | loss | dL/dlogC_s | rel. err. | dL/dlogC_I | rel. err. | "
             "C_I / C_s sensitivity | s |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['steps']} | {r['loss']:.4g} | {r['grad_les_cs']:.6g} | "
                     f"{r['rel_les_cs']:.1e} | {r['grad_les_ci']:.4g} | "
                     f"{r['rel_les_ci']:.1e} | "
                     f"{abs(r['grad_les_ci'] / r['grad_les_cs']):.1e} | {r['wall_s']:.0f} |")
    out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
