"""Command line: ``sphjax run CONFIG.toml --out DIR [--set key=value ...]``."""

from __future__ import annotations

import argparse
import sys
import time

from tqdm import tqdm

from sphjax import config as config_mod
from sphjax import diagnostics
from sphjax import io
from sphjax import scene as scene_mod
from sphjax.rollout import Runner, SimulationError


def run_scene(path, out, overrides=(), progress=True, max_steps=None) -> int:
    sc = scene_mod.load(path, list(overrides))
    writer = io.RunWriter(out, sc)
    stations = sc.stations
    runner = Runner(sc.spec, chunk_steps=sc.config["run"]["chunk_steps"])
    if stations is not None:  # running station sums inside the scan (pipe_bend)
        runner = Runner(sc.spec, chunk_steps=sc.config["run"]["chunk_steps"],
                        observe=diagnostics.make_observer(stations),
                        sample_every=stations.sample_every,
                        acc=diagnostics.Accumulators.zeros(stations, sc.particles.position.dtype))
    every = sc.config["output"]["every_steps"]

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

    state = sc.initial_state()
    writer.write(state, sc.params)
    t_end = sc.end_time
    n_fluid = int((sc.particles.kind == 0).sum())
    print(f"{sc.name}: {sc.particles.n} particles ({n_fluid} fluid), dim {sc.spec.dim}, "
          f"dx {sc.spec.dx:.4g} m, h {sc.spec.h:.4g} m, effects: "
          f"{', '.join(sorted(sc.spec.effects)) or 'core only'}, {sc.spec.dtype}")
    bar = tqdm(total=t_end, unit="s", disable=not progress, bar_format=(
        "{l_bar}{bar}| t={n:.4g}/{total:.4g} s [{elapsed}<{remaining}{postfix}]"))
    start = time.perf_counter()
    last = {"t": 0.0, "step": 0}

    def on_chunk(s):
        t, step = float(s.time), int(s.step)
        bar.update(t - last["t"])
        last["t"] = t
        rate = step / max(time.perf_counter() - start, 1e-9)
        bar.set_postfix_str(f"{step} steps, {rate:.0f} steps/s, dt={float(s.dt):.3g}")
        if step // every > last["step"] // every or t >= t_end:
            save(s)
        last["step"] = step

    try:
        state = runner.run(sc.params, state, t_end, max_steps=max_steps, on_chunk=on_chunk)
    except SimulationError as err:
        bar.close()
        name = save(err.state)
        writer.write_failure(err.report)
        print(err.report, file=sys.stderr)
        print(f"last good state saved as snapshot {name} in {writer.path}", file=sys.stderr)
        return 2
    bar.close()
    save(state)
    wall = time.perf_counter() - start
    print(f"done: t = {float(state.time):.6g} s, {int(state.step)} steps in {wall:.1f} s "
          f"(compile included), neighbour re-allocations: {runner.reallocations}; "
          f"output {writer.path}")
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="sphjax", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run a scene file and write DIR/run.h5")
    run.add_argument("config", help="scene TOML file (see configs/)")
    run.add_argument("--out", required=True, help="output directory")
    run.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                     help="override a config key, e.g. --set time.end_time=0.1")
    run.add_argument("--max-steps", type=int, default=None, help="stop after this many steps")
    run.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    keys = sub.add_parser("keys", help="print the documented config keys (markdown)")
    del keys
    args = parser.parse_args(argv)
    if args.command == "keys":
        print(config_mod.schema_markdown())
        return 0
    try:
        return run_scene(args.config, args.out, args.set, not args.no_progress, args.max_steps)
    except config_mod.ConfigError as err:
        print(f"sphjax: invalid scene: {err}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
