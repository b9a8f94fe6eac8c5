"""`sphjax run` end to end: documented HDF5 output, failure report, invalid input."""

import numpy as np
from helpers import CONFIGS

from sphjax import cli, io


def test_run_writes_documented_output(tmp_path):
    code = cli.main(["run", str(CONFIGS / "taylor_green.toml"), "--out", str(tmp_path),
                     "--set", "geometry.resolution=16", "--set", "time.end_time=0.1",
                     "--set", "run.chunk_steps=10", "--set", "output.every_steps=10",
                     "--no-progress"])
    assert code == 0
    run = io.read_run(tmp_path)
    assert run["config"]["geometry"]["resolution"] == 16
    assert "jax" in run["versions"] and run["failure"] is None
    snaps = run["snapshots"]
    assert len(snaps) >= 3 and snaps[0]["time"] == 0.0
    assert abs(snaps[-1]["time"] - 0.1) < 1e-6
    for key, shape in [("position", (256, 2)), ("velocity", (256, 2)), ("density", (256,)),
                       ("pressure", (256,)), ("kind", (256,))]:
        assert snaps[-1][key].shape == shape
    assert np.all(np.isfinite(snaps[-1]["velocity"]))


def test_failed_run_saves_last_good_state_and_exits_nonzero(tmp_path):
    code = cli.main(["run", str(CONFIGS / "taylor_green.toml"), "--out", str(tmp_path),
                     "--set", "geometry.resolution=16", "--set", "time.dt_floor=1.0",
                     "--no-progress"])
    assert code == 2
    run = io.read_run(tmp_path)
    assert "DT_FLOOR" in run["failure"]
    assert np.all(np.isfinite(run["snapshots"][-1]["position"]))


def test_invalid_scene_exits_with_message(tmp_path, capsys):
    code = cli.main(["run", str(CONFIGS / "taylor_green.toml"), "--out", str(tmp_path),
                     "--set", "fluid.nu=-1.0"])
    assert code == 1
    assert "fluid.nu: must be >= 0" in capsys.readouterr().err


def test_open_channel_runs_from_the_cli_and_records_fluxes(tmp_path):
    code = cli.main(["run", str(CONFIGS / "channel_open.toml"), "--out", str(tmp_path),
                     "--set", "geometry.length=1.0", "--set", "geometry.resolution=8",
                     "--set", "time.end_time=0.3", "--set", "output.every_steps=100",
                     "--no-progress"])
    assert code == 0
    snaps = io.read_run(tmp_path)["snapshots"]
    last = snaps[-1]
    assert set(np.unique(last["kind"])) == {0, 1, 2, 3, 4}
    # plug inflow U = 1 through a gap d = 1 of rho0 = 1 fluid: 0.3 kg per metre in 0.3 s,
    # counted as whole columns of 8 particles (1/8 kg each)
    assert abs(last["mass_in"] - 0.3) <= 1.0 / 8 + 1e-6
