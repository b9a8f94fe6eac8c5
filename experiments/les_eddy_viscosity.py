"""How large the LES eddy viscosity is against nu at a given resolution of the Re = 500 bend.

The paper's closure sets Delta = h (here h = 3 dx, the kernel support), so nu_t =
(C_s Delta)^2 |S| falls as dx^2: at the paper's resolutions it is a small correction, at a
CPU-sized 6 or 8 particles across D it can exceed the molecular viscosity several times
over and turn the laminar Re = 500 bend into a much more viscous flow. This script puts a
number on it: it lays out the bend (layout only, no simulation), imposes a laminar
profile on the fluid of the straight pipe upstream (developed Poiseuille, and a blunt
developing one with the same mean), computes the SPH velocity gradient of
``sphjax.physics.les.velocity_gradient`` (the same sum over ``kernels.grad_factor``, by brute
force in NumPy: fluid and wall neighbours, walls at rest) on a slab 4 dx thick at the S1 station,
and prints nu_t / nu for both LES models.

    python experiments/les_eddy_viscosity.py [--out FILE] [--overwrite]
Writes runs/experiments/les_eddy_viscosity.md (or --out).
"""

import argparse

import numpy as np
from _out import RUNS, options, target

from sphjax import bend, kernels
from sphjax.state import Kind

D, RC, NU, V_B = 0.048, 2.8 * 0.048, 1.005e-6, 0.0105
H_OVER_DX, CS = 3.0, 0.12
MODELS = {"paper (Delta = h)": 1.0, "dualsphysics (Delta = dx/sqrt 3)": 1.0 / (3**0.5 * H_OVER_DX)}
PROFILES = {
    "Poiseuille, 2 v_B (1 - (r/R)^2)": lambda s: 2.0 * (1.0 - s**2),
    "blunt, 4/3 v_B (1 - (r/R)^6)": lambda s: 4.0 / 3.0 * (1.0 - s**6),
}


def eddy_viscosity(res: int) -> dict:
    """Mean nu_t / nu over the slab, per (profile, model), at ``res`` particles across D."""
    dx = D / res
    h = H_OVER_DX * dx
    lay, geometry = bend.layout(D, RC, 90.0, 3 * D, 0.5 * D, res, 3, 2 * dx, h, 5)
    x = np.asarray(lay.position, float)
    kind = np.asarray(lay.kind)
    start = np.asarray(geometry.start, float)
    # straight pipe upstream: axis along +x through ``start``; S1 is 1 D before the bend
    centre_x = start[0] - D
    radial = np.hypot(x[:, 1] - start[1], x[:, 2] - start[2])
    moving = kind == Kind.FLUID
    near = (kind == Kind.FLUID) | (kind == Kind.WALL)
    slab = np.flatnonzero(moving & (np.abs(x[:, 0] - centre_x) < 2.0 * dx))
    pool = np.flatnonzero(near & (np.abs(x[:, 0] - centre_x) < 2.0 * dx + h))
    volume = dx**3
    out = {}
    for pname, shape in PROFILES.items():
        v = np.zeros_like(x)
        v[moving, 0] = V_B * np.clip(shape(np.minimum(radial[moving] / (D / 2), 1.0)), 0, None)
        s_mag = np.empty(len(slab))
        for k, a in enumerate(slab):
            rel = x[a] - x[pool]
            r = np.linalg.norm(rel, axis=1)
            keep = (r > 0) & (r < h)
            grad_w = np.asarray(kernels.grad_factor(r[keep], h, 3))[:, None] * rel[keep]
            dv = v[pool[keep]] - v[a]
            g = volume * dv.T @ grad_w  # [i, j] = d v_i / d x_j
            strain = 0.5 * (g + g.T)
            s_mag[k] = np.sqrt(2.0 * np.sum(strain**2))
        for mname, factor in MODELS.items():
            nu_t = (CS * factor * h) ** 2 * s_mag
            out[pname, mname] = float(nu_t.mean() / NU)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    options(ap, "les_eddy_viscosity.md")
    a = ap.parse_args(argv)
    out = target(a.out or RUNS / "les_eddy_viscosity.md", a.overwrite)
    resolutions = (6, 8, 12, 16, 24, 36)  # 36 across D: the paper's smallest run
    rows = {res: eddy_viscosity(res) for res in resolutions}
    keys = list(rows[resolutions[0]])
    lines = ["| particles across D | " + " | ".join(f"{p}: {m}" for p, m in keys) + " |",
             "|---" * (len(keys) + 1) + "|"]
    for res, row in rows.items():
        lines.append(f"| {res} | " + " | ".join(f"{row[k]:.2f}" for k in keys) + " |")
    text = ("Mean nu_t / nu of the LES closure over a 4 dx slab of the straight pipe at S1, "
            "Re = 500 bend (nu = 1.005e-6 m^2/s, v_B = 10.5 mm/s, C_s = 0.12, h = 3 dx), "
            "for an imposed laminar profile (36 across D matches the paper's 1.08 M run, "
            "experiments/results/bend_resolution.md). Command: "
            "`python experiments/les_eddy_viscosity.py`.\n\n" + "\n".join(lines) + "\n")
    print(text)
    out.write_text(text)


if __name__ == "__main__":
    main()
