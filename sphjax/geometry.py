"""Particle generators: periodic box, plane channel with walls, open-top tank.

Each returns a ``Layout`` in numpy (host) arrays. Fluid sits on a cell-centred lattice
of spacing dx; dynamic-boundary wall particles continue the lattice outside the wall
plane (one wall layer plus ``wall_layers - 1`` outer layers). Non-periodic axes get a
margin of ``margin`` metres on both sides so that no particle sees across the box.
"""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np

from sphjax import kernels
from sphjax.neighbors import Domain
from sphjax.state import Kind


@dataclasses.dataclass
class OpenLayout:
    """Geometry of the open boundaries of a duct along +x (all in metres)."""

    inlet_point: tuple
    outlet_point: tuple
    zone_length: float
    diameter: float
    parking_origin: tuple
    parking_spacing: float
    parking_counts: tuple
    containment: dict  # keyword arguments of sphjax.spec.Containment
    zone_count: int  # particles in the inflow zone
    inlet_normal: tuple | None = None  # into the pipe; None = +x
    outlet_normal: tuple | None = None  # out of the pipe; None = +x


@dataclasses.dataclass
class Layout:
    position: np.ndarray  # (N, d) m
    kind: np.ndarray  # (N,) int32
    velocity: np.ndarray  # (N, d) m/s
    domain: Domain
    dx: float
    wall_plane: dict = dataclasses.field(default_factory=dict)  # named wall coordinates (m)
    volume: np.ndarray | None = None  # (N,) m^(d), mass / rho0; None means dx^d each
    open: OpenLayout | None = None  # inlet, outlet and reservoir (open ducts only)
    flow_direction: np.ndarray | None = None  # (N, d) unit vectors for "uniform"; None = +x
    # the no-slip surface as keyword arguments of sphjax.spec.Containment (fluid inside),
    # or None where the walls have no single surface (a tank)
    wall_surface: dict | None = None

    def __post_init__(self):
        # plain Python floats stay weakly typed in JAX (a numpy float64 would promote
        # float32 arithmetic to float64 whenever x64 is enabled)
        self.dx = float(self.dx)
        self.wall_plane = {k: float(v) for k, v in self.wall_plane.items()}

    @property
    def n(self) -> int:
        return len(self.kind)


def lattice(counts, dx, origin=None):
    """Cell-centred lattice: points origin + (i + 1/2) dx for i < counts along each axis."""
    axes = [(np.arange(c) + 0.5) * dx for c in counts]
    pts = np.array(list(itertools.product(*axes)), dtype=np.float64).reshape(-1, len(counts))
    if origin is not None:
        pts = pts + np.asarray(origin, dtype=np.float64)
    return pts


def periodic_box(size, resolution: int) -> Layout:
    """Fluid filling a fully periodic box; ``resolution`` particles along axis 0."""
    size = np.asarray(size, float)
    dx = size[0] / resolution
    counts = np.rint(size / dx).astype(int)
    if np.any(np.abs(counts * dx - size) > 1e-9 * size):
        raise ValueError(f"box size {size.tolist()} is not a multiple of dx = {dx:g}")
    pos = lattice(counts, dx)
    dim = len(size)
    domain = Domain(
        box=tuple(size.tolist()),
        periodic=(True,) * dim,
        lower=(0.0,) * dim,
        upper=tuple(size.tolist()),
    )
    n = len(pos)
    return Layout(pos, np.full(n, Kind.FLUID, np.int32), np.zeros_like(pos), domain, dx)


