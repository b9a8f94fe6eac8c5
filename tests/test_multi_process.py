"""``sphjax run --distributed``: one run over several processes (``jax.distributed``), as
on several hosts, tested with two local CPU processes of two devices each (Gloo
collectives): the run is split over the 4 devices of both, only the first process
writes, and the outputs equal a one-device run's; a checkpoint written over two
processes resumes on one device and the other way round, to the same end state as an
uninterrupted run; a signal to one process stops both at the same chunk, saved so that
it resumes; a guard stops both with one report.

Float64, so that the comparison is of round-off: the 4-device sums add the same pairs in
another order (measured 3e-15 dx after 15 Taylor-Green steps); the bound, 1e-9 dx, is
far below what a wrong or missing share of the rows would give (a step moves particles
by ~5e-2 dx here, so a lost share of the forces would show at 1e-4 dx or more).
"""

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from sphjax.cli import RUN_OUTPUTS

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "taylor_green.toml"
SETTINGS = ["geometry.resolution=16", "time.end_time=0.05", "run.dtype=float64",
            "run.chunk_steps=10", "output.every_steps=10"]  # 256 particles, 15 steps
DX = 1.0 / 16
ENV = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONUNBUFFERED="1")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _command(args) -> list[str]:
    sets = [a for kv in SETTINGS for a in ("--set", kv)]
    return [sys.executable, "-m", "sphjax.cli", "run", *args, *sets, "--no-progress"]


def run_one(*args) -> str:
    out = subprocess.run(_command(args), capture_output=True, text=True, timeout=600,
                         check=False, env=dict(ENV, XLA_FLAGS=""))
    assert out.returncode == 0, out.stderr[-3000:]
    return out.stdout


