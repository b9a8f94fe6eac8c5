"""Run outputs for viewers: run.xdmf (XDMF 3 for ParaView) in step with run.h5, units on
every dataset, particle masses, and ``sphjax plot`` on a run that is not a bend."""

import json
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET

import h5py
import numpy as np
import pytest
from helpers import CONFIGS, load

from sphjax import cli, io

TG_SETS = ["--set", "geometry.resolution=16", "--set", "run.chunk_steps=10",
           "--set", "output.every_steps=10", "--no-progress"]
SHEAR_SETS = ["--set", "time.end_time=0.06", "--set", "run.chunk_steps=2",
              "--set", "output.every_steps=2", "--no-progress"]
NUMBER_TYPES = {("Float", 4): np.float32, ("Float", 8): np.float64, ("Int", 4): np.int32,
                ("Int", 8): np.int64, ("UInt", 4): np.uint32, ("Char", 1): np.int8}


def _run(config: str, out, *sets) -> None:
    assert cli.main(["run", str(CONFIGS / config), "--out", str(out), *sets]) == 0


@pytest.fixture(scope="module")
def tg_run(tmp_path_factory):
    """A short 2D Taylor-Green run: snapshots at steps 0, 10 and 15 (t = 0.05 s)."""
    out = tmp_path_factory.mktemp("tg")
    _run("taylor_green.toml", out, "--set", "time.end_time=0.05", *TG_SETS)
    return out


def check_xdmf(run_dir) -> list[ET.Element]:
    """Parse run_dir/run.xdmf, check it against run_dir/run.h5 and return its grids: one
    Uniform grid per h5 snapshot in step order, Time = the snapshot's time, every DataItem
    a relative reference into run.h5 with the dataset's shape and number type."""
    root = ET.parse(run_dir / "run.xdmf").getroot()
    assert root.tag == "Xdmf" and root.get("Version") == "3.0"
    (series,) = root.findall("./Domain/Grid")
    assert series.get("GridType") == "Collection"
    assert series.get("CollectionType") == "Temporal"
    grids = series.findall("Grid")
    with h5py.File(run_dir / "run.h5", "r") as f:
        snaps = f["snapshots"]
        names = sorted(snaps, key=lambda k: int(snaps[k].attrs["step"]))
        assert len(grids) == len(names)
        times = [float(g.find("Time").get("Value")) for g in grids]
        assert times == [float(snaps[k].attrs["time"]) for k in names]
        assert all(a < b for a, b in zip(times, times[1:], strict=False))
        dim = int(f.attrs["dim"])
        for grid, name in zip(grids, names, strict=True):
            assert grid.get("GridType") == "Uniform"
            n = snaps[name]["position"].shape[0]
            topo = grid.find("Topology")
            assert topo.get("TopologyType") == "Polyvertex"
            assert int(topo.get("NumberOfElements")) == n
            geo = grid.find("Geometry")
            assert geo.get("GeometryType") == ("XY" if dim == 2 else "XYZ")
            assert geo.find("DataItem").text.strip() == f"run.h5:/snapshots/{name}/position"
            attrs = {a.get("Name"): a for a in grid.findall("Attribute")}
            assert set(attrs) == {"velocity", "density", "pressure", "kind", "mass"}
            assert attrs["velocity"].get("AttributeType") == "Vector"
            for key in ("density", "pressure", "kind", "mass"):
                assert attrs[key].get("AttributeType") == "Scalar"
            assert all(a.get("Center") == "Node" for a in attrs.values())
            for item in grid.iter("DataItem"):
                file_name, path = item.text.strip().split(":", 1)
                assert file_name == "run.h5"  # relative: the directory can move
                assert item.get("Format") == "HDF"
                ds = f[path]
                dims = tuple(int(d) for d in item.get("Dimensions").split())
                assert ds.shape == dims, path
                want = NUMBER_TYPES[(item.get("NumberType"), int(item.get("Precision")))]
                assert ds.dtype == np.dtype(want), path
            vel = f[attrs["velocity"].find("DataItem").text.split(":", 1)[1]]
            assert vel.shape == (n, 3)  # ParaView's active vectors need 3 components
            np.testing.assert_array_equal(vel[:, :dim], snaps[name]["velocity"][()])
            if dim == 2:
                assert np.all(vel[:, 2] == 0)
            conn = f[topo.find("DataItem").text.split(":", 1)[1]][()]
            np.testing.assert_array_equal(conn, np.arange(n))
    return grids


