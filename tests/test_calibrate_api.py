"""The Python calibration API refuses what it cannot do, in one line naming the argument,
before anything is compiled or written: ``Problem.value_and_grad``'s shapes,
``calibrate``'s names, start values, data, ``out`` and an earlier calibration there.

Scene: ``configs/shear_les.toml`` (float32), a 4-step horizon; two compilations in all
(the value-and-grad of both LES constants, made by ``synthetic_data``, and that of
``les_cs`` alone).
"""

import dataclasses
import re

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import CONFIGS

import sphjax
from sphjax import calibrate as cal

NAMES = ("les_cs", "les_ci")


@pytest.fixture(scope="module")
def bare():
    scene = sphjax.load(str(CONFIGS / "shear_les.toml"))
    return cal.Problem(scene, cal.scene_stations(scene), None, n_steps=4)


@pytest.fixture(scope="module")
def problem(bare):
    truth = bare.scene.params._replace(les_cs=jnp.float32(0.12), les_ci=jnp.float32(0.00066))
    return dataclasses.replace(bare, data=cal.synthetic_data(bare, truth))


def test_value_and_grad_refuses_a_theta_or_target_of_another_shape(problem, bare):
    """A theta of one value for two names was taken (JAX clamps the index: both fields
    got it); a short target failed in broadcasting; a problem without data failed on
    ``None.v`` at the first call."""
    vg = problem.value_and_grad(NAMES)
    base = problem.scene.params
    target = jnp.asarray(problem.data.v)
    k = len(problem.data)
    with pytest.raises(ValueError, match=re.escape(
            "theta has shape (1,), expected (2,) for names ('les_cs', 'les_ci')")):
        vg(jnp.log(jnp.asarray([0.2])), base, target)
    with pytest.raises(ValueError, match=re.escape(
            f"target has shape (3,), expected ({k},) for the {k} points of problem.data")):
        vg(cal.to_theta(base, NAMES), base, target[:3])
    (value, _), grad = vg(cal.to_theta(base._replace(les_cs=jnp.float32(0.2)), NAMES), base,
                          target)
    assert np.isfinite(float(value)) and np.all(np.isfinite(np.asarray(grad)))
    with pytest.raises(ValueError, match=r"^problem.data is None: give measured data"):
        bare.value_and_grad(NAMES)


@pytest.mark.parametrize("kwargs, message", [
    (dict(names=("foo",)), r"names: \['foo'\] are not Params fields \(one of rho0, c0, "),
    (dict(start={"foo": 0.2}), r"start: \['foo'\] are not Params fields \(one of rho0, "),
    (dict(names=("les_cs",), start={"les_cs": 0.2, "les_cz": 0.001}),
     r"start: \['les_cz'\] are not Params fields"),
    (dict(start={"les_cs": 0.0}), r"start les_cs=0: a fitted value must be > 0 \(the fit "
                                  r"is on its logarithm, within \(0.01, 0.5\)\)"),
    (dict(start={"les_cs": -0.1}), r"start les_cs=-0.1: a fitted value must be > 0"),
    (dict(start={"les_cs": 0.9}), r"start les_cs=0.9: outside the bounds \(0.01, 0.5\) of "
                                  r"the fit; bounds=\{'les_cs': \(low, high\)\} widens them"),
    (dict(problem="bare"), r"problem.data is None: give measured data \(calibrate."
                           r"read_profiles\) or a twin experiment's \(dataclasses.replace"),
], ids=["names-not-fields", "start-not-fields", "start-extra-key", "start-zero",
        "start-negative", "start-out-of-bounds", "no-data"])
def test_calibrate_refuses_bad_arguments_before_writing(problem, bare, tmp_path, kwargs,
                                                        message):
    """They were a misleading "no bounds for ['foo']", a raw AttributeError (twice), a
    start silently moved to the lower bound, a guard firing in the horizon, a start
    silently clipped to 0.5 and ``'NoneType' object has no attribute 'v'``."""
    kwargs = dict(kwargs)
    prob = bare if kwargs.pop("problem", None) == "bare" else problem
    out = tmp_path / "cal"
    with pytest.raises(ValueError, match=message) as err:
        cal.calibrate(prob, **{"names": NAMES, **kwargs}, iterations=1, out=out,
                      progress=False)
    assert "\n" not in str(err.value)
    assert list(tmp_path.iterdir()) == []  # out not even made


