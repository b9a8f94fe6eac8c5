"""HDF5 output, with an XDMF index for ParaView. One file ``DIR/run.h5`` per run (the
format is documented in the README) and next to it ``DIR/run.xdmf``.

Layout of ``run.h5``::

    /                      attrs: config (resolved TOML as JSON), source (scene file text),
                                  versions (JSON: sphjax, jax, jax-md, numpy, h5py),
                                  dx (m), h (m), dim, units (JSON {attr: unit})
        polyvertex (N,) int32  0 .. N-1: the vertex list run.xdmf's Polyvertex
                               topology points at (ParaView draws no point without it)
    /snapshots/NNNNNNNN/   (NNNNNNNN = the step, zero-padded)
                           attrs: time (s), step, mass_in, mass_out (kg, fluid mass
                                  through the inlet / outlet plane since the start),
                                  units (JSON {attr: unit}: time s, step 1, mass_in kg,
                                  mass_out kg)
        position (N, d) m, velocity (N, d) m/s, density (N,) kg/m^3,
        pressure (N,) Pa, kind (N,) int32 (sphjax.Kind values), mass (N,) kg,
        velocity3 (N, 3) m/s (2D runs only: velocity with a zero z component, for
        ParaView; see ``write_xdmf``)
    /failure               attrs: report (only when a guard stopped the run)
    /diagnostics/          (pipe_bend only) attrs: stations (JSON StationSpec), info (JSON:
                                  v_B, rho0, wall time, ...); datasets: the running sums
                                  count, velocity (S, 3, M, M), streamwise_sq (S, M, M),
                                  coverage (S, M, M), wall_pressure (S, 5) of
                                  sphjax.diagnostics.Accumulators, rewritten with every
                                  snapshot

Every dataset carries a ``units`` attribute: "m", "m/s", "kg/m^3", "Pa", "kg", or "1"
(dimensionless: kind, polyvertex, the sample count and the Shepard coverage); the
diagnostics sums carry the unit of one sample ("m/s", "m^2/s^2", "Pa"), summed over
``count`` samples.

Each snapshot group is written completely and the file is flushed before the run goes
on, so a killed run leaves every finished snapshot readable. ``run.xdmf`` (XDMF 3) is
rewritten from the file's contents after every snapshot (and when a run is resumed), by
way of a temporary file and ``os.replace``, so it always lists exactly the snapshots in
``run.h5``: a temporal collection of Polyvertex grids, one per snapshot, whose data items
name ``run.h5`` by a relative path (the directory can be moved). Open it in ParaView
with the "XDMF Reader" (Xdmf3ReaderS or Xdmf3ReaderT).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import stat
import tempfile
import warnings
import xml.etree.ElementTree as ET
from importlib import metadata
from pathlib import Path

import h5py
import numpy as np

from sphjax import eos, sharding
from sphjax.state import SimState

#: ``units`` attribute of each snapshot dataset
UNITS = {"position": "m", "velocity": "m/s", "velocity3": "m/s", "density": "kg/m^3",
         "pressure": "Pa", "kind": "1", "mass": "kg"}
#: units of the snapshot group's attributes (stored as JSON in its ``units`` attribute)
SNAPSHOT_ATTR_UNITS = {"time": "s", "step": "1", "mass_in": "kg", "mass_out": "kg"}
#: units of the root attributes (stored as JSON in the root ``units`` attribute)
ROOT_ATTR_UNITS = {"dx": "m", "h": "m", "dim": "1"}
#: units of the ``/diagnostics`` running sums (per sample; summed over ``count`` samples)
DIAGNOSTICS_UNITS = {"count": "1", "velocity": "m/s", "streamwise_sq": "m^2/s^2",
                     "coverage": "1", "wall_pressure": "Pa"}
#: snapshot datasets that are derived for viewers and not returned by ``read_run``
DERIVED = ("velocity3",)
XDMF_NAME = "run.xdmf"


def versions() -> dict:
    out = {}
    for pkg in ("sphjax", "jax", "jaxlib", "jax-md", "numpy", "h5py"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "unknown"
    return out


def _put(group, name: str, value, units: str):
    group[name] = np.asarray(value)
    group[name].attrs["units"] = units


def _ensure_polyvertex(f, n: int):
    if "polyvertex" in f and f["polyvertex"].shape == (n,):
        return
    if "polyvertex" in f:
        del f["polyvertex"]
    _put(f, "polyvertex", np.arange(n, dtype=np.int32), "1")


#: what ``RunWriter`` renames a ``run.h5`` it cannot continue to (``.1``, ``.2``, ... after)
UNREADABLE = "run.h5.unreadable"


class RunFileBusy(OSError):
    """``run.h5`` reads whole but cannot be opened to write (another program holds it)."""


def _readable(path: Path) -> bool:
    """Whether ``path`` opens read-only, without a lock, as a run file."""
    try:
        with h5py.File(path, "r", locking=False) as f:
            return "snapshots" in f
    except (OSError, KeyError, ValueError):
        return False


class RunWriter:
    """Append snapshots of one run to ``out_dir/run.h5`` and keep ``out_dir/run.xdmf``
    in step with it. In a run over several processes (``sphjax.sharding.initialize``)
    every process makes one and calls it alike, taking part in gathering the state; the
    first writes the file, the others nothing."""

    def __init__(self, out_dir: str | Path, scene, resume_step: int | None = None):
        """A new ``run.h5``; with ``resume_step`` an existing, readable one is continued
        (snapshots after that step, written before a crash, are dropped: the resumed run
        writes them again, and ``run.xdmf`` is rewritten for the snapshots kept)."""
        self.path = Path(out_dir) / "run.h5"
        self.scene = scene
        self.lead = sharding.is_lead()
        if not self.lead:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if resume_step is not None and self._continue(resume_step):
            write_xdmf(self.path)
            return
        with h5py.File(self.path, "w") as f:
            f.attrs["config"] = json.dumps(scene.config)
            f.attrs["source"] = scene.source
            f.attrs["versions"] = json.dumps(versions())
            f.attrs["dx"] = scene.spec.dx
            f.attrs["h"] = scene.spec.h
            f.attrs["dim"] = scene.spec.dim
            f.attrs["units"] = json.dumps(ROOT_ATTR_UNITS)
            _ensure_polyvertex(f, int(scene.particles.position.shape[0]))
            f.create_group("snapshots")
        write_xdmf(self.path)

    def _continue(self, resume_step: int) -> bool:
        if not self.path.exists():  # resumed into another --out: a new file there
            return False
        try:
            with h5py.File(self.path, "r+") as f:
                snaps = f["snapshots"]
                for name in list(snaps):
                    if int(snaps[name].attrs["step"]) > resume_step:
                        del snaps[name]
                if "failure" in f:
                    del f["failure"]
                _ensure_polyvertex(f, int(self.scene.particles.position.shape[0]))
                f.flush()
        except (OSError, KeyError) as exc:  # keep what is there, start a fresh file
            if _readable(self.path):  # whole, but another program holds it open
                raise RunFileBusy(f"{self.path}: cannot open it to continue ({exc}); is it "
                                  "open in another program (ParaView, a notebook, sphjax "
                                  "plot)? Close it and resume again") from None
            kept = self.path.with_name(UNREADABLE)
            for k in range(1, 1000):  # never over one kept before
                if not kept.exists():
                    break
                kept = self.path.with_name(f"{UNREADABLE}.{k}")
            self.path.replace(kept)
            warnings.warn(f"{self.path}: cannot continue it ({exc}); kept as {kept.name}, "
                          f"and a new run.h5 holds the snapshots from step {resume_step} "
                          "on", stacklevel=3)
            return False
        return True

    def write(self, state: SimState, params) -> str:
        state = sharding.to_host(state)
        p = state.particles
        name = f"{int(state.step):08d}"
        if not self.lead:
            return name
        with h5py.File(self.path, "a") as f:
            snaps = f["snapshots"]
            if name in snaps:
                del snaps[name]
            g = snaps.create_group(name)
            g.attrs["time"] = float(state.time)
            g.attrs["step"] = int(state.step)
            g.attrs["mass_in"] = float(state.mass_in)
            g.attrs["mass_out"] = float(state.mass_out)
            g.attrs["units"] = json.dumps(SNAPSHOT_ATTR_UNITS)
            position = np.asarray(p.position)
            velocity = np.asarray(p.velocity)
            _put(g, "position", position, UNITS["position"])
            _put(g, "velocity", velocity, UNITS["velocity"])
            if velocity.shape[1] == 2:
                _put(g, "velocity3", np.pad(velocity, ((0, 0), (0, 1))), UNITS["velocity3"])
            _put(g, "density", p.density, UNITS["density"])
            _put(g, "pressure", eos.pressure(p.density, params), UNITS["pressure"])
            _put(g, "kind", p.kind, UNITS["kind"])
            _put(g, "mass", p.mass, UNITS["mass"])
            _ensure_polyvertex(f, position.shape[0])  # files from before run.xdmf
            f.flush()
        write_xdmf(self.path)
        return name

    def write_diagnostics(self, stations, acc, info: dict | None = None):
        """Replace ``/diagnostics`` with the running sums (see ``sphjax.diagnostics``)."""
        acc = sharding.to_host(acc)
        if not self.lead:
            return
        with h5py.File(self.path, "a") as f:
            if "diagnostics" in f:
                del f["diagnostics"]
            g = f.create_group("diagnostics")
            g.attrs["stations"] = json.dumps(dataclasses.asdict(stations))
            g.attrs["info"] = json.dumps(info or {})
            for name, value in acc._asdict().items():
                _put(g, name, value, DIAGNOSTICS_UNITS.get(name, "1"))
            f.flush()

    def write_failure(self, report: str):
        if not self.lead:
            return
        with h5py.File(self.path, "a") as f:
            g = f.require_group("failure")
            g.attrs["report"] = report


def _number_type(dtype: np.dtype) -> dict:
    """XDMF NumberType and Precision (bytes) of a numpy dtype."""
    dtype = np.dtype(dtype)
    kind = {"f": "Float", "i": "Int", "u": "UInt"}.get(dtype.kind)
    if kind is None:
        raise TypeError(f"no XDMF number type for {dtype}")
    if dtype.itemsize == 1:
        kind = {"Int": "Char", "UInt": "UChar"}[kind]
    return {"NumberType": kind, "Precision": str(dtype.itemsize)}


def _data_item(parent, h5_name: str, dataset) -> ET.Element:
    item = ET.SubElement(parent, "DataItem", Format="HDF",
                         Dimensions=" ".join(str(n) for n in dataset.shape),
                         **_number_type(dataset.dtype))
    item.text = f"{h5_name}:{dataset.name}"
    return item


def _snapshot_grid(parent, h5_name: str, f, g) -> None:
    n, dim = g["position"].shape
    grid = ET.SubElement(parent, "Grid", Name=f"step {int(g.attrs['step'])}",
                         GridType="Uniform")
    # repr: the shortest text that reads back as the same double
    ET.SubElement(grid, "Time", Value=repr(float(g.attrs["time"])))
    topo = ET.SubElement(grid, "Topology", TopologyType="Polyvertex",
                         NumberOfElements=str(n), NodesPerElement="1")
    # ParaView's XDMF3 reader builds cells only from an explicit vertex list: with
    # NumberOfElements alone it loads the points but no cells, and draws nothing
    _data_item(topo, h5_name, f["polyvertex"])
    geo = ET.SubElement(grid, "Geometry", GeometryType="XY" if dim == 2 else "XYZ")
    _data_item(geo, h5_name, g["position"])
    # ParaView's XDMF3 reader (vtkXdmf3DataSet) makes an attribute the active vector
    # field only when it has 3 components per node; a 2-component "Vector" comes in as a
    # plain 2-component array that Glyph and Stream Tracer cannot orient by. XY geometry
    # is padded to z = 0 by the reader itself, so for 2D runs the velocity is written
    # padded too (velocity3) and declared as a Vector of N x 3.
    vel = g["velocity3"] if dim == 2 and "velocity3" in g else g["velocity"]
    if vel.shape[1] == 3:
        att = ET.SubElement(grid, "Attribute", Name="velocity", AttributeType="Vector",
                            Center="Node")
    else:  # a 2D snapshot from before velocity3 was written: an array, not a Vector
        att = ET.SubElement(grid, "Attribute", Name="velocity", AttributeType="Matrix",
                            Center="Node")
    _data_item(att, h5_name, vel)
    for name in ("density", "pressure", "kind", "mass"):
        if name in g:
            att = ET.SubElement(grid, "Attribute", Name=name, AttributeType="Scalar",
                                Center="Node")
            _data_item(att, h5_name, g[name])


def write_xdmf(path: str | Path) -> Path:
    """(Re)write ``run.xdmf`` next to ``run.h5`` (``path``: the file or its directory)
    from the snapshots the file holds now; returns the XDMF path. Written to a temporary
    file in the same directory and moved into place, so a reader never sees half a file.
    """
    path = Path(path)
    if path.is_dir():
        path = path / "run.h5"
    xdmf = path.with_name(XDMF_NAME)
    root = ET.Element("Xdmf", Version="3.0")
    domain = ET.SubElement(root, "Domain")
    series = ET.SubElement(domain, "Grid", Name="snapshots", GridType="Collection",
                           CollectionType="Temporal")
    with h5py.File(path, "r") as f:
        snaps = f["snapshots"]
        for name in sorted(snaps, key=lambda k: int(snaps[k].attrs["step"])):
            _snapshot_grid(series, path.name, f, snaps[name])
    ET.indent(root)
    text = '<?xml version="1.0" encoding="utf-8"?>\n' + ET.tostring(root, "unicode") + "\n"
    fd, tmp = tempfile.mkstemp(dir=xdmf.parent, prefix=f".{XDMF_NAME}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as out:
            out.write(text)
        os.chmod(tmp, stat.S_IMODE(path.stat().st_mode))  # as run.h5, not mkstemp's 0600
        os.replace(tmp, xdmf)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return xdmf


def _h5_path(path: str | Path) -> Path:
    path = Path(path)
    return path / "run.h5" if path.is_dir() else path


class RunFileError(ValueError):
    """A run file that is missing, is not HDF5, is cut short, or lacks what ``sphjax run``
    writes. The message is one line naming the file."""


#: what a snapshot group needs to be read (``mass`` is optional: files written before it
#: was have none)
SNAPSHOT_DATASETS = ("position", "velocity", "density", "pressure", "kind")
SNAPSHOT_ATTRS = ("time", "step")
ROOT_ATTRS = ("config", "dx", "h", "dim")


def _why_not_open(err: OSError) -> str:
    """h5py's reason for not opening a file, in words a user can act on."""
    text = str(err)
    if "file signature not found" in text:
        return "not an HDF5 file"
    if "truncated file" in text:
        return ("cut short (a copy not finished, or a disk that filled while it was "
                "written?)")
    if "unable to lock file" in text:
        return ("held open by another program (a run still writing it? Wait for it, or "
                "close the program)")
    inner = text[text.find("(") + 1:text.rfind(")")] if "(" in text else text
    return inner or type(err).__name__


