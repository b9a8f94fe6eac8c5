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

from sphjax.neighbors import Domain
from sphjax.state import Kind


@dataclasses.dataclass
class Layout:
    position: np.ndarray  # (N, d) m
    kind: np.ndarray  # (N,) int32
    velocity: np.ndarray  # (N, d) m/s
    domain: Domain
    dx: float
    wall_plane: dict = dataclasses.field(default_factory=dict)  # named wall coordinates (m)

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
    return Layout(pos, kind, vel, domain, dx, {"bottom": offset, "top": offset + width})


def tank(width, depth, height, resolution: int, wall_layers: int, margin: float) -> Layout:
    """2D open-top tank with dx = depth/resolution. Wall layers sit on the walls (x = 0,
    x = width, y = 0) and continue outwards; side walls reach ``height``. Fluid rows are
    at y = dx ... resolution dx and columns at x = dx ... width - dx, so the free surface
    (half a spacing above the top row) is at y = (resolution + 1/2) dx."""
    dx = depth / resolution
    nx = int(round(width / dx))
    ny_wall = int(round(height / dx))
    off = margin + (wall_layers - 1) * dx
    xs_fluid = off + dx * np.arange(1, nx)
    ys_fluid = off + dx * np.arange(1, resolution + 1)
    fluid = np.stack([a.ravel() for a in np.meshgrid(xs_fluid, ys_fluid, indexing="ij")], 1)
    xs_all = off + dx * np.arange(-(wall_layers - 1), nx + wall_layers)
    ys_bottom = off - dx * np.arange(wall_layers)
    bottom = np.stack([a.ravel() for a in np.meshgrid(xs_all, ys_bottom, indexing="ij")], 1)
    ys_side = off + dx * np.arange(1, ny_wall + 1)
    xs_left = off - dx * np.arange(wall_layers)
    xs_right = off + nx * dx + dx * np.arange(wall_layers)
    left = np.stack([a.ravel() for a in np.meshgrid(xs_left, ys_side, indexing="ij")], 1)
    right = np.stack([a.ravel() for a in np.meshgrid(xs_right, ys_side, indexing="ij")], 1)
    walls = np.concatenate([bottom, left, right])
    pos = np.concatenate([fluid, walls])
    kind = np.concatenate([np.full(len(fluid), Kind.FLUID), np.full(len(walls), Kind.WALL)])
    reach = (wall_layers - 0.5) * dx
    box = (nx * dx + 2 * off, ny_wall * dx + 2 * off)
    domain = Domain(
        box=box,
        periodic=(False, False),
        lower=(off - reach, off - reach),
        upper=(off + nx * dx + reach, off + ny_wall * dx + 0.5 * margin),
    )
    return Layout(pos, kind.astype(np.int32), np.zeros_like(pos), domain, dx,
                  {"bottom": off, "left": off, "right": off + nx * dx,
                   "surface": off + (resolution + 0.5) * dx})
