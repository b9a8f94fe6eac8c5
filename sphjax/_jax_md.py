"""The jax-md submodules sphjax uses, without running jax-md's package ``__init__``.

``jax_md/__init__.py`` (0.2.29) imports the whole package: ``energy``, ``nn`` (e3nn-jax,
flax, scipy.signal, sympy), ``rigid_body`` (4 s of its own), ``simulate``, ... although
sphjax uses only ``partition`` and ``space`` (whose own imports are ``util``,
``dataclasses``, jraph and absl). Measured on the shared, loaded 2-core development
machine (``python -c``, median of 3; docs/install.md)::

    import jax, jax.numpy      3.2-3.5 s wall   2.6-2.8 s CPU
    import jax_md             15.4-20 s wall   12.9-13.9 s CPU
    import sphjax.rollout     16.7-18 s wall   13.7-14.2 s CPU   before (all of jax-md)
    import sphjax.rollout      3.5 s wall       2.9 s CPU        with this module

If ``jax_md`` is not imported yet, the package module is created from its spec (so its
``__path__``, ``__file__`` and ``__spec__`` are jax-md's) but its ``__init__`` is not
executed; a module ``__getattr__`` imports ``jax_md.<name>`` on first access instead, so a
user's later ``import jax_md; jax_md.energy``, ``from jax_md import simulate`` and ``from
jax_md import *`` work as before, each paying only for what it touches. A name that is no
submodule runs jax-md's ``__init__`` in the package then (once), in case a later jax-md
defines names there. If ``jax_md`` is already imported, it is used as it is.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys

#: the submodules ``jax_md/__init__.py`` imports, in its order (``from jax_md import *``)
_PACKAGE_ALL = ("space", "energy", "minimize", "simulate", "smap", "partition", "elasticity",
                "dataclasses", "nn", "interpolate", "util", "rigid_body")


def _package():
    """``sys.modules["jax_md"]``: the imported package, else a shell that imports its
    submodules on first access."""
    pkg = sys.modules.get("jax_md")
    if pkg is not None:
        return pkg
    spec = importlib.util.find_spec("jax_md")
    if spec is None:
        raise ModuleNotFoundError("No module named 'jax_md'", name="jax_md")
    pkg = importlib.util.module_from_spec(spec)
    whole = []  # [True] once jax-md's own __init__ has run in ``pkg``

    def __getattr__(name: str):
        missing = AttributeError(f"module 'jax_md' has no attribute {name!r}")
        if name.startswith("__"):
            raise missing
        try:
            # the import system also binds it on the package: the next look-up is direct
            return importlib.import_module(f"jax_md.{name}")
        except ModuleNotFoundError as err:
            if err.name != f"jax_md.{name}":
                raise  # the submodule exists; one of its own imports is missing
        # not a submodule: maybe a name jax-md's __init__ defines (none in 0.2.29), so
        # run that __init__ in the package once, as a plain ``import jax_md`` would have
        if not whole and not name.startswith("_"):
            whole.append(True)
            spec.loader.exec_module(pkg)
            if name in vars(pkg):
                return vars(pkg)[name]
        raise missing

    def __dir__():
        return sorted(set(vars(pkg)) | set(_PACKAGE_ALL))

    pkg.__getattr__ = __getattr__
    pkg.__dir__ = __dir__
    pkg.__all__ = list(_PACKAGE_ALL)
    sys.modules["jax_md"] = pkg
    return pkg


_package()
partition = importlib.import_module("jax_md.partition")
space = importlib.import_module("jax_md.space")

__all__ = ["partition", "space"]
