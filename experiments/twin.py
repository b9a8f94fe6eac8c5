"""Twin experiment: synthetic profiles at C_s = 0.12, C_I = 0.00066; calibrate from
C_s = 0.20, C_I = 0.002 and report the recovered values, the loss drop and how
identifiable C_I is (|dL/dlog C_I| / |dL/dlog C_s| along the way).

    python experiments/twin.py [--scene configs/shear_les.toml] [--set K=V] [--steps 6]
        [--iterations 20] [--float32] [--out DIR] [--overwrite]
Writes runs/experiments/twin[_<scene>]/ (or --out DIR): history.csv, history.png,
summary.md and the optimiser's checkpoint calibration.npz.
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
START = dict(les_cs=0.20, les_ci=0.002)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scene", default=str(ROOT / "configs" / "shear_les.toml"))
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--steps", type=int, default=6)
    ap.add_argument("--spinup-steps", type=int, default=0)
    ap.add_argument("--iterations", type=int, default=20)
    ap.add_argument("--float32", action="store_true")
    options(ap, "twin[_<scene>]/")
    argv = sys.argv[1:] if argv is None else argv
    a = ap.parse_args(argv)
    dtype = [] if a.float32 else ['run.dtype="float64"']
    scene = sphjax.load(a.scene, [*dtype, *a.set])
    tag = "" if scene.name == "shear_les" else f"_{scene.name}"
    out = target(a.out or RUNS / f"twin{tag}", a.overwrite, cal.HISTORY, cal.PLOT,
                 "summary.md", cal.CHECKPOINT)
    (out / cal.CHECKPOINT).unlink(missing_ok=True)  # a fresh start, not a resumed one
    st = cal.scene_stations(scene)
    t0 = time.perf_counter()
    prob = cal.Problem(scene, st, None, a.steps, state=cal.spin_up(scene, a.spinup_steps))
    dt = scene.params.les_cs.dtype
    prob = dataclasses.replace(prob, data=cal.synthetic_data(prob, scene.params._replace(
        **{k: jnp.asarray(v, dt) for k, v in TRUTH.items()})))
    res = cal.calibrate(prob, NAMES, start=START, iterations=a.iterations, out=out,
                        truth=TRUTH)
    h = res.history
    best = min(h, key=lambda r: r["loss"])
    cs, ci = (float(x) for x in res.theta)
    sens = [abs(r["grad_les_ci"] * r["les_ci"]) / max(abs(r["grad_les_cs"] * r["les_cs"]),
                                                      1e-300) for r in h]
    lines = [f"# Twin experiment ({scene.name}, {scene.particles.n} particles, "
             f"{scene.spec.dtype}, horizon {a.steps} steps after {a.spinup_steps} spin-up "
             "steps)", "",
             f"`python experiments/twin.py {' '.join(argv or [])}`, {a.iterations} Adam "
             f"iterations, {time.perf_counter() - t0:.0f} s wall on the shared 2-core CPU.",
             "", "| | C_s | C_I | loss |", "|---|---|---|---|",
             f"| truth | {TRUTH['les_cs']} | {TRUTH['les_ci']} | 0 |",
             f"| start | {START['les_cs']} | {START['les_ci']} | {h[0]['loss']:.3g} |",
             f"| final | {cs:.5f} ({100 * (cs / TRUTH['les_cs'] - 1):+.2f} %) | {ci:.3g} "
             f"({100 * (ci / TRUTH['les_ci'] - 1):+.0f} %) | last evaluated "
             f"{h[-1]['loss']:.3g} |",
             f"| lowest loss (it {best['iteration']}) | {best['les_cs']:.5f} | "
             f"{best['les_ci']:.3g} | {best['loss']:.3g} |", "",
             f"Loss drop start / last evaluated: {h[0]['loss'] / h[-1]['loss']:.0f}x; "
             f"start / lowest: {h[0]['loss'] / best['loss']:.0f}x.", "",
             "C_I identifiability: |dL/dlog C_I| / |dL/dlog C_s| = "
             f"{np.median(sens):.1e} (median over the iterations; range "
             f"{min(sens):.1e} .. {max(sens):.1e})."]
    (out / "summary.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