def channel(width, length, resolution: int, wall_layers: int, margin: float,
            top_wall_velocity: float = 0.0, staggered: bool = False) -> Layout:
    """2D plane channel 0 < y < width, periodic in x over ``length``; dx = width/resolution.

    As in DualSPHysics' dynamic boundaries, the first wall layer sits *on* the wall
    (y = 0 and y = width) and the outer layers continue outwards at spacing dx, so the
    no-slip surface is the wall layer. Fluid rows sit at y = dx ... width - dx. The top
    wall moves with ``top_wall_velocity`` along x (Couette). All y are offset by
    ``margin + (wall_layers - 1) dx`` so that the box starts at 0.

    ``staggered=True`` instead places the wall plane half a spacing beyond the wall layer
    (fluid rows at (j + 1/2) dx, wall rows at -(k + 1/2) dx), the layout the ``no_slip``
    extrapolation assumes (Morris et al. 1997).
    """
    dx = width / resolution
    nx = int(round(length / dx))
    if abs(nx * dx - length) > 1e-9 * length:
        raise ValueError(f"channel length {length:g} is not a multiple of dx = {dx:g}")
    offset = margin + (wall_layers - 1) * dx
    x = (np.arange(nx) + 0.5) * dx
    if staggered:
        rows_fluid = offset + dx * (np.arange(resolution) + 0.5)
        rows_bottom = offset - dx * (np.arange(wall_layers) + 0.5)
    else:
        rows_fluid = offset + dx * np.arange(1, resolution)
        rows_bottom = offset - dx * np.arange(wall_layers)
    rows_top = 2 * offset + width - rows_bottom

    def grid(rows):
        xx, yy = np.meshgrid(x, rows, indexing="ij")
        return np.stack([xx.ravel(), yy.ravel()], axis=1)

    fluid, bottom, top = grid(rows_fluid), grid(rows_bottom), grid(rows_top)
    pos = np.concatenate([fluid, bottom, top])
    kind = np.concatenate(
        [np.full(len(fluid), Kind.FLUID), np.full(len(bottom) + len(top), Kind.WALL)]
    ).astype(np.int32)
    vel = np.zeros_like(pos)
    vel[len(fluid) + len(bottom):, 0] = top_wall_velocity
    reach = (wall_layers - 0.5 + 0.5 * staggered) * dx
    domain = Domain(
        box=(float(length), float(width + 2 * offset)),
        periodic=(True, False),
        lower=(0.0, offset - reach),
        upper=(float(length), offset + width + reach),
    )
    surface = (dict(shape="slab", axis=1, lo=float(offset), hi=float(offset + width))
               if staggered else None)  # unstaggered: the no-slip surface is the wall layer
    return Layout(pos, kind, vel, domain, dx, {"bottom": offset, "top": offset + width},
                  wall_surface=surface)


def tank(width, depth, height, resolution: int, wall_layers: int, margin: float,
         column_width: float | None = None, lid: bool = False) -> Layout:
    """2D tank with dx = depth/resolution. Wall layers sit on the walls (x = 0,
    x = width, y = 0) and continue outwards; side walls reach ``height``. Fluid rows are
    at y = dx ... resolution dx and columns at x = dx ... width - dx, so the free surface
    (half a spacing above the top row) is at y = (resolution + 1/2) dx.

    column_width: fluid only in the columns x = dx ... column_width against the left wall
      (a dam-break column); None fills the tank.
    lid: close the top with wall layers at y = (resolution + 1) dx and up (a closed box;
      the side walls then end at the fluid depth and ``height`` is not used).
    """
    dx = depth / resolution
    nx = int(round(width / dx))
    ny_wall = resolution if lid else int(round(height / dx))
    off = margin + (wall_layers - 1) * dx
    n_cols = nx - 1 if column_width is None else min(int(round(column_width / dx)), nx - 1)
    xs_fluid = off + dx * np.arange(1, n_cols + 1)
    ys_fluid = off + dx * np.arange(1, resolution + 1)
    fluid = _grid(xs_fluid, ys_fluid)
    xs_all = off + dx * np.arange(-(wall_layers - 1), nx + wall_layers)
    bottom = _grid(xs_all, off - dx * np.arange(wall_layers))
    ys_side = off + dx * np.arange(1, ny_wall + 1)
    left = _grid(off - dx * np.arange(wall_layers), ys_side)
    right = _grid(off + nx * dx + dx * np.arange(wall_layers), ys_side)
    walls = [bottom, left, right]
    if lid:
        walls.append(_grid(xs_all, off + dx * (resolution + 1 + np.arange(wall_layers))))
    walls = np.concatenate(walls)
    pos = np.concatenate([fluid, walls])
    kind = np.concatenate([np.full(len(fluid), Kind.FLUID), np.full(len(walls), Kind.WALL)])
    reach = (wall_layers - 0.5) * dx
    top = off + (resolution + 1) * dx + reach if lid else off + ny_wall * dx + 0.5 * margin
    domain = Domain(
        box=(nx * dx + 2 * off, ny_wall * dx + 2 * off + dx * lid),
        periodic=(False, False),
        lower=(off - reach, off - reach),
        upper=(off + nx * dx + reach, top),
    )
    planes = {"bottom": off, "left": off, "right": off + nx * dx,
              "surface": off + (resolution + 0.5) * dx}
    if lid:
        planes["top"] = off + (resolution + 1) * dx
    return Layout(pos, kind.astype(np.int32), np.zeros_like(pos), domain, dx, planes)


