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
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"
# this checkout's sphjax, not another installed copy; experiments/ for _out when this file
# is imported by path (tests/helpers.py: load_script) rather than run
for _path in (ROOT, ROOT / "experiments"):
    if str(_path) not in sys.path:
        sys.path.insert(0, str(_path))
OUTPUTS = ("accuracy_cost.csv", "accuracy_cost.md", "accuracy_cost_pareto.png")

COLUMNS = [
    "case", "sweep", "variant", "resolution", "dtype", "h_over_dx", "format", "n_particles",
    "n_fluid", "mean_neighbours", "status", "steps", "sim_time", "error", "error_rms",
    "compile_s", "compiles", "run_s", "repeats", "wall_per_sim_s", "us_per_particle_step",
    "rss_delta_mb", "xla_bytes_per_particle",
]

TAU = 0.1  # Poiseuille end time in viscous units nu t / d^2
LENGTH_DX = 16  # periodic channel length in particle spacings

VARIANTS = {
    "base": [],
    "shifting": ['scene.effects=["viscosity", "body_force", "walls", "no_slip", "periodic", '
                 '"shifting"]'],
    "les": ['scene.effects=["viscosity", "body_force", "walls", "no_slip", "periodic", '
            '"les"]'],
    "verlet_euler40": ['time.scheme="verlet"', "time.euler_every=40"],
    "verlet_euler0": ['time.scheme="verlet"', "time.euler_every=0"],
    "tg_shifting": [],
    "tg_no_shifting": ['scene.effects=["viscosity", "periodic"]'],
}


def plan(args) -> list[dict]:
    """The list of runs of the study."""
    runs = []

    def add(sweep, variant, resolution, dtype="float32", h=3.0, fmt="dense", case="poiseuille"):
        runs.append(dict(case=case, sweep=sweep, variant=variant, resolution=resolution,
                         dtype=dtype, h_over_dx=h, format=fmt))

    for dtype in args.dtypes:
        for h in args.h_over_dx:
            for r in args.resolutions:
                add("resolution", "base", r, dtype, h)
    for r in args.format_resolutions:
        add("format", "base", r, fmt="sparse")
    r = args.effect_resolution
    for variant in args.effects:
        add("effects", variant, r)
    for r in args.tg_resolutions:
        for variant in ("tg_shifting", "tg_no_shifting"):
            add("taylor_green", variant, r, case="taylor_green")
    return runs


def overrides(run: dict) -> list[str]:
    h = run["h_over_dx"]
    out = [f"geometry.resolution={run['resolution']}", f'run.dtype="{run["dtype"]}"',
           f"kernel.h_over_dx={h}", f'neighbors.format="{run["format"]}"']
    if run["case"] == "poiseuille":
        # periodic length 16 dx (>= 3 cells of the list reach at h = 4 dx); d = 1, nu = 0.1
        out += [f"geometry.wall_layers={max(3, math.ceil(h))}",
                f"geometry.length={LENGTH_DX / run['resolution']!r}",
                f"time.end_time={TAU * 1.0**2 / 0.1}"]
    else:
        out += ["time.end_time=0.3", "kernel.viscous_eps=0.03"]
    return out + VARIANTS[run["variant"]]


