"""Particle count of the pipe bend against resolution, and the resolutions that match the
seed paper's runs. Layout only (numpy, no simulation).

    python experiments/bend_resolution.py [--out FILE] [--overwrite]
Writes runs/experiments/bend_resolution.md (or --out).
"""

import argparse

import numpy as np
from _out import RUNS, options, target

from sphjax import bend
from sphjax.state import Kind

D = 0.048
PAPER = (1_080_924, 2_104_126, 4_042_185, 8_064_442, 16_056_513)


def counts(res: int) -> dict:
    dx = D / res
    lay, _ = bend.layout(D, 2.8 * D, 90.0, 5 * D, 10 * D, res, 3, 2 * dx, 3 * dx, 5)
    k = np.asarray(lay.kind)
    return dict(res=res, total=len(k), fluid=int((k == Kind.FLUID).sum()),
                wall=int((k == Kind.WALL).sum()),
                open=int(np.isin(k, (Kind.INFLOW, Kind.OUTFLOW, Kind.PARKED)).sum()))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    options(ap, "bend_resolution.md")
    a = ap.parse_args(argv)
    out = target(a.out or RUNS / "bend_resolution.md", a.overwrite)
    rows = [counts(r) for r in (8, 16, 24, 36, 48, 60, 76, 98)]
    lines = ["| particles across D | total N | fluid | wall (3 layers) | inflow + outflow + "
             "reservoir | nearest paper run | deviation |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        near = min(PAPER, key=lambda n: abs(np.log(r["total"] / n)))
        dev = r["total"] / near - 1
        mark = f"{near:,}" if abs(dev) <= 0.15 else "-"
        dev_s = f"{100 * dev:+.1f} %" if abs(dev) <= 0.15 else ""
        lines.append(f"| {r['res']} | {r['total']:,} | {r['fluid']:,} | {r['wall']:,} | "
                     f"{r['open']:,} | {mark} | {dev_s} |")
    out.write_text("Pipe bend (D = 48 mm, Rc = 2.8 D, 5 D upstream, 10 D downstream), "
                   "`python experiments/bend_resolution.py`\n\n" + "\n".join(lines) + "\n")
    print(out.read_text())


if __name__ == "__main__":
    main()