@contextlib.contextmanager
def _open_run(path: str | Path):
    """``path`` (a run directory or its ``run.h5``) open read-only, with its root checked:
    every failure to read it is a ``RunFileError`` naming the file and what is wrong."""
    given = Path(path)
    path = _h5_path(given)
    if not path.exists():
        where = (f"{given}: no run.h5 in this directory" if given.is_dir() else
                 f"{path}: no such file")
        raise RunFileError(f"{where} (give a directory `sphjax run --out` wrote, or its "
                           "run.h5)")
    if path.is_dir():
        raise RunFileError(f"{path}: a directory, not a run file")
    try:
        f = h5py.File(path, "r")
    except OSError as err:
        raise RunFileError(f"{path}: unreadable: {_why_not_open(err)}") from None
    with f:
        missing = [a for a in ROOT_ATTRS if a not in f.attrs]
        missing = ([f"root attribute{'s' * (len(missing) > 1)} "
                    + ", ".join(map(repr, missing))] if missing else [])
        if "snapshots" not in f:
            missing.append("group 'snapshots'")
        if missing:
            raise RunFileError(f"{path}: not a run file sphjax wrote (no "
                               f"{' and no '.join(missing)})")
        try:
            yield f
        except (KeyError, json.JSONDecodeError) as err:
            raise RunFileError(f"{path}: cannot read it (no {err}): a damaged file, or "
                               "one another sphjax version wrote") from None


