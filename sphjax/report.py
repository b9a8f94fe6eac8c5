"""Figures of a run (``sphjax plot``): particle scatter plots of any run, and the
figures, tables and summary of a bend run's station statistics.

Reads ``DIR/run.h5`` (see ``sphjax.io``) and writes into ``DIR/report/``:

* for every run, at the chosen snapshots (default: the first, the middle and the last;
  ``snapshots="all"`` or a list of indices): ``particles_speed_NNNNNNNN.png`` and
  ``particles_pressure_NNNNNNNN.png`` (NNNNNNNN = the step), the flowing particles
  (fluid, inflow, outflow) coloured by |v| and by p over the colour range of the data
  plotted (stated on the colour bar), walls in grey, parked slots left out. 2D runs are
  drawn as they are; 3D runs as the mid-plane slice |z - z_mid| <= dx/2 (z_mid: the middle
  of the flowing particles' z range), said in the title;
* for a run without station statistics, ``summary.md``: the snapshots and the figures;
* for a bend run (its ``/diagnostics`` group) also ``profiles.csv``: station, direction,
  r_over_D, v_over_vB, vrms_over_vB (one row per grid node on each diameter inside the
  pipe; ``calibrate.write_profiles``). The same columns are the input format of measured
  data (``--data``, ``calibrate.read_profiles``), vrms_over_vB optional there;
  ``profiles_S2.png`` (streamwise velocity at S2, horizontal and vertical, data
  overlaid), ``rms_S2.png``, ``profiles_all.png`` (every station), ``cp.png`` (wall Cp
  along the inner and outer arcs), ``maps.png`` (v/v_B over the cross-sections of
  ``bend.MAP_STATIONS``, colour range of the data); ``summary.md``: run information,
  boundary-layer thickness at S2, Cp table, RMSE against the data if given.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sphjax import bend as bend_mod
from sphjax import calibrate, diagnostics, io
from sphjax.calibrate import DIRECTIONS
from sphjax.state import Kind

#: smallest y span (v_B) of a profile panel: a nearly uniform profile is not blown up into
#: noise with offset tick labels
MIN_PROFILE_SPAN = 0.02


def load(run_dir: str | Path):
    """(Statistics, StationSpec, info) of a bend run directory or run.h5 file."""
    d = io.read_diagnostics(run_dir)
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


def _min_span(ax, span):
    lo, hi = ax.get_ylim()
    if hi - lo < span:
        mid = 0.5 * (lo + hi)
        ax.set_ylim(mid - span / 2, mid + span / 2)


def plot_profiles(stats, names, path, data=None, rms=False, title=""):
    plt = _plt()
    fig, axes = plt.subplots(len(names), 2, figsize=(8, 0.5 + 2.6 * len(names)),
                             squeeze=False, sharex=True, layout="constrained")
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
            ax.ticklabel_format(axis="y", useOffset=False)
            if not rms:
                _min_span(ax, MIN_PROFILE_SPAN)
            ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("r / D  (inner -> outer, bottom -> top)")
    axes[0, 0].legend(fontsize=8)
    # constrained layout reserves the suptitle's height above the panel titles
    fig.suptitle(title, fontsize=10)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_cp(stats, stations, path, title=""):
    plt = _plt()
    s = (np.asarray(stations.arc) / stations.diameter if stations.arc
         else np.arange(len(stats.names), dtype=float))  # files written before 'arc'
    fig, ax = plt.subplots(figsize=(6.4, 4.0), layout="constrained")
    for a, label in ((0, "inner arc (0 deg)"), (4, "outer arc (180 deg)"), (2, "top (90 deg)")):
        ax.plot(s, stats.cp[:, a], "o-", label=label)
    for x in s:
        ax.axvline(x, color="0.85", lw=0.6, zorder=0)
    # station names on a top axis, clear of the markers (one tick per station)
    top = ax.secondary_xaxis("top")
    top.set_xticks(s, labels=list(stats.names), rotation=90, fontsize=7)
    top.tick_params(length=2, pad=1)
    ax.set_xlabel("centreline distance from the bend inlet / D")
    ax.set_ylabel("Cp (p_ref at S1)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, axis="y")
    ax.set_title(title, fontsize=10)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _data_range(values):
    """(lo, hi) of the finite values, widened a little where they are all equal."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return 0.0, 1.0
    lo, hi = float(v.min()), float(v.max())
    if hi - lo <= 1e-12 * max(abs(lo), abs(hi), 1e-300):
        pad = 1e-6 * max(abs(lo), 1.0)
        lo, hi = lo - pad, hi + pad
    return lo, hi


