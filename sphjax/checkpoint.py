"""Restartable checkpoints: the whole ``SimState``, the neighbour list and the scene.

One file ``DIR/checkpoint.npz`` (numpy ``.npz``, no pickles) holds

* every ``SimState`` leaf under its field name (``particles.position``, ``velocity_prev``,
  ``density_prev``, ``time``, ``step``, ``dt``, ``status``, ``mass_in``, ...) with its
  dtype, so a resumed run continues bit for bit;
* the neighbour list as the running one has it, its rows by particle slot whatever
  their order over the devices (``neighbors.rows_by_slot``): ``neighbors.idx``,
  ``neighbors.reference_position`` (jax-md rebuilds the list when a particle has moved
  half the skin from there), the error code, ``max_occupancy`` and the cell-list capacity,
  and the ``Runner``'s extra capacity and re-allocation count;
* the diagnostics' running sums (``acc.0``, ``acc.1``, ...; bend scenes), so the
  time statistics of a resumed run are those of the uninterrupted one;
* ``meta`` (JSON): the resolved config, the scene file text and the ``--set`` overrides.

Crash safety: the file is written to ``checkpoint.npz.tmp``, flushed and fsynced, then
moved over the old one with ``os.replace`` (atomic on POSIX), so at every instant the
checkpoint on disk is either the previous complete one or the new complete one.
"""

from __future__ import annotations

import dataclasses
import json
import os
import zipfile
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from sphjax import config as config_mod
from sphjax import sharding
from sphjax._jax_md import partition
from sphjax.neighbors import rows_by_slot
from sphjax.reorder import list_to_original_slots
from sphjax.scene import enable_float64_if
from sphjax.state import SUMS, Particles, SimState

FORMAT = 1
FILE_NAME = "checkpoint.npz"


class CheckpointError(ValueError):
    """A checkpoint is missing, unreadable or does not fit the scene."""


@dataclasses.dataclass
class Checkpoint:
    state: SimState
    neighbors: dict  # idx, reference_position, error, max_occupancy, cell_list_capacity
    extra_capacity: int
    reallocations: int
    config: dict
    source: str
    overrides: list
    acc: tuple | None = None  # the runner's diagnostic running sums, if it had any
    halo_doublings: int = 0  # the runner's doublings of its halo (cell_list.OnceWidths)


def path_in(directory: str | Path) -> Path:
    directory = Path(directory)
    return directory if directory.suffix == ".npz" else directory / FILE_NAME


def _state_arrays(state: SimState) -> dict:
    out = {}
    for name, value in state._asdict().items():
        if name == "particles":
            for pname, pvalue in value._asdict().items():
                out[f"particles.{pname}"] = np.asarray(pvalue)
        else:
            out[name] = np.asarray(value)
    return out


def save(directory: str | Path, state: SimState, runner, config: dict, source: str = "",
         overrides=(), neighbors=None, acc=None, order=None) -> Path:
    """Write ``state`` and ``runner``'s neighbour list and running sums (or ``neighbors``
    and ``acc`` given in their place) atomically; returns the path. Over several
    processes every one calls it, taking part in gathering the arrays, and the first
    writes the file. The list is in the runner's order (``Runner.order``: cell order
    between the chunks of a reordered run; ``order`` with ``neighbors`` given, the
    original slot of each of their slots, None for the slot order) and is written by
    original slot."""
    path = path_in(directory)
    nbrs = runner.neighbors if neighbors is None else neighbors
    acc = tuple((getattr(runner, "acc", ()) if acc is None else acc) or ())
    order = getattr(runner, "order", None) if neighbors is None else order
    state, nbrs, acc, order = sharding.to_host((state, nbrs, acc, order))
    if not sharding.is_lead():
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = _state_arrays(state)
    # by slot, whatever the rows' order over the devices: resumes on any device count
    idx, ref = rows_by_slot(nbrs), np.asarray(nbrs.reference_position)
    if order is not None:
        idx, ref = list_to_original_slots(idx, ref, order,
                                          dense=nbrs.format is partition.Dense)
    arrays["neighbors.idx"], arrays["neighbors.reference_position"] = idx, ref
    arrays["neighbors.error"] = np.asarray(nbrs.error.code)
    for i, leaf in enumerate(acc):
        arrays[f"acc.{i}"] = np.asarray(leaf)
    meta = {
        "format": FORMAT,
        "config": config,
        "source": source,
        "overrides": list(overrides),
        "max_occupancy": int(nbrs.max_occupancy),
        "pairs_once": bool(runner.spec.neighbors.once),
        "cell_list_capacity": _capacity(nbrs.cell_list_capacity),
        "extra_capacity": int(runner.extra_capacity),
        "reallocations": int(runner.reallocations),
        "halo_doublings": int(getattr(runner, "halo_doublings", 0)),
        "acc_leaves": len(acc),
    }
    arrays["meta"] = np.asarray(json.dumps(meta))
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    try:  # make the rename itself durable
        fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError:
        pass
    return path