def measure(run: dict, repeats: int) -> dict:
    """Run one configuration in this process and return its CSV row."""
    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np

    import sphjax
    from sphjax import analytic
    from sphjax.profiling import max_rss_bytes, neighbour_stats, timed_runner

    rss0 = max_rss_bytes()
    scene = sphjax.load(CONFIGS / f"{run['case']}.toml", overrides(run))
    chunk_steps = 50 if run["case"] == "poiseuille" else 25
    runner = timed_runner(scene.spec, chunk_steps)
    fluid = np.asarray(scene.particles.kind) == sphjax.Kind.FLUID
    row = dict(run, n_particles=scene.particles.n, n_fluid=int(fluid.sum()), repeats=0)
    energies = []

    def record(s):
        v = np.asarray(s.particles.velocity)
        mass = np.asarray(s.particles.mass)
        energies.append((float(s.time), float(np.sum(mass * (v**2).sum(1)))))

    times, state = [], None
    runner.allocate(scene.initial_state())  # warms jax-md's eager allocation ops (untimed)
    try:
        for _ in range(repeats):
            energies.clear()
            runner.neighbors = None  # re-allocated from the start state (same capacity)
            compile_before = runner._chunk.compile_s
            t0 = time.perf_counter()
            state = runner.run(scene.params, scene.initial_state(), scene.end_time,
                               on_chunk=record)
            jax.block_until_ready(state)
            times.append(time.perf_counter() - t0 - (runner._chunk.compile_s - compile_before))
            if times[0] > 20:  # a long run: one is enough on a shared 2-core machine
                break
        row["status"] = "ok"
    except sphjax.SimulationError as err:
        state = err.state
        row["status"] = f"failed at step {int(state.fail_step)}"
        times.append(float("nan"))
    run_s = statistics.median(times)
    row.update(repeats=len(times), run_s=run_s, compile_s=runner._chunk.compile_s,
               compiles=runner._chunk.compiles, steps=int(state.step),
               sim_time=float(state.time),
               rss_delta_mb=(max_rss_bytes() - rss0) / 2**20)
    mem = runner._chunk.memory
    row["xla_bytes_per_particle"] = mem["total"] / scene.particles.n if mem else float("nan")
    row["mean_neighbours"] = neighbour_stats(scene.spec, state.particles,
                                             runner.neighbors.idx)["mean_neighbours"]
    row["wall_per_sim_s"] = run_s / max(row["sim_time"], 1e-30)
    row["us_per_particle_step"] = run_s / max(row["steps"], 1) / scene.particles.n * 1e6
    if row["status"] != "ok":
        row["error"] = row["error_rms"] = float("nan")
    elif run["case"] == "poiseuille":
        nu, d = float(scene.params.nu), scene.config["geometry"]["width"]
        force = float(scene.params.body_force[0])
        kinds = np.asarray(state.particles.kind) == sphjax.Kind.FLUID
        y = np.asarray(state.particles.position)[kinds, 1] - scene.layout.wall_plane["bottom"]
        u = np.asarray(state.particles.velocity)[kinds, 0]
        du = (u - analytic.poiseuille_startup(y, float(state.time), d, force, nu))
        u_max = force * d**2 / (8 * nu)
        row["error"] = float(np.max(np.abs(du)) / u_max)
        row["error_rms"] = float(np.sqrt(np.mean(du**2)) / u_max)
    else:
        t, e = np.array(energies).T
        keep = t > 0.05  # skip the acoustic start-up transient (as tests/test_validation.py)
        rate = np.polyfit(t[keep], np.log(e[keep]), 1)[0] / 2
        re = float(scene.config["initial"]["amplitude"] / scene.params.nu)
        row["error"] = float(abs(rate / analytic.taylor_green_decay_rate(re) - 1))
        row["error_rms"] = float("nan")
    return row


def measure_in_subprocess(run: dict, repeats: int) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
    out = subprocess.run([sys.executable, __file__, "--one", json.dumps(run),
                          "--repeats", str(repeats)], capture_output=True, text=True, env=env,
                         check=False)
    if out.returncode != 0:
        raise RuntimeError(f"run {run} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def convergence_order(dx, errors) -> float:
    """Least-squares slope of log(error) against log(dx)."""
    import numpy as np

    dx, errors = np.asarray(dx, float), np.asarray(errors, float)
    ok = np.isfinite(errors) & (errors > 0)
    if ok.sum() < 2:
        return float("nan")
    return float(np.polyfit(np.log(dx[ok]), np.log(errors[ok]), 1)[0])


def orders(rows) -> list[dict]:
    """Convergence order per (dtype, h/dx) curve of the resolution sweep."""
    out = []
    curves = sorted({(r["dtype"], r["h_over_dx"]) for r in rows if r["sweep"] == "resolution"})
    for dtype, h in curves:
        sel = [r for r in rows if r["sweep"] == "resolution" and r["dtype"] == dtype
               and r["h_over_dx"] == h and r["status"] == "ok"]
        dx = [1.0 / r["resolution"] for r in sel]
        out.append(dict(dtype=dtype, h_over_dx=h,
                        resolutions=[r["resolution"] for r in sel],
                        order_max=convergence_order(dx, [r["error"] for r in sel]),
                        order_rms=convergence_order(dx, [r["error_rms"] for r in sel])))
    return out


def write_csv(rows, path: Path):
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})


def fmt(v, spec=".3g"):
    return "–" if isinstance(v, float) and not math.isfinite(v) else format(v, spec)


