"""sphjax: differentiable weakly compressible SPH in JAX (see README).

The public names below are imported on first use (PEP 562), so that ``import sphjax``,
the ``sphjax`` command's help and scene validation do not pay for importing JAX and
jax-md (several CPU seconds); ``sphjax.Runner`` and the rest work as plain attributes.
"""

from __future__ import annotations

import importlib
import importlib.util

__version__ = "0.1.0"

#: public name -> the submodule that defines it (a submodule itself maps to None)
_EXPORTS = {
    "eos": None, "neighbors": None,
    "ConfigError": "config",
    "Runner": "rollout", "SimulationError": "rollout", "make_chunk": "rollout",
    "simulate": "rollout",
    "Scene": "scene", "from_dict": "scene", "load": "scene",
    "EFFECTS": "spec", "Spec": "spec", "TimeSpec": "spec",
    "Kind": "state", "Params": "state", "Particles": "state", "SimState": "state",
    "Status": "state",
}

__all__ = [
    "EFFECTS", "ConfigError", "eos", "neighbors", "Kind", "Params", "Particles", "Runner",
    "Scene", "SimState",
    "SimulationError", "Spec", "Status", "TimeSpec", "from_dict", "load", "make_chunk",
    "simulate",
]


def __getattr__(name: str):
    if name in _EXPORTS and _EXPORTS[name] is not None:
        value = getattr(importlib.import_module(f"sphjax.{_EXPORTS[name]}"), name)
    elif not name.startswith("__") and importlib.util.find_spec(f"sphjax.{name}"):
        # any submodule (sphjax.scene, sphjax.io, ...): the eager package imported them all
        value = importlib.import_module(f"sphjax.{name}")
    else:
        raise AttributeError(f"module 'sphjax' has no attribute {name!r}")
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS))