def _check_snapshot(g) -> None:
    missing = ([f"dataset {k!r}" for k in SNAPSHOT_DATASETS if k not in g]
               + [f"attribute {k!r}" for k in SNAPSHOT_ATTRS if k not in g.attrs])
    if missing:
        raise RunFileError(f"{g.file.filename}: snapshot {g.name} is incomplete (no "
                           f"{', '.join(missing)})")


def _snapshot(g) -> dict:
    _check_snapshot(g)
    snap = {k: g[k][()] for k in g if k not in DERIVED}
    snap.update(time=float(g.attrs["time"]), step=int(g.attrs["step"]),
                mass_in=float(g.attrs.get("mass_in", 0.0)),
                mass_out=float(g.attrs.get("mass_out", 0.0)))
    return snap


def snapshot_index(path: str | Path) -> list[dict]:
    """[dict(name, time, step)] of a run's snapshots in step order, without their data."""
    with _open_run(path) as f:
        snaps = f["snapshots"]
        for k in snaps:
            _check_snapshot(snaps[k])
        return [dict(name=k, time=float(snaps[k].attrs["time"]),
                     step=int(snaps[k].attrs["step"])) for k in sorted(snaps)]


def read_snapshot(path: str | Path, name: str | int | dict) -> dict:
    """One snapshot, as in ``read_run``: ``name`` as in ``snapshot_index`` (its entry,
    or the entry's ``name``), or its place in step order (0 the first, -1 the last)."""
    with _open_run(path) as f:
        names = sorted(f["snapshots"])
        if isinstance(name, dict):
            name = name.get("name")
        if isinstance(name, (int, np.integer)) and not isinstance(name, bool):
            if not -len(names) <= name < len(names):
                raise RunFileError(f"{f.filename}: no snapshot {name} (it has "
                                   f"{len(names)}: 0 to {len(names) - 1}, or -1 the last)")
            name = names[name]
        if name not in names:
            shown = ", ".join(names[:3]) + (", ..." if len(names) > 3 else "")
            raise RunFileError(f"{f.filename}: no snapshot {name!r} (it has {len(names)}: "
                               f"{shown}, or give its place, 0 to {len(names) - 1})")
        return _snapshot(f["snapshots"][name])


