"""Feedback in a second (issue 28): the command answers --help, `keys` and every scene
error without importing JAX, refuses a scene beyond the machine's memory before
generating it, names the key the user set, and reports rates without the compile."""

import resource
import subprocess
import sys
import time

import numpy as np
import pytest
from helpers import CONFIGS, ROOT

from sphjax import checkpoint, cli, config, scene
from sphjax.state import Kind

#: CPU seconds (user + sys) a jax-free command may take. Measured 0.05-0.10 s for each
#: command below on the loaded 2-core machine of this work (against 6-7 s before, when
#: every call imported jax and all of jax-md), so the bound has a 10x margin.
CPU_LIMIT_S = 1.0
BIG_BEND = ["run", str(CONFIGS / "pipe_bend_coarse.toml"), "--set",
            "geometry.resolution=10000"]


def _child(args, **kw):
    """Run ``python -m sphjax.cli ARGS``; (completed process, child CPU s, wall s)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "sphjax.cli", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=120, **kw)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return done, cpu, wall


@pytest.mark.parametrize("args, code, says", [
    (["--help"], 0, "sphjax run CONFIG.toml"),
    (["keys"], 0, "`geometry.resolution`"),
    (["run", str(CONFIGS / "taylor_green.toml"), "--set", "fluid.nuu=1"], 1,
     "[fluid]: unknown key(s) ['nuu']"),
    (["run", str(CONFIGS / "pipe_bend_coarse.toml"), "--set", "geometry.resolution=7"], 1,
     "geometry.resolution: the resolution (particles across D) must be even"),
])
def test_help_keys_and_config_errors_take_under_a_cpu_second(tmp_path, args, code, says):
    if args[0] == "run":
        args = [*args, "--out", str(tmp_path / "out")]
    done, cpu, _ = _child(args)
    assert done.returncode == code, done.stderr
    assert says in done.stdout + done.stderr
    assert cpu < CPU_LIMIT_S, f"{args}: {cpu:.2f} CPU s"


def test_the_validation_path_never_imports_jax(tmp_path):
    out = tmp_path / "out"
    script = f"""
import sys
import sphjax, sphjax.cli as cli
try:
    cli.main(["--help"])
except SystemExit:
    pass
assert cli.main(["keys"]) == 0
tg, bend = {str(CONFIGS / "taylor_green.toml")!r}, {str(CONFIGS / "pipe_bend_coarse.toml")!r}
assert cli.main(["run", tg, "--out", {str(out)!r}, "--set", "fluid.nuu=1"]) == 1
assert cli.main(["run", bend, "--out", {str(out)!r}, "--set", "geometry.resolution=7"]) == 1
assert cli.main(["run", bend, "--out", {str(out)!r}, "--set",
                 "geometry.resolution=10000"]) == 1
