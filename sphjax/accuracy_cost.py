"""The accuracy-cost study: error against analytic solutions vs wall time per run.

The measurements behind ``experiments/accuracy_cost.py`` (its command line, sweeps and
outputs are described there and in docs/accuracy_cost.md): ``plan`` lists the runs of a
sweep, ``measure`` runs one in this process and returns its row, ``run_study`` runs a
plan, ``orders`` fits the convergence order on resolution, and ``write_outputs`` writes
``accuracy_cost.csv``, ``accuracy_cost.md`` and ``accuracy_cost_pareto.png``.

>>> from sphjax import accuracy_cost as ac
>>> runs = ac.plan(resolutions=[8, 10, 12], dtypes=["float64"])
>>> rows, fits = ac.run_study(runs)          # doctest: +SKIP
>>> ac.write_outputs(rows, fits, "runs/ac")  # doctest: +SKIP

Poiseuille runs: plane Poiseuille start-up (``configs/poiseuille.toml``) to tau = nu t /
d^2 = 0.1, error max and RMS |u - u_exact| / u_max over the fluid at the end;
Taylor-Green runs (``configs/taylor_green.toml``): |b / b_exact - 1| of the kinetic-energy
decay rate. Per run also the steps, compile time (apart), run time (median over the
repeats), wall time per simulated second, growth of the process's peak RSS, and XLA's
``memory_analysis`` of the compiled chunk per particle.
"""

from __future__ import annotations

import csv
import math
import os
import statistics
import time
from collections.abc import Callable
from pathlib import Path

#: the scenes of the study: the checkout's configs/ (the study runs from a clone)
CONFIGS = Path(__file__).resolve().parents[1] / "configs"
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


def plan(resolutions=(), dtypes=("float32",), h_over_dx=(3.0,), format_resolutions=(),
         effect_resolution: int = 16, effects=(), tg_resolutions=()) -> list[dict]:
    """The list of runs of the study: the Poiseuille resolution sweep for every dtype and
    kernel support ``h_over_dx`` (in dx); the sparse neighbour list at
    ``format_resolutions``; the ``effects`` variants (keys of ``VARIANTS``: shifting, les,
    verlet_euler40, verlet_euler0) at ``effect_resolution``; Taylor-Green with and without
    shifting at ``tg_resolutions``."""
    runs = []

    def add(sweep, variant, resolution, dtype="float32", h=3.0, fmt="dense", case="poiseuille"):
        runs.append(dict(case=case, sweep=sweep, variant=variant, resolution=resolution,
                         dtype=dtype, h_over_dx=h, format=fmt))

    for dtype in dtypes:
        for h in h_over_dx:
            for r in resolutions:
                add("resolution", "base", r, dtype, h)
    for r in format_resolutions:
        add("format", "base", r, fmt="sparse")
    for variant in effects:
        add("effects", variant, effect_resolution)
    for r in tg_resolutions:
        for variant in ("tg_shifting", "tg_no_shifting"):
            add("taylor_green", variant, r, case="taylor_green")
    return runs


def overrides(run: dict) -> list[str]:
    """The scene overrides (``--set`` strings) of one run of ``plan``."""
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


def measure(run: dict, repeats: int, configs: Path = CONFIGS) -> dict:
    """Run one configuration of ``plan`` in this process and return its CSV row (the
    ``COLUMNS``). Turns on JAX's float64 (the float64 runs need it); the scene is
    ``configs/<case>.toml`` with ``overrides(run)``."""
    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np

    import sphjax
    from sphjax import analytic
    from sphjax.profiling import max_rss_bytes, neighbour_stats, timed_runner

    rss0 = max_rss_bytes()
    scene = sphjax.load(Path(configs) / f"{run['case']}.toml", overrides(run))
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
                                             runner.neighbors,
                                             runner.order)["mean_neighbours"]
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


def _fmt(v, spec=".3g"):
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
        err = _fmt(r["error"]) if r["status"] == "ok" else r["status"]
        if r["status"] == "ok" and math.isfinite(r["error_rms"]):
            err += f" ({_fmt(r['error_rms'])})"
        lines.append(
            f"| {r['case']} | {r['sweep']} | {r['variant']} | {r['resolution']} | "
            f"{r['dtype']} | {r['h_over_dx']:g} | {r['format']} | {r['n_particles']} | "
            f"{r['mean_neighbours']:.1f} | {r['steps']} | {err} | {r['compile_s']:.2f} | "
            f"{_fmt(r['run_s'])} | {_fmt(r['wall_per_sim_s'])} | "
            f"{_fmt(r['us_per_particle_step'])} | {r['rss_delta_mb']:.0f} | "
            f"{_fmt(r['xla_bytes_per_particle'], '.0f')} |")
    lines += ["", "Convergence order on resolution (slope of log error vs log dx, "
              "Poiseuille, tau = 0.1):", "",
              "| dtype | h/dx | resolutions | order (max) | order (RMS) |",
              "| --- | --- | --- | --- | --- |"]
    for f in fits:
        lines.append(f"| {f['dtype']} | {f['h_over_dx']:g} | {f['resolutions']} | "
                     f"{_fmt(f['order_max'], '.2f')} | {_fmt(f['order_rms'], '.2f')} |")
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


def run_study(runs, repeats: int = 1, measure_run: Callable | None = None,
              log: Callable[[str], None] | None = print) -> tuple[list[dict], list[dict]]:
    """Measure every run of ``plan`` (with ``measure``, or ``measure_run(run, repeats)``,
    e.g. one process per run) and fit the convergence orders. Returns (rows, fits);
    ``log`` gets one line per run."""
    measure_run = measure if measure_run is None else measure_run
    rows = []
    for i, run in enumerate(runs):
        t0 = time.perf_counter()
        row = measure_run(run, repeats)
        rows.append(row)
        if log is not None:
            log(f"[{i + 1}] {run} -> {row['status']}, error {row['error']:.3g}, "
                f"run {row['run_s']:.2f} s, compile {row['compile_s']:.2f} s "
                f"({time.perf_counter() - t0:.0f} s)")
    return rows, orders(rows)


def write_outputs(rows, fits, out, command: str = "python experiments/accuracy_cost.py"):
    """Write ``OUTPUTS`` into the directory ``out`` (which must exist): the CSV of the
    rows, the Markdown table with the convergence orders (headed by ``command``) and the
    error-against-wall-time figure."""
    out = Path(out)
    write_csv(rows, out / OUTPUTS[0])
    write_markdown(rows, fits, out / OUTPUTS[1], command)
    plot(rows, out / OUTPUTS[2], fits)
