"""The accuracy-cost study (sphjax.accuracy_cost) and the throughput benchmark at smoke
size (well-formed output), the convergence order of plane Poiseuille start-up on
resolution, and the cost model's fit. No timing thresholds: benchmarks are not tests."""

import csv
import math

import pytest
from helpers import load_script

from sphjax import accuracy_cost as ac


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    """Three Poiseuille resolutions (float64, h = 3 dx), nothing else: the smallest sweep
    that exercises every output and gives a convergence order (as ``python
    experiments/accuracy_cost.py --quick --resolutions 8 10 12 --dtypes float64
    --format-resolutions --effects --tg-resolutions``)."""
    out = tmp_path_factory.mktemp("accuracy_cost")
    runs = ac.plan(resolutions=[8, 10, 12], dtypes=["float64"], h_over_dx=[3.0])
    rows, fits = ac.run_study(runs, repeats=1)
    ac.write_outputs(rows, fits, out, "tests/test_accuracy_cost.py")
    return out, rows, fits


def test_study_writes_well_formed_outputs(study):
    out, rows, _ = study
    with (out / "accuracy_cost.csv").open() as f:
        table = list(csv.DictReader(f))
    assert list(table[0]) == ac.COLUMNS
    assert len(table) == 3
    for r in table:
        assert r["status"] == "ok"
        for key in ("error", "error_rms", "compile_s", "run_s", "wall_per_sim_s",
                    "us_per_particle_step", "mean_neighbours", "xla_bytes_per_particle"):
            assert math.isfinite(float(r[key])) and float(r[key]) > 0, (key, r[key])
        assert int(r["steps"]) > 0 and int(r["n_particles"]) > 0
        assert abs(float(r["sim_time"]) - 1.0) < 1e-9  # tau = 0.1 at nu = 0.1, d = 1
    assert (out / "accuracy_cost_pareto.png").stat().st_size > 1000
    md = (out / "accuracy_cost.md").read_text()
    assert "Convergence order" in md and md.count("| poiseuille |") == 3


def test_poiseuille_convergence_order_above_one(study):
    # d/8, d/10, d/12 at tau = 0.1 (float64, h = 3 dx, no-slip walls); measured 1.7
    *_, fits = study
    (fit,) = fits
    assert fit["resolutions"] == [8, 10, 12]
    assert fit["order_max"] > 1.0, fit
    assert fit["order_rms"] > 1.0, fit


def test_convergence_order_of_a_power_law():
    dx = [0.1, 0.05, 0.025]
    assert ac.convergence_order(dx, [3 * d**2 for d in dx]) == pytest.approx(2.0)
    assert math.isnan(ac.convergence_order(dx, [float("nan")] * 3))


def test_benchmark_runs_at_smoke_size(tmp_path):
    bench = load_script("benchmarks/bench_throughput.py")
    result = bench.main(["--resolutions", "4", "--steps", "1", "--repeats", "1",
                         "--no-layouts", "--no-profile", "--inprocess",
                         "--json", str(tmp_path / "bench.json")])
    (row,) = result["sizes"]
    for key in ("particle_steps_per_s", "pairs_per_s", "mean_neighbours", "compile_s",
                "xla_bytes_per_particle", "step_s"):
        assert math.isfinite(row[key]) and row[key] > 0, (key, row[key])
    assert row["h_over_dx"] == 3.0 and row["n"] > row["n_active"] > 0
    # pair interactions = particle-steps x half the mean neighbours (each pair once)
    assert row["pairs_per_s"] == pytest.approx(
        0.5 * row["mean_neighbours"] * row["particle_steps_per_s"], rel=1e-6)
    assert (tmp_path / "bench.json").stat().st_size > 100


def test_cost_model_fit_recovers_a_known_model():
    bench = load_script("benchmarks/bench_throughput.py")
    truth = (2e-6, 5e-8)  # s per particle-step, s per neighbour per particle-step
    rows = [dict(n=n, mean_neighbours=k, step_s=bench.predict(truth, n, k))
            for n in (1e4, 5e4) for k in (50, 100)]
    fit = bench.fit_cost_model(rows)
    assert fit == pytest.approx(truth, rel=1e-9)
    for r in rows:  # reproduces its fit data
        assert bench.predict(fit, r["n"], r["mean_neighbours"]) == pytest.approx(r["step_s"])
