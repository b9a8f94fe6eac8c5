"""Runs over several devices: the rows of the neighbour list split over a device mesh.

A run with ``run.devices = D`` (``Runner(devices=D)``, or ``with on(D):`` around
``simulate`` and its gradients) traces the same step as a one-device run, under a mesh
of D devices with one axis, ``AXIS``. The strategy (``sphjax.physics.strategy``) puts
one constraint on the list it walks: its rows are split over that axis
(``split_rows``), or, for blocked rates, each device walks the rows it holds
(``strategy.by_local_rows``; ``by_local_blocks_once`` for a list with each pair once,
whose sums are added over the devices once a pass). XLA's SPMD
partitioner does the rest: each device evaluates the pairs of its N / D rows, the
per-pair temporaries (most of a step's memory) are divided by D, and the per-particle
columns a device's pairs read are gathered from the others by collectives XLA
inserts. In cell order (``neighbors.reorder``) a device's
rows are a slab of space.

Where the walls have rows of their own and blocked rates walk the list
(``row_layout``), the list's rows are laid out by device (``RowLayout``): each device
holds its share of the mobile rows and then of the wall rows, so each walks as many of
each as any other; the list records the layout (``neighbors.row_order``), and
checkpoints hold its rows by slot.

A list with each pair once (the periodic boxes') allocated on the mesh has a halo
(``cell_list.OnceWidths``): no row lists a neighbour farther than that many slots from
its own (``slot_reach``), so each device reads only its own slots' columns and a window
of its neighbouring devices' (``halo_fits``; collective permutes in
``strategy.by_local_blocks_once``), and sends the sums at the window's halo slots back.
A rebuild or a reordering that lists a neighbour beyond the halo overflows, and the
host re-allocates with it doubled. Elsewhere (lists with both ends: the bends; once
lists without a halo that fits, or where D does not divide N) the per-particle columns
(positions, velocities, densities, a few floats a particle) are all-gathered where the
pairs read them, so that part of the memory and the traffic grows with N, not N / D;
and so, everywhere, does the rebuild's sorted order (docs/multi_device.md).

Every effect, guard, diagnostic and gradient of a one-device run is there, the same to
round-off (the sums are added in another order; a maximum tied between two devices
shares its gradient differently); the states, snapshots and checkpoints are global
arrays in the original slot order, so a run may resume on another device count.

Over several processes (hosts; ``initialize``, ``sphjax run --distributed``) the mesh
holds every process's devices and the step is the same; what differs is the host side:
outputs are gathered whole on each process (``to_host``) and the first writes them
(``is_lead``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import operator
import warnings

import jax
import numpy as np
from jax.sharding import Mesh, PartitionSpec

#: the mesh axis the list's rows are split over
AXIS = "particles"


def initialize(coordinator: str | None = None, processes: int | None = None,
               process_id: int | None = None) -> None:
    """Join a run over several processes (``jax.distributed.initialize``): one process a
    host, or a GPU, every one running the same ``sphjax run`` command. Without arguments
    JAX reads them from the cluster's environment (SLURM, and the others it detects). Must come
    before anything else touches JAX's devices. A CPU process exchanges its arrays with
    the others through Gloo (JAX's own CPU collectives)."""
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address=coordinator, num_processes=processes,
                               process_id=process_id)


def process_count() -> int:
    """Processes of this run (1 unless ``initialize`` joined several)."""
    return jax.process_count()


def process_index() -> int:
    """This process's number in a run over several (0 for the first, or the only one)."""
    return jax.process_index()


def is_lead() -> bool:
    """Whether this process writes a run's outputs: the first of several, or the only
    one. The others take part in gathering every output (``to_host``) and write none."""
    return process_index() == 0


#: the most bytes of an array ``to_host`` replicates on the devices at once: a split
#: array is gathered in pieces of rows no larger, each within one device's rows (a
#: whole neighbour list at 16 M particles, 17 GB, would not fit beside the run on each
#: device)
GATHER_PIECE_BYTES = 1 << 28


