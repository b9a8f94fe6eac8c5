"""Each class of bad input gives a clear error naming the key and what is accepted."""

import json

import pytest
from helpers import CONFIGS, load

import sphjax
from sphjax import config
from sphjax.config import ConfigError


@pytest.mark.parametrize(("override", "message"), [
    ("fluid.viscosity=0.1", "[fluid]: unknown key(s) ['viscosity']"),
    ("physics.nu=0.1", "unknown section(s) ['physics']"),
    ("fluid.nu=-0.1", "fluid.nu: must be >= 0"),
    ('fluid.nu="thick"', "fluid.nu: expected float"),
    ("fluid.c0=5.0", "fluid.c0: must be at least 10 v_max"),
    ("geometry.resolution=0", "geometry.resolution: must be >= 4"),
    ("geometry.resolution=2.5", "geometry.resolution: expected an integer"),
    ('scene.effects=["viscosity", "magic"]', "scene.effects: 'magic' is not accepted"),
    ('run.dtype="float16"', "run.dtype: 'float16' is not accepted; choose from"),
    ("fluid.body_force=[0.0, 1.0, 2.0]", "fluid.body_force: needs 2 components"),
    ("geometry.depth=1.0", "do not apply to geometry 'periodic_box'"),
    ("output.every_steps=150", "output.every_steps: 150 is not a multiple of run.chunk_steps"),
    ("kernel.h_over_dx=nan", "kernel.h_over_dx: NaN is not accepted"),
    ("nonsense", "expected section.key=value"),
    ('neighbors.block_rows="small"', "neighbors.block_rows: 'small'; accepted: a positive "
     "integer or \"auto\""),
    ("neighbors.block_rows=true", "neighbors.block_rows: True; accepted"),
    ("neighbors.block_rows=0", "neighbors.block_rows: must be >= 1"),
    ("neighbors.block_rows=-5", "neighbors.block_rows: must be >= 1"),
    ("neighbors.block_rows=1024.5", "neighbors.block_rows: expected int or str"),
])
def test_bad_values_name_the_key(override, message):
    with pytest.raises(ConfigError) as info:
        load("taylor_green", override)
    assert message in str(info.value)


def test_block_rows_auto_follows_the_backend():
    """"auto" gives cache-sized blocks on a CPU and large ones elsewhere; a number is kept."""
    cfg = load("taylor_green").config
    assert cfg["neighbors"]["block_rows"] == "auto"
    assert config.block_rows(cfg, "cpu") == config.AUTO_BLOCK_ROWS_CPU == 1024
    assert config.block_rows(cfg, "gpu") == config.block_rows(cfg) == 16_384
    import jax

    assert load("taylor_green").spec.neighbors.block_rows == config.block_rows(
        cfg, jax.default_backend())  # 1,024 on the CPU the suite runs on
    assert load("taylor_green", "neighbors.block_rows=300").spec.neighbors.block_rows == 300


def test_walls_must_cover_the_kernel():
    with pytest.raises(ConfigError, match="kernel.h_over_dx: 3.5 exceeds geometry.wall_layers"):
        load("poiseuille", "kernel.h_over_dx=3.5")


def test_missing_required_key(tmp_path):
    text = (CONFIGS / "taylor_green.toml").read_text().replace("c0 = 10.0\n", "")
    path = tmp_path / "scene.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match="fluid.c0: required"):
        sphjax.load(path)


