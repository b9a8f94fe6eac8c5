"""``sphjax calibrate``: the command's body (its arguments come from ``sphjax.cli``)."""

from __future__ import annotations

from sphjax.calibrate.data import read_profiles
from sphjax.calibrate.loop import calibrate, check_arguments
from sphjax.calibrate.loss import Problem, scene_stations, spin_up
from sphjax.state import Params


def parse_assignments(text: str | None) -> dict:
    """'les_cs=0.2,les_ci=0.002' -> {'les_cs': 0.2, 'les_ci': 0.002}."""
    out = {}
    for part in (text or "").split(","):
        if part.strip():
            key, _, value = part.partition("=")
            if key.strip() not in Params._fields or not value:
                raise ValueError(f"--start {part!r}: expected FIELD=VALUE with FIELD one of "
                                 f"{', '.join(Params._fields)}")
            try:
                out[key.strip()] = float(value)
            except ValueError:
                raise ValueError(f"--start {part!r}: {value!r} is not a number") from None
    return out


def main(args) -> int:
    """``sphjax calibrate`` (arguments from ``sphjax.cli``); exit status."""
    from sphjax import scene as scene_mod
    sc = scene_mod.load(args.config, list(args.set))
    names = tuple(n.strip() for n in args.params.split(",") if n.strip())
    # calibrate's own checks, before the spin-up, in the words of the options
    names, start = check_arguments(names, parse_assignments(args.start), out=args.out,
                                   cli=True)
    stations = scene_stations(sc)
    data = read_profiles(args.data, stations.names)
    state = spin_up(sc, args.spinup_steps)
    problem = Problem(sc, stations, data, args.steps, args.checkpoint_every, state=state)
    print(f"{sc.name}: {sc.particles.n} particles, {len(data)} data points at "
          f"{len(set(data.station.tolist()))} station(s), horizon {args.steps} steps "
          f"after {args.spinup_steps} spin-up steps, calibrating {', '.join(names)}")
    res = calibrate(problem, names, start=start,
                    iterations=args.iterations, learning_rate=args.lr, out=args.out,
                    progress=not args.no_progress)
    last = res.history[-1] if res.history else {}
    print("done: " + ", ".join(f"{n} = {v:.6g}" for n, v in zip(names, res.theta,
                                                                  strict=True))
          + (f"; last evaluated loss {last['loss']:.4g}" if last else "")
          + f"; output {args.out}")
    return 0
