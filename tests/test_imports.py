"""A run imports only the jax-md submodules it uses (sphjax._jax_md): jax-md's package
``__init__`` imports all of jax-md (energy, nn with e3nn-jax and flax, rigid_body, ...),
about 11 of the 14 CPU seconds ``import sphjax.rollout`` took (runs/jax_md_import.md), and
a user's own ``import jax_md`` afterwards still gets the whole package, lazily."""

import subprocess
import sys

from helpers import ROOT

#: jax-md's heavy submodules and the libraries only they import
HEAVY = ("jax_md.energy", "jax_md.rigid_body", "jax_md.nn", "jax_md.simulate",
         "jax_md.minimize", "jax_md.elasticity", "flax", "e3nn_jax", "sympy", "pymatgen")

SCRIPT = f"""
import sys
import sphjax

heavy = {HEAVY!r}
scene = sphjax.from_dict({{
    "scene": {{"geometry": "periodic_box", "dimension": 2,
               "effects": ["viscosity", "periodic"]}},
    "fluid": {{"rho0": 1.0, "nu": 0.01, "c0": 10.0, "v_max": 1.0}},
    "geometry": {{"size": [1.0, 1.0], "resolution": 12}},
    "time": {{"end_time": 1e9}},
}})
state = sphjax.Runner(scene.spec, chunk_steps=2).run(
    scene.params, scene.initial_state(), 1e9, max_steps=2)
assert int(state.step) == 2 and int(state.status) == 0, state.step
loaded = sorted(m for m in heavy if m in sys.modules)
assert not loaded, loaded
assert "jax_md.partition" in sys.modules and "jax_md.space" in sys.modules

# a user's jax-md after sphjax's: the package, each submodule imported on first use
import jax_md
from jax_md import simulate
from jax_md import energy, partition, space

assert jax_md.energy is energy and callable(energy.soft_sphere_pair)
assert jax_md.space is space and callable(space.free)
assert callable(partition.neighbor_list) and callable(simulate.nve)
assert sphjax.neighbors.partition is partition
print("ok")
"""


def test_a_run_does_not_import_jax_md_whole_and_jax_md_still_works():
    done = subprocess.run([sys.executable, "-c", SCRIPT], cwd=ROOT, capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.strip().endswith("ok")


def test_jax_md_imported_first_is_used_as_it_is():
    script = """
import jax_md
from sphjax import _jax_md
assert _jax_md.partition is jax_md.partition and _jax_md.space is jax_md.space
import sys
assert sys.modules["jax_md"] is jax_md and "jax_md.rigid_body" in sys.modules
"""
    done = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
