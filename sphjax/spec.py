"""Static description of a simulation: which effects run, at what resolution, in what box.

Everything here is hashable and baked into the compiled step: changing any field of a
``Spec`` recompiles. Values a user might differentiate live in ``sphjax.state.Params``.
"""

from __future__ import annotations

import dataclasses

from sphjax.neighbors import Domain, NeighborSpec

#: Effects a scene may name. Continuity, pressure and the equation of state always run.
EFFECTS = {
    "viscosity": "laminar Lo-Shao viscosity (eq. 10, second term)",
    "body_force": "constant body force / gravity (eq. 10, last term)",
    "shifting": "particle shifting (eqs. 11-12)",
    "walls": "dynamic boundary particles (Crespo et al. 2007)",
    "periodic": "periodic axes through jax-md's periodic space",
    "no_slip": "wall velocity extrapolated for the viscous term (Morris 1997; Adami 2012)",
}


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
class Spec:
    """dim: 2 or 3.  dx: initial spacing (m).  h: kernel support radius (m).
    effects: names from ``EFFECTS``.  domain, neighbors, time: see their classes.
    dtype: 'float32' or 'float64'.  eps_factor: epsilon / h of eq. 10 (0.1 = paper)."""

    dim: int
    dx: float
    h: float
    effects: frozenset[str]
    domain: Domain
    neighbors: NeighborSpec
    time: TimeSpec = TimeSpec()
    dtype: str = "float32"
    eps_factor: float = 0.1

    def __post_init__(self):
        unknown = set(self.effects) - set(EFFECTS)
        if unknown:
            raise ValueError(f"unknown effects {sorted(unknown)}; accepted: {sorted(EFFECTS)}")
        if self.dim != self.domain.dim:
            raise ValueError(f"dim={self.dim} but the domain has {self.domain.dim} axes")

    @property
    def smoothing_length(self) -> float:
        """h of eqs. 10 and 20 (m): ``time.length_factor`` x support radius."""
        return self.time.length_factor * self.h

    def has(self, effect: str) -> bool:
        return effect in self.effects
