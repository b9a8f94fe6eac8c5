"""The 90-degree pipe bend of the seed paper: centreline, stations and particle layout.

Coordinates: the upstream leg runs along +x, the bend turns in the x-y plane towards +y
(the plane of the bend, "horizontal"), z is vertical. The centreline is

    upstream    s < 0:          start + s e_x
    arc         0 <= s <= L_a:  C + Rc (sin phi, -cos phi, 0),  phi = s / Rc, L_a = Rc alpha
    downstream  s > L_a:        end + (s - L_a) t_end

with C = start + Rc e_y the centre of curvature. At every s the station frame is
(t, n_out, e_z): the tangent, the in-plane normal pointing away from C (towards the
outer wall of the bend) and the vertical. The horizontal diameter runs along n_out from
the inner wall (-D/2) to the outer wall (+D/2); the vertical diameter along e_z.

Each cross-section is the cell-centred square lattice of spacing dx cut by circles
(``geometry.lattice_section``): fluid at r < D/2, the wall layer and the outer layers at
D/2 <= r < D/2 + wall_layers dx (the staircase wall of a lattice generator, e.g.
DualSPHysics' GenCase). A square lattice, unlike concentric rings, gives the same kernel
sum everywhere (rings put 3 particles 0.87 dx apart at the axis: +6 % kernel sum there,
measured). Sections are swept along the centreline one every dx of arc length (in the
arc: every dphi = L_a / n_arc, so a particle at in-plane offset u sits (1 + u / Rc) Rc
dphi from its neighbour along the pipe, and its volume carries the same factor).
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np

from sphjax.geometry import Layout, OpenLayout, lattice_section, reservoir_sizes
from sphjax.neighbors import Domain
from sphjax.safe import safe_sqrt
from sphjax.state import Kind

#: Station name -> (where, value): 'up' = D upstream of the bend inlet, 'angle' = degrees
#: into the bend, 'down' = D downstream of the bend outlet (section 3 of the paper).
STATIONS = {
    "S1": ("up", 1.0), "S2": ("up", 0.58),
    "theta15": ("angle", 15.0), "theta30": ("angle", 30.0),
    "theta60": ("angle", 60.0), "theta75": ("angle", 75.0),
    "S3": ("down", 1.0), "S4": ("down", 2.0), "S5": ("down", 6.0),
}
#: Stations whose cross-section maps the paper shows (Figures 6 and 9).
MAP_STATIONS = ("theta30", "theta60", "theta75", "S3", "S5")
#: Azimuths of the wall-pressure taps (degrees): 0 = inner arc, 180 = outer, 90 = top.
CP_AZIMUTHS = (0.0, 45.0, 90.0, 135.0, 180.0)


@dataclasses.dataclass(frozen=True)
class Bend:
    """Static bend geometry (m, degrees). ``start``: centreline point of the bend inlet."""

    diameter: float
    bend_radius: float
    angle: float
    upstream: float
    downstream: float
    start: tuple[float, float, float]

    @property
    def arc_length(self) -> float:
        return self.bend_radius * math.radians(self.angle)

    @property
    def centre(self) -> np.ndarray:
        return np.asarray(self.start) + np.array([0.0, self.bend_radius, 0.0])

    def frame(self, s: float):
        """(point, tangent, outer normal) of the centreline at arc length s (numpy)."""
        start, c = np.asarray(self.start, float), self.centre
        ez = np.array([0.0, 0.0, 1.0])
        if s <= 0:
            return start + s * np.array([1.0, 0, 0]), np.array([1.0, 0, 0]), np.array(
                [0.0, -1, 0])
        phi = min(s, self.arc_length) / self.bend_radius
        out = np.array([math.sin(phi), -math.cos(phi), 0.0])
        tangent = np.cross(ez, out)
        point = c + self.bend_radius * out
        if s > self.arc_length:
            point = point + (s - self.arc_length) * tangent
        return point, tangent, out

    def station_s(self, name: str) -> float:
        where, value = STATIONS[name]
        D = self.diameter
        if where == "up":
            return -value * D
        if where == "angle":
            return self.bend_radius * math.radians(value)
        return self.arc_length + value * D

    def distance(self, position):
        """Distance of each position (..., 3) from the centreline, extended beyond the
        inlet and outlet planes as straight lines (jnp). Its gradient is finite
        everywhere, on the centreline and at the centre of the bend too (where it is
        not defined, it is zero there), since the no-slip term differentiates it at
        every particle (``walls.NoSlip``)."""
        dtype = position.dtype
        rel = position - jnp.asarray(self.centre, dtype)
        a = math.radians(self.angle)
        # in-plane coordinates: p along the upstream direction, q towards C
        p, q, z = rel[..., 0], -rel[..., 1], rel[..., 2]
        rc = self.bend_radius
        up = jnp.where(p <= 0, (q - rc) ** 2, p**2 + (q - rc) ** 2)
        rho2 = p**2 + q**2
        off_centre = rho2 > 0  # arctan2's derivative is 0 / 0 at the centre
        phi = jnp.arctan2(jnp.where(off_centre, p, 0.0), jnp.where(off_centre, q, 1.0))
        rho = safe_sqrt(rho2)
        on_arc = (phi >= 0) & (phi <= a)
        arc = jnp.where(on_arc, (rho - rc) ** 2, jnp.inf)
        # Python floats (weakly typed): numpy scalars would promote float32 to float64
        end = (math.sin(a) * rc, math.cos(a) * rc)  # in (p, q)
        t_end = (math.cos(a), -math.sin(a))
        dp, dq = p - end[0], q - end[1]
        along = jnp.maximum(dp * t_end[0] + dq * t_end[1], 0.0)
        down = (dp - along * t_end[0]) ** 2 + (dq - along * t_end[1]) ** 2
        d2 = jnp.minimum(jnp.minimum(up, arc), down) + z**2
        return safe_sqrt(d2)


def layout(diameter, bend_radius, angle, upstream, downstream, resolution: int,
           wall_layers: int, margin: float, reach: float, zone_layers: int = 5,
           reservoir=None, parking_spots=None) -> tuple[Layout, Bend]:
    """Particles of the bend scene (fluid, walls, inflow and outflow zones, reservoir)."""
    if resolution % 2:
        raise ValueError(f"resolution (particles across D) must be even, got {resolution}")
    if bend_radius < diameter / 2 + wall_layers * diameter / resolution:
        raise ValueError(f"bend_radius {bend_radius:g} m is too tight for D = {diameter:g} m "
                         f"(needs > D/2 + the wall layers)")
    dx = diameter / resolution
    n_up, n_down = (int(round(v / dx)) for v in (upstream, downstream))
    for name, v, n in (("upstream", upstream, n_up), ("downstream", downstream, n_down)):
        if n < 1 or abs(n * dx - v) > 1e-6 * v:
            raise ValueError(f"{name} length {v:g} m is not a multiple of dx = {dx:g} m")
    J = resolution // 2
    outer = (J + wall_layers) * dx  # radius reached by the outer wall layer
    start = (margin + outer + zone_layers * dx + upstream, margin + outer, margin + outer)
    bend = Bend(float(diameter), float(bend_radius), float(angle), float(upstream),
                float(downstream), tuple(map(float, start)))
    la = bend.arc_length
    n_arc = max(1, int(round(la / dx)))
    ds_arc = la / n_arc
    zone = zone_layers * dx
    s_in = -dx * (np.arange(zone_layers) + 0.5) - upstream
    s_fluid = np.concatenate([-upstream + dx * (np.arange(n_up) + 0.5),
                              ds_arc * (np.arange(n_arc) + 0.5),
                              la + dx * (np.arange(n_down) + 0.5)])
    s_out = la + downstream + dx * (np.arange(zone_layers) + 0.5)
    f_pts, f_area = lattice_section(0.0, J)
    w_pts, w_area = lattice_section(J, J + wall_layers)

    def sweep(ss, pts, area):
        pos, vol, tan = [], [], []
        for s in ss:
            c, t, out = bend.frame(float(s))
            u, w = dx * pts[:, 0], dx * pts[:, 1]
            pos.append(c + u[:, None] * out + w[:, None] * np.array([0.0, 0, 1]))
            stretch = 1.0 + u / bend_radius if 0 < s < la else np.ones_like(u)
            step = ds_arc if 0 < s < la else dx
            vol.append(area * dx**2 * step * stretch)
            tan.append(np.tile(t, (len(u), 1)))
        return np.concatenate(pos), np.concatenate(vol), np.concatenate(tan)

    s_all = np.concatenate([s_in[::-1], s_fluid, s_out])
    parts = [sweep(s_fluid, f_pts, f_area), sweep(s_in, f_pts, f_area),
             sweep(s_out, f_pts, f_area), sweep(s_all, w_pts, w_area)]
    kinds = [Kind.FLUID, Kind.INFLOW, Kind.OUTFLOW, Kind.WALL]
    zone_count = len(s_in) * len(f_pts)
    reservoir, parking_spots = reservoir_sizes(zone_count, reservoir, parking_spots)

    body = np.concatenate([p for p, _, _ in parts])
    lo, hi = body.min(axis=0) - 0.5 * dx, body.max(axis=0) + 0.5 * dx
    # the reservoir parks above the pipe: layers of spots over the x-y footprint
    spacing = 1.05 * reach
    per_axis = np.floor((hi[:2] - lo[:2]) / spacing).astype(int) + 1
    layers = -(-parking_spots // int(np.prod(per_axis)))
    counts = (int(per_axis[0]), int(per_axis[1]), int(layers))
    origin = np.array([lo[0], lo[1], hi[2] + reach + spacing])
    grids = np.meshgrid(*[np.arange(c) for c in counts], indexing="ij")
    spots = origin + spacing * np.stack([g.ravel() for g in grids], axis=-1)

    pos = np.concatenate([body, spots[:reservoir]])
    fluid_vol = parts[0][1]
    volume = np.concatenate([v for _, v, _ in parts] + [np.full(reservoir, fluid_vol.mean())])
    tangent = np.concatenate([t for _, _, t in parts] + [np.zeros((reservoir, 3))])
    kind = np.concatenate([np.full(len(p), k) for (p, _, _), k in zip(parts, kinds, strict=True)]
                          + [np.full(reservoir, Kind.PARKED)]).astype(np.int32)
    box = tuple(float(b) for b in np.maximum(spots.max(axis=0), hi) + margin)
    domain = Domain(box=box, periodic=(False,) * 3, lower=tuple(map(float, lo - dx)),
                    upper=tuple(map(float, hi + dx)))
    p_in, t_in, _ = bend.frame(-upstream)
    p_out, t_out, _ = bend.frame(la + downstream)
    lay = Layout(pos, kind, np.zeros_like(pos), domain, dx, {}, volume=volume,
                 flow_direction=tangent,
                 wall_surface=dict(shape="bend", radius=float(diameter / 2), bend=bend))
    lay.open = OpenLayout(
        inlet_point=tuple(map(float, p_in)),
        outlet_point=tuple(map(float, p_out)),
        zone_length=float(zone),
        diameter=float(diameter),
        parking_origin=tuple(map(float, origin)),
        parking_spacing=float(spacing),
        parking_counts=counts,
        containment=dict(shape="bend", radius=float(diameter / 2 + dx), bend=bend),
        zone_count=int(zone_count),
        inlet_normal=tuple(map(float, t_in)),
        outlet_normal=tuple(map(float, t_out)),
    )
    return lay, bend
