"""Are the particles of an open duct pairing up? Nearest-neighbour distances along the flow.

Reads a restart checkpoint (``sphjax run SCENE --out DIR --set
output.checkpoint_every_steps=50`` writes DIR/checkpoint.npz) and prints, per slab of
``--slab`` metres past the inlet plane along the inflow direction: the particle count, the
fraction of fluid and outflow particles whose nearest mobile neighbour is closer than
``--below`` x dx, the fraction of fluid particles below rho0 (negative pressure without
a background pressure: the regime of the tensile instability) and the mean fluid density.
A second table gives, per slab, the mass flux (inflow, fluid and outflow particles) over
the inflow rate rho0 v_B A, and the fluid and outflow particles per radial bin of dx over
the initial layout's: a drain shows as a flux above 1, a cavity as an empty bin.

    python experiments/pairing.py runs/pipe/checkpoint.npz

The nearest neighbour is found with a k-d tree over the fluid and outflow particles
(positions in a non-periodic frame, which is what the open scenes use).
"""

from __future__ import annotations

import argparse

import numpy as np
from scipy.spatial import cKDTree

from sphjax import checkpoint, open_boundary, scene
from sphjax.state import Kind


def slab_starts(along, slab: float):
    """Lower ends of the slabs of length ``slab`` that cover the coordinates ``along``."""
    return np.arange(np.floor(along.min() / slab) * slab, along.max(), slab)


def pairing_table(state, spec, rho0: float, slab: float, below: float):
    """Rows (lo, hi, n, paired fraction, fraction with rho < rho0, mean fluid rho)."""
    p = state.particles
    kind = np.asarray(p.kind)
    x = np.asarray(p.position)
    rho = np.asarray(p.density)
    mobile = (kind == Kind.FLUID) | (kind == Kind.OUTFLOW)
    nearest = cKDTree(x[mobile]).query(x[mobile], k=2)[0][:, 1]
    along = np.asarray(open_boundary.inlet_coordinates(spec.open, p.position)[0])[mobile]
    rho, fluid_m = rho[mobile], kind[mobile] == Kind.FLUID
    rows = []
    for lo in slab_starts(along, slab):
        m = (along >= lo) & (along < lo + slab)
        if not m.any():
            continue
        f = m & fluid_m
        rho_f = rho[f]
        rows.append((lo, lo + slab, int(m.sum()), float(np.mean(nearest[m] < below * spec.dx)),
                     float(np.mean(rho_f < rho0)) if f.any() else float("nan"),
                     float(rho_f.mean()) if f.any() else float("nan")))
    return rows


def slab_table(state, initial, spec, rho0: float, u_b: float, slab: float):
    """Rows (lo, hi, mass flux / (rho0 u_b A), [count per radial bin of dx / initial
    count]) per slab along the inflow direction; A = pi D^2 / 4 (3D) or D (2D, per unit
    depth)."""
    o = spec.open
    normal = np.asarray(o.inlet_normal)
    area = np.pi * o.diameter**2 / 4 if spec.dim == 3 else o.diameter
    nbins = max(1, int(np.ceil(0.5 * o.diameter / spec.dx)))

    def columns(st):
        p = st.particles
        kind = np.asarray(p.kind)
        along, r = (np.asarray(a) for a in open_boundary.inlet_coordinates(o, p.position))
        b = np.clip(np.floor(r / spec.dx).astype(int), 0, nbins - 1)
        return kind, along, b

    kind, along, b = columns(state)
    kind0, along0, b0 = columns(initial)
    moving = (kind == Kind.FLUID) | (kind == Kind.OUTFLOW) | (kind == Kind.INFLOW)
    counted, counted0 = ((k == Kind.FLUID) | (k == Kind.OUTFLOW) for k in (kind, kind0))
    m = np.asarray(state.particles.mass)
    vn = np.asarray(state.particles.velocity) @ normal
    rows = []
    for lo in slab_starts(along, slab):
        s, s0 = (along >= lo) & (along < lo + slab), (along0 >= lo) & (along0 < lo + slab)
        if not (s & moving).any():
            continue
        flux = float(np.sum((m * vn)[s & moving]) / slab / (rho0 * u_b * area))
        c = np.bincount(b[s & counted], minlength=nbins)
        c0 = np.bincount(b0[s0 & counted0], minlength=nbins)
        rows.append((lo, lo + slab, flux, [float(x / y) if y else float("nan")
                                           for x, y in zip(c, c0, strict=True)]))
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint", help="DIR or DIR/checkpoint.npz written by sphjax run")
    ap.add_argument("--slab", type=float, default=None, help="slab length (m); default D")
    ap.add_argument("--below", type=float, default=0.5, help="pair threshold in units of dx")
    args = ap.parse_args(argv)
    ck = checkpoint.load(args.checkpoint)
    sc = scene.build(ck.config, ck.source)
    spec = sc.spec
    if spec.open is None:
        raise SystemExit(f"{args.checkpoint}: the scene has no open boundaries")
    slab = args.slab or spec.open.diameter
    print(f"step {int(ck.state.step)}, t = {float(ck.state.time):.4g} s; pairs: nearest "
          f"fluid/outflow neighbour < {args.below} dx")
    print("| from (m) | to (m) | particles | paired | fluid below rho0 | mean rho/rho0 |")
    print("| --- | --- | --- | --- | --- | --- |")
    for lo, hi, n, paired, neg, mean in pairing_table(ck.state, spec, float(sc.params.rho0), slab,
                                                        args.below):
        print(f"| {lo:.2f} | {hi:.2f} | {n} | {paired:.3f} | {neg:.2f} | {mean:.4f} |")
    u_b = float(sc.params.inlet_velocity)
    if u_b > 0:
        print("\nmass flux / inflow rate, and particles per radial bin of dx (axis first) "
              "/ the initial layout's")
        print("| from (m) | to (m) | flux / inflow | particles per radial bin / initial |")
        print("| --- | --- | --- | --- |")
        for lo, hi, flux, occ in slab_table(ck.state, sc.initial_state(), spec,
                                            float(sc.params.rho0), u_b, slab):
            print(f"| {lo:.2f} | {hi:.2f} | {flux:.3f} | "
                  f"{' '.join(f'{x:.2f}' for x in occ)} |")


if __name__ == "__main__":
    main()
