"""Static description of a simulation: which effects run, at what resolution, in what box.

Everything here is hashable and baked into the compiled step: changing any field of a
``Spec`` recompiles. Values a user might differentiate live in ``sphjax.state.Params``.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from sphjax.effects import EFFECTS  # noqa: F401 (re-exported; jax-free for sphjax.config)
from sphjax.neighbors import Domain, NeighborSpec
from sphjax.safe import safe_sqrt


@dataclasses.dataclass(frozen=True)
class TimeSpec:
    """Time stepping (eqs. 18-23).

    scheme: 'verlet' (eqs. 18-19, the paper's) or 'symplectic' (predictor-corrector, two
      force evaluations a step; see ``sphjax.integrate.advance_symplectic``).
    cfl_force, cfl_acoustic: the 0.25 and 0.40 of eq. 20.
    length_factor: the smoothing length h of eqs. 10 (epsilon) and 20 as a fraction of
      the kernel support radius. The paper's h in eq. 13 is the support radius, while
      eqs. 10 and 20 come from DualSPHysics where h is the smoothing length (half the
      support); 0.5 keeps the acoustic Courant number c dt / dx below 1 at h = 3 dx.
    euler_every: an Euler step (eq. 19) replaces Verlet (eq. 18) every this many steps;
      0 means Verlet only (after the first step, which is always Euler).
    fixed_dt: if set, use this dt (s) instead of eqs. 20-21.
    dt_floor: a step below this (s) stops the run (guard).
    density_bounds: fluid density outside [lo, hi] * rho0 stops the run (guard).
    """

    scheme: str = "verlet"
    cfl_force: float = 0.25
    cfl_acoustic: float = 0.40
    length_factor: float = 0.5
    euler_every: int = 40
    fixed_dt: float | None = None
    dt_floor: float = 0.0
    density_bounds: tuple[float, float] = (0.7, 1.3)


@dataclasses.dataclass(frozen=True)
class Containment:
    """Where fluid may be; a fluid, inflow or outflow particle outside has gone through
    a wall (``Status.THROUGH_WALL``).

    shape: 'slab' (``lo <= x[axis] <= hi``), 'tube' (distance from the line through
      ``point`` along ``direction`` at most ``radius``), 'bend' (distance from the
      centreline of ``bend``, a ``sphjax.bend.Bend``, at most ``radius``) or 'box'
      (``lower <= x <= upper`` on every axis; an open side is +-inf).
    """

    shape: str
    axis: int = 1
    lo: float = 0.0
    hi: float = 0.0
    point: tuple[float, ...] = ()
    direction: tuple[float, ...] = ()
    radius: float = 0.0
    bend: object = None
    lower: tuple[float, ...] = ()
    upper: tuple[float, ...] = ()

    def depth(self, position):
        """Signed distance from the region's boundary, positive inside (m; jnp, any
        leading shape ``(..., d)``). The ``no_slip`` extrapolation reads the no-slip
        surface this way (``Spec.wall_surface``)."""
        if self.shape == "slab":
            x = position[..., self.axis]
            return jnp.minimum(x - self.lo, self.hi - x)
        if self.shape == "bend":
            return self.radius - self.bend.distance(position)
        if self.shape == "box":
            lower = jnp.asarray(self.lower, position.dtype)
            upper = jnp.asarray(self.upper, position.dtype)
            return jnp.min(jnp.minimum(position - lower, upper - position), axis=-1)
        if self.shape != "tube":
            raise ValueError(f"Containment.shape: {self.shape!r}; accepted: slab, tube, bend, "
                             "box")
        point = jnp.asarray(self.point, position.dtype)
        direction = jnp.asarray(self.direction, position.dtype)
        rel = position - point
        perp = rel - jnp.sum(rel * direction, axis=-1, keepdims=True) * direction
        r2 = jnp.sum(perp**2, axis=-1)
        # double-where: sqrt has an infinite derivative on the axis
        return self.radius - safe_sqrt(r2)


@dataclasses.dataclass(frozen=True)
class OpenSpec:
    """Open boundaries (section 2.4 and Figure 1 of the seed paper), all static.

    inlet_point, inlet_normal: a point on the inlet plane and the unit normal pointing
      into the pipe (the inflow direction). The inflow zone is the slab of depth
      ``zone_length`` behind the plane.
    outlet_point, outlet_normal: the same for the outlet, the normal pointing out of the
      pipe; the outflow zone is the slab of depth ``zone_length`` beyond the plane.
    zone_length: 5 dx in the paper (m).
    diameter: pipe diameter / channel width (m), the D of the profile table's r/D.
    profile: ((r/D, v/v_B), ...) sorted by r/D, linearly interpolated, or () for a plug.
      r is the distance from the inlet axis (the line through ``inlet_point`` along
      ``inlet_normal``). The inflow speed is ``Params.inlet_velocity`` times this.
    outflow: 'convective' (eqs. 14-16 as printed: velocity advected with the smoothed
      streamwise speed, density by eq. 9) or 'characteristic' (also advects the normal
      velocity and the density with the outgoing acoustic speed v_n + c, so pressure
      waves leave; see ``sphjax.physics.outflow``).
    outflow_axial: if True, outflow particles keep only v . n n after every step (their
      transverse velocity is removed; outflow particles feel no pressure or wall force, so
      a transverse velocity would carry them through the wall).
    parking_origin, parking_spacing, parking_counts: the lattice of reservoir spots
      (far from every other particle, one particle per spot, ``parking_spacing`` above the
      neighbour-list cut-off so parked particles have no neighbours at all).
    containment: where fluid may be (see ``Containment``).
    outflow_capacity: the most outflow particles at once. With a dense neighbour list the
      outflow equations are evaluated on that many gathered rows instead of on every
      particle (``Status.OUTFLOW_FULL`` stops a run that exceeds it); 0 = every row.
    outflow_relaxation: sigma of the partially non-reflecting outlet (characteristic mode;
      0 = purely non-reflecting, see ``sphjax.physics.outflow``).
    relaxation_length: L of that relaxation (m), the inlet-to-outlet distance.
    inflow_density: 'prescribed' (the paper: inflow particles carry rho0) or
      'extrapolated' (they carry the mean density of the fluid within ``inflow_slab`` past
      the inlet plane, so only the velocity is imposed; see ``sphjax.open_boundary``).
    inflow_slab: depth of that fluid slab (m), the kernel support radius.
    shift_margin: with ``shifting``, fluid closer than this to the inlet or the outlet
      plane is not shifted (m; 0 = shifted everywhere, the paper).
    """

    inlet_point: tuple[float, ...]
    inlet_normal: tuple[float, ...]
    outlet_point: tuple[float, ...]
    outlet_normal: tuple[float, ...]
    zone_length: float
    diameter: float
    parking_origin: tuple[float, ...]
    parking_spacing: float
    parking_counts: tuple[int, ...]
    containment: Containment
    profile: tuple[tuple[float, float], ...] = ()
    outflow: str = "convective"
    outflow_axial: bool = False
    outflow_capacity: int = 0
    outflow_relaxation: float = 0.0
    relaxation_length: float = 1.0
    inflow_density: str = "prescribed"
    inflow_slab: float = 0.0
    shift_margin: float = 0.0

    def __post_init__(self):
        if self.inflow_density not in ("prescribed", "extrapolated"):
            raise ValueError(f"inflow_density must be 'prescribed' or 'extrapolated', "
                             f"got {self.inflow_density!r}")
        if self.outflow not in ("convective", "characteristic"):
            raise ValueError(f"outflow must be 'convective' or 'characteristic', "
                             f"got {self.outflow!r}")
        if self.outflow_relaxation and self.outflow != "characteristic":
            raise ValueError("outflow_relaxation needs outflow = 'characteristic'")

    @property
    def parking_spots(self) -> int:
        n = 1
        for c in self.parking_counts:
            n *= c
        return n


@dataclasses.dataclass(frozen=True)
class Spec:
    """dim: 2 or 3.  dx: initial spacing (m).  h: kernel support radius (m).
    effects: names from ``EFFECTS``.  domain, neighbors, time: see their classes.
    dtype: 'float32' or 'float64'.  eps_factor: epsilon / h of eq. 10 (0.1 = paper).
    open: inlet, outlet and reservoir of the ``open_boundaries`` effect, else None.
    wall_surface: the no-slip surface of the walls as a ``Containment`` (fluid inside),
      or None. With it the ``no_slip`` extrapolation weighs the fluid velocity by the
      distances to that surface (``sphjax.physics.walls``); without it (a tank, or
      ``walls.extrapolation = "shepard"``) it uses the plain Shepard average.
    wall_rows: the last ``wall_rows`` slots are wall particles for the whole run (the
      scene puts them there). With a dense neighbour list their rows get only what walls
      need, continuity (eq. 9) and the no-slip extrapolation, not the momentum, LES,
      shifting or outflow sums; 0 = every row gets every term. ``NeighborSpec.wall_rows``
      (set to this or 0) has the list hold only their mobile neighbours.
    wall_pressure: 'dynamic' (Crespo et al. 2007, the paper: wall density by eq. 9) or
      'extrapolated' (wall pressure from the neighbouring fluid's, Adami et al. 2012;
      needs ``wall_rows``).
    containment: where fluid may be in a closed scene (a tank: the box inside its first
      wall layer, open at the top unless it has a lid), as a ``Containment``; a fluid
      particle on or behind that line has gone through a wall (``Status.THROUGH_WALL``).
      None: not checked. Open scenes use ``open.containment``."""

    dim: int
    dx: float
    h: float
    effects: frozenset[str]
    domain: Domain
    neighbors: NeighborSpec
    time: TimeSpec = TimeSpec()
    dtype: str = "float32"
    eps_factor: float = 0.1
    open: OpenSpec | None = None
    wall_rows: int = 0
    wall_surface: Containment | None = None
    wall_pressure: str = "dynamic"
    containment: Containment | None = None

    def __post_init__(self):
        if self.wall_pressure not in ("dynamic", "extrapolated"):
            raise ValueError(f"wall_pressure must be 'dynamic' or 'extrapolated', "
                             f"got {self.wall_pressure!r}")
        if self.wall_pressure == "extrapolated" and not self.wall_rows:
            raise ValueError("wall_pressure = 'extrapolated' needs wall rows (the walls "
                             "effect and a dense neighbour list)")
        if self.neighbors.wall_rows not in (0, self.wall_rows):
            raise ValueError(f"NeighborSpec.wall_rows = {self.neighbors.wall_rows}: the "
                             f"list's wall rows are the scene's, 0 or Spec.wall_rows = "
                             f"{self.wall_rows}")
        unknown = set(self.effects) - set(EFFECTS)
        if unknown:
            raise ValueError(f"unknown effects {sorted(unknown)}; accepted: {sorted(EFFECTS)}")
        if self.dim != self.domain.dim:
            raise ValueError(f"dim={self.dim} but the domain has {self.domain.dim} axes")
        if self.has("open_boundaries") != (self.open is not None):
            raise ValueError("the 'open_boundaries' effect and Spec.open go together")

    @property
    def smoothing_length(self) -> float:
        """h of eqs. 10 and 20 (m): ``time.length_factor`` x support radius."""
        return self.time.length_factor * self.h

    def has(self, effect: str) -> bool:
        return effect in self.effects

    @property
    def terms(self) -> tuple:
        """The scene's terms (``sphjax.physics.terms``), derived from its effects: what
        the rates fold over. An effect without a term here is never traced."""
        from sphjax.physics.terms import terms_for

        return terms_for(self)
