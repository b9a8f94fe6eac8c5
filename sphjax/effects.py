"""The effects a scene may name (jax-free, so that validating a scene file imports no
JAX: ``sphjax.config`` reads them; ``sphjax.spec`` re-exports them)."""

#: Effects a scene may name. Continuity, pressure and the equation of state always run.
EFFECTS = {
    "viscosity": "laminar Lo-Shao viscosity (eq. 10, second term)",
    "body_force": "constant body force / gravity (eq. 10, last term)",
    "shifting": "particle shifting (eqs. 11-12)",
    "walls": "dynamic boundary particles (Crespo et al. 2007)",
    "periodic": "periodic axes through jax-md's periodic space",
    "no_slip": "wall velocity extrapolated for the viscous term (Morris 1997; Adami 2012)",
    "open_boundaries": "inflow zone, non-reflecting outflow zone and particle reservoir",
    "summation_density": "fluid density from the kernel sum instead of eq. 9 (remedy)",
    "les": "sub-particle stresses: Smagorinsky + Yoshizawa (eqs. 7-8, eq. 10 third term)",
    "density_diffusion": "delta-SPH density diffusion in eq. 9 (Molteni & Colagrossi 2009; "
                         "remedy)",
    "gradient_correction": "eq. 9 with the renormalised kernel gradient (Bonet & Lok 1999), "
                           "exact for linear velocity fields (remedy)",
    "artificial_stress": "repulsion between close pairs under tension (Monaghan 2000; "
                         "remedy for the tensile instability)",
    "wall_density_floor": "dynamic boundary particles never below rho0, so a wall never "
                          "pulls fluid towards it (remedy)",
}
