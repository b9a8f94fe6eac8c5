"""Are the particles of an open duct pairing up? Per-slab tables along the inflow direction.

``pairing_table``: per slab past the inlet plane, the particle count, the fraction of fluid
and outflow particles whose nearest mobile neighbour is closer than a threshold (pairs),
the fraction of the fluid below rho0 (negative pressure without a background pressure:
the regime of the tensile instability) and the mean fluid density. ``slab_table``: per
slab, the mass flux over the inflow rate rho0 v_B A, and the fluid and outflow particles
per radial bin of dx over the initial layout's: a drain shows as a flux above 1, a cavity
as an empty bin. ``experiments/pairing.py`` prints both from a restart checkpoint.

The nearest neighbour is found with a k-d tree over the fluid and outflow particles
(positions in a non-periodic frame, which is what the open scenes use).
"""

from __future__ import annotations

import numpy as np

from sphjax import open_boundary
from sphjax.state import Kind


def slab_starts(along, slab: float):
    """Lower ends of the slabs of length ``slab`` that cover the coordinates ``along``."""
    return np.arange(np.floor(along.min() / slab) * slab, along.max(), slab)


def pairing_table(state, spec, rho0: float, slab: float, below: float):
    """Rows (lo, hi, n, paired fraction, fraction with rho < rho0, mean fluid rho) per slab
    of length ``slab`` (m) along the inflow direction: n fluid and outflow particles, the
    fraction of them whose nearest fluid or outflow neighbour is closer than ``below`` x
    dx, and of the fluid's the fraction below ``rho0`` and the mean density. Needs scipy
    (the ``dev`` extra) for the k-d tree."""
    from scipy.spatial import cKDTree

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
