"""Where along an open 3D pipe does the profile depart from Hagen-Poiseuille, and where
does the mass go?

Runs ``configs/pipe_straight.toml`` (with ``--set`` overrides) and, from ``--average-from``
seconds on, time-averages per slab of D/2 along the pipe: u_x in radial bins of width dx,
the particle count per bin, and the mass flux sum(m u_x) / slab length. Prints those
against u = 2 U_b (1 - r^2 / R^2) and the inflow rate, plus the rates in and out (slopes
of the cumulative crossings) and the fluid count and mean density at the start and end.

    python experiments/open_pipe_profile.py --end 3 --average-from 2 \\
        --set fluid.nu=0.1 --set fluid.c0=20 --set geometry.length=3.0 \\
        --set open.outflow_relaxation=2

(Re 10, entrance length ~0.9 D: 17 min on this project's 2-core CPU.) Writes
runs/experiments/open_pipe_profile.md (or ``--out FILE``), and with ``--figure PNG`` a plot
of the time-averaged profile per slab against the parabola; neither replaces an existing
file without ``--overwrite``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from _out import RUNS, options, target

import sphjax
from sphjax import open_boundary
from sphjax.state import Kind

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--end", type=float, default=8.0, help="end time (s)")
    ap.add_argument("--average-from", type=float, default=6.0, help="averaging start (s)")
    ap.add_argument("--set", action="append", default=[], metavar="K=V",
                    help="config override (repeatable)")
    options(ap, "open_pipe_profile.md")
    ap.add_argument("--figure", default=None, metavar="PNG",
                    help="also plot u_x(r) per slab against Hagen-Poiseuille")
    args = ap.parse_args(argv)
    out = target(args.out or RUNS / "open_pipe_profile.md", args.overwrite)
    if args.figure:
        target(args.figure, args.overwrite)

    sc = sphjax.load(ROOT / "configs/pipe_straight.toml", args.set)
    o, dx = sc.spec.open, sc.spec.dx
    length = sc.config["geometry"]["length"]
    nbins = sc.config["geometry"]["resolution"] // 2
    edges = np.arange(0.0, length + 1e-9, 0.5 * o.diameter)
    ns = len(edges) - 1
    vel, cnt, flux = np.zeros((ns, nbins)), np.zeros((ns, nbins)), np.zeros(ns)
    samples = 0
    log = []

    def on_chunk(s):
        nonlocal samples
        p = s.particles
        k, v, m = (np.asarray(a) for a in (p.kind, p.velocity, p.mass))
        fl = k == Kind.FLUID
        log.append((float(s.time), float(s.mass_in), float(s.mass_out), int(fl.sum()),
                    float(np.asarray(p.density)[fl].mean())))
        if float(s.time) < args.average_from:
            return
        along, r = (np.asarray(a) for a in open_boundary.inlet_coordinates(o, p.position))
        i = np.clip(np.searchsorted(edges, along[fl], side="right") - 1, 0, ns - 1)
        j = np.clip(np.floor(r[fl] / dx).astype(int), 0, nbins - 1)
        np.add.at(vel, (i, j), v[fl, 0])
        np.add.at(cnt, (i, j), 1)
        np.add.at(flux, i, m[fl] * v[fl, 0])
        samples += 1

    t0 = time.perf_counter()
    state = sphjax.Runner(sc.spec, chunk_steps=sc.config["run"]["chunk_steps"]).run(
        sc.params, sc.initial_state(), args.end, on_chunk=on_chunk)
    wall = time.perf_counter() - t0
    if not samples:
        sys.exit(f"no samples: --average-from {args.average_from} is past --end {args.end}")

    lg = np.array(log)
    late = lg[:, 0] >= args.average_from
    rate_in = np.polyfit(lg[late, 0], lg[late, 1], 1)[0]
    rate_out = np.polyfit(lg[late, 0], lg[late, 2], 1)[0]
    r = (np.arange(nbins) + 0.5) * dx
    radius, u_b = 0.5 * o.diameter, float(sc.params.inlet_velocity)
    exact = 2 * u_b * (1 - (r / radius) ** 2)
    lines = [
        "# Open pipe: profile and mass flux along the pipe",
        "",
        f"`python experiments/open_pipe_profile.py --end {args.end:g} --average-from "
        f"{args.average_from:g}" + "".join(f" --set {s}" for s in args.set) + "`",
        "",
        f"N = {sc.particles.n}, {int(state.step)} steps, {wall:.0f} s wall "
        f"(compile included), averaged over {samples} chunks from t = "
        f"{args.average_from:g} s.",
        "",
        f"Rates (slopes of the cumulative crossings): in {rate_in:.4f}, out {rate_out:.4f} "
        f"({100 * (rate_out / rate_in - 1):+.2f} %). Fluid particles {lg[0, 3]:.0f} -> "
        f"{lg[-1, 3]:.0f}; mean fluid density / rho0 {lg[0, 4]:.4f} -> {lg[-1, 4]:.4f}.",
        "",
        "| x / D | u_x / U_b per radial bin (r/R = " + ", ".join(f"{v:.1f}" for v in r / radius)
        + ") | particles per bin (fraction) | max err / U_max | mass flux / inflow rate |",
        "| --- | --- | --- | --- | --- |",
        f"| exact | {' '.join(f'{v:.3f}' for v in exact / u_b)} | "
        f"{' '.join(f'{(2 * j + 1) / nbins**2:.3f}' for j in range(nbins))} (area) | | 1 |",
    ]
    for a in range(ns):
        u = vel[a] / np.maximum(cnt[a], 1)
        frac = cnt[a] / max(cnt[a].sum(), 1)
        f = flux[a] / samples / (edges[a + 1] - edges[a]) / rate_in
        lines.append(
            f"| {edges[a] / o.diameter:.1f}–{edges[a + 1] / o.diameter:.1f} | "
            f"{' '.join(f'{v:.3f}' for v in u / u_b)} | {' '.join(f'{v:.3f}' for v in frac)} | "
            f"{np.abs(u - exact).max() / (2 * u_b):.3f} | {f:.3f} |")
    if args.figure:
        lines += ["", f"Figure: `{args.figure}`."]
        plot_profiles(args.figure, edges / o.diameter, r / radius, vel / np.maximum(cnt, 1) / u_b,
                      int(state.step), args.average_from, args.end)
    text = "\n".join(lines) + "\n"
    print(text)
    out.write_text(text)


def plot_profiles(path, edges_d, r_over_r, u, steps, t_from, t_end):
    """u_x / U_b against r / R for every second slab (edges in D), with the parabola."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 4))
    rr = np.linspace(0.0, 1.0, 101)
    ax.plot(rr, 2 * (1 - rr**2), "k-", lw=1.5, label="Hagen–Poiseuille")
    slabs = range(1, len(edges_d) - 1, 2)
    colours = plt.cm.viridis(np.linspace(0.0, 0.9, len(slabs)))
    for c, a in zip(colours, slabs, strict=True):
        ax.plot(r_over_r, u[a], "o--", color=c, ms=4,
                label=f"{edges_d[a]:.1f}–{edges_d[a + 1]:.1f} D")
    ax.set_xlabel("r / R (radial bins of width dx)")
    ax.set_ylabel("u_x / U_b")
    ax.set_title(f"open pipe, time mean over t = {t_from:g}–{t_end:g} s ({steps} steps)",
                 fontsize=9)
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 2.2)
    ax.legend(fontsize=8, title="slab past the inlet", title_fontsize=8)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
