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
(positions in a non-periodic frame, which is what the open scenes use). The tables are
``sphjax.pairing``'s; this script is their command line.
"""

from __future__ import annotations

import argparse

from sphjax import checkpoint, scene
from sphjax.pairing import pairing_table, slab_table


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