def plot_maps(stats, path, title=""):
    plt = _plt()
    names = [n for n in bend_mod.MAP_STATIONS if n in stats.names]
    fig, axes = plt.subplots(1, len(names), figsize=(2.3 * len(names) + 1.4, 3.2),
                             squeeze=False, sharey=True, layout="constrained")
    maps = [stats.mean[stats.names.index(n), 0] for n in names]
    lo, hi = _data_range(maps)  # the data's range: a 0..1 scale hides a 0.94..1 field
    ticks = [-0.5, 0.0, 0.5]
    for k, (ax, name, m) in enumerate(zip(axes[0], names, maps, strict=True)):
        im = ax.imshow(m.T, origin="lower", extent=(-0.5, 0.5, -0.5, 0.5), vmin=lo, vmax=hi,
                       cmap="viridis")
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("inner <- r/D -> outer", fontsize=7)
        ax.set_xticks(ticks, labels=["-0.5", "0", "0.5"], fontsize=7)
        # end labels inside their own panel, so neighbouring panels' labels cannot touch
        labels = ax.get_xticklabels()
        labels[0].set_horizontalalignment("left")
        labels[-1].set_horizontalalignment("right")
        ax.set_yticks(ticks, labels=["-0.5", "0", "0.5"], fontsize=7)
        if k == 0:
            ax.set_ylabel("bottom <- z/D -> top", fontsize=7)
    cb = fig.colorbar(im, ax=axes[0].tolist(), shrink=0.85)
    cb.set_label(f"v / v_B (streamwise); data range {lo:.3f} to {hi:.3f}", fontsize=8)
    cb.ax.tick_params(labelsize=7)
    fig.suptitle(title, fontsize=10)
    fig.savefig(path, dpi=120)
    plt.close(fig)


FLOWING = (Kind.FLUID, Kind.INFLOW, Kind.OUTFLOW)
QUANTITIES = {
    "speed": ("speed |v| (m/s)", "viridis"),
    "pressure": ("pressure p (Pa)", "magma"),
}


