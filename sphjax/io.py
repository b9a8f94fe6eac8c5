"""HDF5 output. One file ``DIR/run.h5`` per run; the format is documented in the README.

Layout::

    /                      attrs: config (resolved TOML as JSON), source (scene file text),
                                  versions (JSON: sphjax, jax, jax-md, numpy, h5py),
                                  dx, h, dim
    /snapshots/NNNNNN/     attrs: time (s), step, mass_in, mass_out (kg, fluid mass
                                  through the inlet / outlet plane since the start)
        position (N, d) m, velocity (N, d) m/s, density (N,) kg/m^3,
        pressure (N,) Pa, kind (N,) int32 (sphjax.Kind values)
    /failure               attrs: report (only when a guard stopped the run)
    /diagnostics/          (pipe_bend only) attrs: stations (JSON StationSpec), info (JSON:
                                  v_B, rho0, wall time, ...); datasets: the running sums
                                  count, velocity (S, 3, M, M), streamwise_sq (S, M, M),
                                  coverage (S, M, M), wall_pressure (S, 5) of
                                  sphjax.diagnostics.Accumulators, rewritten with every
                                  snapshot

Each snapshot group is written completely and the file is flushed before the run goes
on, so a killed run leaves every finished snapshot readable.
"""

from __future__ import annotations

import dataclasses
import json
from importlib import metadata
from pathlib import Path

import h5py
import numpy as np

from sphjax import eos
from sphjax.state import SimState


def versions() -> dict:
    out = {}
    for pkg in ("sphjax", "jax", "jaxlib", "jax-md", "numpy", "h5py"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "unknown"
    return out


class RunWriter:
    """Append snapshots of one run to ``out_dir/run.h5``."""

    def __init__(self, out_dir: str | Path, scene, resume_step: int | None = None):
        """A new ``run.h5``; with ``resume_step`` an existing, readable one is continued
        (snapshots after that step, written before a crash, are dropped: the resumed run
        writes them again)."""
        self.path = Path(out_dir) / "run.h5"
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.scene = scene
        if resume_step is not None and self._continue(resume_step):
            return
        with h5py.File(self.path, "w") as f:
            f.attrs["config"] = json.dumps(scene.config)
            f.attrs["source"] = scene.source
            f.attrs["versions"] = json.dumps(versions())
            f.attrs["dx"] = scene.spec.dx
            f.attrs["h"] = scene.spec.h
            f.attrs["dim"] = scene.spec.dim
            f.create_group("snapshots")

    def _continue(self, resume_step: int) -> bool:
        try:
            with h5py.File(self.path, "a") as f:
                snaps = f["snapshots"]
                for name in list(snaps):
                    if int(snaps[name].attrs["step"]) > resume_step:
                        del snaps[name]
                if "failure" in f:
                    del f["failure"]
                f.flush()
        except (OSError, KeyError):
            if self.path.exists():  # keep what is there, start a fresh file
                self.path.replace(self.path.with_name("run.h5.unreadable"))
            return False
        return True

    def write(self, state: SimState, params) -> str:
        p = state.particles
        name = f"{int(state.step):08d}"
        with h5py.File(self.path, "a") as f:
            snaps = f["snapshots"]
            if name in snaps:
                del snaps[name]
            g = snaps.create_group(name)
            g.attrs["time"] = float(state.time)
            g.attrs["step"] = int(state.step)
            g.attrs["mass_in"] = float(state.mass_in)
            g.attrs["mass_out"] = float(state.mass_out)
            g["position"] = np.asarray(p.position)
            g["velocity"] = np.asarray(p.velocity)
            g["density"] = np.asarray(p.density)
            g["pressure"] = np.asarray(eos.pressure(p.density, params))
            g["kind"] = np.asarray(p.kind)
            f.flush()
        return name

    def write_diagnostics(self, stations, acc, info: dict | None = None):
        """Replace ``/diagnostics`` with the running sums (see ``sphjax.diagnostics``)."""
        with h5py.File(self.path, "a") as f:
            if "diagnostics" in f:
                del f["diagnostics"]
            g = f.create_group("diagnostics")
            g.attrs["stations"] = json.dumps(dataclasses.asdict(stations))
            g.attrs["info"] = json.dumps(info or {})
            for name, value in acc._asdict().items():
                g[name] = np.asarray(value)
            f.flush()

    def write_failure(self, report: str):
        with h5py.File(self.path, "a") as f:
            g = f.require_group("failure")
            g.attrs["report"] = report


def read_run(path: str | Path) -> dict:
    """Load a run file: {'config', 'versions', 'snapshots': [dict(time, step, ...)]}."""
    path = Path(path)
    if path.is_dir():
        path = path / "run.h5"
    with h5py.File(path, "r") as f:
        snaps = []
        for name in sorted(f["snapshots"]):
            g = f["snapshots"][name]
            snap = {k: g[k][()] for k in g}
            snap.update(time=float(g.attrs["time"]), step=int(g.attrs["step"]),
                        mass_in=float(g.attrs.get("mass_in", 0.0)),
                        mass_out=float(g.attrs.get("mass_out", 0.0)))
            snaps.append(snap)
        return {
            "config": json.loads(f.attrs["config"]),
            "versions": json.loads(f.attrs["versions"]),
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
