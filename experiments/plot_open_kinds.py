"""Figure of particle kinds along the straight pipe (README, "Open boundaries").

    python experiments/plot_open_kinds.py [configs/pipe_straight.toml] [--out PNG] [--overwrite]
Writes runs/experiments/open_kinds.png (or --out; the README's figure is
docs/figures/open_kinds.png).

Left: a side view (slab |z - axis| < dx around the axis plane) of the inflow zone, fluid,
outflow zone, walls and the parked reservoir; right: one cross-section.
"""

import argparse

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from _out import RUNS, options, target  # noqa: E402

import sphjax  # noqa: E402
from sphjax.state import Kind  # noqa: E402

COLORS = {Kind.FLUID: "tab:blue", Kind.WALL: "0.45", Kind.INFLOW: "tab:green",
          Kind.OUTFLOW: "tab:orange", Kind.PARKED: "tab:purple"}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config", nargs="?", default="configs/pipe_straight.toml")
    options(ap, "open_kinds.png")
    a = ap.parse_args(argv)
    out = target(a.out or RUNS / "open_kinds.png", a.overwrite)
    sc = sphjax.load(a.config)
    p = sc.particles
    x, kind = np.asarray(p.position), np.asarray(p.kind)
    o, dx = sc.spec.open, sc.spec.dx
    centre = np.asarray(o.inlet_point)
    fig, (side, cut) = plt.subplots(1, 2, figsize=(11, 3.6),
                                    gridspec_kw={"width_ratios": [4, 1]})
    near = np.abs(x[:, 2] - centre[2]) < dx
    parked = kind == Kind.PARKED
    parked_plane = parked & (np.abs(x[:, 2] - x[parked, 2].min()) < 0.5 * dx)
    for k, c in COLORS.items():
        m = (kind == k) & (near | parked_plane if k == Kind.PARKED else near)
        side.scatter(x[m, 0] - o.inlet_point[0], x[m, 1] - centre[1], s=3, c=c,
                     label=f"{k.name.lower()} ({int((kind == k).sum())})")
    for plane, name in ((0.0, "inlet"), (o.outlet_point[0] - o.inlet_point[0], "outlet")):
        side.axvline(plane, color="k", lw=0.8, ls="--")
        side.text(plane, 0.75 * o.diameter, name, ha="center", fontsize=8)
    side.set_xlabel("x / D from the inlet plane")
    side.set_ylabel("y / D")
    side.set_aspect("equal")
    side.legend(loc="upper center", bbox_to_anchor=(0.5, -0.55), ncol=5, fontsize=8,
                markerscale=3, frameon=False)
    side.set_title(f"{sc.name}: kinds at t = 0 (N = {p.n}, reservoir on its parking lot)",
                   fontsize=9)
    station = np.abs(x[:, 0] - (o.inlet_point[0] + 0.5 * dx)) < 0.5 * dx
    for k in (Kind.FLUID, Kind.WALL):
        m = station & (kind == k)
        cut.scatter(x[m, 1] - centre[1], x[m, 2] - centre[2], s=6, c=COLORS[k])
    cut.set_aspect("equal")
    cut.set_title("cross-section", fontsize=9)
    cut.set_xlabel("y / D")
    cut.set_ylabel("z / D")
    fig.tight_layout()
    fig.savefig(out, dpi=130)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