def select_snapshots(count: int, which=None) -> list[int]:
    """Indices into a run's ``count`` snapshots: None (the first, the middle and the
    last), "all", comma-separated indices ("0,3,-1"; negative from the end), or an index
    or a list of them."""
    if count == 0:
        return []
    if which is None:
        return sorted({0, (count - 1) // 2, count - 1})
    if isinstance(which, (int, np.integer)) and not isinstance(which, bool):
        which = [int(which)]
    if isinstance(which, str):
        if which.strip().lower() == "all":
            return list(range(count))
        try:
            which = [int(w) for w in which.split(",") if w.strip()]
        except ValueError:
            raise ValueError(f"--snapshots {which!r}: give 'all' or comma-separated "
                             "indices, e.g. 0,2,-1") from None
    out = []
    for i in which:
        if not -count <= i < count:
            raise ValueError(f"snapshot index {i} out of range: the run has {count} "
                             f"snapshots (0 .. {count - 1})")
        out.append(i % count)
    return sorted(set(out))


def _view(position, kind, dim, dx):
    """(mask of the flowing particles shown, mask of the walls shown, what the view is)
    for a 2D run, or for the mid-plane slice of a 3D one."""
    flowing = np.isin(kind, FLOWING)
    walls = kind == Kind.WALL
    if dim == 2:
        return flowing, walls, "2D"
    z = position[:, 2]
    z_mid = 0.5 * (z[flowing].min() + z[flowing].max()) if flowing.any() else 0.0
    near = np.abs(z - z_mid) <= 0.5 * dx * (1 + 1e-6)
    if (flowing & near).any():
        return flowing & near, walls & near, (f"3D: mid-plane slice |z - {z_mid:.4g} m| "
                                              f"<= dx/2")
    return flowing, walls, "3D: projection onto z = const (all particles)"


def _marker_area(fig, ax, span, dx):
    """Scatter marker area (points^2) of a disc about dx across on ``ax``."""
    ax.apply_aspect()
    width_in = ax.get_position().width * fig.get_figwidth()
    side = 72.0 * width_in * dx / span
    return max(0.5, (0.9 * side) ** 2)


def plot_particles(snap: dict, quantity: str, path, dim: int, dx: float, name: str = ""):
    """Scatter plot of one snapshot coloured by ``quantity`` ("speed" or "pressure")."""
    plt = _plt()
    label, cmap = QUANTITIES[quantity]
    pos = np.asarray(snap["position"], dtype=float)
    kind = np.asarray(snap["kind"])
    value = (np.linalg.norm(np.asarray(snap["velocity"], dtype=float), axis=1)
             if quantity == "speed" else np.asarray(snap["pressure"], dtype=float))
    shown, walls, view = _view(pos, kind, dim, dx)
    pts = pos[shown | walls][:, :2]
    lo_xy = pts.min(axis=0) - dx if len(pts) else np.zeros(2)
    hi_xy = pts.max(axis=0) + dx if len(pts) else np.ones(2)
    extent = hi_xy - lo_xy
    fig_w = 6.4
    fig_h = float(np.clip(fig_w * extent[1] / extent[0], 2.5, 9.0)) + 1.0
    fig, ax = plt.subplots(figsize=(fig_w + 1.2, fig_h), layout="constrained")
    ax.set_xlim(lo_xy[0], hi_xy[0])
    ax.set_ylim(lo_xy[1], hi_xy[1])
    ax.set_aspect("equal")
    fig.canvas.draw()  # settle the layout, so the marker size matches dx on the axes
    area = _marker_area(fig, ax, extent[0], dx)
    if walls.any():
        ax.scatter(pos[walls, 0], pos[walls, 1], s=area, c="0.7", marker="s", lw=0,
                   label="walls")
    lo, hi = _data_range(value[shown])
    order = np.argsort(value[shown])  # the extremes on top where particles overlap
    xy, v = pos[shown][order], value[shown][order]
    sc = ax.scatter(xy[:, 0], xy[:, 1], c=v, s=area, cmap=cmap, vmin=lo, vmax=hi, lw=0)
    cb = fig.colorbar(sc, ax=ax, shrink=0.8)
    cb.set_label(f"{label}; range {lo:.4g} to {hi:.4g}", fontsize=8)
    cb.ax.tick_params(labelsize=7)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"{name}: {quantity} at t = {snap['time']:.4g} s (step {snap['step']}), "
                 f"{view}", fontsize=9)
    if walls.any():
        ax.legend(fontsize=7, loc="upper right", markerscale=1)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_particle_figures(run_dir, out, snapshots=None) -> list[Path]:
    """The scatter figures of ``snapshots`` (see ``select_snapshots``) in ``out``."""
    out = Path(out)
    attrs = io.read_attrs(run_dir)
    index = io.snapshot_index(run_dir)
    chosen = select_snapshots(len(index), snapshots)
    out.mkdir(parents=True, exist_ok=True)
    name = attrs["config"].get("scene", {}).get("name", "")
    paths = []
    for i in chosen:
        snap = io.read_snapshot(run_dir, index[i]["name"])
        for quantity in QUANTITIES:
            path = out / f"particles_{quantity}_{index[i]['name']}.png"
            plot_particles(snap, quantity, path, attrs["dim"], attrs["dx"], name)
            paths.append(path)
    return paths


def _report_dir(run_dir, out) -> Path:
    run_dir = Path(run_dir)
    out = Path(out) if out is not None else (run_dir if run_dir.is_dir() else
                                             run_dir.parent) / "report"
    if out.exists() and not out.is_dir():
        raise ValueError(f"out: {out} is a file, not a directory (the report's)")
    return out


def write_report(run_dir: str | Path, data_path: str | Path | None = None,
                 out: str | Path | None = None, snapshots=None) -> Path:
    """Write the particle figures of ``snapshots`` (see ``select_snapshots``) and, for a
    bend run, profiles.csv, the station figures and summary.md; for any other run a
    short summary.md. Returns the report directory. A run file that cannot be read is an
    ``io.RunFileError``, raised before anything is written."""
    out = _report_dir(run_dir, out)
    # every snapshot complete, and those asked for there, before the report directory
    index = io.snapshot_index(run_dir)
    select_snapshots(len(index), snapshots)
    if io.read_diagnostics(run_dir) is None:
        if data_path:
            raise ValueError(f"{run_dir}: --data needs a bend run (this run has no "
                             "/diagnostics group)")
        figures = write_particle_figures(run_dir, out, snapshots)
        attrs = io.read_attrs(run_dir)
        lines = [f"# Run report: {run_dir}", "",
                 f"- scene {attrs['config'].get('scene', {}).get('name', '?')}, "
                 f"dimension {attrs['dim']}, dx {attrs['dx']:.4g} m", "",
                 "| snapshot | step | t (s) |", "|---|---|---|"]
        lines += [f"| {k} | {s['step']} | {s['time']:.6g} |"
                  for k, s in enumerate(index)]
        lines += ["", "Figures: " + ", ".join(p.name for p in figures)]
        (out / "summary.md").write_text("\n".join(lines) + "\n")
        return out
    out = _write_bend_report(run_dir, data_path, out)
    write_particle_figures(run_dir, out, snapshots)
    return out


def _write_bend_report(run_dir, data_path, out: Path) -> Path:
    """profiles.csv, the station figures and summary.md of a bend run in ``out``."""
    stats, stations, info = load(run_dir)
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
