"""Murnaghan-Tait equation of state (eq. 3) and sound speed (eq. 22)."""

from __future__ import annotations


def reference_pressure(rho0, c0, gamma):
    """p0 = c0^2 rho0 / gamma (Pa)."""
    return c0**2 * rho0 / gamma


def pressure(density, params):
    """p = p0 [(rho/rho0)^gamma - 1] + p_background (Pa), eq. 3.

    ``params.background_pressure`` is 0 in the paper's set-up; a positive value is the
    classic remedy against tensile instability (documented as a remedy, not a default).
    """
    p0 = reference_pressure(params.rho0, params.c0, params.gamma)
    return p0 * ((density / params.rho0) ** params.gamma - 1.0) + params.background_pressure


def sound_speed(density, params):
    """c = c0 (rho/rho0)^((gamma-1)/2) (m/s), eq. 22."""
    return params.c0 * (density / params.rho0) ** (0.5 * (params.gamma - 1.0))


def density_from_pressure(p, rho0, c0, gamma):
    """Inverse of eq. 3 without background pressure: rho = rho0 (1 + p/p0)^(1/gamma)."""
    p0 = reference_pressure(rho0, c0, gamma)
    return rho0 * (1.0 + p / p0) ** (1.0 / gamma)
