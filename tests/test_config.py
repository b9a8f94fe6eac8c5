"""Each class of bad input gives a clear error naming the key and what is accepted."""

import pytest
from helpers import CONFIGS, load

import sphjax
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
])
def test_bad_values_name_the_key(override, message):
    with pytest.raises(ConfigError) as info:
        load("taylor_green", override)
    assert message in str(info.value)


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
    ('scene.effects=["viscosity", "walls"]', "add \"open_boundaries\""),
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


def test_open_boundaries_need_an_open_geometry():
    with pytest.raises(ConfigError, match="needs geometry channel_open or pipe"):
        load("poiseuille", 'scene.effects=["viscosity", "walls", "periodic", '
             '"open_boundaries"]')


@pytest.mark.parametrize("name", ["taylor_green", "poiseuille", "couette", "hydrostatic",
                                  "channel_open", "pipe_straight"])
def test_shipped_configs_are_valid(name):
    scene = load(name)
    assert scene.particles.n > 0
