"""Shared helpers for the tests (analytic references live in sphjax.analytic)."""

from pathlib import Path

import numpy as np

import sphjax
from sphjax.state import Kind

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def load(name: str, *overrides: str) -> sphjax.Scene:
    return sphjax.load(CONFIGS / f"{name}.toml", list(overrides))


def fluid(state):
    p = state.particles
    f = np.asarray(p.kind) == Kind.FLUID
    return {k: np.asarray(getattr(p, k))[f] for k in ("position", "velocity", "density", "mass")}