def test_names_as_one_string_is_one_name(problem):
    """``names="les_cs"`` was iterated: "no bounds for ['l', 'e', 's', ...]"."""
    res = cal.calibrate(problem, "les_cs", start={"les_cs": 0.2}, iterations=1,
                        progress=False)
    assert res.theta.shape == (1,) and "grad_les_cs" in res.history[0]


def test_a_scene_value_outside_the_bounds_is_refused_not_clipped(problem, tmp_path):
    """A fitted field the start does not set starts from the scene's value; outside the
    bounds it was clipped to them and the fit started from there without a word."""
    nu = float(problem.scene.params.nu)  # 1.005e-6, below these bounds
    with pytest.raises(ValueError, match=r"^names: the scene's nu = .* is outside the "
                       r"bounds \(1e-05, 0.0001\) of the fit"):
        cal.calibrate(problem, ("nu",), bounds={"nu": (1e-5, 1e-4)}, iterations=1,
                      out=tmp_path / "c", progress=False)
    assert not (tmp_path / "c").exists()
    assert nu < 1e-5


def test_calibrate_refuses_an_out_that_is_a_file(problem, tmp_path):
    """It was pathlib's FileExistsError."""
    path = tmp_path / "a_file"
    path.write_text("keep")
    with pytest.raises(ValueError, match=rf"^out: {re.escape(str(path))} is a file, not a "
                       r"directory$"):
        cal.calibrate(problem, NAMES, out=path, iterations=1, progress=False)
    assert path.read_text() == "keep"


def test_a_calibration_in_out_is_not_overwritten_unless_told(problem, tmp_path):
    """``resume=False`` on an ``out`` holding a calibration replaced its checkpoint,
    history.csv and history.png without a word; now it is refused, leaving them as they
    were, and ``overwrite=True`` starts over (the default ``resume=True`` with it too)."""
    out = tmp_path / "cal"
    args = dict(start={"les_cs": 0.2}, out=out, progress=False)
    cal.calibrate(problem, ("les_cs",), iterations=2, **args)
    files = {p.name: p.read_bytes() for p in out.iterdir()}
    assert {cal.CHECKPOINT, cal.HISTORY, cal.PLOT} <= set(files)
    with pytest.raises(ValueError, match=rf"^{re.escape(str(out / cal.CHECKPOINT))} holds a "
                       r"calibration of 2 iterations; resume=True continues it, "
                       rf"overwrite=True starts over in {re.escape(str(out))}, or give "
                       r"another out$"):
        cal.calibrate(problem, ("les_cs",), iterations=1, resume=False, **args)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == files
    res = cal.calibrate(problem, ("les_cs",), iterations=1, overwrite=True, **args)
    assert [r["iteration"] for r in res.history] == [0]
    assert len((out / cal.HISTORY).read_text().strip().splitlines()) == 1 + 1
    assert (out / cal.CHECKPOINT).read_bytes() != files[cal.CHECKPOINT]


def test_cli_refuses_a_start_outside_the_bounds(tmp_path, capsys):
    """The command shares calibrate's checks: a start beyond the bounds was clipped."""
    from sphjax import cli
    data = tmp_path / "p.csv"
    data.write_text("station,direction,r_over_D,v_over_vB\nmid,horizontal,0.1,1\n")
    code = cli.main(["calibrate", str(CONFIGS / "shear_les.toml"), "--data", str(data),
                     "--out", str(tmp_path / "cal"), "--start", "les_cs=0.9", "--steps",
                     "2", "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and len(err) == 1, err
    assert "--start les_cs=0.9: outside the bounds (0.01, 0.5) of the fit; from Python, " \
           "calibrate(..., bounds={'les_cs': (low, high)}) widens them" in err[0], err
    assert not (tmp_path / "cal").exists()
