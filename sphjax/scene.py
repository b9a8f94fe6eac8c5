"""From a validated scene config to the static ``Spec``, ``Params`` and initial state."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from sphjax import bend, diagnostics, eos, geometry, open_boundary
from sphjax import config as config_mod
from sphjax.neighbors import NeighborSpec
from sphjax.spec import Containment, OpenSpec, Spec, TimeSpec
from sphjax.state import Kind, Params, Particles, SimState


@dataclasses.dataclass
class Scene:
    """A ready-to-run scene. ``config`` is the resolved (defaults filled) dict."""

    config: dict
    spec: Spec
    params: Params
    particles: Particles
    layout: geometry.Layout
    source: str = ""
    stations: diagnostics.StationSpec | None = None  # measuring planes (pipe_bend)

    @property
    def name(self) -> str:
        return self.config["scene"]["name"]

    @property
    def end_time(self) -> float:
        return self.config["time"]["end_time"]

    def initial_state(self) -> SimState:
        return SimState.create(self.particles)


def enable_float64_if(dtype: str):
    if dtype == "float64" and not jax.config.jax_enable_x64:
        jax.config.update("jax_enable_x64", True)


def load(path: str | Path, overrides: list[str] = ()) -> Scene:
    cfg, text = config_mod.load(path, overrides)
    return build(cfg, text)


def from_dict(raw: dict, overrides: list[str] = ()) -> Scene:
    return build(config_mod.resolve(raw, overrides))


def _layout(cfg: dict, margin_over_dx: float, reach_over_dx: float) -> geometry.Layout:
    g = cfg["geometry"]
    kind = cfg["scene"]["geometry"]
    op = cfg["open"]
    if kind in ("channel_open", "pipe"):
        size = g["width"] if kind == "channel_open" else g["diameter"]
        dx = size / g["resolution"]
        args = (size, g["length"], g["resolution"], g["wall_layers"], margin_over_dx * dx,
                reach_over_dx * dx, op["zone_layers"], op["reservoir"], op["parking_spots"])
        if kind == "channel_open":
            return geometry.open_channel(*args)
        return geometry.pipe(*args, h_over_dx=cfg["kernel"]["h_over_dx"])
    if kind == "pipe_bend":
        dx = g["diameter"] / g["resolution"]
        lay, _ = bend.layout(g["diameter"], g["bend_radius"], g["bend_angle"], g["upstream"],
                             g["downstream"], g["resolution"], g["wall_layers"],
                             margin_over_dx * dx, reach_over_dx * dx, op["zone_layers"],
                             op["reservoir"], op["parking_spots"])
        return lay
    if kind == "periodic_box":
        return geometry.periodic_box(g["size"], g["resolution"])
    if kind == "pipe_periodic":
        dx = g["diameter"] / g["resolution"]
        return geometry.periodic_pipe(g["diameter"], g["length"], g["resolution"],
                                      g["wall_layers"], margin_over_dx * dx,
                                      h_over_dx=cfg["kernel"]["h_over_dx"])
    if kind == "channel":
        dx = g["width"] / g["resolution"]
        return geometry.channel(g["width"], g["length"], g["resolution"], g["wall_layers"],
                                (margin_over_dx + 1) * dx, g["top_wall_velocity"],
                                staggered="no_slip" in cfg["scene"]["effects"])
    if kind == "tank":
        dx = g["depth"] / g["resolution"]
        return geometry.tank(g["width"], g["depth"], g["height"], g["resolution"],
                             g["wall_layers"], margin_over_dx * dx, g["column_width"],
                             g["lid"])
    raise config_mod.ConfigError(f"scene.geometry: unknown '{kind}'")


def build(cfg: dict, source: str = "") -> Scene:
    dtype_name = cfg["run"]["dtype"]
    enable_float64_if(dtype_name)
    dtype = jnp.float64 if dtype_name == "float64" else jnp.float32
    dim = cfg["scene"]["dimension"]
    h_over_dx = cfg["kernel"]["h_over_dx"]
    skin_over_dx = cfg["neighbors"]["skin_over_dx"]
    try:
        layout = _layout(cfg, margin_over_dx=h_over_dx + skin_over_dx + 1.0,
                         reach_over_dx=h_over_dx + skin_over_dx)
    except ValueError as exc:
        raise config_mod.ConfigError(f"[geometry]: {exc}") from None
    if layout.n == 0 or not np.any(layout.kind == Kind.FLUID):
        raise config_mod.ConfigError("geometry.resolution: the scene has no fluid particles")
    dx = layout.dx
    h = h_over_dx * dx
    for axis, (periodic, side) in enumerate(zip(layout.domain.periodic, layout.domain.box,
                                                 strict=True)):
        if periodic and side < 2 * h * (1 - 1e-9):
            key = "geometry.size" if cfg["scene"]["geometry"] == "periodic_box" else \
                "geometry.length"
            raise config_mod.ConfigError(
                f"{key}: the periodic length {side:g} m along axis {axis} is shorter than "
                f"twice the kernel support, 2 h = {2 * h:g} m; a pair would see two images")
    fl = cfg["fluid"]
    tcfg = cfg["time"]
    dt_floor = tcfg["dt_floor"]
    if dt_floor is None:
        dt_floor = 1e-2 * tcfg["cfl_acoustic"] * tcfg["length_factor"] * h / fl["c0"]
    spec = Spec(
        dim=dim,
        dx=dx,
        h=h,
        effects=frozenset(cfg["scene"]["effects"]),
        domain=layout.domain,
        neighbors=NeighborSpec(
            cutoff=h,
            skin=skin_over_dx * dx,
            capacity_multiplier=cfg["neighbors"]["capacity_multiplier"],
            blocked=cfg["neighbors"]["blocked"],
            block_rows=cfg["neighbors"]["block_rows"],
            format=cfg["neighbors"]["format"],
        ),
        time=TimeSpec(
            scheme=tcfg["scheme"],
            cfl_force=tcfg["cfl_force"],
            cfl_acoustic=tcfg["cfl_acoustic"],
            length_factor=tcfg["length_factor"],
            euler_every=tcfg["euler_every"],
            fixed_dt=tcfg["dt"],
            dt_floor=dt_floor,
        ),
        dtype=dtype_name,
        eps_factor=cfg["kernel"]["viscous_eps"],
        open=_open_spec(cfg, layout),
        wall_rows=(int(np.sum(layout.kind == Kind.WALL))
                   if "walls" in cfg["scene"]["effects"] else 0),
        wall_surface=(Containment(**layout.wall_surface)
                      if "no_slip" in cfg["scene"]["effects"] and layout.wall_surface
                      and cfg["walls"]["extrapolation"] == "distance" else None),
        wall_pressure=cfg["walls"]["pressure"],
    )
    params = Params.create(
        dim=dim,
        dtype=dtype,
        rho0=fl["rho0"],
        c0=fl["c0"],
        gamma=fl["gamma"],
        nu=fl["nu"],
        v_max=fl["v_max"],
        background_pressure=fl["background_pressure"],
        shift_beta=cfg["shifting"]["beta"],
        body_force=fl["body_force"],
        inlet_velocity=cfg["open"]["inlet_velocity"],
        diffusion_delta=cfg["diffusion"]["delta"],
        artificial_stress=cfg["artificial_stress"]["epsilon"],
        **les_params(cfg),
    )
    particles = _initial_particles(cfg, layout, dtype)
    # walls last, so that the rates give their rows only what walls need (Spec.wall_rows)
    order = np.argsort(layout.kind == Kind.WALL, kind="stable")
    layout = _reordered(layout, order)
    particles = jax.tree.map(lambda a: a[order], particles)
    if spec.open is not None:
        particles = open_boundary.impose_inflow(spec, params, particles)
    stations = None
    if cfg["scene"]["geometry"] == "pipe_bend":
        d = cfg["diagnostics"]
        radius = h if d["sample_radius"] is None else d["sample_radius"] * dx
        stations = diagnostics.StationSpec.for_bend(
            layout.open.containment["bend"], d["grid"], radius, dx, d["spinup"],
            d["sample_every"])
    return Scene(cfg, spec, params, particles, layout, source, stations)


def _reordered(layout: geometry.Layout, order) -> geometry.Layout:
    """The layout with its particle slots permuted (``order`` a permutation of 0..N-1)."""
    def take(a):
        return None if a is None else a[order]
    return dataclasses.replace(layout, position=take(layout.position), kind=take(layout.kind),
                               velocity=take(layout.velocity), volume=take(layout.volume),
                               flow_direction=take(layout.flow_direction))


def les_params(cfg: dict) -> dict:
    """C_s, C_I, filter factor and shear factor of the chosen ``les.model``."""
    les = cfg["les"]
    if les["model"] == "dualsphysics":
        ci, filt, shear = 0.0066, 1.0 / (3.0**0.5 * cfg["kernel"]["h_over_dx"]), 2.0 / 3.0
    else:
        ci, filt, shear = 0.00066, 1.0, 1.0
    ci = ci if les["ci"] is None else les["ci"]
    filt = filt if les["filter"] is None else les["filter"]
    return dict(les_cs=les["cs"], les_ci=ci, les_filter=filt, les_shear=shear)


def _open_spec(cfg: dict, layout: geometry.Layout) -> OpenSpec | None:
    o = layout.open
    if o is None:
        return None
    dim = len(o.inlet_point)
    axis = (1.0,) + (0.0,) * (dim - 1)
    return OpenSpec(
        inlet_point=o.inlet_point,
        inlet_normal=o.inlet_normal or axis,
        outlet_point=o.outlet_point,
        outlet_normal=o.outlet_normal or axis,
        zone_length=o.zone_length,
        diameter=o.diameter,
        parking_origin=o.parking_origin,
        parking_spacing=o.parking_spacing,
        parking_counts=o.parking_counts,
        containment=Containment(**o.containment),
        profile=tuple(tuple(pair) for pair in cfg["open"]["profile"]),
        outflow=cfg["open"]["outflow"],
        outflow_axial=cfg["open"]["outflow_axial"],
        outflow_capacity=(cfg["open"]["outflow_capacity"]
                          or 2 * o.zone_count + 16),
        outflow_relaxation=cfg["open"]["outflow_relaxation"],
        relaxation_length=float(np.linalg.norm(np.subtract(o.outlet_point, o.inlet_point))),
        inflow_density=cfg["open"]["inflow_density"],
        inflow_slab=cfg["kernel"]["h_over_dx"] * layout.dx,
        shift_margin=cfg["open"]["shift_margin"] * cfg["kernel"]["h_over_dx"] * layout.dx,
    )


def _initial_particles(cfg: dict, layout: geometry.Layout, dtype) -> Particles:
    init = cfg["initial"]
    fl = cfg["fluid"]
    pos = layout.position.copy()
    vel = layout.velocity.copy()
    fluid = layout.kind == Kind.FLUID
    dim = pos.shape[1]
    if init["jitter"] > 0:
        rng = np.random.default_rng(init["seed"])
        noise = rng.uniform(-1, 1, size=pos.shape) * init["jitter"] * layout.dx
        pos[fluid] += noise[fluid]
        box = np.asarray(layout.domain.box)
        per = np.asarray(layout.domain.periodic)
        pos[:, per] = np.mod(pos[:, per], box[per])
    U = init["amplitude"]
    if init["velocity"] == "taylor_green":
        if dim != 2:
            raise config_mod.ConfigError("initial.velocity: taylor_green is 2D (dimension = 2)")
        L = layout.domain.box[0]
        kx, ky = 2 * np.pi * pos[:, 0] / L, 2 * np.pi * pos[:, 1] / L
        vel[:, 0] = -U * np.cos(kx) * np.sin(ky)
        vel[:, 1] = U * np.sin(kx) * np.cos(ky)
    elif init["velocity"] == "shear_wave":
        if cfg["scene"]["geometry"] != "periodic_box":
            raise config_mod.ConfigError("initial.velocity: shear_wave needs geometry "
                                         "'periodic_box'")
        vel[:, 0] = U * np.sin(2 * np.pi * pos[:, 1] / layout.domain.box[1])
    elif init["velocity"] == "uniform":
        moving = fluid | (layout.kind == Kind.OUTFLOW)
        if layout.flow_direction is None:
            vel[moving, 0] = U
        else:  # along the local pipe axis (bend)
            vel[moving] = U * layout.flow_direction[moving]
    rho = np.full(len(pos), fl["rho0"])
    if init["velocity"] == "taylor_green" and init["pressure"]:
        # the exact solution's pressure at t = 0: p = -rho0 U^2 (cos 2kx + cos 2ky) / 4
        p0 = -0.25 * fl["rho0"] * U**2 * (np.cos(2 * kx) + np.cos(2 * ky))
        rho = np.asarray(eos.density_from_pressure(p0, fl["rho0"], fl["c0"], fl["gamma"]))
    if init["hydrostatic"]:
        g = -(fl["body_force"] or [0.0] * dim)[-1]
        surface = layout.wall_plane["surface"]
        depth = np.clip(surface - pos[:, -1], 0.0, None)
        rho = np.asarray(eos.density_from_pressure(fl["rho0"] * g * depth, fl["rho0"], fl["c0"],
                                                   fl["gamma"]))
    volume = layout.volume if layout.volume is not None else np.full(len(pos), layout.dx**dim)
    mass = fl["rho0"] * volume
    return Particles(
        position=jnp.asarray(pos, dtype),
        velocity=jnp.asarray(vel, dtype),
        density=jnp.asarray(rho, dtype),
        mass=jnp.asarray(mass, dtype),
        kind=jnp.asarray(layout.kind, jnp.int32),
    )
