"""Shared helpers for the tests (analytic references live in sphjax.analytic)."""

import importlib.util
from pathlib import Path

import numpy as np

import sphjax
from sphjax.state import Kind

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"


def load_script(relative: str):
    """Import a script of the repository (e.g. ``experiments/pairing.py``) as a module."""
    path = ROOT / relative
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def load(name: str, *overrides: str) -> sphjax.Scene:
    return sphjax.load(CONFIGS / f"{name}.toml", list(overrides))


def fluid(state):
    p = state.particles
    f = np.asarray(p.kind) == Kind.FLUID
    return {k: np.asarray(getattr(p, k))[f] for k in ("position", "velocity", "density", "mass")}


def assert_open_counts(counts):
    """Particle counts of an open scene, one row per measurement (``np.bincount`` of the
    kinds, the start first): walls and the inflow zone keep theirs, and fluid + outflow +
    parked slots stay constant (the reservoir only moves particles between them)."""
    counts = np.asarray(counts)
    for k in (Kind.WALL, Kind.INFLOW):
        assert np.all(counts[:, k] == counts[0, k]), Kind(k).name
    moving = counts[:, Kind.FLUID] + counts[:, Kind.OUTFLOW] + counts[:, Kind.PARKED]
    assert np.all(moving == moving[0])