def start_two(*args, cwd=(None, None)) -> list[subprocess.Popen]:
    """Two processes of two CPU devices each, joined through a local coordinator."""
    port = _free_port()
    env = dict(ENV, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    return [subprocess.Popen(_command([*args, "--distributed", "--coordinator",
                                       f"localhost:{port}", "--processes", "2",
                                       "--process-id", str(i)]),
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             env=env, cwd=cwd[i]) for i in range(2)]


def finish(procs, code: int = 0) -> list[tuple[str, str]]:
    """Each process's (stdout, stderr), once both ended, both with exit status ``code``."""
    logs = []
    for p in procs:
        try:
            logs.append(p.communicate(timeout=600))
        except subprocess.TimeoutExpired:
            for q in procs:
                q.kill()
            raise
    for p, (_, err) in zip(procs, logs, strict=True):
        assert p.returncode == code, err[-3000:]
    return logs


def run_two(*args, code: int = 0, cwd=(None, None)) -> list[tuple[str, str]]:
    return finish(start_two(*args, cwd=cwd), code)


def snapshots(run_dir: Path) -> dict:
    with h5py.File(run_dir / "run.h5", "r") as f:
        return {k: (f["snapshots"][k]["position"][:], f["snapshots"][k].attrs["time"])
                for k in f["snapshots"]}


def assert_same(got: dict, ref: dict, name: str) -> None:
    for step, (position, t) in got.items():
        # the time steps are minima over the particles of round-off-different values
        assert abs(t - ref[step][1]) <= 1e-12 * ref[step][1], (name, step)
        err = np.abs(position - ref[step][0]).max() / DX
        assert err < 1e-9, (name, step, err)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The uninterrupted one-device run: 15 steps, snapshots at 0, 10 and 15."""
    whole = tmp_path_factory.mktemp("whole")
    run_one(str(CONFIG), "--out", str(whole))
    ref = snapshots(whole)
    assert sorted(ref) == ["00000000", "00000010", "00000015"]
    # the particles moved: the comparisons are not of a frozen state
    assert np.abs(ref["00000015"][0] - ref["00000000"][0]).max() > 0.1 * DX
    return ref


def test_a_run_over_two_processes_equals_one_device_and_resumes_across_them(
        tmp_path, reference):
    # each process in a directory of its own, --out relative: the first writes in its
    # own, the second nothing
    homes = [tmp_path / "host0", tmp_path / "host1"]
    for home in homes:
        home.mkdir()
    logs = run_two(str(CONFIG), "--out", "split", "--max-steps", "10", cwd=homes)
    # the run was split over both processes' devices, and said so
    assert all("on 4 devices of 2 processes" in out for out, _ in logs), logs[0][0][-500:]
    assert "the first process wrote the output" in logs[1][0]
    assert not [n for n in RUN_OUTPUTS if (homes[1] / "split" / n).exists()]
    split = homes[0] / "split"
    run_one("--resume", str(split))  # the 2-process checkpoint, continued on 1 device
    one, split_resumed = tmp_path / "one", tmp_path / "split_resumed"
    run_one(str(CONFIG), "--out", str(one), "--max-steps", "10")
    run_two("--resume", str(one), "--out", str(split_resumed))  # and the other way

    got = snapshots(split)  # 0 and 10 over two processes, 15 on one device
    assert sorted(got) == sorted(reference)
    assert_same(got, reference, "two processes, then one device")
    got = snapshots(split_resumed)  # a resumed run in a new --out starts with its state
    assert sorted(got) == ["00000010", "00000015"]
    assert_same(got, reference, "one device, then two processes")


def test_a_signal_to_one_process_stops_both_at_one_chunk_and_resumes(tmp_path, reference):
    """SIGTERM to the second process during the first chunk's compile: both finish that
    chunk (step 10), save it and exit with status 130; the checkpoint, continued on one
    device, ends as the uninterrupted run."""
    procs = start_two(str(CONFIG), "--out", str(tmp_path))
    # the handler is set just after the run announces itself; the compile takes seconds
    line = procs[1].stdout.readline()
    while line and "(starting)" not in line:
        line = procs[1].stdout.readline()
    time.sleep(1.0)
    procs[1].send_signal(signal.SIGTERM)
    logs = finish(procs, code=130)
    assert "terminated (SIGTERM) at step 10" in logs[1][1]
    assert "stopped with the other processes (one of them was signalled) at step 10" \
        in logs[0][1]
    assert "--resume" in logs[0][1] and "--distributed" in logs[0][1]
    assert sorted(snapshots(tmp_path)) == ["00000000", "00000010"]
    run_one("--resume", str(tmp_path))
    got = snapshots(tmp_path)
    assert sorted(got) == sorted(reference)
    assert_same(got, reference, "stopped at 10, resumed on one device")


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


def test_a_check_failing_on_one_process_stops_both_before_anything_is_written(tmp_path):
    """The second process's --out holds an earlier run, the first's does not: both stop
    with exit status 1 (none waits for the other), and the first writes nothing."""
    homes = [tmp_path / "host0", tmp_path / "host1"]
    for home in homes:
        home.mkdir()
    (homes[1] / "out").mkdir()
    (homes[1] / "out" / "run.h5").write_bytes(b"an earlier run")
    logs = run_two(str(CONFIG), "--out", "out", cwd=homes, code=1)
    assert "already holds a run" in logs[1][1]
    assert "another process of this run could not start" in logs[0][1]
    assert not [n for n in RUN_OUTPUTS if (homes[0] / "out" / n).exists()]
    assert (homes[1] / "out" / "run.h5").read_bytes() == b"an earlier run"


def test_joining_without_a_cluster_or_flag_says_what_to_give(tmp_path):
    out = tmp_path / "out"
    alone = subprocess.run(_command([str(CONFIG), "--out", str(out), "--processes", "2"]),
                           capture_output=True, text=True, timeout=120, check=False)
    assert alone.returncode == 2
    assert "--coordinator, --processes and --process-id go with --distributed" in alone.stderr
    # no SLURM, no Open MPI, no coordinator: a one-line error naming the flags to give,
    # before --out is made
    env = {k: v for k, v in ENV.items()
           if not k.startswith(("SLURM_", "OMPI_", "PMI_", "JAX_COORDINATOR"))}
    lost = subprocess.run(_command([str(CONFIG), "--out", str(out), "--distributed"]),
                          capture_output=True, text=True, timeout=120, check=False, env=env)
    assert lost.returncode == 1, lost.stderr[-2000:]
    assert lost.stderr.startswith("sphjax: --distributed: cannot join the other processes")
    assert "--coordinator HOST:PORT --processes N --process-id I" in lost.stderr
    assert not out.exists()


GATHER = r"""
import re
import sys
import numpy as np
from sphjax import sharding
sharding.initialize(sys.argv[1], 2, int(sys.argv[2]))
import jax
from jax.sharding import NamedSharding, PartitionSpec
mesh = sharding.mesh_for("all")
whole = np.arange(1004 * 3, dtype=np.float32).reshape(1004, 3)  # 251 rows a device
split = jax.device_put(whole, NamedSharding(mesh, PartitionSpec(sharding.AXIS)))
sharding.GATHER_PIECE_BYTES = 100  # pieces of 8 rows of 12 B, the last of each device 3
got = sharding.to_host({"a": split, "n": 3})
assert not split.is_fully_addressable and got["n"] == 3
assert np.array_equal(got["a"], whole), "pieces"
pieces = sharding.pieces(split)
assert pieces[0] == (0, 8) and (248, 251) in pieces and (251, 259) in pieces, pieces
assert all(lo // 251 == (hi - 1) // 251 for lo, hi in pieces), "a piece across devices"
# what moves between the devices for a piece at each device's first and last rows: no
# collective larger than the piece, padded to a multiple of the 4 devices (one across a
# boundary moved about a device's rows)
rep = NamedSharding(mesh, PartitionSpec())
largest = 0
for lo, hi in [q for q in pieces if q[0] % 251 == 0 or q[1] % 251 == 0]:
    text = sharding.rows_on_every_device.lower(split, lo, hi, rep).compile().as_text()
    for shape in re.findall(r"= f32\[([0-9,]+)\][^=]*(?:all-gather|collective-permute|"
                            r"all-reduce|all-to-all)\(", text):
        size = int(np.prod([int(d) for d in shape.split(",")]))
        assert size <= 3 * 4 * -(-(hi - lo) // 4), (lo, hi, shape)  # padded to 4 devices
        largest = max(largest, size)
assert largest > 0  # the pattern found the collectives
print("gathered", len(split.sharding.device_set))
"""


def test_to_host_gathers_a_split_array_in_pieces():
    """``sharding.to_host`` of an array split over two processes' four devices, gathered
    in pieces of 8 rows (``GATHER_PIECE_BYTES``), none across two devices' rows: the same
    array on each process, and no collective of a piece larger than the piece."""
    port = _free_port()
    env = dict(ENV, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    procs = [subprocess.Popen([sys.executable, "-c", GATHER, f"localhost:{port}", str(i)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              env=env) for i in range(2)]
    for out, _ in finish(procs):
        assert "gathered 4" in out


@pytest.mark.parametrize("blocked", ["run.h5", "checkpoint.npz.tmp"])
def test_a_write_failing_on_the_first_process_stops_both(tmp_path, blocked):
    """The first process cannot write a file (a dangling link of that name in its --out,
    which the --out check passes): run.h5, before the run begins, or the first
    checkpoint's temporary file at step 10, after the split state and list were gathered.
    Both processes stop with exit status 1, the second told that another failed, and
    neither waits for the other."""
    homes = [tmp_path / "host0", tmp_path / "host1"]
    for home in homes:
        (home / "out").mkdir(parents=True)
    (homes[0] / "out" / blocked).symlink_to(tmp_path / "nowhere" / "file")
    t0 = time.perf_counter()
    logs = run_two(str(CONFIG), "--out", "out", cwd=homes, code=1)
    assert "cannot write the run" in logs[0][1]
    assert "another process of this run failed to write it" in logs[1][1]
    assert time.perf_counter() - t0 < 120  # JAX's shutdown barrier would hold them 300 s
    if blocked == "checkpoint.npz.tmp":  # the snapshot before it was written
        assert "00000010" in snapshots(homes[0] / "out")
