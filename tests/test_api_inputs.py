"""What the Python API says about inputs it cannot use: a state of another scene, of
another float type or size, arguments out of range, overrides and snapshot names in the
forms a notebook gives them. Each refusal is one line naming what is wrong, raised
before anything is compiled."""

import shutil

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import CONFIGS

import sphjax
from sphjax import cli, io, report
from sphjax.rollout import cast_params

TG = str(CONFIGS / "taylor_green.toml")


@pytest.fixture(scope="module")
def tg():
    return sphjax.load(TG, ["geometry.resolution=16"])


def _one_line(err) -> str:
    text = str(err.value)
    assert "\n" not in text
    return text


def test_a_state_of_another_scene_is_refused(tg):
    walled = sphjax.load(str(CONFIGS / "poiseuille.toml"), ["geometry.resolution=20"])
    with pytest.raises(ValueError, match="the state has wall slots, which this spec's "
                       "scene has no rates for") as err:
        sphjax.Runner(tg.spec, chunk_steps=10).run(tg.params, walled.initial_state(), 0.02)
    _one_line(err)
    box3 = sphjax.load(str(CONFIGS / "shear_les.toml"))
    nf = sphjax.neighbors.neighbor_fn(tg.spec.domain, tg.spec.neighbors)
    state = box3.initial_state()
    with pytest.raises(ValueError, match="positions are 3D and the spec's scene is 2D"):
        sphjax.simulate(tg.spec, nf, tg.params, state, None, 5)


def test_a_state_of_another_float_type_is_refused(tg):
    wide = sphjax.load(TG, ["geometry.resolution=16", 'run.dtype="float64"'])
    with pytest.raises(ValueError, match="the state holds float64 arrays and the spec is "
                       "float32") as err:
        sphjax.Runner(tg.spec, chunk_steps=5).run(tg.params, wide.initial_state(), 0.01)
    assert 'run.dtype = "float32"' in _one_line(err)


def test_parameters_given_as_float64_values_keep_a_float32_run_float32(tg):
    """With x64 on (a float64 scene loaded earlier in the process turns it on; the suite
    runs with it on), a NumPy float64 put into a float32 scene's Params made the scan's
    carry float64: a TypeError from lax.scan. Cast to the spec's type, the run equals
    the one given float32 values, bit for bit."""
    state = tg.initial_state()
    nu = np.float64(0.015)
    given = sphjax.Runner(tg.spec, chunk_steps=5).run(tg.params._replace(nu=nu), state, 0.01)
    same = sphjax.Runner(tg.spec, chunk_steps=5).run(
        tg.params._replace(nu=jnp.float32(nu)), state, 0.01)
    assert given.particles.position.dtype == jnp.float32
    assert int(given.step) == int(same.step) > 0
    np.testing.assert_array_equal(given.particles.position, same.particles.position)
    assert cast_params(tg.spec, tg.params._replace(nu=nu)).nu.dtype == jnp.float32


def test_a_runner_given_a_state_of_another_size_says_it_runs_one_scene(tg):
    """It broadcast the old list against the new positions (a TypeError), and a state of
    another resolution would have run with this spec's dx and h."""
    runner = sphjax.Runner(tg.spec, chunk_steps=5)
    runner.run(tg.params, tg.initial_state(), 0.01)
    other = sphjax.load(TG, ["geometry.resolution=20"])
    with pytest.raises(ValueError, match="this Runner ran a state of 256 particles and is "
                       "given one of 400: a Runner runs one scene") as err:
        runner.run(other.params, other.initial_state(), 0.01)
    _one_line(err)


