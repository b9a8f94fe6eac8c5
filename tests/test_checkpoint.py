"""Checkpoint / restart: a resumed run continues bit for bit; a killed run loses nothing."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import CONFIGS

from sphjax import checkpoint, cli, io, scene

ROOT = Path(__file__).resolve().parents[1]

# Taylor-Green on 16^2 with the paper's Verlet + Euler-every-40 scheme, adaptive dt,
# shifting and viscosity: the state carries v^{n-1}, rho^{n-1}, the step counter and dt,
# and the vortex moves particles far beyond the skin, so the neighbour list is rebuilt
# many times. Checkpoint at step 100 (chunks of 50): 100 is not a multiple of the Euler
# period 40, so the counter must come from the state.
SCENE = str(CONFIGS / "taylor_green.toml")
SETS = ["--set", "geometry.resolution=16", "--set", "run.chunk_steps=50",
        "--set", "output.every_steps=100", "--set", 'time.scheme="verlet"',
        "--set", "time.end_time=5.0", "--no-progress"]


def arrays(path):
    with np.load(checkpoint.path_in(path)) as data:
        return {k: data[k] for k in data.files if k != "meta"}


def test_resume_matches_uninterrupted_run_bit_for_bit(tmp_path):
    straight, split = tmp_path / "straight", tmp_path / "split"
    assert cli.main(["run", SCENE, "--out", str(straight), "--max-steps", "200", *SETS]) == 0
    assert cli.main(["run", SCENE, "--out", str(split), "--max-steps", "100", *SETS]) == 0
    at_100 = arrays(split)
    assert int(at_100["step"]) == 100
    # resume without the scene file: the checkpoint holds the config
    assert cli.main(["run", "--resume", str(split), "--max-steps", "100", "--no-progress"]) == 0
    a, b = arrays(straight), arrays(split)
    assert int(a["step"]) == 200 and set(a) == set(b)
    for key in a:  # every SimState field and the neighbour list, exactly (same CPU, float32)
        assert a[key].dtype == b[key].dtype, key
        assert np.array_equal(a[key], b[key]), key
    # the resumed half really rebuilt the neighbour list (so equality is not trivial)
    assert not np.array_equal(at_100["neighbors.reference_position"],
                              b["neighbors.reference_position"])
    # run.h5 was continued, not overwritten: the same snapshots, the same last one
    ra, rb = io.read_run(straight), io.read_run(split)
    assert [s["step"] for s in ra["snapshots"]] == [s["step"] for s in rb["snapshots"]] \
        == [0, 100, 200]
    for key in ("position", "velocity", "density", "pressure", "kind"):
        assert np.array_equal(ra["snapshots"][-1][key], rb["snapshots"][-1][key])


def test_resume_refuses_changed_physics_and_missing_checkpoint(tmp_path, capsys):
    assert cli.main(["run", SCENE, "--out", str(tmp_path), "--max-steps", "50",
                     "--set", "output.every_steps=50", *SETS]) == 0
    code = cli.main(["run", "--resume", str(tmp_path), "--set", "fluid.nu=0.02",
                     "--no-progress"])
    assert code == 1
    err = capsys.readouterr().err
    assert "fluid.nu differ from the checkpointed run" in err and "time.end_time" in err
    assert cli.main(["run", "--resume", str(tmp_path / "nothing"), "--no-progress"]) == 1
    assert "no checkpoint here" in capsys.readouterr().err
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "checkpoint.npz").write_bytes(b"not a zip file")
    assert cli.main(["run", "--resume", str(tmp_path / "bad"), "--no-progress"]) == 1
    assert "unreadable checkpoint" in capsys.readouterr().err


def test_killed_run_leaves_readable_snapshots_and_a_resumable_checkpoint(tmp_path):
    out = tmp_path / "run"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])]))
    # snapshots and checkpoints every chunk, and an end time far away: the run is still
    # going (computing or writing) when it is killed
    cmd = [sys.executable, "-m", "sphjax.cli", "run", SCENE, "--out", str(out), *SETS,
           "--set", "time.end_time=1000.0", "--set", "output.every_steps=50",
           "--set", "output.checkpoint_every_steps=50"]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 90
        ck = checkpoint.path_in(out)
        while not ck.exists():
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.monotonic() < deadline, "no checkpoint appeared within 90 s"
            time.sleep(0.05)
        time.sleep(0.3)  # let it get a chunk or two further: the kill lands mid-run
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL
    saved = checkpoint.load(out)  # the last complete checkpoint
    step = int(saved.state.step)
    assert step >= 50 and step % 50 == 0
    run = io.read_run(out)  # every finished snapshot is readable
    steps = [s["step"] for s in run["snapshots"]]
    assert steps[0] == 0 and steps == sorted(set(steps)) and step in steps
    snap = run["snapshots"][steps.index(step)]
    assert np.array_equal(snap["position"], np.asarray(saved.state.particles.position))
    kept = tmp_path / "kept.npz"
    shutil.copy(checkpoint.path_in(out), kept)
    assert cli.main(["run", "--resume", str(out), "--max-steps", "100", "--no-progress"]) == 0
    resumed = arrays(out)
    assert int(resumed["step"]) == step + 100
    assert np.all(np.isfinite(resumed["particles.velocity"]))
    steps_after = [s["step"] for s in io.read_run(out)["snapshots"]]
    assert steps_after == sorted(set(steps_after)) and steps_after[-1] == step + 100


@pytest.mark.parametrize("every", [30])
def test_checkpoint_interval_must_fit_the_chunks(every, tmp_path, capsys):
    code = cli.main(["run", SCENE, "--out", str(tmp_path), *SETS,
                     "--set", f"output.checkpoint_every_steps={every}"])
    assert code == 1
    assert "output.checkpoint_every_steps: 30 is not a multiple of run.chunk_steps = 50" \
        in capsys.readouterr().err


def test_keys_lists_the_checkpoint_key(capsys):
    assert cli.main(["keys"]) == 0
    assert "`output.checkpoint_every_steps`" in capsys.readouterr().out


def test_a_checkpoint_from_before_a_new_key_loads_with_its_default(tmp_path):
    """A checkpoint's stored config lacks keys added to sphjax after it was written (here
    the artificial_stress section, dropped from the meta by hand): ``checkpoint.load``
    fills in their defaults, so ``scene.build(ck.config, ck.source)`` still works. One
    from before the running sums were compensated (no ``sum_error``, dropped by hand)
    loads with nothing left out of them."""
    run = tmp_path / "run"
    assert cli.main(["run", SCENE, "--out", str(run), "--max-steps", "50", *SETS]) == 0
    path = checkpoint.path_in(run)
    with np.load(path) as data:
        content = {k: data[k] for k in data.files}
    meta = json.loads(str(content["meta"]))
    del meta["config"]["artificial_stress"]
    content["meta"] = np.asarray(json.dumps(meta))
    assert content.pop("sum_error").shape == (3,)
    np.savez(path, **content)
    ck = checkpoint.load(run)
    assert ck.config["artificial_stress"] == {"epsilon": 0.2}
    assert ck.state.sum_error.dtype == ck.state.time.dtype
    assert np.array_equal(np.asarray(ck.state.sum_error), np.zeros(3))
    sc = scene.build(ck.config, ck.source)
    assert float(sc.params.artificial_stress) == pytest.approx(0.2)


def test_a_walled_scene_resumes_bit_for_bit_with_its_wall_rows_own_columns(tmp_path):
    """The open channel (walls, inflow, outflow), whose wall rows list their mobile
    neighbours in columns of their own width: the checkpoint keeps those sizes, the
    resumed run continues bit for bit; a checkpoint from before they existed (one
    candidate width) resumes on a fresh list, and one from before the list kept its
    sorts' grid columns (three sizes) resumes with the fresh list's columns."""
    cfg = str(CONFIGS / "channel_open.toml")
    sets = ["--set", "run.chunk_steps=20", "--set", "output.every_steps=40", "--no-progress"]
    straight, split = tmp_path / "straight", tmp_path / "split"
    assert cli.main(["run", cfg, "--out", str(straight), "--max-steps", "80", *sets]) == 0
    assert cli.main(["run", cfg, "--out", str(split), "--max-steps", "40", *sets]) == 0
    old, three = tmp_path / "old", tmp_path / "three"
    shutil.copytree(split, old)
    shutil.copytree(split, three)
    with np.load(checkpoint.path_in(split)) as data:
        meta = json.loads(str(data["meta"]))
    width, wall_width, wall_k, columns = meta["cell_list_capacity"]
    assert wall_k < meta["max_occupancy"] and wall_width < width
    assert columns == -1 or columns > 0  # the grid columns its sorts hold (-1: all)
    assert cli.main(["run", "--resume", str(split), "--max-steps", "40", "--no-progress"]) == 0
    a, b = arrays(straight), arrays(split)
    assert int(a["step"]) == int(b["step"]) == 80
    for key in a:
        assert np.array_equal(a[key], b[key]), key
    # the format before: an int capacity; the list is allocated afresh and the run goes on
    with np.load(checkpoint.path_in(old)) as data:
        saved = {k: data[k] for k in data.files}
    meta["cell_list_capacity"] = width
    saved["meta"] = np.asarray(json.dumps(meta))
    with open(checkpoint.path_in(old), "wb") as f:
        np.savez(f, **saved)
    assert cli.main(["run", "--resume", str(old), "--max-steps", "40", "--no-progress"]) == 0
    c = arrays(old)
    assert int(c["step"]) == 80
    assert np.allclose(c["particles.position"], a["particles.position"], atol=1e-4)
    # the format before the grid columns were kept: three sizes; the columns are the
    # fresh list's, from the saved reference positions, and the run goes on
    with np.load(checkpoint.path_in(three)) as data:
        saved = {k: data[k] for k in data.files}
    meta["cell_list_capacity"] = [width, wall_width, wall_k]
    saved["meta"] = np.asarray(json.dumps(meta))
    with open(checkpoint.path_in(three), "wb") as f:
        np.savez(f, **saved)
    assert cli.main(["run", "--resume", str(three), "--max-steps", "40",
                     "--no-progress"]) == 0
    d = arrays(three)
    assert int(d["step"]) == 80
    assert np.allclose(d["particles.position"], a["particles.position"], atol=1e-4)


def test_a_reordered_run_checkpoints_its_list_by_original_slot_and_resumes(tmp_path):
    """``neighbors.reorder``: the runner holds its list in cell order between chunks, and
    the run's checkpoint writes it by original slot, matching the state beside it: every
    particle within half the skin (0.25 dx) of its saved reference position (measured
    0.088 dx; the list left in cell order put them 8.1 dx away), and the listed pairs
    exactly those within h + skin = 3.5 dx of those positions (brute force, periodic).
    The resumed run ends where an uninterrupted reordered one does to float32 round-off:
    1e-4 dx (measured 1.8e-5 dx; the entry's order sums the rates in another order; the
    list in cell order gave 2.5e-3 dx)."""
    sets = [*SETS, "--set", "neighbors.reorder=true"]
    straight, split = tmp_path / "straight", tmp_path / "split"
    assert cli.main(["run", SCENE, "--out", str(split), "--max-steps", "100", *sets]) == 0
    at_100 = arrays(split)
    pos, ref = at_100["particles.position"], at_100["neighbors.reference_position"]
    idx = at_100["neighbors.idx"]
    n, dx = pos.shape[0], 1.0 / 16  # the unit box at resolution 16

    def wrapped(d):  # the periodic unit box's nearest image
        return (d + 0.5) % 1.0 - 0.5

    assert np.linalg.norm(wrapped(pos - ref), axis=1).max() <= 0.25 * dx
    i, k = np.nonzero(idx < n)
    j = idx[i, k]
    listed = set(zip(np.minimum(i, j).tolist(), np.maximum(i, j).tolist(), strict=True))
    dist = np.linalg.norm(wrapped(ref[:, None] - ref[None]), axis=-1)
    a, b = np.nonzero(np.triu(dist < 3.5 * dx, 1))
    assert listed == set(zip(a.tolist(), b.tolist(), strict=True)) and len(listed) > 10 * n

    assert cli.main(["run", "--resume", str(split), "--max-steps", "100", "--no-progress"]) == 0
    assert cli.main(["run", SCENE, "--out", str(straight), "--max-steps", "200", *sets]) == 0
    got, want = arrays(split), arrays(straight)
    assert int(got["step"]) == int(want["step"]) == 200
    moved = wrapped(got["particles.position"] - want["particles.position"])
    assert np.abs(moved).max() <= 1e-4 * dx
