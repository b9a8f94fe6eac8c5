"""Profile data files of the calibration: the CSV of the bend diagnostics.

``read_profiles`` / ``write_profiles``: columns
``station,direction,r_over_D,v_over_vB[,vrms_over_vB]``; ``direction`` is ``horizontal``
(inner -> outer wall) or ``vertical`` (bottom -> top), r/D in [-0.5, 0.5], velocities
normalised by the bulk speed v_B. ``data_from_profiles``: the same points from model
profiles (synthetic data, no file round trip). numpy only.
"""

from __future__ import annotations

import csv
import dataclasses
import math
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from sphjax.diagnostics import StationSpec, Statistics

DIRECTIONS = ("horizontal", "vertical")
REQUIRED_COLUMNS = ("station", "direction", "r_over_D", "v_over_vB")
RMS_COLUMN = "vrms_over_vB"


class DataError(ValueError):
    """A profile data file is malformed; the message names the file and the line."""


@dataclasses.dataclass(frozen=True)
class ProfileData:
    """Measured profile points (numpy). station: (K,) index into ``names``; direction:
    (K,) 0 horizontal, 1 vertical; r: (K,) r/D; v: (K,) v/v_B; vrms: (K,) v_rms/v_B or
    None; names: the station names of the scene the indices refer to."""

    station: np.ndarray
    direction: np.ndarray
    r: np.ndarray
    v: np.ndarray
    vrms: np.ndarray | None
    names: tuple[str, ...]
    source: str = ""

    def __len__(self) -> int:
        return len(self.r)




def _number(text: str, where: str, column: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise DataError(f"{where}: column {column}: {text!r} is not a number") from None
    if not math.isfinite(value):
        raise DataError(f"{where}: column {column}: {text!r} is not finite (NaN or inf)")
    return value


def read_profiles(path: str | Path, station_names: Sequence[str]) -> ProfileData:
    """Read a profile CSV; every row must name a station of ``station_names``.

    Parameters
    ----------
    path : str or Path
        A CSV with the header ``station,direction,r_over_D,v_over_vB`` and optionally
        ``vrms_over_vB``; lines starting with ``#`` are comments. ``direction`` is
        ``horizontal`` (inner -> outer wall) or ``vertical`` (bottom -> top), r/D in
        [-0.5, 0.5], velocities divided by the bulk velocity v_B.
    station_names : sequence of str
        The scene's station names (``scene_stations(scene).names``).

    Returns
    -------
    ProfileData
        The points, with station indices into ``station_names``.

    Raises
    ------
    DataError
        A missing column, an unknown station, a bad direction, a value that is not a
        finite number or r/D outside the pipe; the message names the file and line.

    Examples
    --------
    >>> import sphjax
    >>> from sphjax import calibrate as cal
    >>> scene = sphjax.load("configs/pipe_bend_coarse.toml", ["geometry.resolution=4"])
    >>> data = cal.read_profiles("data/sample_profiles_pipe_bend_coarse.csv",
    ...                          cal.scene_stations(scene).names)
    """
    path = Path(path)
    names = tuple(station_names)
    try:
        text = path.read_text()
    except OSError as exc:
        raise DataError(f"{path}: cannot read ({exc.strerror})") from None
    rows = csv.reader(line for line in text.splitlines() if not line.lstrip().startswith("#"))
    header = next(rows, None)
    if header is None:
        raise DataError(f"{path}: empty file (expected the header "
                        f"{','.join(REQUIRED_COLUMNS)}[,{RMS_COLUMN}])")
    header = [h.strip() for h in header]
    missing = [c for c in REQUIRED_COLUMNS if c not in header]
    if missing:
        raise DataError(f"{path}: line 1: missing column(s) {', '.join(missing)}; the header "
                        f"must hold {','.join(REQUIRED_COLUMNS)}[,{RMS_COLUMN}], got "
                        f"{','.join(header)}")
    col = {c: header.index(c) for c in header}
    has_rms = RMS_COLUMN in col
    lines = [i + 1 for i, line in enumerate(text.splitlines())
             if not line.lstrip().startswith("#")][1:]
    st, dr, r, v, rms = [], [], [], [], []
    for line_no, row in zip(lines, rows, strict=False):
        if not row or all(not c.strip() for c in row):
            continue
        where = f"{path}: line {line_no}"
        if len(row) != len(header):
            raise DataError(f"{where}: {len(row)} fields, the header has {len(header)}")
        name = row[col["station"]].strip()
        if name not in names:
            raise DataError(f"{where}: unknown station {name!r}; the scene has "
                            f"{', '.join(names)}")
        direction = row[col["direction"]].strip()
        if direction not in DIRECTIONS:
            raise DataError(f"{where}: direction {direction!r} must be 'horizontal' or "
                            "'vertical'")
        x = _number(row[col["r_over_D"]], where, "r_over_D")
        if abs(x) > 0.5 + 1e-9:
            raise DataError(f"{where}: r_over_D = {x:g} lies outside the pipe [-0.5, 0.5]")
        st.append(names.index(name))
        dr.append(DIRECTIONS.index(direction))
        r.append(x)
        v.append(_number(row[col["v_over_vB"]], where, "v_over_vB"))
        if has_rms:
            rms.append(_number(row[col[RMS_COLUMN]], where, RMS_COLUMN))
    if not r:
        raise DataError(f"{path}: no data rows after the header")
    return ProfileData(np.asarray(st, np.int32), np.asarray(dr, np.int32), np.asarray(r),
                       np.asarray(v), np.asarray(rms) if has_rms else None, names, str(path))


def write_profiles(path: str | Path, stats: Statistics, stations: Sequence[str] | None = None,
                   directions: Sequence[str] = DIRECTIONS) -> Path:
    """Write the mean (and rms) profiles of ``stats`` in the format ``read_profiles``
    reads; nodes outside the fluid (NaN) are left out.

    Parameters
    ----------
    path : str or Path
        The CSV to write.
    stats : Statistics
        Station statistics (``diagnostics.statistics``, or ``report.load`` of a run).
    stations : sequence of str, optional
        Stations to write (default: all of them).
    directions : sequence of str
        Diameters to write (default both, ``horizontal`` and ``vertical``).

    Returns
    -------
    Path
        ``path``.
    """
    path = Path(path)
    stations = stats.names if stations is None else stations
    with path.open("w", newline="") as f:
        out = csv.writer(f)
        out.writerow([*REQUIRED_COLUMNS, RMS_COLUMN])
        for name in stations:
            for direction in directions:
                r, v, rms = stats.profile(name, direction)
                for x, a, b in zip(r, v, rms, strict=True):
                    if np.isfinite(a) and np.isfinite(b):
                        out.writerow([name, direction, f"{x:.6f}", f"{a:.10g}", f"{b:.10g}"])
    return path


def data_from_profiles(st: StationSpec, profiles, stations: Sequence[str] | None = None,
                       directions: Sequence[str] = DIRECTIONS) -> ProfileData:
    """ProfileData at the station nodes from model profiles ``(S, 2, M)`` (synthetic data
    for twin experiments, no file round trip)."""
    prof = np.asarray(profiles)
    stations = st.names if stations is None else stations
    s, d, r, v = [], [], [], []
    for name in stations:
        for direction in directions:
            k, j = st.index(name), DIRECTIONS.index(direction)
            for x, a in zip(st.nodes, prof[k, j], strict=True):
                s.append(k)
                d.append(j)
                r.append(x)
                v.append(a)
    return ProfileData(np.asarray(s, np.int32), np.asarray(d, np.int32), np.asarray(r),
                       np.asarray(v), None, tuple(st.names), "synthetic")
