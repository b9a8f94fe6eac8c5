"""Station diagnostics of the bend (section 3 of the seed paper), accumulated on device.

At each measuring plane (``sphjax.bend.STATIONS``) the fluid is sampled on an M x M grid
of nodes spanning the pipe section (node spacing D/M, M odd so one row and one column
run along the horizontal and the vertical diameter). A node's value is the Shepard
interpolant of the fluid particles within the kernel support,

    f(x_n) = sum_j V_j f_j W(|x_n - x_j|) / sum_j V_j W(|x_n - x_j|),   V_j = m_j / rho_j,

computed by *depositing* each particle onto the (2K + 1)^2 nodes around it (K = ceil(h
M / D)), so the cost is linear in N and no neighbour search is needed. Sampled are the
velocity in the station frame (streamwise t, outer n, vertical z) and, at the wall taps
(radius D/2 - dx/2, azimuths ``bend.CP_AZIMUTHS``), the pressure.

Time statistics (eqs. 27-30) are running sums over samples taken every
``sample_every`` steps once t >= ``spinup``: sum v, sum v_t^2, sum p_wall and the sample
count. No per-step storage; the sums are part of the scan carry and differentiable.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import PartitionSpec

from sphjax import bend as bend_mod
from sphjax import eos, kernels
from sphjax.safe import safe_divide, safe_sqrt
from sphjax.sharding import AXIS, row_devices
from sphjax.state import Kind, Params, SimState


@dataclasses.dataclass(frozen=True)
class StationSpec:
    """Static description of the measuring planes (hashable; baked into the scan).

    names: station names.  points, tangents, outers: (S, 3) centreline point, tangent
    and in-plane outer normal of each plane.  diameter: D (m).  grid: M (odd).
    h: sampling kernel support (m).  tap_radius: radius of the wall taps (m).
    spinup: samples start at t >= spinup (s).  sample_every: steps between samples.
    arc: centreline distance of each plane from the bend inlet (m; upstream < 0).
    """

    names: tuple[str, ...]
    points: tuple[tuple[float, ...], ...]
    tangents: tuple[tuple[float, ...], ...]
    outers: tuple[tuple[float, ...], ...]
    diameter: float
    grid: int
    h: float
    tap_radius: float
    spinup: float = 0.0
    sample_every: int = 10
    arc: tuple[float, ...] = ()

    @classmethod
    def for_bend(cls, b: bend_mod.Bend, grid: int, h: float, dx: float, spinup: float,
                 sample_every: int, names=tuple(bend_mod.STATIONS)) -> StationSpec:
        if grid % 2 == 0:
            raise ValueError(f"grid must be odd (a node row on each diameter), got {grid}")
        frames = [b.frame(b.station_s(n)) for n in names]
        as_t = lambda v: tuple(float(x) for x in v)  # noqa: E731
        return cls(tuple(names), tuple(as_t(f[0]) for f in frames),
                   tuple(as_t(f[1]) for f in frames), tuple(as_t(f[2]) for f in frames),
                   float(b.diameter), int(grid), float(h), float(b.diameter / 2 - dx / 2),
                   float(spinup), int(sample_every),
                   tuple(float(b.station_s(n)) for n in names))

    @property
    def nodes(self) -> np.ndarray:
        """(M,) node coordinates across the section in units of D, -0.5 .. 0.5."""
        return -0.5 + (np.arange(self.grid) + 0.5) / self.grid

    def index(self, name: str) -> int:
        return self.names.index(name)


class Accumulators(NamedTuple):
    """Running sums. count: samples taken.  velocity: (S, 3, M, M) sum of the sampled
    velocity in the station frame (t, n, z).  streamwise_sq: (S, M, M) sum of v_t^2.
    coverage: (S, M, M) sum of the Shepard denominator (0 where no fluid reached the
    node).  wall_pressure: (S, A) sum of the tap pressures (Pa)."""

    count: jax.Array
    velocity: jax.Array
    streamwise_sq: jax.Array
    coverage: jax.Array
    wall_pressure: jax.Array

    @classmethod
    def zeros(cls, st: StationSpec, dtype=jnp.float32) -> Accumulators:
        S, M, A = len(st.names), st.grid, len(bend_mod.CP_AZIMUTHS)
        return cls(jnp.zeros((), dtype), jnp.zeros((S, 3, M, M), dtype),
                   jnp.zeros((S, M, M), dtype), jnp.zeros((S, M, M), dtype),
                   jnp.zeros((S, A), dtype))


#: particles one block of the station sampling deposits at once. A particle reaches
#: (2K + 1)^2 nodes (81 on the bend configs' grids), so depositing every particle at
#: once held (N, 81) temporaries: about 2 KB a particle, 7.8 GiB for the paper's 4.06 M
#: bend, more than the whole step (``tests/test_bend.py`` bounds the blocked sample's).
#: A block holds them for this many particles; a block with no fluid within h of a
#: station skips that station (``lax.cond``).
STATION_BLOCK = 16_384


def _grid_sums(st: StationSpec, point, tangent, outer, pos, vel, vol, fluid):
    """The Shepard sums of one station over some particles: the numerator (M * M, 3) of
    the frame velocity and the denominator (M * M,)."""
    M, D, h = st.grid, st.diameter, st.h
    g = D / M
    K = math.ceil(h / g)
    ez = jnp.asarray([0.0, 0.0, 1.0], pos.dtype)
    rel = pos - point
    s, u, w = rel @ tangent, rel @ outer, rel @ ez
    near = fluid & (jnp.abs(s) < h)
    offs = jnp.arange(-K, K + 1)
    iu = jnp.floor((u + D / 2) / g).astype(jnp.int32)[:, None] + offs  # (B, 2K+1)
    iw = jnp.floor((w + D / 2) / g).astype(jnp.int32)[:, None] + offs
    du = u[:, None] - ((iu + 0.5) * g - D / 2)
    dw = w[:, None] - ((iw + 0.5) * g - D / 2)
    r2 = s[:, None, None] ** 2 + du[:, :, None] ** 2 + dw[:, None, :] ** 2
    inside = ((iu >= 0) & (iu < M))[:, :, None] & ((iw >= 0) & (iw < M))[:, None, :]
    weight = jnp.where(near[:, None, None] & inside,
                       vol[:, None, None] * kernels.w(safe_sqrt(r2), h, 3), 0.0)
    flat = (jnp.clip(iu, 0, M - 1)[:, :, None] * M + jnp.clip(iw, 0, M - 1)[:, None, :])
    flat = flat.reshape(-1)
    frame_v = jnp.stack([vel @ tangent, vel @ outer, vel @ ez], axis=-1)  # (B, 3)
    contrib = (weight[..., None] * frame_v[:, None, None, :]).reshape(-1, 3)
    den = jnp.zeros(M * M, pos.dtype).at[flat].add(weight.reshape(-1))
    num = jnp.zeros((M * M, 3), pos.dtype).at[flat].add(contrib)
    return num, den


def _tap_sums(st: StationSpec, point, outer, pos, vol, pressure, fluid):
    """The Shepard sums of the pressure at one station's wall taps over some particles:
    the numerator (A,) and the denominator (A,)."""
    ez = jnp.asarray([0.0, 0.0, 1.0], pos.dtype)
    az = jnp.asarray(np.radians(bend_mod.CP_AZIMUTHS), pos.dtype)
    dirs = (-jnp.cos(az)[:, None] * outer[None, :] + jnp.sin(az)[:, None] * ez[None, :])
    taps = point + st.tap_radius * dirs  # (A, 3)
    r2 = jnp.sum((taps[:, None, :] - pos[None, :, :]) ** 2, axis=-1)
    weight = jnp.where(fluid[None, :], vol[None, :] * kernels.w(safe_sqrt(r2), st.h, 3), 0.0)
    return weight @ pressure, jnp.sum(weight, axis=1)


def sample(st: StationSpec, params: Params, particles, block: int = STATION_BLOCK):
    """One sample: (velocity (S, 3, M, M), coverage (S, M, M), wall pressure (S, A)).

    The particles are deposited ``block`` at a time (``STATION_BLOCK``), so the
    temporaries do not grow with N, nor, as each block is recomputed for a gradient
    (``jax.checkpoint``), those of its gradient; the sums are those of every particle
    at once, in another order. A station skips a block with no fluid within h of its
    plane: every node and tap lies in the plane, so no particle of that block reaches
    one. On several devices (``sphjax.sharding``; D dividing N) each device deposits
    the particles it holds and the sums are added over the devices."""
    dtype = particles.position.dtype
    n = particles.position.shape[0]
    columns = (particles.position, particles.velocity,
               particles.mass / particles.density,
               eos.pressure(particles.density, params), particles.kind == Kind.FLUID)
    d = row_devices()
    if d == 1 or n % d:
        sums = _sums(st, columns, block, dtype)
    else:
        def local(*columns):
            return jax.lax.psum(_sums(st, columns, block, dtype, varying=True), AXIS)

        sums = jax.shard_map(local, in_specs=(PartitionSpec(AXIS),) * len(columns),
                             out_specs=PartitionSpec())(*columns)
    M = st.grid
    vel_grid = jnp.stack([safe_divide(num, den[:, None]).T.reshape(3, M, M)
                          for num, den, _, _ in sums])
    coverage = jnp.stack([den.reshape(M, M) for _, den, _, _ in sums])
    taps = jnp.stack([safe_divide(tnum, tden) for _, _, tnum, tden in sums])
    return vel_grid, coverage, taps


def _sums(st: StationSpec, columns, block: int, dtype, varying: bool = False):
    """Each station's (grid numerator, grid denominator, tap numerator, tap denominator)
    over the particles of ``columns`` (position, velocity, volume, pressure, fluid),
    ``block`` at a time. ``varying``: inside a ``shard_map``, each device's own sums."""
    pos = columns[0]
    n = pos.shape[0]
    frames = [tuple(jnp.asarray(v, dtype) for v in f)
              for f in zip(st.points, st.tangents, st.outers, strict=True)]
    M, A = st.grid, len(bend_mod.CP_AZIMUTHS)
    b = max(min(int(block), n), 1)
    n_blocks = -(-n // b)

    def body(i, sums):
        # the last block is shifted back to end at the last particle; the rows it shares
        # with the block before are masked out
        start = jnp.minimum(i * b, n - b)
        fresh = start + jnp.arange(b) >= i * b
        p, v, vo, pr, f = (jax.lax.dynamic_slice_in_dim(a, start, b) for a in columns)
        f = f & fresh
        out = []
        for (point, tangent, outer), acc in zip(frames, sums, strict=True):

            def add(acc, point=point, tangent=tangent, outer=outer):
                num, den = _grid_sums(st, point, tangent, outer, p, v, vo, f)
                tnum, tden = _tap_sums(st, point, outer, p, vo, pr, f)
                return acc[0] + num, acc[1] + den, acc[2] + tnum, acc[3] + tden

            close = jnp.any(f & (jnp.abs((p - point) @ tangent) < st.h))
            out.append(jax.lax.cond(close, add, lambda acc: acc, acc))
        return out

    zero = [(jnp.zeros((M * M, 3), dtype), jnp.zeros(M * M, dtype), jnp.zeros(A, dtype),
             jnp.zeros(A, dtype)) for _ in frames]
    if varying:  # the loop's sums differ between devices
        zero = jax.tree.map(lambda a: jax.lax.pcast(a, (AXIS,), to="varying"), zero)
    # a gradient recomputes each block's deposit rather than keeping it for every block
    return jax.lax.fori_loop(0, n_blocks, jax.checkpoint(body), zero)


def make_observer(st: StationSpec):
    """``observe(params, state, acc) -> acc``: add one sample if t >= spinup."""

    def add(params: Params, state: SimState, acc: Accumulators) -> Accumulators:
        v, den, p = sample(st, params, state.particles)
        return Accumulators(
            count=acc.count + 1,
            velocity=acc.velocity + v,
            streamwise_sq=acc.streamwise_sq + v[:, 0] ** 2,
            coverage=acc.coverage + den,
            wall_pressure=acc.wall_pressure + p,
        )

    def observe(params: Params, state: SimState, acc: Accumulators) -> Accumulators:
        # before the spin-up nothing is sampled (a cond, not a multiply by 0)
        return jax.lax.cond(state.time >= st.spinup, add, lambda _p, _s, a: a,
                            params, state, acc)

    return observe


@dataclasses.dataclass
class Statistics:
    """Time statistics of a run, normalised (numpy). Shapes: S stations, M nodes.

    mean: (S, 3, M, M) mean velocity / v_B in the station frame (t, n, z); NaN outside
    the pipe.  rms: (S, M, M) streamwise v'_rms / v_B (eqs. 28-30).
    cp: (S, A) wall pressure coefficient (eq. 26), p_ref = mean of the taps at S1.
    samples: number of samples.  nodes: (M,) node coordinates / D.
    """

    names: tuple[str, ...]
    nodes: np.ndarray
    mean: np.ndarray
    rms: np.ndarray
    cp: np.ndarray
    samples: int

    def profile(self, station: str, direction: str):
        """(r/D, v/v_B, v_rms/v_B) along the horizontal (inner -> outer wall) or vertical
        (bottom -> top) diameter."""
        k = self.names.index(station)
        c = len(self.nodes) // 2
        if direction == "horizontal":
            return self.nodes, self.mean[k, 0, :, c], self.rms[k, :, c]
        if direction == "vertical":
            return self.nodes, self.mean[k, 0, c, :], self.rms[k, c, :]
        raise ValueError(f"direction must be 'horizontal' or 'vertical', got {direction!r}")


def statistics(st: StationSpec, acc: Accumulators, v_bulk: float, rho0: float) -> Statistics:
    """Means, rms and Cp from the running sums (host side)."""
    a = jax.tree.map(np.asarray, acc)
    n = float(a.count)
    if n == 0:
        raise ValueError("no samples were taken: the run ended before diagnostics.spinup")
    mean = a.velocity / n / v_bulk
    var = np.maximum(a.streamwise_sq / n - (a.velocity[:, 0] / n) ** 2, 0.0)
    rms = np.sqrt(var) / v_bulk
    x = st.nodes
    outside = (x[:, None] ** 2 + x[None, :] ** 2 > 0.25) | (a.coverage <= 0)
    mean = np.where(outside[:, None], np.nan, mean)
    rms = np.where(outside, np.nan, rms)
    p = a.wall_pressure / n
    cp = np.full_like(p, np.nan)
    if "S1" in st.names:
        p_ref = p[st.index("S1")].mean()
        cp = 2.0 * (p - p_ref) / (rho0 * v_bulk**2)
    return Statistics(st.names, x, mean, rms, cp, int(n))
