"""Figures, tables and a summary of a bend run's station statistics (``sphjax plot``).

Reads ``DIR/run.h5`` (its ``/diagnostics`` group, see ``sphjax.io``) and writes into
``DIR/report/``:

* ``profiles.csv``: station, direction, r_over_D, v_over_vB, vrms_over_vB (one row per
  grid node on each diameter inside the pipe; ``calibrate.write_profiles``). The same
  columns are the input format of measured data (``--data``, ``calibrate.read_profiles``),
  vrms_over_vB optional there;
* ``profiles_S2.png`` (streamwise velocity at S2, horizontal and vertical, data overlaid),
  ``rms_S2.png``, ``profiles_all.png`` (every station), ``cp.png`` (wall Cp along the
  inner and outer arcs), ``maps.png`` (v/v_B over the cross-sections of
  ``bend.MAP_STATIONS``);
* ``summary.md``: run information, boundary-layer thickness at S2, Cp table, RMSE against
  the data if given.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sphjax import bend as bend_mod
from sphjax import calibrate, diagnostics, io
from sphjax.calibrate import DIRECTIONS


def load(run_dir: str | Path):
    """(Statistics, StationSpec, info) of a bend run directory or run.h5 file."""
    run = io.read_run(run_dir)
    d = run.get("diagnostics")
    if d is None:
        raise ValueError(f"{run_dir}: no /diagnostics group (only pipe_bend runs have one)")
    info = d["info"]
    stats = diagnostics.statistics(d["stations"], d["acc"], info["v_bulk"], info["rho0"])
    return stats, d["stations"], info


def rmse(stats: diagnostics.Statistics, data: calibrate.ProfileData) -> dict:
    """RMSE of v/v_B (model interpolated linearly to the data r/D) per (station,
    direction) present in the data, in units of v_B (host side; the differentiable loss
    is ``calibrate.loss``)."""
    out = {}
    for k, d in sorted({(int(k), int(d)) for k, d in zip(data.station, data.direction,
                                                          strict=True)}):
        station, direction = data.names[k], DIRECTIONS[d]
        x, v, _ = stats.profile(station, direction)
        ok = np.isfinite(v)
        sel = (data.station == k) & (data.direction == d)
        vm = np.interp(data.r[sel], x[ok], v[ok])
        out[(station, direction)] = float(np.sqrt(np.mean((vm - data.v[sel]) ** 2)))
    return out


def _data_points(data, name, direction, rms):
    """(r/D, value) of the data at one station and diameter, or None."""
    if data is None or name not in data.names or (rms and data.vrms is None):
        return None
    sel = (data.station == data.names.index(name)) & (
        data.direction == DIRECTIONS.index(direction))
    if not sel.any():
        return None
    return data.r[sel], (data.vrms if rms else data.v)[sel]


def boundary_layer_thickness(r: np.ndarray, v: np.ndarray, fraction: float = 0.99):
    """delta / D on each side of a diameter profile: the wall distance at which v first
    reaches ``fraction`` of the core (maximum) velocity, linear between nodes. The wall
    is at r/D = -0.5 and +0.5."""
    ok = np.isfinite(v)
    r, v = r[ok], v[ok]
    target = fraction * v.max()
    result = []
    for rr, vv in ((r, v), (-r[::-1], v[::-1])):  # from the -0.5 wall, then the +0.5 wall
        i = int(np.argmax(vv >= target))
        if i == 0:
            result.append(float(rr[0] + 0.5))
            continue
        x = np.interp(target, [vv[i - 1], vv[i]], [rr[i - 1], rr[i]])
        result.append(float(x + 0.5))
    return tuple(result)


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_profiles(stats, names, path, data=None, rms=False, title=""):
    plt = _plt()
    fig, axes = plt.subplots(len(names), 2, figsize=(8, 2.6 * len(names)), squeeze=False,
                             sharex=True)
    for i, name in enumerate(names):
        for j, direction in enumerate(DIRECTIONS):
            ax = axes[i, j]
            x, v, vr = stats.profile(name, direction)
            ax.plot(x, vr if rms else v, "o-", ms=3, label="sphjax")
            pts = _data_points(data, name, direction, rms)
            if pts is not None:
                ax.plot(*pts, "ks", mfc="none", ms=4, label="data")
            ax.set_title(f"{name}, {direction}", fontsize=9)
            ax.set_ylabel("v'_rms / v_B" if rms else "v / v_B")
            ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("r / D  (inner -> outer, bottom -> top)")
    axes[0, 0].legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_cp(stats, stations, path, title=""):
    plt = _plt()
    s = (np.asarray(stations.arc) / stations.diameter if stations.arc
         else np.arange(len(stats.names), dtype=float))  # files written before 'arc'
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for a, label in ((0, "inner arc (0 deg)"), (4, "outer arc (180 deg)"), (2, "top (90 deg)")):
        ax.plot(s, stats.cp[:, a], "o-", label=label)
    for n, x in zip(stats.names, s, strict=True):
        ax.annotate(n, (x, ax.get_ylim()[0]), fontsize=6, rotation=90, va="bottom")
    ax.set_xlabel("centreline distance from the bend inlet / D")
    ax.set_ylabel("Cp (p_ref at S1)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_maps(stats, path, title=""):
    plt = _plt()
    names = [n for n in bend_mod.MAP_STATIONS if n in stats.names]
    fig, axes = plt.subplots(1, len(names), figsize=(2.6 * len(names), 2.9), squeeze=False)
    lim = np.nanmax([np.nanmax(stats.mean[stats.names.index(n), 0]) for n in names])
    for ax, name in zip(axes[0], names, strict=True):
        m = stats.mean[stats.names.index(name), 0]
        im = ax.imshow(m.T, origin="lower", extent=(-0.5, 0.5, -0.5, 0.5), vmin=0, vmax=lim,
                       cmap="viridis")
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("inner  <- r/D ->  outer", fontsize=7)
        ax.set_xticks([-0.5, 0, 0.5])
        ax.set_yticks([-0.5, 0, 0.5])
    fig.colorbar(im, ax=axes[0].tolist(), shrink=0.8, label="v / v_B")
    fig.suptitle(title, fontsize=10)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_report(run_dir: str | Path, data_path: str | Path | None = None,
                 out: str | Path | None = None) -> Path:
    """Write profiles.csv, the figures and summary.md; returns the report directory."""
    stats, stations, info = load(run_dir)
    run_dir = Path(run_dir)
    out = Path(out) if out is not None else (run_dir if run_dir.is_dir() else
                                            run_dir.parent) / "report"
    out.mkdir(parents=True, exist_ok=True)
    data = calibrate.read_profiles(data_path, stats.names) if data_path else None
    calibrate.write_profiles(out / "profiles.csv", stats)
    re = info["v_bulk"] * stations.diameter / info["nu"]
    title = (f"Re = {re:.0f}, {info['particles']:,} particles (res {info['resolution']}), "
             f"{stats.samples} samples, t = {info['time']:.3g} s")
    plot_profiles(stats, ["S2"], out / "profiles_S2.png", data, title=title)
    plot_profiles(stats, ["S2"], out / "rms_S2.png", data, rms=True, title=title)
    plot_profiles(stats, list(stats.names), out / "profiles_all.png", data, title=title)
    plot_cp(stats, stations, out / "cp.png", title=title)
    plot_maps(stats, out / "maps.png", title=title)
    lines = [f"# Bend run report: {run_dir}", "", title, "",
             f"- Re = v_B D / nu = {re:.0f} (v_B = {info['v_bulk']:.4g} m/s, D = "
             f"{stations.diameter:g} m, nu = {info['nu']:.4g} m^2/s)",
             f"- particles {info['particles']:,} ({info['fluid']:,} fluid), resolution "
             f"{info['resolution']} across D; steps {info['steps']:,}; simulated "
             f"{info['time']:.4g} s; wall time {info['wall_s']:.0f} s",
             f"- samples {stats.samples} (every {stations.sample_every} steps from t = "
             f"{stations.spinup:g} s)", ""]
    if "S2" in stats.names:
        for direction in DIRECTIONS:
            r, v, _ = stats.profile("S2", direction)
            d_lo, d_hi = boundary_layer_thickness(r, v)
            lines.append(f"- boundary-layer thickness at S2 ({direction}, 99 % of the core "
                         f"velocity): {d_lo:.3f} D and {d_hi:.3f} D (grid node spacing "
                         f"{1 / stations.grid:.3f} D)")
    lines += ["", "| station | peak v/v_B (horizontal) | at r/D (+ = outer wall) | peak "
              "v/v_B (vertical) | at r/D (+ = top) |", "|---|---|---|---|---|"]
    for name in stats.names:
        cells = []
        for direction in DIRECTIONS:
            r, v, _ = stats.profile(name, direction)
            i = int(np.nanargmax(v))
            cells += [f"{v[i]:.3f}", f"{r[i]:+.3f}"]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += ["", "| station | " + " | ".join(f"Cp {a:g} deg" for a in bend_mod.CP_AZIMUTHS)
              + " |", "|---" * (1 + len(bend_mod.CP_AZIMUTHS)) + "|"]
    for k, name in enumerate(stats.names):
        lines.append(f"| {name} | " + " | ".join(f"{c:.3f}" for c in stats.cp[k]) + " |")
    if data:
        lines += ["", "| station | direction | RMSE (v/v_B) |", "|---|---|---|"]
        for (name, direction), e in rmse(stats, data).items():
            lines.append(f"| {name} | {direction} | {e:.4f} |")
    (out / "summary.md").write_text("\n".join(lines) + "\n")
    return out
