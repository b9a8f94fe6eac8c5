"""Command line: ``sphjax run CONFIG.toml --out DIR [--set key=value ...]``,
``sphjax run --resume DIR [--set time.end_time=...]``, ``sphjax plot RUN_DIR [--data CSV]``,
``sphjax calibrate CONFIG.toml --data PROFILES.csv --out DIR`` and ``sphjax keys``."""

from __future__ import annotations

import argparse
import shutil
import signal
import sys
import tempfile
import time
import tomllib
from pathlib import Path

from tqdm import tqdm

from sphjax import checkpoint, diagnostics, io
from sphjax import config as config_mod
from sphjax import scene as scene_mod
from sphjax.rollout import Runner, SimulationError

#: keys a resumed run may change; anything else would not continue the same run
RESUME_MAY_CHANGE = {("time", "end_time"), ("output", "every_steps"),
                     ("output", "checkpoint_every_steps")}


#: what a run writes into its --out directory (an --overwrite removes these, nothing else)
RUN_OUTPUTS = ("run.h5", "run.h5.unreadable", checkpoint.FILE_NAME, "report")


class OutputError(OSError):
    """The --out directory cannot take this run (it holds one, or cannot be written)."""


def check_out(out, resume=None, overwrite: bool = False) -> list[Path]:
    """Check ``--out`` before anything is built: it must be a writable directory (made if
    missing) that holds no earlier run, unless ``overwrite`` or it is the ``resume``
    directory itself. Returns the earlier run's outputs that ``overwrite`` will replace
    (removed only once the new scene has been built, see ``clear_outputs``)."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise OutputError(f"--out {out}: exists and is not a directory")
    continuing = resume is not None and out.exists() and \
        Path(resume).resolve() == out.resolve()
    held = [out / name for name in RUN_OUTPUTS if (out / name).exists()]
    if held and not continuing and not overwrite:
        names = ", ".join(p.name for p in held)
        raise OutputError(f"--out {out} already holds a run ({names}); nothing was changed. "
                          f"Give --overwrite to replace it, --resume {out} to continue it, "
                          "or another --out")
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out, prefix=".sphjax-write-test-"):
            pass
    except OSError as exc:
        raise OutputError(f"--out {out}: not writable ({exc.strerror or exc})") from None
    return [] if continuing else held


def clear_outputs(paths) -> None:
    for path in paths:
        if path.is_dir():
            shutil.rmtree(path)
        else:
            path.unlink(missing_ok=True)


class _Terminated(KeyboardInterrupt):
    """SIGTERM, handled like Ctrl-C."""


def _raise_terminated(signum, frame):
    raise _Terminated()


def _resume_scene(resume, path, overrides):
    """(scene, checkpoint, overrides to store) for ``--resume DIR``."""
    ck = checkpoint.load(resume)
    if path is not None:
        cfg, text = config_mod.load(path, list(overrides))
        stored_overrides = list(overrides)
    else:
        stored_overrides = list(ck.overrides) + list(overrides)
        try:
            raw = tomllib.loads(ck.source)
        except tomllib.TOMLDecodeError as exc:
            raise checkpoint.CheckpointError(f"checkpoint scene text: {exc}") from None
        cfg, text = config_mod.resolve(raw, stored_overrides), ck.source
    changed = sorted(f"{sec}.{key}" for sec in cfg for key in cfg[sec]
                     if (sec, key) not in RESUME_MAY_CHANGE
                     and cfg[sec][key] != ck.config.get(sec, {}).get(key, cfg[sec][key]))
    if changed:
        raise config_mod.ConfigError(
            f"--resume: {', '.join(changed)} differ from the checkpointed run; a resumed run "
            f"may change only {', '.join(sorted('.'.join(k) for k in RESUME_MAY_CHANGE))}")
    sc = scene_mod.build(cfg, text)
    if ck.state.particles.position.shape != sc.particles.position.shape:
        raise checkpoint.CheckpointError(
            f"checkpoint has {ck.state.particles.n} particles, the scene "
            f"{sc.particles.n}")
    return sc, ck, stored_overrides


def run_scene(path, out, overrides=(), progress=True, max_steps=None, resume=None,
              overwrite: bool = False) -> int:
    """Run a scene file (or continue the run checkpointed in ``resume``); exit status.

    ``out`` must not hold an earlier run unless ``overwrite`` (or it is ``resume``).
    Ctrl-C or SIGTERM saves the last good state as a snapshot and a checkpoint, prints how
    to resume, and returns 130."""
    out = out if out is not None else resume
    replaced = check_out(out, resume, overwrite)
    if resume is None:
        sc = scene_mod.load(path, list(overrides))
        stored_overrides = list(overrides)
        state = sc.initial_state()
    else:
        sc, ck, stored_overrides = _resume_scene(resume, path, overrides)
        state = ck.state
    stations = sc.stations  # running station sums inside the scan (pipe_bend)
    observed = {} if stations is None else dict(
        observe=diagnostics.make_observer(stations), sample_every=stations.sample_every,
        acc=diagnostics.Accumulators.zeros(stations, sc.particles.position.dtype))
    if stations is not None and resume is not None and ck.acc is not None:
        observed["acc"] = diagnostics.Accumulators(*ck.acc)
    runner = Runner(sc.spec, chunk_steps=sc.config["run"]["chunk_steps"],
                    max_reallocations=sc.config["neighbors"]["max_reallocations"], **observed)
    clear_outputs(replaced)  # only --overwrite gets here with an earlier run
    if resume is None:
        writer = io.RunWriter(out, sc)
        writer.write(state, sc.params)
    else:
        runner.restore_neighbors(ck.neighbors, ck.extra_capacity, ck.reallocations)
        writer = io.RunWriter(out, sc, resume_step=int(state.step))
        writer.write(state, sc.params)
    every = sc.config["output"]["every_steps"]
    ck_every = sc.config["output"]["checkpoint_every_steps"]
    ck_every = every if ck_every is None else ck_every

    def save_checkpoint(s):
        if ck_every:
            checkpoint.save(out, s, runner, sc.config, sc.source, stored_overrides)

    start = time.perf_counter()

    def save(s):
        name = writer.write(s, sc.params)
        if stations is not None:
            writer.write_diagnostics(stations, runner.acc, dict(
                v_bulk=float(sc.params.inlet_velocity), rho0=float(sc.params.rho0),
                nu=float(sc.params.nu), particles=sc.particles.n,
                fluid=int((sc.particles.kind == 0).sum()), steps=int(s.step),
                time=float(s.time), wall_s=time.perf_counter() - start,
                resolution=sc.config["geometry"]["resolution"]))
        return name

    t_end = sc.end_time
    n_fluid = int((sc.particles.kind == 0).sum())
    verb = f"resumed at step {int(state.step)}, t = {float(state.time):.6g} s" if resume \
        else "starting"
    print(f"{sc.name} ({verb}): {sc.particles.n} particles ({n_fluid} fluid), dim "
          f"{sc.spec.dim}, dx {sc.spec.dx:.4g} m, h {sc.spec.h:.4g} m, effects: "
          f"{', '.join(sorted(sc.spec.effects)) or 'core only'}, {sc.spec.dtype}")
    bar = tqdm(total=t_end, initial=float(state.time), unit="s", disable=not progress,
               bar_format="{l_bar}{bar}| t={n:.4g}/{total:.4g} s "
                          "[{elapsed}<{remaining}{postfix}]")
    first_step = int(state.step)
    last = {"t": float(state.time), "step": first_step, "state": state}

    def on_chunk(s):
        last["state"] = s
        t, step = float(s.time), int(s.step)
        bar.update(t - last["t"])
        last["t"] = t
        rate = (step - first_step) / max(time.perf_counter() - start, 1e-9)
        bar.set_postfix_str(f"{step} steps, {rate:.0f} steps/s, dt={float(s.dt):.3g}")
        if step // every > last["step"] // every or t >= t_end:
            save(s)
        if ck_every and step // ck_every > last["step"] // ck_every:
            save_checkpoint(s)
        last["step"] = step

    old_term = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        state = runner.run(sc.params, state, t_end, max_steps=max_steps, on_chunk=on_chunk)
    except KeyboardInterrupt as exc:
        bar.close()
        return _save_interrupted(last["state"], runner, sc, out, writer, stored_overrides,
                                 save, isinstance(exc, _Terminated))
    except SimulationError as err:
        bar.close()
        name = save(err.state)
        writer.write_failure(err.report)
        print(err.report, file=sys.stderr)
        print(f"last good state saved as snapshot {name} in {writer.path}", file=sys.stderr)
        if ck_every:
            print(f"the last checkpoint ({checkpoint.path_in(out)}) is from before the "
                  f"failure", file=sys.stderr)
        return 2
    finally:
        signal.signal(signal.SIGTERM, old_term)
    bar.close()
    save(state)
    save_checkpoint(state)
    wall = time.perf_counter() - start
    print(f"done: t = {float(state.time):.6g} s, {int(state.step)} steps in {wall:.1f} s "
          f"(compile included), neighbour re-allocations: {runner.reallocations}; "
          f"output {writer.path}")
    return 0


def _save_interrupted(state, runner, sc, out, writer, overrides, save, terminated) -> int:
    """Ctrl-C / SIGTERM: keep the last completed chunk's state (snapshot + checkpoint)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C must not cut the save
    try:
        if runner.neighbors is None or runner.neighbors.idx.is_deleted():
            # the interrupted chunk had taken the list; rebuild it for the saved state
            runner.neighbors = None
            runner.allocate(state)
        name = save(state)
        path = checkpoint.save(out, state, runner, sc.config, sc.source, overrides)
    finally:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    what = "terminated (SIGTERM)" if terminated else "interrupted"
    print(f"{what} at step {int(state.step)}, t = {float(state.time):.6g} s: the last good "
          f"state is saved (snapshot {name} in {writer.path}, checkpoint {path})\n"
          f"continue with: sphjax run --resume {out}", file=sys.stderr)
    return 130


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="sphjax", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run a scene file and write DIR/run.h5")
    run.add_argument("config", nargs="?", default=None,
                     help="scene TOML file (see configs/); optional with --resume")
    run.add_argument("--out", default=None, help="output directory (default: the --resume "
                     "directory)")
    run.add_argument("--resume", default=None, metavar="DIR",
                     help="continue the run checkpointed in DIR/checkpoint.npz")
    run.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                     help="override a config key, e.g. --set time.end_time=0.1")
    run.add_argument("--overwrite", action="store_true",
                     help="replace an earlier run in --out (run.h5, checkpoint, report/)")
    run.add_argument("--max-steps", type=int, default=None, help="stop after this many steps")
    run.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    cal = sub.add_parser("calibrate", help="fit LES constants (or other Params) to "
                         "measured station profiles by gradient descent")
    cal.add_argument("config", help="scene TOML file (pipe_bend or 3D periodic_box)")
    cal.add_argument("--data", required=True, help="profile CSV: station,direction,"
                     "r_over_D,v_over_vB[,vrms_over_vB]")
    cal.add_argument("--out", required=True, help="output directory (calibration.npz, "
                     "history.csv, history.png); an existing checkpoint there is resumed")
    cal.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                     help="override a config key")
    cal.add_argument("--params", default="les_cs,les_ci", help="Params fields to fit")
    cal.add_argument("--start", default=None, metavar="FIELD=VALUE,...",
                     help="initial values, e.g. les_cs=0.2,les_ci=0.002")
    cal.add_argument("--steps", type=int, default=20, help="differentiated horizon (steps)")
    cal.add_argument("--spinup-steps", type=int, default=0,
                     help="undifferentiated steps before the horizon")
    cal.add_argument("--checkpoint-every", type=int, default=None,
                     help="steps per checkpointed chunk (memory ~ sqrt of the horizon)")
    cal.add_argument("--iterations", type=int, default=30, help="optimiser iterations")
    cal.add_argument("--lr", type=float, default=0.15, help="initial Adam rate (log space)")
    cal.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    keys = sub.add_parser("keys", help="print the documented config keys (markdown)")
    del keys
    plot = sub.add_parser("plot", help="particle figures of any run; for a bend run also "
                          "profiles.csv, the station figures and summary.md")
    plot.add_argument("run_dir", help="run directory (or its run.h5)")
    plot.add_argument("--data", default=None, metavar="CSV",
                      help="measured profiles to overlay (station,direction,r_over_D,"
                           "v_over_vB[,vrms_over_vB]; bend runs)")
    plot.add_argument("--out", default=None, help="report directory (default RUN_DIR/report)")
    plot.add_argument("--snapshots", default=None, metavar="I,J,...|all",
                      help="snapshots to draw as particle figures: comma-separated indices "
                           "(negative from the end) or 'all' (default: first, middle, last)")
    args = parser.parse_args(argv)
    if args.command == "keys":
        print(config_mod.schema_markdown())
        return 0
    if args.command == "plot":
        from sphjax import report

        try:
            out = report.write_report(args.run_dir, args.data, args.out, args.snapshots)
        except (ValueError, OSError, KeyError) as err:
            print(f"sphjax plot: {err}", file=sys.stderr)
            return 1
        print(f"report written to {out}")
        return 0
    if args.command == "calibrate":
        from sphjax import calibrate
        try:
            return calibrate.main(args)
        except config_mod.ConfigError as err:
            print(f"sphjax: invalid scene: {err}", file=sys.stderr)
        except calibrate.DataError as err:
            print(f"sphjax: bad profile data: {err}", file=sys.stderr)
        except (ValueError, RuntimeError) as err:
            print(f"sphjax: calibrate: {err}", file=sys.stderr)
        return 1
    if args.config is None and args.resume is None:
        parser.error("run: give a scene file, --resume DIR, or both")
    if args.out is None and args.resume is None:
        parser.error("run: --out DIR is required (unless resuming with --resume DIR)")
    try:
        return run_scene(args.config, args.out, args.set, not args.no_progress, args.max_steps,
                         args.resume, args.overwrite)
    except config_mod.ConfigError as err:
        print(f"sphjax: invalid scene: {err}", file=sys.stderr)
        return 1
    except checkpoint.CheckpointError as err:
        print(f"sphjax: cannot resume: {err}", file=sys.stderr)
        return 1
    except OutputError as err:
        print(f"sphjax: {err}", file=sys.stderr)
        return 1
    except OSError as err:  # disk full, permissions, a vanished directory
        where = f"{err.filename}: " if err.filename else ""
        print(f"sphjax: cannot write the run: {where}{err.strerror or err}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