def write_markdown(rows, fits, path: Path, command: str):
    lines = [
        "# What accuracy costs (measured)", "",
        f"Command: `{command}`. CPU backend, {os.cpu_count()} cores (shared, noisy).",
        "Error: Poiseuille max |u - u_exact| / u_max over the fluid at tau = 0.1 (RMS in "
        "brackets); Taylor-Green |b/b_exact - 1| of the decay rate. Run time: median over "
        "the repeats, compile apart. XLA B/p: memory_analysis of the compiled chunk "
        "(arguments + outputs + temporaries) per particle, the peak device memory of a "
        "step; RSS: growth of the process's peak resident set during the run (compiler "
        "included; in-process runs show 0 when an earlier run already reached that "
        "peak).", "",
        "| case | sweep | variant | d/dx | dtype | h/dx | list | N | nbrs | steps | error "
        "(rms) | compile s | run s | wall s / sim s | µs / particle-step | RSS MB | XLA B/p |",
        "| --- " * 17 + "|",
    ]
    for r in rows:
        err = fmt(r["error"]) if r["status"] == "ok" else r["status"]
        if r["status"] == "ok" and math.isfinite(r["error_rms"]):
            err += f" ({fmt(r['error_rms'])})"
        lines.append(
            f"| {r['case']} | {r['sweep']} | {r['variant']} | {r['resolution']} | "
            f"{r['dtype']} | {r['h_over_dx']:g} | {r['format']} | {r['n_particles']} | "
            f"{r['mean_neighbours']:.1f} | {r['steps']} | {err} | {r['compile_s']:.2f} | "
            f"{fmt(r['run_s'])} | {fmt(r['wall_per_sim_s'])} | "
            f"{fmt(r['us_per_particle_step'])} | {r['rss_delta_mb']:.0f} | "
            f"{fmt(r['xla_bytes_per_particle'], '.0f')} |")
    lines += ["", "Convergence order on resolution (slope of log error vs log dx, "
              "Poiseuille, tau = 0.1):", "",
              "| dtype | h/dx | resolutions | order (max) | order (RMS) |",
              "| --- | --- | --- | --- | --- |"]
    for f in fits:
        lines.append(f"| {f['dtype']} | {f['h_over_dx']:g} | {f['resolutions']} | "
                     f"{fmt(f['order_max'], '.2f')} | {fmt(f['order_rms'], '.2f')} |")
    path.write_text("\n".join(lines) + "\n")


def plot(rows, path: Path, fits=()):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.8))
    curves = sorted({(r["dtype"], r["h_over_dx"]) for r in rows if r["sweep"] == "resolution"})
    for dtype, h in curves:
        sel = sorted((r for r in rows if r["sweep"] == "resolution" and r["dtype"] == dtype
                      and r["h_over_dx"] == h and r["status"] == "ok"),
                     key=lambda r: r["resolution"])
        x = [r["wall_per_sim_s"] for r in sel]
        y = [r["error"] for r in sel]
        order = next((f["order_max"] for f in fits
                      if f["dtype"] == dtype and f["h_over_dx"] == h), float("nan"))
        ax.loglog(x, y, "o-" if dtype == "float64" else "s--",
                  label=f"{dtype}, h = {h:g} dx (order {order:.2f})")
        for r in sel:
            ax.annotate(f"d/{r['resolution']}", (r["wall_per_sim_s"], r["error"]),
                        fontsize=7, xytext=(3, 3), textcoords="offset points")
    marks = {"sparse": "v", "shifting": "^", "les": "D", "verlet_euler40": "*"}
    for r in rows:
        if r["case"] != "poiseuille" or r["sweep"] == "resolution" or r["status"] != "ok":
            continue
        label = "sparse list" if r["format"] == "sparse" else r["variant"]
        ax.loglog(r["wall_per_sim_s"], r["error"], marks.get(label.split()[0], "x"),
                  color="k", mfc="none", label=f"{label} (float32, d/{r['resolution']})")
    ax.set_xlabel("wall time per simulated second (s), compile excluded")
    ax.set_ylabel("max |u - u_exact| / u_max at tau = 0.1")
    ax.set_title("Plane Poiseuille start-up: error vs cost (2-core CPU)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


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
    ap.add_argument("--effects", nargs="*", choices=list(VARIANTS)[1:5])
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
        args.out = target(args.out or RUNS, args.overwrite, *OUTPUTS)
    return args


def main(argv=None):
    args = parse(argv)
    if args.one:
        print(json.dumps(measure(json.loads(args.one), args.repeats or 1)))
        return None
    rows = []
    for i, run in enumerate(plan(args)):
        t0 = time.perf_counter()
        row = measure(run, args.repeats) if args.inprocess else measure_in_subprocess(
            run, args.repeats)
        rows.append(row)
        print(f"[{i + 1}] {run} -> {row['status']}, error {row['error']:.3g}, "
              f"run {row['run_s']:.2f} s, compile {row['compile_s']:.2f} s "
              f"({time.perf_counter() - t0:.0f} s)", flush=True)
    fits = orders(rows)
    command = "python experiments/accuracy_cost.py" + (" " + " ".join(argv or sys.argv[1:]))
    write_csv(rows, args.out / "accuracy_cost.csv")
    write_markdown(rows, fits, args.out / "accuracy_cost.md", command.strip())
    plot(rows, args.out / "accuracy_cost_pareto.png", fits)
    for f in fits:
        print(f"convergence order {f['dtype']} h = {f['h_over_dx']:g} dx: "
              f"{f['order_max']:.2f} (max), {f['order_rms']:.2f} (RMS)")
    return rows, fits


if __name__ == "__main__":
    main()
