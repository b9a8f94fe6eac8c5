"""Sample profile data for ``sphjax calibrate``: the station profiles of one short run of
the coarse bend at known LES constants (C_s = 0.12, C_I = 0.00066), written in the
profile CSV format (``station,direction,r_over_D,v_over_vB,vrms_over_vB``).

    python experiments/sample_profiles.py [--scene configs/pipe_bend_coarse.toml]
        [--resolution 4] [--steps 20] [--set K=V] [--out FILE] [--overwrite]

Writes runs/experiments/sample_profiles_<scene>.csv (or --out FILE). The shipped file is
refreshed with ``--out data/sample_profiles_pipe_bend_coarse.csv --overwrite``.

The run starts from the scene's initial state and lasts ``--steps`` steps, the horizon
``sphjax calibrate --steps`` differentiates (default 20 in both), so calibrating the same
scene at the same resolution against this file is a twin experiment whose answer is
known:

    sphjax calibrate configs/pipe_bend_coarse.toml \\
        --data data/sample_profiles_pipe_bend_coarse.csv --out runs/cal \\
        --set geometry.resolution=4 --start les_cs=0.2,les_ci=0.002
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
from _out import RUNS, options, target

import sphjax
from sphjax import calibrate as cal
from sphjax import diagnostics

ROOT = Path(__file__).resolve().parents[1]
TRUTH = dict(les_cs=0.12, les_ci=0.00066)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", default=str(ROOT / "configs" / "pipe_bend_coarse.toml"))
    ap.add_argument("--resolution", type=int, default=4, help="geometry.resolution")
    ap.add_argument("--steps", type=int, default=20,
                    help="steps of the run (the calibration horizon)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    options(ap, "sample_profiles_<scene>.csv")
    argv = sys.argv[1:] if argv is None else argv
    a = ap.parse_args(argv)
    t0 = time.perf_counter()
    scene = sphjax.load(a.scene, [f"geometry.resolution={a.resolution}", *a.set])
    out = target(a.out or RUNS / f"sample_profiles_{scene.name}.csv", a.overwrite)
    dt = scene.params.les_cs.dtype
    params = scene.params._replace(**{k: jnp.asarray(v, dt) for k, v in TRUTH.items()})
    stations = cal.scene_stations(scene)
    problem = cal.Problem(scene, stations, None, a.steps)
    end, nbrs, acc = jax.jit(lambda p: cal.run_statistics(problem, p))(params)
    if bool(nbrs.did_buffer_overflow) or int(end.status) != 0:
        sys.exit(f"the run did not finish cleanly (overflow {bool(nbrs.did_buffer_overflow)},"
                 f" status {int(end.status)})")
    stats = diagnostics.statistics(stations, acc, float(scene.params.inlet_velocity),
                                   float(scene.params.rho0))
    body = out.with_suffix(".tmp")
    cal.write_profiles(body, stats)
    rows = body.read_text().splitlines()
    header = [
        f"# Sample station profiles for sphjax calibrate: {scene.name} "
        f"({Path(a.scene).name}) at geometry.resolution = {a.resolution}",
        f"# ({scene.particles.n} particles, {scene.spec.dtype}), {a.steps} steps from the "
        f"initial state (t = {float(end.time):.4g} s), {stats.samples} samples,",
        f"# LES constants les_cs = {TRUTH['les_cs']}, les_ci = {TRUTH['les_ci']} "
        "(the truth a calibration should recover).",
        "# Made by: python experiments/sample_profiles.py " + " ".join(argv),
        "# Calibrate against it with the same scene, resolution and --steps.",
    ]
    out.write_text("\n".join([*header, *rows]) + "\n")
    body.unlink()
    print(f"{out}: {len(rows) - 1} points at {len(stats.names)} stations, "
          f"{scene.particles.n} particles, {a.steps} steps, "
          f"{time.perf_counter() - t0:.1f} s wall")


if __name__ == "__main__":
    main()