def _grid(xs, ys):
    """All points (x, y) of the product xs x ys, as an (n, 2) array."""
    return np.stack([a.ravel() for a in np.meshgrid(xs, ys, indexing="ij")], 1)


def _open_duct(section_fluid, mass_fluid, section_wall, mass_wall, dx, length, zone_layers,
               reservoir, parking_spots, margin, reach, diameter, axis, containment):
    """A straight duct along +x with inflow zone, outflow zone, walls and parked reservoir.

    section_*: (M, d-1) transverse coordinates of one cross-section (already offset into
    the box), mass_*: (M,) particle volumes (mass / rho0); axis: transverse coordinates
    of the duct axis. Columns sit at x = (i + 1/2) dx from the inlet
    plane; ``zone_layers`` columns of inflow upstream and of outflow downstream; the walls
    cover all of them. Parking spots lie beyond the outflow zone, ``reach`` (the
    neighbour-list radius) from everything else and from each other.
    """
    nx = int(round(length / dx))
    if abs(nx * dx - length) > 1e-9 * length:
        raise ValueError(f"length {length:g} is not a multiple of dx = {dx:g}")
    zone = zone_layers * dx
    x_in = margin + zone
    x_out = x_in + nx * dx
    cols_in = x_in - dx * (np.arange(zone_layers) + 0.5)
    cols_fluid = x_in + dx * (np.arange(nx) + 0.5)
    cols_out = x_out + dx * (np.arange(zone_layers) + 0.5)
    cols_all = np.concatenate([cols_in[::-1], cols_fluid, cols_out])

    def extrude(cols, section, mass):
        xs = np.repeat(cols, len(section))
        tr = np.tile(section, (len(cols), 1))
        return np.column_stack([xs, tr]), np.tile(mass, len(cols))

    parts = [extrude(cols_fluid, section_fluid, mass_fluid),
             extrude(cols_in, section_fluid, mass_fluid),
             extrude(cols_out, section_fluid, mass_fluid),
             extrude(cols_all, section_wall, mass_wall)]
    kinds = [Kind.FLUID, Kind.INFLOW, Kind.OUTFLOW, Kind.WALL]
    zone_count = len(cols_in) * len(section_fluid)
    reservoir, parking_spots = reservoir_sizes(zone_count, reservoir, parking_spots)

    # parking lot: a transverse grid of spacing `spacing`, columns stacked along +x
    spacing = 1.05 * reach
    tr_all = np.concatenate([section_fluid, section_wall])
    lo_t, hi_t = tr_all.min(axis=0), tr_all.max(axis=0)
    per_axis = np.floor((hi_t - lo_t) / spacing).astype(int) + 1
    per_col = int(np.prod(per_axis))
    n_cols = -(-parking_spots // per_col)
    counts = (n_cols, *per_axis.tolist())
    origin = np.array([cols_all[-1] + 0.5 * dx + reach + spacing, *lo_t])
    grids = np.meshgrid(*[np.arange(c) for c in counts], indexing="ij")
    spots = origin + spacing * np.stack([g.ravel() for g in grids], axis=-1)
    parked = spots[:reservoir]

    pos = np.concatenate([p for p, _ in parts] + [parked])
    mass = np.concatenate([m for _, m in parts] + [np.full(reservoir, mass_fluid.mean())])
    kind = np.concatenate([np.full(len(p), k) for (p, _), k in zip(parts, kinds, strict=True)]
                          + [np.full(reservoir, Kind.PARKED)]).astype(np.int32)
    dim = pos.shape[1]
    box_hi = spots.max(axis=0) + margin
    box_hi[1:] = np.maximum(box_hi[1:], hi_t + margin)
    box = tuple(float(b) for b in box_hi)
    wall_lo = section_wall.min(axis=0) - 0.5 * dx
    wall_hi = section_wall.max(axis=0) + 0.5 * dx
    domain = Domain(
        box=box,
        periodic=(False,) * dim,
        lower=(float(x_in - zone - dx), *map(float, wall_lo)),
        upper=(float(x_out + zone + dx), *map(float, wall_hi)),
    )
    centre = np.asarray(axis, float)
    layout = Layout(pos, kind, np.zeros_like(pos), domain, dx,
                    {"inlet": x_in, "outlet": x_out}, volume=mass)
    layout.open = OpenLayout(
        inlet_point=(float(x_in), *map(float, centre)),
        outlet_point=(float(x_out), *map(float, centre)),
        zone_length=float(zone),
        diameter=float(diameter),
        parking_origin=tuple(map(float, origin)),
        parking_spacing=float(spacing),
        parking_counts=tuple(int(c) for c in counts),
        containment=containment(centre),
        zone_count=int(zone_count),
    )
    return layout


def open_channel(width, length, resolution: int, wall_layers: int, margin: float,
                 reach: float, zone_layers: int = 5, reservoir=None,
                 parking_spots=None) -> Layout:
    """2D plane channel 0 < y < width with an inflow zone before x = 0 and an outflow zone
    after x = length (staggered layout: fluid rows at (j + 1/2) dx, wall rows at
    -(k + 1/2) dx and width + (k + 1/2) dx, dx = width / resolution).

    reach: the neighbour-list radius (cut-off + skin), sets the parking spacing.
    """
    dx = width / resolution
    off = margin + wall_layers * dx
    ys = off + dx * (np.arange(resolution) + 0.5)
    ys_wall = np.concatenate([off - dx * (np.arange(wall_layers) + 0.5),
                              off + width + dx * (np.arange(wall_layers) + 0.5)])
    m = dx**2  # volume per particle
    lo, hi = off - 0.5 * dx, off + width + 0.5 * dx
    layout = _open_duct(ys[:, None], np.full(resolution, m), ys_wall[:, None],
                        np.full(len(ys_wall), m), dx, length, zone_layers, reservoir,
                        parking_spots, margin, reach, width, [off + 0.5 * width],
                        lambda c: dict(shape="slab", axis=1, lo=float(lo), hi=float(hi)))
    layout.wall_surface = dict(shape="slab", axis=1, lo=float(off), hi=float(off + width))
    return layout


def pipe_section(radius_cells: int, first_ring: int = 0, rings: int | None = None):
    """Concentric rings j at r = (j + 1/2) dx with round(2 pi r / dx) particles each
    (alternate rings rotated half a step). Returns (points / dx, area / dx^2 per point)."""
    pts, area = [], []
    last = radius_cells if rings is None else first_ring + rings
    for j in range(first_ring, last):
        r = j + 0.5
        n = max(1, int(round(2 * np.pi * r)))
        ang = 2 * np.pi * (np.arange(n) + 0.5 * (j % 2)) / n
        pts.append(np.column_stack([r * np.cos(ang), r * np.sin(ang)]))
        area.append(np.full(n, np.pi * (2 * j + 1) / n))
    return np.concatenate(pts), np.concatenate(area)


def balanced_section(f_pts, f_area, w_pts, w_area, h_over_dx: float, tol: float = 1e-4):
    """Fluid areas (units of dx^2) of a duct cross-section extruded at spacing dx, such
    that the kernel sum sum_b V_b W_ab / sigma (``kernels.lattice_kernel_sum``) is 1 at
    every fluid point: a layout at rest then has rho0 under the ``summation_density``
    effect, like the inflow zone and the walls it meets. Wall areas are kept.

    The ring section is not a lattice: its 3 innermost points sit 0.87 dx apart, and their
    kernel sum is 6 % above the interior's (measured, 10 across D, h = 3 dx). Without this
    balance the axis of an open pipe is over-pressured against the inflow zone's rho0.
    Jacobi iteration V_a <- V_a / s_a on the fluid points, to 1e-4."""
    n = int(np.ceil(h_over_dx))
    pts = np.concatenate([f_pts, w_pts])
    shifts = np.arange(-n, n + 1, dtype=float)
    # every point of the 2n + 1 slices around the central one, relative to each fluid point
    rel_t = f_pts[:, None, :] - pts[None, :, :]  # (F, P, 2)
    r = np.sqrt(np.sum(rel_t**2, -1)[:, :, None] + shifts[None, None, :] ** 2)  # (F, P, S)
    w = kernels.w_numpy(r, h_over_dx, 3)
    weight = w.sum(-1) / kernels.lattice_kernel_sum(h_over_dx, 3)  # (F, P)
    area = np.concatenate([np.asarray(f_area, float), np.asarray(w_area, float)])
    nf = len(f_pts)
    for _ in range(500):
        s = weight @ area
        if np.max(np.abs(s - 1.0)) < tol:
            break
        area[:nf] = area[:nf] / s
    else:
        raise ValueError("the section's kernel sums did not balance in 500 sweeps")
    return area[:nf]


def reservoir_sizes(zone_count: int, reservoir=None, parking_spots=None) -> tuple[int, int]:
    """(parked particles at the start, parking spots) of an open duct: defaults 2 x the
    inflow-zone count and 2 x reservoir + the zone count (``open.reservoir``,
    ``open.parking_spots``)."""
    if reservoir is None:
        reservoir = 2 * zone_count
    if parking_spots is None:
        parking_spots = 2 * reservoir + zone_count
    if parking_spots < reservoir:
        raise ValueError(f"parking_spots = {parking_spots} is below reservoir = {reservoir}")
    return reservoir, parking_spots


def lattice_section(r_min: float, r_max: float):
    """Points of the cell-centred square lattice (units of dx, centred on the axis) with
    r_min <= r < r_max, and their areas (1 each, in dx^2)."""
    n = int(np.ceil(r_max)) + 1
    g = np.arange(-n, n) + 0.5
    pts = np.stack([a.ravel() for a in np.meshgrid(g, g, indexing="ij")], axis=1)
    r = np.hypot(pts[:, 0], pts[:, 1])
    keep = (r >= r_min) & (r < r_max)
    return pts[keep], np.ones(int(keep.sum()))


def _ring_section(diameter, resolution: int, wall_layers: int, margin: float,
                  h_over_dx: float | None):
    """The pipes' cross-section: (dx, axis coordinate, fluid points / dx, fluid areas /
    dx^2, wall points / dx, wall areas / dx^2), the fluid balanced when ``h_over_dx``."""
    if resolution % 2:
        raise ValueError(f"resolution (particles across D) must be even, got {resolution}")
    dx = diameter / resolution
    J = resolution // 2
    centre = margin + (J + wall_layers) * dx
    f_pts, f_area = pipe_section(J)
    w_pts, w_area = pipe_section(J, first_ring=J, rings=wall_layers)
    if h_over_dx is not None:
        f_area = balanced_section(f_pts, f_area, w_pts, w_area, h_over_dx)
    return dx, centre, f_pts, f_area, w_pts, w_area


def pipe(diameter, length, resolution: int, wall_layers: int, margin: float, reach: float,
         zone_layers: int = 5, reservoir=None, parking_spots=None,
         h_over_dx: float | None = None) -> Layout:
    """3D straight circular pipe along x with inflow and outflow zones.

    ``resolution`` (even) particles across D; dx = D / resolution. The cross-section is
    ``resolution / 2`` fluid rings (``pipe_section``); the wall layer and the outer layers
    are the next ``wall_layers`` rings, so the wall surface r = D/2 lies half a spacing
    inside the wall layer. Particle volumes are (ring area per particle) x dx, or, with
    ``h_over_dx``, the fluid's balanced so that the kernel sum is rho0 on the layout
    (``balanced_section``).
    """
    dx, centre, f_pts, f_area, w_pts, w_area = _ring_section(
        diameter, resolution, wall_layers, margin, h_over_dx)
    radius = diameter / 2 + 0.5 * dx
    layout = _open_duct(centre + dx * f_pts, f_area * dx**3, centre + dx * w_pts,
                        w_area * dx**3, dx, length, zone_layers, reservoir, parking_spots,
                        margin, reach, diameter, [centre, centre],
                        lambda c: dict(shape="tube", point=(0.0, *map(float, c)),
                                       direction=(1.0, 0.0, 0.0), radius=float(radius)))
    layout.wall_surface = dict(shape="tube", point=(0.0, float(centre), float(centre)),
                               direction=(1.0, 0.0, 0.0), radius=float(diameter / 2))
    return layout


def periodic_pipe(diameter, length, resolution: int, wall_layers: int, margin: float,
                  h_over_dx: float | None = None) -> Layout:
    """3D circular pipe along x, periodic over ``length`` (a multiple of dx = D /
    ``resolution``, even): the cross-section of ``pipe`` (``resolution / 2`` fluid rings,
    then ``wall_layers`` wall rings; the no-slip surface r = D/2 half a spacing inside
    the wall layer) repeated in slices at x = (i + 1/2) dx. Driven by a body force it is
    Hagen-Poiseuille flow without open boundaries. ``h_over_dx``: balance the fluid
    volumes as in ``pipe``."""
    dx, centre, f_pts, f_area, w_pts, w_area = _ring_section(
        diameter, resolution, wall_layers, margin, h_over_dx)
    nx = int(round(length / dx))
    if nx < 1 or abs(nx * dx - length) > 1e-9 * length:
        raise ValueError(f"pipe length {length:g} is not a multiple of dx = {dx:g}")
    xs = (np.arange(nx) + 0.5) * dx

    def extrude(section):
        return np.column_stack([np.repeat(xs, len(section)),
                                centre + dx * np.tile(section, (nx, 1))])

    pos = np.concatenate([extrude(f_pts), extrude(w_pts)])
    volume = np.concatenate([np.tile(f_area, nx), np.tile(w_area, nx)]) * dx**3
    kind = np.concatenate([np.full(nx * len(f_pts), Kind.FLUID),
                           np.full(nx * len(w_pts), Kind.WALL)]).astype(np.int32)
    side = 2 * centre
    reach = centre - margin  # the outer wall ring's radius + dx / 2
    domain = Domain(box=(float(length), float(side), float(side)),
                    periodic=(True, False, False),
                    lower=(0.0, float(centre - reach), float(centre - reach)),
                    upper=(float(length), float(centre + reach), float(centre + reach)))
    surface = dict(shape="tube", point=(0.0, float(centre), float(centre)),
                   direction=(1.0, 0.0, 0.0), radius=float(diameter / 2))
    return Layout(pos, kind, np.zeros_like(pos), domain, dx, {"axis": float(centre)},
                  volume=volume, wall_surface=surface)