def test_xdmf_describes_every_snapshot_of_a_2d_run(tg_run, tmp_path):
    grids = check_xdmf(tg_run)
    assert [g.get("Name") for g in grids] == ["step 0", "step 10", "step 15"]
    assert float(grids[-1].find("Time").get("Value")) == pytest.approx(0.05, abs=1e-6)
    # a moved directory still opens: every reference is relative to the XDMF file
    moved = shutil.copytree(tg_run, tmp_path / "moved")
    check_xdmf(moved)
    assert not list(tg_run.glob(".run.xdmf.*"))  # no temporary file left behind


def test_units_on_every_dataset_and_on_the_attributes(tg_run):
    seen = []

    def visit(name, obj):
        if isinstance(obj, h5py.Dataset):
            seen.append(name)
            assert "units" in obj.attrs, name
            key = name.rsplit("/", 1)[-1]
            want = io.UNITS.get(key, "1")
            assert obj.attrs["units"] == want, name

    with h5py.File(tg_run / "run.h5", "r") as f:
        f.visititems(visit)
        assert json.loads(f.attrs["units"]) == {"dx": "m", "h": "m", "dim": "1"}
        for g in f["snapshots"].values():
            units = json.loads(g.attrs["units"])
            assert units == {"time": "s", "step": "1", "mass_in": "kg", "mass_out": "kg"}
            assert set(units) <= set(g.attrs)
    assert {n.rsplit("/", 1)[-1] for n in seen} >= {
        "position", "velocity", "velocity3", "density", "pressure", "kind", "mass"}
    assert [io.UNITS[k] for k in ("position", "velocity", "density", "pressure", "kind",
                                  "mass")] == ["m", "m/s", "kg/m^3", "Pa", "1", "kg"]


def test_mass_in_every_snapshot_is_the_scenes(tg_run):
    sc = load("taylor_green", "geometry.resolution=16", "time.end_time=0.05")
    mass = np.asarray(sc.particles.mass)
    snaps = io.read_run(tg_run)["snapshots"]
    for snap in snaps:
        assert snap["mass"].shape == (256,)
        np.testing.assert_array_equal(snap["mass"], mass)
        assert "velocity3" not in snap  # derived for viewers, not part of the state
    # rho0 = 1 kg/m^3 over the unit square
    assert float(mass.sum()) == pytest.approx(1.0, rel=1e-6)


def test_xdmf_of_a_3d_run(tmp_path):
    _run("shear_les.toml", tmp_path, *SHEAR_SETS)
    grids = check_xdmf(tmp_path)
    assert len(grids) == 3  # steps 0, 2, 4
    item = grids[-1].find("./Attribute[@Name='velocity']/DataItem")
    assert item.text.strip() == "run.h5:/snapshots/00000004/velocity"  # no padded copy
    with h5py.File(tmp_path / "run.h5", "r") as f:
        assert "velocity3" not in f["snapshots/00000004"]
    assert cli.main(["plot", str(tmp_path), "--snapshots", "-1"]) == 0
    for quantity in ("speed", "pressure"):
        assert (tmp_path / "report" / f"particles_{quantity}_00000004.png").stat().st_size \
            > 10_000


def test_plot_draws_particles_of_a_run_without_diagnostics(tg_run, tmp_path, capsys):
    out = tmp_path / "report"
    assert cli.main(["plot", str(tg_run), "--out", str(out)]) == 0
    pngs = sorted(p.name for p in out.glob("*.png"))
    assert pngs == [f"particles_{q}_{s}.png" for q in ("pressure", "speed")
                    for s in ("00000000", "00000010", "00000015")]
    assert all((out / p).stat().st_size > 10_000 for p in pngs)
    assert "| 2 | 15 |" in (out / "summary.md").read_text()
    every = tmp_path / "every"
    assert cli.main(["plot", str(tg_run), "--out", str(every), "--snapshots", "0,-1"]) == 0
    assert len(list(every.glob("particles_speed_*.png"))) == 2
    assert cli.main(["plot", str(tg_run), "--out", str(every), "--snapshots", "7"]) == 1
    assert "out of range" in capsys.readouterr().err
    data = tmp_path / "data.csv"
    data.write_text("station,direction,r_over_D,v_over_vB\nS2,horizontal,0.0,1.1\n")
    assert cli.main(["plot", str(tg_run), "--out", str(every), "--data", str(data)]) == 1
    assert "needs a bend run" in capsys.readouterr().err


