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


def bessel_j(order: int, x, samples: int = 1024):
    """Bessel function of the first kind J_order(x) (numpy), from Bessel's integral
    (1 / 2 pi) int_0^{2 pi} cos(order t - x sin t) dt by the trapezoidal rule, which is
    spectrally accurate for this periodic integrand (|x| up to a few hundred)."""
    x = np.asarray(x, float)
    t = 2 * np.pi * np.arange(samples) / samples
    return np.mean(np.cos(order * t - x[..., None] * np.sin(t)), axis=-1)


def bessel_j0_zeros(count: int):
    """The first ``count`` positive zeros of J_0 (Newton from McMahon's (n - 1/4) pi)."""
    x = (np.arange(1, count + 1) - 0.25) * np.pi
    for _ in range(8):
        x = x + bessel_j(0, x) / bessel_j(1, x)  # J_0' = -J_1
    return x


def hagen_poiseuille_startup(r, t, radius, force, nu, terms: int = 60):
    """Start-up of flow from rest in a circular pipe under a body force (Szymanski 1932):
    u = U_max [1 - r^2 / R^2 - sum_n 8 J_0(l_n r / R) / (l_n^3 J_1(l_n))
    exp(-l_n^2 nu t / R^2)], U_max = force R^2 / (4 nu), l_n the zeros of J_0."""
    r = np.asarray(r, float) / radius
    u = 1.0 - r**2
    for lam in bessel_j0_zeros(terms):
        u = u - 8.0 * bessel_j(0, lam * r) / (lam**3 * bessel_j(1, lam)) * np.exp(
            -(lam**2) * nu * t / radius**2)
    return force * radius**2 / (4 * nu) * u


def taylor_green_decay_rate(reynolds: float) -> float:
    """Velocity decay rate b = -8 pi^2 / Re of the 2D Taylor-Green vortex on [0, 1]^2."""
    return -8 * np.pi**2 / reynolds


def hydrostatic_pressure(z, surface, rho0, g):
    """p = rho0 g (H - z)."""
    return rho0 * g * (surface - np.asarray(z))
