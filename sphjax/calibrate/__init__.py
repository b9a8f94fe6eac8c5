"""Differentiable calibration of the LES constants (C_s, C_I, ...) against station profiles.

Pieces, each a small function, in one module per concern (every name is importable from
``sphjax.calibrate`` itself):

* ``data``: ``read_profiles`` / ``write_profiles``, the profile CSV of the bend
  diagnostics, columns ``station,direction,r_over_D,v_over_vB[,vrms_over_vB]``;
  ``direction`` is ``horizontal`` (inner -> outer wall) or ``vertical`` (bottom -> top),
  r/D in [-0.5, 0.5], velocities normalised by the bulk speed v_B.
* ``loss``: ``mean_profiles`` / ``profile_rmse``, the time-averaged streamwise velocity
  along both diameters of every station straight from the running sums
  (``diagnostics.Accumulators``, on device, differentiable) and the RMSE of v/v_B at the
  data points (linear interpolation in r/D); ``Problem`` / ``make_loss``, the loss as a
  function of the ``Params`` pytree, through ``sphjax.simulate`` with the station
  observer and checkpointed chunks. ``Problem`` is immutable (``dataclasses.replace``).
* ``loop``: ``calibrate``, optax (Adam by default) on log-parameters clipped to bounds, a
  tqdm bar, an atomic ``calibration.npz`` checkpoint (resume).
* ``outputs``: ``history.csv`` and ``history.png``.
* ``cli``: the body of ``sphjax calibrate``.

Stations: the bend scene brings its own (``Scene.stations``); a periodic box gets one
plane "mid" through the box centre normal to x (``box_stations``), used by the small
shear-wave scene of the tests (``configs/shear_les.toml``).
"""

from sphjax.calibrate.cli import main, parse_assignments
from sphjax.calibrate.data import (
    DIRECTIONS,
    REQUIRED_COLUMNS,
    RMS_COLUMN,
    DataError,
    ProfileData,
    data_from_profiles,
    read_profiles,
    write_profiles,
)
from sphjax.calibrate.loop import (
    CHECKPOINT,
    DEFAULT_BOUNDS,
    NonFiniteGradient,
    Result,
    calibrate,
    default_optimizer,
    from_theta,
    load_state,
    log_bounds,
    save_state,
    to_theta,
)
from sphjax.calibrate.loss import (
    Problem,
    at_data,
    box_stations,
    compiled_memory,
    make_loss,
    mean_profiles,
    profile_rmse,
    reference_velocity,
    rms_profiles,
    run_statistics,
    scene_stations,
    spin_up,
    synthetic_data,
    window_value_and_grad,
)
from sphjax.calibrate.outputs import HISTORY, PLOT, plot_history, write_history

__all__ = [
    "CHECKPOINT", "DEFAULT_BOUNDS", "DIRECTIONS", "HISTORY", "PLOT", "REQUIRED_COLUMNS",
    "RMS_COLUMN", "DataError", "NonFiniteGradient", "Problem", "ProfileData", "Result",
    "at_data", "box_stations", "calibrate", "compiled_memory", "data_from_profiles",
    "default_optimizer", "from_theta", "load_state", "log_bounds", "main", "make_loss",
    "mean_profiles", "parse_assignments", "plot_history", "profile_rmse", "read_profiles",
    "reference_velocity", "rms_profiles", "run_statistics", "save_state", "scene_stations",
    "spin_up", "synthetic_data", "to_theta", "window_value_and_grad", "write_history",
    "write_profiles",
]
