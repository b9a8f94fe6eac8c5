"""What accuracy costs in time: error against analytic solutions vs wall time per run.

    python experiments/accuracy_cost.py                  # the full study (19 min on 2 shared cores)
    python experiments/accuracy_cost.py --quick --out /tmp/ac    # smoke size (~2 min)
    python experiments/accuracy_cost.py --subprocess     # one process per run (clean RSS)
    python experiments/accuracy_cost.py --out experiments/results --overwrite  # the record

Sweeps (all runs in this process by default; ``--subprocess`` runs each in its own, so
that the RSS growth is that run's own):

* resolution: plane Poiseuille start-up (``configs/poiseuille.toml``, Re = 10,
  symplectic, no-slip walls) to tau = nu t / d^2 = 0.1 at d/R for R in ``--resolutions``,
  for float32 and float64 and kernel support h/dx0 in ``--h-over-dx``: one Pareto curve per
  (precision, kernel), and the convergence order fitted on resolution.
* neighbour-list format: jax-md sparse against the dense default.
* effects: shifting on, LES on, and the paper's Verlet with an Euler step every 40 steps
  (``time.euler_every = 40``) or never (``0``) instead of the symplectic scheme.
* Taylor-Green (Re = 100, dx/8 jitter) decay-rate error, shifting on and off.

Per run: error (Poiseuille: max and RMS |u - u_exact| / u_max over the fluid at the end;
Taylor-Green: |b / b_exact - 1| of the kinetic-energy decay rate), steps, compile time
(ahead-of-time ``lower().compile()``, apart), run time (median over ``--repeats`` runs
from the start state, compiled once), wall time per simulated second, peak memory as the
growth of the process's max RSS during the run (compiler included, CPU backend) and XLA's
``memory_analysis`` of the compiled chunk (arguments + outputs + temporaries).

Writes ``accuracy_cost.csv``, ``accuracy_cost.md`` and ``accuracy_cost_pareto.png`` into
``--out`` (default ``runs/experiments/``); refuses to replace them without ``--overwrite``.
The measurements are ``sphjax.accuracy_cost``'s; this script is their command line.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# this checkout's sphjax, not another installed copy
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from sphjax import accuracy_cost as ac  # noqa: E402


def measure_in_subprocess(run: dict, repeats: int) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
    out = subprocess.run([sys.executable, __file__, "--one", json.dumps(run),
                          "--repeats", str(repeats)], capture_output=True, text=True, env=env,
                         check=False)
    if out.returncode != 0:
        raise RuntimeError(f"run {run} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


FULL = dict(resolutions=[8, 12, 16, 24], dtypes=["float32", "float64"],
            h_over_dx=[3.0, 4.0], format_resolutions=[12, 24], effect_resolution=16,
            effects=["shifting", "les", "verlet_euler40", "verlet_euler0"],
            tg_resolutions=[24, 40], repeats=3, inprocess=True)
QUICK = dict(FULL, resolutions=[8, 10], h_over_dx=[3.0], format_resolutions=[8],
             effect_resolution=8, tg_resolutions=[12], repeats=1)


def parse(argv=None):
    from _out import RUNS, options, target

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true",
                    help="smoke size: tiny grid, one repeat, in-process (flags still override)")
    options(ap, "")
    ap.add_argument("--resolutions", type=int, nargs="+", help="Poiseuille d/dx levels")
    ap.add_argument("--dtypes", nargs="+", choices=["float32", "float64"])
    ap.add_argument("--h-over-dx", type=float, nargs="+", help="kernel support / dx")
    ap.add_argument("--format-resolutions", type=int, nargs="*", help="sparse-list runs")
    ap.add_argument("--effect-resolution", type=int)
    ap.add_argument("--effects", nargs="*", choices=list(ac.VARIANTS)[1:5])
    ap.add_argument("--tg-resolutions", type=int, nargs="*", help="Taylor-Green runs")
    ap.add_argument("--repeats", type=int)
    ap.add_argument("--subprocess", dest="inprocess", action="store_false", default=None,
                    help="each run in its own process (clean peak RSS, slower)")
    ap.add_argument("--one", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    for key, value in (QUICK if args.quick else FULL).items():
        if getattr(args, key) is None:
            setattr(args, key, value)
    if not args.one:  # refuse before the study, not after it
        args.out = target(args.out or RUNS, args.overwrite, *ac.OUTPUTS)
    return args


def main(argv=None):
    args = parse(argv)
    if args.one:
        print(json.dumps(ac.measure(json.loads(args.one), args.repeats or 1)))
        return None
    runs = ac.plan(resolutions=args.resolutions, dtypes=args.dtypes, h_over_dx=args.h_over_dx,
                   format_resolutions=args.format_resolutions,
                   effect_resolution=args.effect_resolution, effects=args.effects,
                   tg_resolutions=args.tg_resolutions)
    rows, fits = ac.run_study(runs, args.repeats,
                              None if args.inprocess else measure_in_subprocess,
                              log=lambda line: print(line, flush=True))
    command = "python experiments/accuracy_cost.py" + (" " + " ".join(argv or sys.argv[1:]))
    ac.write_outputs(rows, fits, args.out, command.strip())
    for f in fits:
        print(f"convergence order {f['dtype']} h = {f['h_over_dx']:g} dx: "
              f"{f['order_max']:.2f} (max), {f['order_rms']:.2f} (RMS)")
    return rows, fits


if __name__ == "__main__":
    main()
