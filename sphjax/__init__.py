"""sphjax: differentiable weakly compressible SPH in JAX (see README)."""

from sphjax import eos, neighbors
from sphjax.config import ConfigError
from sphjax.rollout import Runner, SimulationError, make_chunk, simulate
from sphjax.scene import Scene, from_dict, load
from sphjax.spec import EFFECTS, Spec, TimeSpec
from sphjax.state import Kind, Params, Particles, SimState, Status

__version__ = "0.1.0"

__all__ = [
    "EFFECTS", "ConfigError", "eos", "neighbors", "Kind", "Params", "Particles", "Runner",
    "Scene", "SimState",
    "SimulationError", "Spec", "Status", "TimeSpec", "from_dict", "load", "make_chunk",
    "simulate",
]
