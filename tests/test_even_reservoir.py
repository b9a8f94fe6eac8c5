"""An open scene's default reservoir takes the parked slots that make its run's devices
divide its particles (``scene.even_reservoir``); the run over 4 devices and its resume on
1 are in ``tests/test_multi_device.py``."""

import numpy as np
import pytest
from helpers import CONFIGS, load

from sphjax import Kind
from sphjax.scene import particle_counts

OPEN = {"channel_open": [], "bend_re500_cpu": ["geometry.resolution=4"]}


@pytest.mark.parametrize("name", sorted(OPEN))
def test_the_default_reservoir_takes_the_slots_that_make_the_devices_divide(name):
    plain = load(name, *OPEN[name])
    n0, walls = plain.particles.n, plain.spec.wall_rows
    parked0 = int(np.sum(np.asarray(plain.particles.kind) == Kind.PARKED))
    assert plain.config["open"]["reservoir"] is None and walls > 0
    padded = 0
    for devices in (3, 4, 7, 8):
        sc = load(name, *OPEN[name], f"run.devices={devices}")
        n, extra = sc.particles.n, -n0 % devices
        assert n == n0 + extra and n % devices == 0, (devices, n0, n)
        assert sum(particle_counts(sc.config).values()) == n  # the counts a run sizes by
        if extra == 0:  # already divisible: the scene as it is
            assert sc.config["open"] == plain.config["open"]
            continue
        padded += 1
        assert sc.config["open"]["reservoir"] == parked0 + extra
        assert sc.config["open"]["parking_spots"] == 2 * parked0 + parked0 // 2  # the default
        assert sc.spec.domain == plain.spec.domain  # the same parking grid, so box and cells
        assert sc.spec.wall_rows == walls
        # the slots: the scene's mobile ones, the parked ones added, its walls (last)
        mapped = np.r_[np.arange(n0 - walls), np.arange(n0 - walls + extra, n)]
        added = np.arange(n0 - walls, n0 - walls + extra)
        for field in ("position", "velocity", "density", "mass", "kind"):
            a, b = np.asarray(getattr(plain.particles, field)), np.asarray(
                getattr(sc.particles, field))
            np.testing.assert_array_equal(b[mapped], a, err_msg=f"{devices} {field}")
        assert np.all(np.asarray(sc.particles.kind)[added] == Kind.PARKED)
        # on free parking spots, apart from the others
        pos = np.asarray(sc.particles.position)
        gaps = np.linalg.norm(pos[added][:, None] - pos[mapped][None], axis=-1)
        assert gaps.min() > sc.spec.h
    assert padded >= 2  # the cases above did add slots


def test_a_set_reservoir_a_closed_scene_and_too_few_spots_are_left_as_they_are():
    """Only the default reservoir is raised: one the user set (the run warns instead,
    ``sharding.warn_uneven``), a scene without one, and parking spots set too few for
    the slots keep their counts."""
    plain = load("channel_open")
    parked0 = int(np.sum(np.asarray(plain.particles.kind) == Kind.PARKED))
    odd = load("channel_open", f"open.reservoir={parked0 + 1}", "run.devices=4")
    assert odd.particles.n == plain.particles.n + 1 and odd.particles.n % 4
    tight = load("channel_open", "geometry.length=2.0625", f"open.parking_spots={parked0}",
                 "run.devices=4")
    assert tight.particles.n % 4 and tight.config["open"]["reservoir"] is None
    closed = load("taylor_green", "geometry.resolution=31", "run.devices=4")
    assert closed.particles.n == 31**2


def test_a_checkpoint_resumes_into_its_own_particle_count_on_any_device_count(tmp_path):
    """Checkpoints of the channel of 1,106 particles as it is (written by a 1-device
    run) and made even for 4 devices (1,108), resumed for 1, 3 and 4 devices, with the
    scene file given and without: each resumed scene has its checkpoint's particles
    (a resume raises no reservoir; the even one is in the checkpoint's config)."""
    import sphjax
    from sphjax import checkpoint, cli

    over = ["geometry.length=2.0625"]
    for devices, n in ((1, 1106), (4, 1108)):
        sc = load("channel_open", *over, f"run.devices={devices}")
        assert sc.particles.n == n
        runner = sphjax.Runner(sc.spec, devices=1)
        state = sc.initial_state()
        runner.allocate(state)
        where = tmp_path / str(devices)
        checkpoint.save(where, state, runner, sc.config, sc.source,
                        [*over, f"run.devices={devices}"])
        for resumed_on in (1, 3, 4):
            for path, given in ((None, []), (CONFIGS / "channel_open.toml", over)):
                got, ck, _ = cli._resume_scene(where, path,
                                               [*given, f"run.devices={resumed_on}"])
                assert got.particles.n == ck.state.particles.n == n, (devices, resumed_on,
                                                                      path)
                assert got.config["open"]["reservoir"] == sc.config["open"]["reservoir"]


# closed scenes at resolutions whose particles 4 devices do not divide: the periodic
# boxes (2D, 3D), the walled channel (its length takes every fifth resolution) and tank
# (2D), the periodic pipe (even only); and the nearest that 4 divide (generated below)
CLOSED = {"taylor_green": (31, [(30, 900), (32, 1024)]),
          "shear_les": (5, [(4, 64), (6, 216)]),
          # 15 is the least the geometry takes: 2 h = 6 dx within the periodic length
          "couette": (15, [(20, 208)]),
          "hydrostatic": (4, [(7, 196)]),  # none below 4, the least resolution
          "pipe_periodic": (6, [(8, 1232)]),  # 6: as the couette
          "dam_break": (4, [])}  # 151, 190, 231, 274, ...: odd or 2 mod 4 at each


@pytest.mark.parametrize("name", sorted(CLOSED))
def test_a_closed_scene_names_the_nearest_resolutions_the_devices_divide(name):
    """``scene.even_resolutions``, which the uneven-split warning names (``sphjax run``):
    the nearest resolution below and above that the geometry takes and whose particles 4
    devices divide, with that count, nearest first; every resolution nearer is refused
    by the geometry or not divisible (each generated). The dam break's tank has none
    within reach (64): its counts alternate 3 and 2 mod 4 (checked here to 24)."""
    from sphjax.config import ConfigError
    from sphjax.scene import even_resolutions

    res, expected = CLOSED[name]
    sc = load(name, f"geometry.resolution={res}")
    assert sc.particles.n % 4, sc.particles.n  # the case is uneven
    found = even_resolutions(sc.config, 4)
    assert found == expected, found
    for r, count in found:
        generated = load(name, f"geometry.resolution={r}").particles.n
        assert count == generated and generated % 4 == 0, (r, count, generated)
    lo = min([r for r, _ in found if r < res], default=3)
    hi = max([r for r, _ in found if r > res], default=24)
    for r in [*range(max(lo + 1, 4), res), *range(res + 1, hi)]:
        try:
            n = load(name, f"geometry.resolution={r}").particles.n
        except ConfigError:  # the geometry does not take it
            continue
        assert n % 4, (r, n)  # none nearer divides
    assert even_resolutions(sc.config, 1) == []
    assert even_resolutions(load("channel_open").config, 4) == []  # open: its reservoir