def read_attrs(path: str | Path) -> dict:
    """The root attributes of a run file: {'config', 'dx', 'h', 'dim'} (no snapshots)."""
    with _open_run(path) as f:
        return {"config": json.loads(f.attrs["config"]), "dx": float(f.attrs["dx"]),
                "h": float(f.attrs["h"]), "dim": int(f.attrs["dim"])}


def read_diagnostics(path: str | Path) -> dict | None:
    """The ``/diagnostics`` group as in ``read_run`` (None without one), no snapshots."""
    with _open_run(path) as f:
        return _read_diagnostics(f)


def read_run(path: str | Path) -> dict:
    """Load a run file: {'config', 'versions', 'snapshots': [dict(time, step, position,
    velocity, density, pressure, kind, mass, ...)], 'failure', 'diagnostics'} (``mass``
    is absent in files written before it was; units in the module docstring). A file that
    cannot be read is a ``RunFileError`` (a ``ValueError``) naming it and what is wrong."""
    with _open_run(path) as f:
        snaps = [_snapshot(f["snapshots"][name]) for name in sorted(f["snapshots"])]
        return {
            "config": json.loads(f.attrs["config"]),
            "versions": json.loads(f.attrs.get("versions", "{}")),
            "snapshots": snaps,
            "failure": f["failure"].attrs["report"] if "failure" in f else None,
            "diagnostics": _read_diagnostics(f),
        }


def _read_diagnostics(f):
    if "diagnostics" not in f:
        return None
    from sphjax.diagnostics import Accumulators, StationSpec

    g = f["diagnostics"]
    st = json.loads(g.attrs["stations"])
    for k in ("names", "points", "tangents", "outers", "arc"):
        st[k] = tuple(tuple(v) if isinstance(v, list) else v for v in st.get(k, ()))
    acc = Accumulators(**{k: g[k][()] for k in Accumulators._fields})
    return {"stations": StationSpec(**st), "acc": acc, "info": json.loads(g.attrs["info"])}