@pytest.mark.parametrize("make, says", [
    (lambda s: sphjax.Runner(s.spec, chunk_steps=0), "Runner.chunk_steps must be an "
     "integer >= 1, got 0"),
    (lambda s: sphjax.Runner(s.spec, chunk_steps=2.5), "got 2.5"),
    (lambda s: sphjax.Runner(s.spec, chunk_steps=5, observe=lambda p, st, a: a),
     r"needs the running sums it updates: acc=diagnostics.Accumulators.zeros\(stations\)"),
    (lambda s: sphjax.Runner(s.spec, chunk_steps=5).run(s.params, s.initial_state(), None),
     "t_end must be a number of seconds"),
    (lambda s: sphjax.Runner(s.spec, chunk_steps=5).run(s.params, s.initial_state(),
                                                        float("nan")), "got nan"),
    (lambda s: sphjax.Runner(s.spec, chunk_steps=5).run(s.params, s.initial_state(), 1.0,
                                                        max_steps=0), "max_steps must be"),
    (lambda s: sphjax.simulate(s.spec, None, s.params, s.initial_state(), None, 0),
     "n_steps must be an integer >= 1, got 0"),
    (lambda s: sphjax.simulate(s.spec, None, s.params, s.initial_state(), None, -3),
     "got -3"),
])
def test_arguments_out_of_range_are_one_line_errors(tg, make, says):
    with pytest.raises(ValueError, match=says) as err:
        make(tg)
    _one_line(err)


def test_overrides_in_the_forms_python_gives_them():
    assert sphjax.load(TG, "geometry.resolution=16").particles.n == 256  # one string
    assert sphjax.load(TG, None).particles.n == 2500  # the file's resolution, 50
    assert sphjax.load(TG, (f"geometry.{k}={v}" for k, v in [("resolution", 16)])
                       ).particles.n == 256  # a generator: walked once
    assert sphjax.load(TG, {"geometry.resolution": np.int64(16),
                            "fluid.nu": np.float32(0.02)}).particles.n == 256
    with pytest.raises(sphjax.ConfigError, match="overrides: expected 'section.key=value' "
                       "strings"):
        sphjax.load(TG, [16])
    with pytest.raises(sphjax.ConfigError, match="key must look like section.key"):
        sphjax.load(TG, {"resolution": 16})
    raw = {"scene": {"name": "x", "geometry": "periodic_box", "dimension": 2,
                     "effects": ("viscosity", "periodic")},
           "fluid": {"rho0": np.float64(1.0), "nu": np.float32(0.01), "c0": 10,
                     "v_max": 1.0},
           "geometry": {"size": np.array([1.0, 1.0]), "resolution": np.int64(16)},
           "initial": {"velocity": "taylor_green"}, "time": {"end_time": 0.1}}
    scene = sphjax.scene.from_dict(raw)
    assert scene.particles.n == 256
    assert scene.config["geometry"]["size"] == [1.0, 1.0]
    assert type(scene.config["geometry"]["resolution"]) is int


@pytest.fixture(scope="module")
def tg_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("tg")
    assert cli.main(["run", TG, "--out", str(out), "--set", "geometry.resolution=16",
                     "--set", "time.end_time=0.05", "--set", "run.chunk_steps=10",
                     "--set", "output.every_steps=10", "--no-progress"]) == 0
    return out


def test_a_snapshot_by_its_place_or_its_index_entry(tg_run):
    index = io.snapshot_index(tg_run)
    assert [s["step"] for s in index] == [0, 10, 15]
    assert io.read_snapshot(tg_run, 0)["step"] == 0
    assert io.read_snapshot(tg_run, -1)["step"] == 15
    assert io.read_snapshot(tg_run, index[1])["step"] == 10
    assert io.read_snapshot(tg_run, index[1]["name"])["step"] == 10
    with pytest.raises(io.RunFileError, match="no snapshot 3 .it has 3: 0 to 2, or -1"):
        io.read_snapshot(tg_run, 3)
    with pytest.raises(io.RunFileError, match="no snapshot '15' .it has 3: 00000000, "):
        io.read_snapshot(tg_run, "15")


def test_a_report_of_one_snapshot_and_into_a_file(tg_run, tmp_path):
    out = report.write_report(tg_run, out=tmp_path / "one", snapshots=-1)
    assert sorted(p.name for p in out.glob("*.png")) == [
        "particles_pressure_00000015.png", "particles_speed_00000015.png"]
    afile = tmp_path / "afile"
    afile.write_text("mine")
    with pytest.raises(ValueError, match="is a file, not a directory"):
        report.write_report(tg_run, out=afile)
    assert afile.read_text() == "mine"
    with pytest.raises(ValueError, match="out of range"):
        report.write_report(tg_run, out=tmp_path / "nine", snapshots=9)
    assert not (tmp_path / "nine").exists()  # refused before the directory was made
    shutil.rmtree(out)