def to_host(tree):
    """``tree`` with every array that lives partly on other processes' devices gathered
    into a NumPy array on each process (every process must call it, in the same order);
    the rest unchanged. The identity in a one-process run. A split array is gathered in
    pieces of at most ``GATHER_PIECE_BYTES``, each within one device's rows
    (``pieces``): a piece that straddled two devices' rows would be assembled from
    shard-sized exchanges."""
    if jax.process_count() == 1:
        return tree
    from jax.experimental import multihost_utils
    from jax.sharding import NamedSharding

    def get(a):
        if not isinstance(a, jax.Array) or a.is_fully_addressable:
            return a
        if a.is_fully_replicated:  # every process holds it whole
            return np.asarray(a.addressable_data(0))
        if a.ndim == 0 or not isinstance(a.sharding, NamedSharding):
            return np.asarray(multihost_utils.process_allgather(a, tiled=True))
        whole = NamedSharding(a.sharding.mesh, PartitionSpec())
        out = np.empty(a.shape, a.dtype)
        for lo, hi in pieces(a):
            out[lo:hi] = np.asarray(rows_on_every_device(a, lo, hi, whole).addressable_data(0))
        return out

    return jax.tree.map(get, tree)


def pieces(a, limit: int | None = None) -> list[tuple[int, int]]:
    """The row ranges ``to_host`` gathers ``a`` in: at most ``limit`` bytes
    (``GATHER_PIECE_BYTES``) each, none across a boundary between devices' rows."""
    limit = GATHER_PIECE_BYTES if limit is None else limit
    row_bytes = a.dtype.itemsize * int(np.prod(a.shape[1:], dtype=np.int64))
    step = max(1, limit // max(row_bytes, 1))
    starts = {index[0].start or 0 for index in a.sharding.devices_indices_map(a.shape).values()}
    bounds = sorted(starts | {a.shape[0]})
    return [(s, min(s + step, hi)) for lo, hi in zip(bounds, bounds[1:], strict=False)
            for s in range(lo, hi, step)]


@functools.partial(jax.jit, static_argnums=(1, 2, 3))
def rows_on_every_device(a, lo: int, hi: int, whole):
    """Rows ``lo .. hi - 1`` of ``a``, whole on every device (``whole``: a replicated
    sharding); bounds fixed at compile time, so only those rows move."""
    return jax.lax.with_sharding_constraint(jax.lax.slice_in_dim(a, lo, hi), whole)


def all_agree(ok: bool) -> bool:
    """Whether ``ok`` holds on every process of the run (``ok`` itself with one): every
    process must call it. A check that fails on one process must stop them all, or the
    others would wait for it at their next collective."""
    if jax.process_count() == 1:
        return bool(ok)
    from jax.experimental import multihost_utils

    return bool(np.all(multihost_utils.process_allgather(np.asarray(bool(ok)))))


def device_count(value, available: int | None = None) -> int:
    """The number of devices ``run.devices`` asks for: a positive integer or ``"all"``
    (every device JAX sees). Raises ``ConfigError`` naming the key when it is neither,
    asks for more devices than there are, or, with several processes
    (``jax.distributed``), fewer than all of theirs."""
    from sphjax.config import ConfigError

    available = jax.device_count() if available is None else available
    if value == "all":
        return available
    try:
        count = -1 if isinstance(value, bool) else operator.index(value)
    except TypeError:
        count = -1
    if count < 1:
        raise ConfigError(f"run.devices: {value!r}; accepted: a positive integer or \"all\"")
    if count > available:
        raise ConfigError(
            f"run.devices: {count} devices asked, {available} available "
            f"({jax.default_backend()}); on a CPU, set XLA_FLAGS="
            f"--xla_force_host_platform_device_count={count} before JAX starts")
    if jax.process_count() > 1 and count != available:
        raise ConfigError(f"run.devices: {count} of {available} devices over "
                          f"{jax.process_count()} processes; several processes need them "
                          "all (\"all\")")
    return count


def warn_unsplit(spec, devices: int) -> None:
    """Warn that a run over several devices will not split its work: only dense lists
    are split, and only the sorted-cell build divides its blocks."""
    nb = spec.neighbors
    if devices > 1 and nb.format != "dense":
        warnings.warn("run.devices: a sparse list is not split over the devices; every "
                      "device does all the work (use neighbors.format = \"dense\")",
                      stacklevel=3)
    elif devices > 1 and nb.build != "cells":
        warnings.warn("run.devices: jax-md's build (neighbors.build = \"jax_md\") is not "
                      "split over the devices; the rates are", stacklevel=3)


def warn_uneven(n: int, devices: int, open_scene: bool, reservoir: int | None = None,
                resolutions=None, available: int | None = None) -> None:
    """Warn that ``devices`` do not divide the ``n`` particles, so the state and the list
    are held whole on every device (JAX places only even splits): its memory does not
    fall with the device count. The fix named: for an open scene, its reservoir
    (``open.reservoir``; ``reservoir``: its size at the start of a new run, None where
    unknown or resumed) can take the slots that make the count divisible; for a closed
    scene, another resolution (``resolutions``: the ``(resolution, particles)`` pairs of
    ``scene.even_resolutions``, None where not looked for). A resumed run's and a closed
    scene's warning also names the device counts up to ``available`` (JAX's count by
    default) that divide ``n``."""
    if devices <= 1 or n % devices == 0:
        return
    pad = -n % devices
    spots = "and open.parking_spots, if set, to at least the new reservoir"
    available = jax.device_count() if available is None else available
    counts = [d for d in range(1, max(available, devices) + 1) if n % d == 0]
    fewer = "1 device" if len(counts) == 1 else (
        ", ".join(map(str, counts[:-1])) + f" or {counts[-1]} devices, which divide it")
    if not open_scene:
        if resolutions:
            named = " or ".join(f"{r} ({m:,} particles)" for r, m in resolutions)
            fix = f"for a new run, set geometry.resolution = {named}"
        elif resolutions is not None:  # looked for, and none near gives such a count
            fix = ("no geometry.resolution near it gives a particle count that the "
                   "devices divide (another size may)")
        else:
            fix = ("for a new run, choose a resolution that the devices divide "
                   "(sphjax.scene.even_resolutions names the nearest)")
        fix += f"; or run on {fewer}"
    elif reservoir is None:  # a resumed run: its checkpoint holds its own count
        fix = (f"resume on {fewer}; or, for a new run, raise open.reservoir by {pad} parked "
               f"slots, {spots} (a checkpoint resumes only into a scene of its own particle "
               "count)")
    else:
        fix = (f"set open.reservoir = {reservoir + pad} (it is {reservoir}), {spots}; or, "
               f"with open.reservoir unset, build the scene with run.devices = {devices}, "
               "which raises the default reservoir so where open.parking_spots is unset "
               "or has room")
    warnings.warn(f"run.devices: {devices} devices do not divide the {n:,} particles, so "
                  f"the state and the list are held whole on every device; {fix}",
                  stacklevel=3)


def mesh_for(devices) -> Mesh | None:
    """A one-axis mesh (``AXIS``) of the first ``devices`` devices, None for one."""
    count = device_count(devices)
    if count == 1:
        return None
    return Mesh(np.asarray(jax.devices()[:count]), (AXIS,))


def using(mesh: Mesh | None):
    """The context that traces and runs under ``mesh`` (nothing for None)."""
    return contextlib.nullcontext() if mesh is None else jax.set_mesh(mesh)


def on(devices):
    """``with sharding.on(4): ...``: trace and run ``simulate`` (and its gradients) with
    the list's rows split over 4 devices."""
    return using(mesh_for(devices))


def split_rows(x):
    """``x`` with its leading axis (rows of the list, or particles) split over the
    current mesh's ``AXIS``; ``x`` unchanged outside such a mesh. The split need not be
    even: the partitioner pads the last device's share."""
    mesh = jax.sharding.get_abstract_mesh()
    if AXIS not in mesh.axis_names or mesh.shape[AXIS] == 1:
        return x
    return jax.lax.with_sharding_constraint(
        x, PartitionSpec(AXIS, *([None] * (x.ndim - 1))))



def row_devices() -> int:
    """Devices the current mesh splits rows over (1 outside such a mesh)."""
    mesh = jax.sharding.get_abstract_mesh()
    return int(mesh.shape[AXIS]) if AXIS in mesh.axis_names else 1


@dataclasses.dataclass(frozen=True)
class RowLayout:
    """The list's rows over ``d`` devices when a scene has wall rows of their own: each
    device's N / d rows are its share of the mobile rows and then its share of the wall
    rows, every share within one row of the others, so that each device walks as many
    mobile rows and as many wall rows as any other. The state keeps its slots (mobile
    ``0 .. m - 1``, walls ``m .. n - 1``); only the list's rows are in this order.

    Share k of the mobile slots is ``mobile_start[k] .. + mobile_rows[k] - 1``, held at
    the device's first ``mobile_rows[k]`` rows; its wall share follows. Every map is
    arithmetic (no table of N entries in the program)."""

    n: int
    m: int
    d: int

    @property
    def local(self) -> int:
        return self.n // self.d

    @property
    def mobile_rows(self) -> np.ndarray:
        q, r = divmod(self.m, self.d)
        return q + (np.arange(self.d) < r)

    @property
    def wall_rows(self) -> np.ndarray:
        return self.local - self.mobile_rows

    @property
    def mobile_start(self) -> np.ndarray:
        return np.concatenate([[0], np.cumsum(self.mobile_rows)[:-1]]).astype(np.int64)

    @property
    def wall_start(self) -> np.ndarray:
        return np.concatenate([[0], np.cumsum(self.wall_rows)[:-1]]).astype(np.int64)

    def rows_of(self, lo: int, count: int | None = None):
        """(begin, end, base), each (d,): the group starting at slot ``lo`` (0, the
        mobile rows, or ``m``, the wall rows; ``count`` its rows, which ``lo`` implies)
        holds device k's local rows ``begin[k] .. end[k] - 1``, local row ``o`` being
        slot ``base[k] + o``."""
        if lo == 0:
            return np.zeros(self.d, np.int64), self.mobile_rows, self.mobile_start
        if lo == self.m:
            return (self.mobile_rows, np.full(self.d, self.local),
                    self.m + self.wall_start - self.mobile_rows)
        raise ValueError(f"slot {lo} starts neither the mobile nor the wall rows of {self}")

    def slot_of_row(self, r, xp=np):
        """The particle slot of list row ``r`` (an integer array)."""
        q, rem = divmod(self.m, self.d)
        k, o = r // self.local, r % self.local
        a = q + (k < rem)  # the device's mobile rows
        mobile_start = k * q + xp.minimum(k, rem)
        wall_start = k * (self.local - q) - xp.minimum(k, rem)
        return xp.where(o < a, mobile_start + o, self.m + wall_start + (o - a))

    def row_of_slot(self, s, xp=np):
        """The list row of particle slot ``s`` (an integer array): ``slot_of_row``'s
        inverse."""
        q, rem = divmod(self.m, self.d)
        big = rem * (q + 1)  # the mobile slots of the devices holding q + 1
        km = xp.where(s < big, s // (q + 1), rem + (s - big) // max(q, 1))
        row_m = km * self.local + (s - (km * q + xp.minimum(km, rem)))
        w = self.local - q  # wall rows of a device holding q mobile rows
        u = s - self.m
        big_w = rem * (w - 1)  # the wall slots of the devices holding w - 1
        kw = xp.where(u < big_w, u // max(w - 1, 1), rem + (u - big_w) // w)
        row_w = kw * self.local + (q + (kw < rem)) + (u - (kw * w - xp.minimum(kw, rem)))
        return xp.where(s < self.m, row_m, row_w)

    def to_slots(self, idx):
        """A (N, K) host list in this layout, its rows back in slot order."""
        return np.asarray(idx)[self.row_of_slot(np.arange(self.n))]

    def from_slots(self, idx):
        """A (N, K) host list in slot order, its rows in this layout."""
        return np.asarray(idx)[self.slot_of_row(np.arange(self.n))]


@dataclasses.dataclass(frozen=True)
class SlotRows:
    """A list's rows in slot order over ``d`` devices that divide its ``n`` rows: device
    k holds rows k n / d .. (k + 1) n / d - 1, so a group of rows may lie on some
    devices only (``rows_of`` as ``RowLayout.rows_of``). How ``cell_list`` has each
    device build its own rows of a list not laid out by device."""

    n: int
    d: int

    def rows_of(self, lo: int, count: int):
        """(begin, end, base), each (d,): slots ``lo .. lo + count - 1`` (``count`` needed:
        unlike ``RowLayout``'s, a group's rows are not implied by its first) are device k's
        local rows ``begin[k] .. end[k] - 1`` (none where equal), local row ``o``
        being slot ``base[k] + o``."""
        local = self.n // self.d
        base = np.arange(self.d, dtype=np.int64) * local
        begin = np.clip(lo - base, 0, local)
        end = np.clip(lo + count - base, 0, local)
        return begin, end, base


#: rows a device reads at a time in ``slot_reach`` (its temporaries are one block's)
REACH_BLOCK = 4096


def slot_reach(idx, rank=None):
    """The farthest any listed neighbour's slot lies from its row's, around the ring of
    slots (N, a padding slot, counts as none): a () int32 of a (N, K) list in slot order;
    with ``rank`` (N,) int32, of the list with slot ``i`` moved to ``rank[i]``. Device
    k's rows k L .. (k + 1) L - 1 (L = N / D) then read only slots within that reach of
    their own (``halo_fits``); in cell order (``neighbors.reorder``) it is about the
    particles of the cell planes one support deep. Each device reads its own rows, in
    blocks of ``REACH_BLOCK``."""
    import jax.numpy as jnp

    from sphjax.neighbors import even_blocks

    n = idx.shape[0]
    d = row_devices()
    d = d if d > 1 and n % d == 0 else 1
    local = n // d
    rows_a_block, n_blocks = even_blocks(local, REACH_BLOCK)

    def reach(idx_l, rank):
        first = jax.lax.axis_index(AXIS).astype(jnp.int32) * local if d > 1 else 0

        def body(i, far):
            at = jnp.minimum(i * rows_a_block, local - rows_a_block).astype(jnp.int32)
            ib = jax.lax.dynamic_slice_in_dim(idx_l, at, rows_a_block, axis=0)
            rows = first + at + jnp.arange(rows_a_block, dtype=jnp.int32)
            if rank is not None:
                ib, rows = jnp.where(ib < n, rank[jnp.minimum(ib, n - 1)], n), rank[rows]
            apart = jnp.abs(ib - rows[:, None])
            apart = jnp.minimum(apart, n - apart)  # around the ring (the periodic seam)
            return jnp.maximum(far, jnp.max(jnp.where(ib < n, apart, 0)))

        zero = jnp.zeros((), jnp.int32)
        if d > 1:
            zero = jax.lax.pcast(zero, (AXIS,), to="varying")
        far = jax.lax.fori_loop(0, n_blocks, body, zero)
        return jax.lax.pmax(far, AXIS) if d > 1 else far

    if d == 1:
        return reach(idx, rank)
    ranks = () if rank is None else (rank,)
    return jax.shard_map(lambda i, *r: reach(i, r[0] if r else None),
                         in_specs=(PartitionSpec(AXIS),) + (PartitionSpec(),) * len(ranks),
                         out_specs=PartitionSpec())(idx, *ranks)


#: the largest share of the particles a device's window (its slots and two halos) may
#: be for the halo to be used: at 0.81 (the 32^3 box on 2 devices) it saved 1 % of a
#: device's memory for 1.15x the step on the CPU (``benchmarks/bench_halo.py``)
WINDOW_SHARE = 0.75


def halo_fits(n: int, d: int, halo: int | None) -> bool:
    """Whether each of ``d`` devices holding ``n`` / d slots of a list in slot order
    reads its rows' neighbours from its own slots and ``halo`` slots of each
    neighbouring device (``strategy.by_local_blocks_once``): the devices divide ``n``,
    the halo lies within one neighbour's slots, and the window of own and halo slots is
    at most ``WINDOW_SHARE`` of the particles (with 2 devices the two halos are the
    other device's two ends)."""
    if halo is None or d < 2 or n % d:
        return False
    local = n // d
    return 0 < halo <= local and local + 2 * halo <= WINDOW_SHARE * n


def row_layout(nspec, n: int, devices: int | None = None) -> RowLayout | None:
    """The ``RowLayout`` of a list of ``n`` rows over ``devices`` (default: the devices
    the current mesh splits rows over, ``row_devices``), or None where its rows are in
    slot order: where rows are walked in blocks by each device (blocked rates, both
    ends: ``strategy.by_local_rows``) and the sorted-cell build gives the walls rows of
    their own (``NeighborSpec.wall_rows``), with a share of each group on every
    device."""
    d = row_devices() if devices is None else int(devices)
    walls = int(nspec.wall_rows)
    if (d == 1 or n % d or nspec.format != "dense" or nspec.build != "cells"
            or not nspec.blocked or nspec.once or not walls):
        return None
    if n - walls < d or walls < 2 * d:
        return None
    return RowLayout(n, n - walls, d)


def map_rows(fn, rows: tuple, shared: tuple = (), maxima: int = 0):
    """``fn(*rows, *shared)`` for per-row arrays ``rows`` (leading axis B), each device
    taking B / D of the rows (``jax.shard_map``) and every device all of the arrays
    ``shared`` (a pytree): the results are per-row arrays split as the rows, except the
    last ``maxima``, scalars reduced by a maximum over the devices. Outside a mesh, or
    when D does not divide B, it is ``fn(*rows, *shared)``."""
    d = row_devices()
    if d == 1 or rows[0].shape[0] % d:
        return fn(*rows, *shared)
    per_row = PartitionSpec(AXIS)

    def local(*args):
        out = fn(*args)
        head, tail = out[:len(out) - maxima], out[len(out) - maxima:]
        return (*head, *(jax.lax.pmax(m, AXIS) for m in tail))

    count = len(jax.eval_shape(fn, *rows, *shared))
    specs = tuple(per_row if i < count - maxima else PartitionSpec() for i in range(count))
    in_specs = (per_row,) * len(rows) + jax.tree.map(lambda _: PartitionSpec(), shared)
    return jax.shard_map(local, in_specs=in_specs, out_specs=specs)(*rows, *shared)


def place(tree, mesh: Mesh | None, n: int | None):
    """The arrays of ``tree`` on ``mesh``: those with ``n`` rows split by rows where the
    devices divide ``n`` (JAX places only even splits), the rest (all for ``n`` None)
    whole on every device. A run places its state and list so before each chunk (a no-op
    once they are), the layout the chunk's outputs have, so that the chunk compiles once."""
    if mesh is None:
        return tree
    from jax.sharding import NamedSharding

    even = n is not None and n % mesh.shape[AXIS] == 0

    def put(a):
        if not isinstance(a, jax.Array | np.ndarray):
            return a
        split = even and a.ndim >= 1 and a.shape[0] == n
        where = NamedSharding(mesh, PartitionSpec(AXIS) if split else PartitionSpec())
        if isinstance(a, np.ndarray):
            # a host array (the same on every process) goes to each device as its own
            # rows: not by way of one device, nor, over several processes, through the
            # whole-array comparison device_put makes between them
            return jax.make_array_from_callback(a.shape, where, lambda index: a[index])
        return jax.device_put(a, where)

    return jax.tree.map(put, tree)
