"""Analytic reference solutions used by the tests and experiments (PHYSICS_NOTES)."""

from __future__ import annotations

import numpy as np


def poiseuille_startup(y, t, d, force, nu, terms: int = 200):
    """Plane Poiseuille start-up, walls at y = 0 and d (Morris, Fox & Zhu 1997)."""
    y = np.asarray(y, float)
    u = force / (2 * nu) * y * (d - y)
    for n in range(terms):
        k = 2 * n + 1
        u = u - 4 * force * d**2 / (nu * np.pi**3 * k**3) * np.sin(k * np.pi * y / d) * np.exp(
            -(k**2) * np.pi**2 * nu * t / d**2
        )
    return u


def couette_startup(y, t, d, v0, nu, terms: int = 400):
    """Couette start-up: wall y = 0 at rest, wall y = d moving at v0 from t = 0."""
    y = np.asarray(y, float)
    u = v0 * y / d
    for n in range(1, terms):
        u = u + 2 * v0 / (n * np.pi) * (-1) ** n * np.sin(n * np.pi * y / d) * np.exp(
            -nu * n**2 * np.pi**2 * t / d**2
        )
    return u


def taylor_green_decay_rate(reynolds: float) -> float:
    """Velocity decay rate b = -8 pi^2 / Re of the 2D Taylor-Green vortex on [0, 1]^2."""
    return -8 * np.pi**2 / reynolds


def hydrostatic_pressure(z, surface, rho0, g):
    """p = rho0 g (H - z)."""
    return rho0 * g * (surface - np.asarray(z))