def _not_hdf5(path):
    path.write_text("station,direction\n")


def _cut_short(path):
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def _no_root_attributes(path):
    with h5py.File(path, "a") as f:
        for a in list(f.attrs):
            del f.attrs[a]


def _snapshot_without_positions(path):
    with h5py.File(path, "a") as f:
        del f["snapshots/00000010/position"]


@pytest.mark.parametrize("damage, says", [
    (None, "no run.h5 in this directory"),
    (_not_hdf5, "unreadable: not an HDF5 file"),
    (_cut_short, "unreadable: cut short"),
    (_no_root_attributes, "not a run file sphjax wrote (no root attributes 'config', 'dx'"),
    (_snapshot_without_positions,
     "snapshot /snapshots/00000010 is incomplete (no dataset 'position')"),
])
def test_plot_of_a_damaged_run_file_is_one_line_naming_it(tg_run, tmp_path, capsys, damage,
                                                          says):
    run = tmp_path / "run"
    run.mkdir()
    if damage is not None:
        shutil.copy(tg_run / "run.h5", run / "run.h5")
        damage(run / "run.h5")
    assert cli.main(["plot", str(run)]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"sphjax plot: {run}") and says in err, err
    assert len(err.splitlines()) == 1
    assert not (run / "report").exists()  # nothing written for a file that cannot be read
    if damage is not None:
        with pytest.raises(io.RunFileError, match="run.h5"):
            io.read_run(run)


def test_plot_of_a_run_file_another_program_holds_open_says_so(tg_run, tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    shutil.copy(tg_run / "run.h5", run / "run.h5")
    holder = subprocess.Popen(  # h5py locks a file opened to write
        [sys.executable, "-c", "import h5py, sys; f = h5py.File(sys.argv[1], 'a'); "
         "print('open', flush=True); sys.stdin.read()", str(run / "run.h5")],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "open"
        assert cli.main(["plot", str(run)]) == 1
    finally:
        holder.communicate("", timeout=60)
    err = capsys.readouterr().err.strip()
    assert err == (f"sphjax plot: {run / 'run.h5'}: unreadable: held open by another "
                   "program (a run still writing it? Wait for it, or close the program)")
    assert cli.main(["plot", str(run)]) == 0  # and once it is closed, it reads


def test_select_snapshots():
    from sphjax.report import select_snapshots

    assert select_snapshots(5) == [0, 2, 4]
    assert select_snapshots(2) == [0, 1]
    assert select_snapshots(1) == [0]
    assert select_snapshots(4, "all") == [0, 1, 2, 3]
    assert select_snapshots(4, "3, 0,-1") == [0, 3]
    with pytest.raises(ValueError, match="comma-separated"):
        select_snapshots(4, "first")


def test_resume_rewrites_the_xdmf_for_the_snapshots_kept(tmp_path):
    # the writer itself: snapshots after the resume step are dropped from both files
    sc = load("taylor_green", "geometry.resolution=16")
    state = sc.initial_state()
    writer = io.RunWriter(tmp_path / "w", sc)
    for step in (0, 10, 20):
        writer.write(state._replace(step=step, time=state.time + 0.01 * step), sc.params)
    assert len(check_xdmf(tmp_path / "w")) == 3
    io.RunWriter(tmp_path / "w", sc, resume_step=10)
    grids = check_xdmf(tmp_path / "w")
    assert [g.get("Name") for g in grids] == ["step 0", "step 10"]
    # and through the command line: a resumed run with a later end time
    out = tmp_path / "cli"
    _run("taylor_green.toml", out, "--set", "time.end_time=0.05", *TG_SETS)
    assert cli.main(["run", "--resume", str(out), "--set", "time.end_time=0.08",
                     "--no-progress"]) == 0
    grids = check_xdmf(out)
    steps = [s["step"] for s in io.read_run(out)["snapshots"]]
    assert [g.get("Name") for g in grids] == [f"step {s}" for s in steps]
    assert steps[:3] == [0, 10, 15] and len(steps) > 3
    assert float(grids[-1].find("Time").get("Value")) == pytest.approx(0.08, abs=1e-6)
