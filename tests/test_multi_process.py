"""``sphjax run --distributed``: one run over several processes (``jax.distributed``), as
on several hosts, tested with two local CPU processes of two devices each (Gloo
collectives): the run is split over the 4 devices of both, the first process writes
every output, and those outputs equal a one-device run's; a checkpoint written over two
processes resumes on one device and the other way round, to the same end state as an
uninterrupted run.

Float64, so that the comparison is of round-off: the 4-device sums add the same pairs in
another order (measured 3e-15 dx after 15 Taylor-Green steps); the bound, 1e-9 dx, is
far below what a wrong or missing share of the rows would give (O(dx) after a step's
motion of ~1e-2 dx would be at least 1e-4 dx).
"""

import os
import socket
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "taylor_green.toml"
SETTINGS = ["geometry.resolution=16", "time.end_time=0.05", "run.dtype=float64",
            "run.chunk_steps=10", "output.every_steps=10"]  # 256 particles, 15 steps
DX = 1.0 / 16


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _command(args) -> list[str]:
    sets = [a for kv in SETTINGS for a in ("--set", kv)]
    return [sys.executable, "-m", "sphjax.cli", "run", *args, *sets, "--no-progress"]


def run_one(*args) -> str:
    out = subprocess.run(_command(args), capture_output=True, text=True, timeout=600,
                         check=False, env=dict(os.environ, XLA_FLAGS=""))
    assert out.returncode == 0, out.stderr[-3000:]
    return out.stdout


def run_two(*args, code: int = 0) -> list[tuple[str, str]]:
    """Two processes of two CPU devices each, joined through a local coordinator; each
    one's (stdout, stderr), after checking that both exited with ``code``."""
    port = _free_port()
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    procs = [subprocess.Popen(_command([*args, "--distributed", "--coordinator",
                                        f"localhost:{port}", "--processes", "2",
                                        "--process-id", str(i)]),
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              env=env) for i in range(2)]
    logs = []
    for p in procs:
        stdout, stderr = p.communicate(timeout=600)
        assert p.returncode == code, stderr[-3000:]
        logs.append((stdout, stderr))
    return logs


def snapshots(run_dir: Path) -> dict:
    with h5py.File(run_dir / "run.h5", "r") as f:
        return {k: (f["snapshots"][k]["position"][:], f["snapshots"][k].attrs["time"])
                for k in f["snapshots"]}


def test_a_run_over_two_processes_equals_one_device_and_resumes_across_them(tmp_path):
    whole, split, split_resumed, one = (tmp_path / n for n in ("whole", "split", "sr", "one"))
    run_one(str(CONFIG), "--out", str(whole))  # uninterrupted, one device: 15 steps
    logs = run_two(str(CONFIG), "--out", str(split), "--max-steps", "10")
    # the run was split over both processes' devices, and said so
    assert all("on 4 devices of 2 processes" in out for out, _ in logs), logs[0][0][-500:]
    run_one("--resume", str(split))  # the 2-process checkpoint, continued on 1 device
    run_one(str(CONFIG), "--out", str(one), "--max-steps", "10")
    run_two("--resume", str(one), "--out", str(split_resumed))  # and the other way

    ref = snapshots(whole)
    assert sorted(ref) == ["00000000", "00000010", "00000015"]
    runs = {"two processes, then one device": snapshots(split),  # 0, 10 on two; 15 on one
            "one device, then two processes": snapshots(split_resumed)}
    # a resumed run in a new --out starts it with the checkpointed state
    assert sorted(runs["one device, then two processes"]) == ["00000010", "00000015"]
    assert sorted(runs["two processes, then one device"]) == sorted(ref)
    for name, got in runs.items():
        for step, (position, time) in got.items():
            assert time == ref[step][1], (name, step)
            err = np.abs(position - ref[step][0]).max() / DX
            assert err < 1e-9, (name, step, err)
    # the particles moved: the comparison is not of a frozen state
    assert np.abs(ref["00000015"][0] - ref["00000000"][0]).max() > 1e-3 * DX


def test_joining_without_a_cluster_or_flag_says_what_to_give(tmp_path):
    out = tmp_path / "out"
    alone = subprocess.run(_command([str(CONFIG), "--out", str(out), "--processes", "2"]),
                           capture_output=True, text=True, timeout=120, check=False)
    assert alone.returncode == 2
    assert "--coordinator, --processes and --process-id go with --distributed" in alone.stderr
    # no SLURM, no Open MPI, no coordinator: a one-line error naming the flags to give,
    # before --out is made
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("SLURM_", "OMPI_", "PMI_", "JAX_COORDINATOR"))}
    lost = subprocess.run(_command([str(CONFIG), "--out", str(out), "--distributed"]),
                          capture_output=True, text=True, timeout=120, check=False, env=env)
    assert lost.returncode == 1, lost.stderr[-2000:]
    assert lost.stderr.startswith("sphjax: --distributed: cannot join the other processes")
    assert "--coordinator HOST:PORT --processes N --process-id I" in lost.stderr
    assert not out.exists()


def test_a_guard_on_two_processes_stops_both_with_one_report(tmp_path):
    """``time.dt_floor = 1`` fires the DT_FLOOR guard at the first step: every process
    stops with exit status 2 and the same report, and the first one writes the last good
    state and the report (``io.read_run``)."""
    from sphjax import io

    logs = run_two(str(CONFIG), "--out", str(tmp_path), "--set", "time.dt_floor=1.0",
                   code=2)
    reports = [err[err.index("simulation stopped"):].splitlines()[0] for _, err in logs]
    assert reports[0] == reports[1] and "DT_FLOOR" in reports[0]
    run = io.read_run(tmp_path)
    assert "DT_FLOOR" in run["failure"]
    assert np.all(np.isfinite(run["snapshots"][-1]["position"]))