def _capacity(cap):
    """A list's ``cell_list_capacity`` as JSON: None, an int, or the sizes of a
    ``cell_list.Widths`` (wall rows of their own) as a list: candidates, wall
    candidates, wall columns and the grid columns its sorts hold (-1: every column;
    checkpoints before it have the first three)."""
    if cap is None:
        return None
    if hasattr(cap, "wall_k"):
        columns = getattr(cap, "columns", None)
        return [int(cap.candidates), int(cap.wall_candidates), int(cap.wall_k),
                -1 if columns is None else int(columns)]
    return int(cap)


def why_unreadable(exc: Exception) -> str:
    """What ``np.load`` of an ``.npz`` sphjax did not write says, less its advice to
    load pickled objects (which sphjax never writes, and which would run code)."""
    text = str(exc)
    return "it holds pickled objects, not arrays: not a file sphjax wrote" \
        if "pickle" in text else text


def load(directory: str | Path) -> Checkpoint:
    """Read a checkpoint (a run directory or the ``.npz`` itself)."""
    path = path_in(directory)
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except FileNotFoundError:
        raise CheckpointError(f"{path}: no checkpoint here (was the run started with "
                              "output.checkpoint_every_steps > 0?)") from None
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise CheckpointError(f"{path}: unreadable checkpoint ({why_unreadable(exc)})"
                              ) from None
    try:
        meta = json.loads(str(arrays.pop("meta")))
        if meta.get("format") != FORMAT:
            raise CheckpointError(f"{path}: checkpoint format {meta.get('format')!r}, "
                                  f"this sphjax reads {FORMAT}")
        # float64 states need x64 before they become JAX arrays
        enable_float64_if(meta["config"]["run"]["dtype"])
        particles = Particles(**{f: jnp.asarray(arrays[f"particles.{f}"])
                                 for f in Particles._fields})
        if "sum_error" not in arrays:  # written before the running sums were compensated
            arrays["sum_error"] = np.zeros(len(SUMS), arrays["time"].dtype)
        fields = {f: jnp.asarray(arrays[f]) for f in SimState._fields if f != "particles"}
        state = SimState(particles=particles, **fields)
        neighbors = {
            "idx": arrays["neighbors.idx"],
            "reference_position": arrays["neighbors.reference_position"],
            "error": arrays["neighbors.error"],
            "max_occupancy": meta["max_occupancy"],
            "cell_list_capacity": meta["cell_list_capacity"],
            "once": meta.get("pairs_once", False),
        }
        n_acc = meta.get("acc_leaves", 0)
        acc = tuple(jnp.asarray(arrays[f"acc.{i}"]) for i in range(n_acc)) if n_acc else None
    except (KeyError, TypeError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"{path}: incomplete checkpoint (missing {exc})") from None
    return Checkpoint(state, neighbors, meta["extra_capacity"], meta["reallocations"],
                      config_mod.with_new_defaults(meta["config"]), meta["source"],
                      meta["overrides"], acc,
                      int(meta.get("halo_doublings", 0)))  # 0: written before it was kept