sphjax.ConfigError, sphjax.scene.particle_counts  # the jax-free names
heavy = sorted(m for m in sys.modules if m.split(".")[0] in ("jax", "jaxlib", "jax_md"))
assert not heavy, heavy
"""
    done = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0, done.stderr


def test_the_public_api_still_resolves():
    import sphjax
    from sphjax import neighbors, rollout, spec, state

    assert sphjax.Runner is rollout.Runner and sphjax.simulate is rollout.simulate
    assert sphjax.neighbors is neighbors and sphjax.Kind is state.Kind
    assert sphjax.load is scene.load and sphjax.EFFECTS is spec.EFFECTS
    assert sphjax.ConfigError is config.ConfigError
    assert set(sphjax.__all__) <= set(dir(sphjax))
    with pytest.raises(AttributeError):
        sphjax.no_such_name  # noqa: B018
    assert cli.Runner is rollout.Runner  # tests patch it there
    assert checkpoint.FILE_NAME in cli.RUN_OUTPUTS


@pytest.mark.parametrize("name", ["pipe_bend_coarse", "pipe_straight"])
def test_a_scene_beyond_memory_is_refused_in_a_second(tmp_path, name):
    args = ["run", str(CONFIGS / f"{name}.toml"), "--out", str(tmp_path / "out"), "--set",
            "geometry.resolution=10000"]
    done, cpu, wall = _child(args)
    assert done.returncode == 1
    err = done.stderr.strip()
    assert len(err.splitlines()) == 1, err
    assert err.startswith("sphjax: scene too large: geometry.resolution: 10000 makes about ")
    assert "particles" in err and "of memory" in err and "lower geometry.resolution" in err
    assert cpu < CPU_LIMIT_S and wall < 10, (cpu, wall)
    assert not (tmp_path / "out" / "run.h5").exists()


def test_no_memory_check_runs_a_scene_the_estimate_refuses(tmp_path, monkeypatch, capsys):
    """The estimate is a CPU run's host memory; a GPU run, which holds the state on the
    device, can be told to go on. Here the machine is made to look as if it had 1 MB."""
    monkeypatch.setattr(scene, "available_memory", lambda: 1e6)
    args = ["run", str(CONFIGS / "taylor_green.toml"), "--set", "geometry.resolution=16",
            "--max-steps", "1", "--no-progress"]
    assert cli.main([*args, "--out", str(tmp_path / "refused")]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("sphjax: scene too large: ") and len(err.splitlines()) == 1
    assert err.endswith("on a GPU, whose memory it does not estimate, --no-memory-check "
                        "runs it"), err
    assert not (tmp_path / "refused").exists()
    assert cli.main([*args, "--out", str(tmp_path / "ran"), "--no-memory-check"]) == 0
    assert "(estimate, not checked: --no-memory-check)" in capsys.readouterr().out
    assert (tmp_path / "ran" / "run.h5").exists()


def test_the_refusal_names_a_resolution_that_fits():
    # whole-list rates (the default "auto" would block at this size and give no hint)
    cfg, _ = config.load(CONFIGS / "pipe_bend_coarse.toml", ["geometry.resolution=64",
                                                           "neighbors.blocked=false"])
    with pytest.raises(scene.SceneTooLarge) as info:
        scene.check_size(cfg, available=4e9)
    fit = int(str(info.value).split("(about ")[1].split()[0])
    assert fit % 2 == 0
    cfg["geometry"]["resolution"] = fit
    assert scene.estimate_size(cfg, 4e9).fits
    cfg["geometry"]["resolution"] = fit + 2
    assert not scene.estimate_size(cfg, 4e9).fits
    assert "neighbors.blocked = true" in str(info.value)


def _small_configs():
    names = []
    for path in sorted(CONFIGS.glob("*.toml")):
        cfg, _ = config.load(path)
        if sum(scene.particle_counts(cfg).values()) < 40_000:
            names.append(path.stem)
    return names


@pytest.mark.parametrize("name", _small_configs())
def test_counts_before_generation_match_the_generated_layout(name):
    cfg, _ = config.load(CONFIGS / f"{name}.toml")
    est = scene.particle_counts(cfg)
    h, skin = cfg["kernel"]["h_over_dx"], cfg["neighbors"]["skin_over_dx"]
    kind = scene._layout(cfg, h + skin + 1.0, h + skin).kind
    got = dict(fluid=np.sum(kind == Kind.FLUID), walls=np.sum(kind == Kind.WALL),
               open=np.sum((kind == Kind.INFLOW) | (kind == Kind.OUTFLOW)),
               parked=np.sum(kind == Kind.PARKED))
    assert est == {k: int(v) for k, v in got.items()}


@pytest.mark.parametrize("name, override", [
    ("pipe_bend_coarse", "geometry.resolution=7"),
    ("pipe_straight", "geometry.resolution=9"),
    ("pipe_periodic", "geometry.resolution=11"),
])
def test_an_odd_pipe_resolution_names_the_key_the_user_set(name, override):
    with pytest.raises(config.ConfigError) as info:
        config.load(CONFIGS / f"{name}.toml", [override])
    msg = str(info.value)
    assert msg.startswith("geometry.resolution: ") and "must be even" in msg
    assert "diagnostics.grid" not in msg
    res = int(override.split("=")[1])
    assert f"got {res}; use {res - 1} or {res + 1}" in msg


def test_an_even_grid_the_user_set_is_still_named():
    with pytest.raises(config.ConfigError, match="diagnostics.grid: must be odd"):
        config.load(CONFIGS / "pipe_bend_coarse.toml", ["diagnostics.grid=8"])


@pytest.mark.parametrize("rate, text", [
    (0.083, "12.0 s/step"), (0.5, "2.00 s/step"), (1 / 1.25, "1.25 s/step"),
    (3.42, "3.4 steps/s"), (250.4, "250 steps/s"), (None, "-"), (0.0, "-"),
])
def test_format_rate(rate, text):
    assert cli.format_rate(rate) == text


@pytest.mark.parametrize("seconds, text", [
    (42.4, "42 s"), (725, "12 min 05 s"), (3 * 3600 + 7 * 60, "3 h 07 min"),
    (2 * 86400 + 4 * 3600, "2 d 04 h"), (None, "-"), (float("inf"), "-"),
])
def test_format_duration(seconds, text):
    assert cli.format_duration(seconds) == text


class _Clock:
    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now


def test_rate_and_eta_exclude_the_compile():
    clock = _Clock()
    p = cli.RunProgress(step=0, time_s=0.0, t_end=1.0, chunk_steps=10, clock=clock)
    assert p.postfix(0, 1e-3).startswith("compiling (the first chunk of 10 steps")
    clock.now = 180.0  # 60 s of compile (as JAX reports it), then 10 steps in 120 s
    p.chunk_done(10, 0.01, compile_s=60.0)
    assert p.steps_per_s == pytest.approx(1 / 12)
    assert p.eta_s == pytest.approx(0.99 / 0.01 * 120)  # 0.01 s of flow per 120 s
    text = p.postfix(10, 1e-3)
    assert "12.0 s/step" in text and "ETA 3 h 18 min" in text and "0 steps/s" not in text
    clock.now = 300.0  # the second chunk: measured without the first
    p.chunk_done(20, 0.02, compile_s=60.0)
    assert p.steps_per_s == pytest.approx(1 / 12)
    clock.now = 430.0  # a re-allocated list recompiled for 10 s within this chunk
    p.chunk_done(30, 0.03, compile_s=70.0, recompiled=True)
    assert p.steps_per_s == pytest.approx(1 / 12)
    assert p.summary() == "first chunk 3 min 00 s (1 min 00 s of it compile), then 12.0 s/step"


def test_without_compile_times_the_rate_starts_after_the_first_chunk():
    clock = _Clock()
    p = cli.RunProgress(step=0, time_s=0.0, t_end=1.0, chunk_steps=10, clock=clock)
    clock.now = 60.0
    p.chunk_done(10, 0.01)
    assert p.steps_per_s is None
    assert "first chunk (compile included) 1 min 00 s; measuring" in p.postfix(10, 1e-3)
    clock.now = 72.0
    p.chunk_done(20, 0.02)
    assert p.steps_per_s == pytest.approx(10 / 12)
    clock.now = 400.0  # a re-allocated list recompiles: that chunk is not a rate
    p.chunk_done(30, 0.03, recompiled=True)
    assert p.steps_per_s is None
    clock.now = 412.0
    p.chunk_done(40, 0.04)
    assert p.steps_per_s == pytest.approx(10 / 12)


def test_the_compile_clock_hears_jax():
    import jax
    import jax.numpy as jnp

    with cli.CompileClock() as clock:
        jax.jit(lambda x: jnp.sin(x) * 3.0 + x)(jnp.arange(7.0)).block_until_ready()
    assert clock.seconds is not None and clock.seconds > 0
    seen = clock.seconds
    jax.jit(lambda x: x + 1)(1.0)  # unregistered on exit
    assert clock.seconds == seen


def test_eta_stops_at_max_steps():
    clock = _Clock()
    p = cli.RunProgress(step=100, time_s=0.0, t_end=1e9, chunk_steps=10, max_steps=50,
                        clock=clock)
    clock.now = 15.0  # 5 s of compile, 10 steps in 10 s
    p.chunk_done(110, 0.001, compile_s=5.0)
    assert p.eta_s == pytest.approx(40 * 1.0)  # 40 steps left at 1 step/s
    clock.now = 25.0
    p.chunk_done(120, 0.002, compile_s=5.0)
    assert p.eta_s == pytest.approx(30 * 1.0)


def test_the_progress_bar_says_compiling_then_the_rate(tmp_path, capsys):
    code = cli.main(["run", str(CONFIGS / "taylor_green.toml"), "--out", str(tmp_path),
                     "--set", "geometry.resolution=16", "--set", "time.end_time=0.1",
                     "--set", "run.chunk_steps=10", "--set", "output.every_steps=10"])
    assert code == 0
    captured = capsys.readouterr()
    assert "about 256 particles (256 fluid)" in captured.out
    assert "compiling (the first chunk of 10 steps includes compile)" in captured.err
    assert "steps/s" in captured.err or "s/step" in captured.err
    assert "ETA" in captured.err and "of it compile), then " in captured.out