def test_malformed_toml_and_missing_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[scene\nname = 1")
    with pytest.raises(ConfigError, match="not valid TOML"):
        sphjax.load(bad)
    with pytest.raises(ConfigError, match="cannot read scene file"):
        sphjax.load(tmp_path / "nowhere.toml")


@pytest.mark.parametrize(("override", "message"), [
    ("open.zone_layers=2", "open.zone_layers: 2 columns do not cover the kernel support"),
    ("open.profile=[[0.3, 1.0], [0.1, 1.2]]", "open.profile: r/D must ascend strictly"),
    ("open.profile=[[0.0, nan]]", "open.profile: NaN is not accepted"),
    ("open.profile=[1.0, 2.0]", "open.profile: entries must be [number, number] pairs"),
    ('open.outflow="sponge"', "open.outflow: 'sponge' is not accepted"),
    ("open.inlet_velocity=2.0", "fluid.v_max: 1.5 m/s is below the peak inflow speed 2"),
    ("open.parking_spots=10", "open.parking_spots: 10 is below open.reservoir"),
])
def test_open_boundary_errors_name_the_key(override, message):
    with pytest.raises(ConfigError) as info:
        load("channel_open", "open.reservoir=20", override)
    assert message in str(info.value)


@pytest.mark.parametrize(("name", "effects", "implied"), [
    ("channel_open", '["viscosity", "summation_density"]', {"walls", "open_boundaries"}),
    ("hydrostatic", '["viscosity", "body_force"]', {"walls"}),
    ("pipe_periodic", '["viscosity", "body_force", "walls"]', {"periodic"}),
    ("taylor_green", '["viscosity", "shifting"]', {"periodic"}),
])
def test_the_geometry_implies_its_walls_periodic_axes_and_open_boundaries(
        name, effects, implied):
    """Listing them stays allowed; leaving them out gives the same scene."""
    cfg = config.load(CONFIGS / f"{name}.toml", [f"scene.effects={effects}"])[0]
    got = set(cfg["scene"]["effects"])
    assert implied <= got and got - implied == set(json.loads(effects))
    listed = config.load(CONFIGS / f"{name}.toml", [
        f"scene.effects={json.dumps(sorted(got))}"])[0]
    assert set(listed["scene"]["effects"]) == got


def test_a_value_for_an_effect_the_scene_does_not_run_is_an_error():
    """fluid.body_force without the body_force effect was accepted and dropped."""
    with pytest.raises(ConfigError) as err:
        load("taylor_green", "fluid.body_force=[0.0, -9.81]")
    msg = str(err.value)
    assert msg.startswith("fluid.body_force: set, but the scene does not run") and \
        '"body_force"' in msg


def test_open_boundaries_need_an_open_geometry():
    with pytest.raises(ConfigError, match="needs geometry channel_open or pipe"):
        load("poiseuille", 'scene.effects=["viscosity", "body_force", "walls", "periodic", '
             '"open_boundaries"]')


@pytest.mark.parametrize("name", ["taylor_green", "poiseuille", "couette", "hydrostatic",
                                  "channel_open", "pipe_straight", "pipe_periodic"])
def test_shipped_configs_are_valid(name):
    scene = load(name)
    assert scene.particles.n > 0


@pytest.mark.parametrize(("name", "override", "message"), [
    ("dam_break", "geometry.column_width=0.5", "geometry.column_width: 0.5 m exceeds "
     "geometry.width"),
    ("dam_break", "geometry.lid=true", "geometry.height: a tank with geometry.lid = true"),
    ("dam_break", "geometry.lid=1", "geometry.lid: expected true or false"),
    ("dam_break", "diffusion.delta=2.0", "diffusion.delta: must be <= 1"),
    ("dam_break", "diffusion.strength=0.1", "[diffusion]: unknown key(s) ['strength']"),
    ("taylor_green", "geometry.column_width=0.5", "do not apply to geometry 'periodic_box'"),
    ("taylor_green", 'scene.effects="viscosity"', "scene.effects: expected list"),
    ("taylor_green", "scene.effects=[1, 2]", "scene.effects: entries must be strings"),
    ("taylor_green", "geometry.size=[1.0, \"a\"]", "geometry.size: entries must be numbers"),
    ("taylor_green", "geometry.size=[1.0, -1.0]", "geometry.size: [1.0, -1.0]; accepted: side "
     "lengths > 0"),
    ("taylor_green", "time.end_time=0.0", "time.end_time: must be > 0"),
    ("taylor_green", "time.end_time=inf", "time.end_time: must be finite"),
    ("taylor_green", "initial.jitter=0.9", "initial.jitter: must be <= 0.45"),
    ("taylor_green", "scene.dimension=4", "scene.dimension: 4 is not accepted"),
    ("taylor_green", "fluid={}", "key must look like section.key"),
    ("taylor_green", "time.dt_floor=-1.0", "time.dt_floor: must be >= 0"),
    ("hydrostatic", "geometry.height=0.05", "geometry.height: must be at least geometry.depth"),
    ("long_channel", 'open.outflow="convective"', "open.outflow_relaxation: 5 needs "
     "open.outflow = \"characteristic\""),
    ("channel_open", "open.outflow_relaxation=-1.0", "open.outflow_relaxation: must be >= 0"),
    ("hydrostatic", 'scene.effects=["viscosity", "body_force", "walls", "no_slip"]',
     "walls.extrapolation: a tank's walls have no single no-slip surface"),
    ("poiseuille", 'walls.extrapolation="mirror"', "walls.extrapolation: 'mirror' is not "
     "accepted"),
    ("poiseuille", 'walls.pressure="mirror"', "walls.pressure: 'mirror' is not accepted"),
    ("taylor_green", 'walls.pressure="extrapolated"', "walls.pressure: \"extrapolated\" "
     "needs the \"walls\" effect"),
    ("bend_re500_cpu", "diagnostics.sample_radius=0.5", "diagnostics.sample_radius: must be "
     ">= 1"),
    ("pipe_straight", 'scene.effects=["viscosity", "walls", "no_slip", "open_boundaries", '
     '"shifting", "wall_density_floor"]', "walls.pressure = \"extrapolated\" replaces"),
    ("taylor_green", 'scene.effects=["periodic", "wall_density_floor"]',
     "scene.effects: \"wall_density_floor\" needs \"walls\""),
    ("pipe_periodic", "geometry.resolution=11", "resolution (particles across D) must be even"),
    ("pipe_periodic", "geometry.length=0.55", "pipe length 0.55 is not a multiple of dx"),
    ("pipe_periodic", "geometry.length=0.5", "geometry.length: the periodic length 0.5 m "
     "along axis 0 is shorter than twice the kernel support"),
    ("poiseuille", "geometry.resolution=10", "geometry.length: the periodic length 0.4 m"),
])
def test_more_bad_values_name_the_key(name, override, message):
    with pytest.raises(ConfigError) as info:
        load(name, override)
    assert message in str(info.value)


def test_periodic_pipe_is_3d_only():
    with pytest.raises(ConfigError, match="geometry 'pipe_periodic' is 3D only"):
        load("pipe_periodic", "scene.dimension=2", "fluid.body_force=[1.6, 0.0]")


def test_unreadable_scene_files_name_the_file(tmp_path):
    binary = tmp_path / "binary.toml"
    binary.write_bytes(b"\xff\xfe[scene]\x00")
    with pytest.raises(ConfigError, match="binary.toml: cannot read scene file"):
        sphjax.load(binary)
    with pytest.raises(ConfigError, match="cannot read scene file"):
        sphjax.load(tmp_path)  # a directory
    with pytest.raises(ConfigError, match="scene.geometry: required"):
        (tmp_path / "empty.toml").write_text("")
        sphjax.load(tmp_path / "empty.toml")


FUZZ_SCENES = ("taylor_green", "poiseuille", "hydrostatic", "dam_break", "channel_open",
               "disordered_box")
FUZZ_VALUES = (None, -1, 0, 0.5, 3, 1e30, -1e-3, float("nan"), "text", True, [], [1.0],
               {"a": 1}, [[0.1, 1.0]])


def corrupt(raw: dict, rng) -> tuple[dict, str]:
    """One random corruption of a parsed scene: a key removed, an unknown key or section
    added, or a value replaced by one of ``FUZZ_VALUES``. Returns (scene, what changed)."""
    import copy

    raw = copy.deepcopy(raw)
    section = str(rng.choice(sorted(raw)))
    keys = sorted(raw[section])
    action = rng.integers(4) if keys else 1
    if action == 0:
        key = str(rng.choice(keys))
        del raw[section][key]
        return raw, f"{section}.{key} removed"
    if action == 1:
        raw[section]["bogus_key"] = 1.0
        return raw, f"{section}.bogus_key added"
    if action == 2:
        raw["bogus_section"] = {"x": 1}
        return raw, "bogus_section added"
    key = str(rng.choice(keys))
    value = FUZZ_VALUES[rng.integers(len(FUZZ_VALUES))]
    raw[section][key] = value
    return raw, f"{section}.{key} = {value!r}"


def corrupt_text(text: str, rng) -> str:
    """Random bytes of a scene file replaced by TOML punctuation."""
    chars = list(text)
    for i in rng.integers(0, len(chars), size=3):
        chars[i] = str(rng.choice(list("[]=\"'{},.#\n")))
    return "".join(chars)


def test_fuzzed_configs_give_a_set_up_or_a_config_error(tmp_path):
    """300 randomly corrupted scenes (parsed values and raw text): each either builds a
    scene whose initial state is finite or raises ConfigError, never anything else."""
    import tomllib

    import numpy as np

    from sphjax import config as config_mod

    rng = np.random.default_rng(2026)
    outcomes = {"valid": 0, "error": 0}
    for i in range(300):
        name = FUZZ_SCENES[i % len(FUZZ_SCENES)]
        text = (CONFIGS / f"{name}.toml").read_text()
        if i % 3 == 2:
            path = tmp_path / f"fuzz{i}.toml"
            path.write_text(corrupt_text(text, rng))
            what = "text corrupted"
            make = lambda path=path: config_mod.load(path)[0]
        else:
            raw, what = corrupt(tomllib.loads(text), rng)
            make = lambda raw=raw: config_mod.resolve(raw)
        try:
            cfg = make()
        except ConfigError as exc:
            assert str(exc), what
            outcomes["error"] += 1
            continue
        except Exception as exc:  # noqa: BLE001 - the test is that nothing else escapes
            pytest.fail(f"{name}, {what}: {type(exc).__name__}: {exc}")
        if cfg["geometry"]["resolution"] > 64:
            outcomes["valid"] += 1
            continue  # a valid but large scene: building it is not a config question
        try:
            scene = sphjax.scene.build(cfg)
        except ConfigError:
            outcomes["error"] += 1
            continue
        except Exception as exc:  # noqa: BLE001
            pytest.fail(f"{name}, {what}: building raised {type(exc).__name__}: {exc}")
        assert np.all(np.isfinite(np.asarray(scene.particles.position))), what
        outcomes["valid"] += 1
    assert outcomes["valid"] > 20 and outcomes["error"] > 100, outcomes
