"""The term protocol: each effect a value, the rates one fold over them.

A term is a small frozen (hashable) dataclass with

* ``stage``: when it runs (``Stage``). Each stage is one pass over the neighbour list and
  may set per-particle ``Fields`` that the later stages read at every neighbour (summed
  density, the walls' pressure and no-slip velocity, the LES stress);
* ``group``: the rows it runs on (``Group``): mobile particles, wall rows, or the
  outflow particles, whose rates it replaces;
* ``pair(ctx, params) -> Contribution``: its sums over the rows of ``ctx``
  (``sphjax.physics.context.PairContext``), one signature for every term. Fields a term
  does not touch stay ``None`` (absent), not zero;
* ``post(params, rows, contribution) -> contribution`` (optional): a per-particle step
  on the mobile rows' summed result (a body force, prescribed kinds).

``terms_for(spec)`` derives the tuple from the scene (``Spec.terms``); a term the scene
does not call for is not in the tuple, so it is never traced. How rows are laid out
(dense, sparse or blocked lists, wall and outflow row groups) is
``sphjax.physics.strategy``'s business; no term knows about it.

Adding an effect: write its term class next to its physics, add it in ``terms_for``
under the effect's name, and give the effect its config keys (``sphjax.config``).
"""

from __future__ import annotations

import dataclasses
import enum
from typing import TYPE_CHECKING, ClassVar, NamedTuple

import jax
import jax.numpy as jnp

if TYPE_CHECKING:
    from sphjax.physics.context import PairContext
    from sphjax.spec import Spec
    from sphjax.state import Params, Particles


class Stage(enum.IntEnum):
    """Passes over the neighbour list, in order; each reads the fields the earlier set."""

    DENSITY = 0  # the kernel-sum density (then the equation of state)
    WALLS = 1  # the walls' pressure, no-slip velocity and eq. 9
    GRADIENT = 2  # the LES velocity gradient, hence the sub-particle stress
    RATES = 3  # eqs. 9-11, shifting, the dt signal speed; the outflow equations


class Group(enum.IntEnum):
    """Rows of the neighbour list a term runs on (``sphjax.physics.strategy``)."""

    MOBILE = 0  # every particle but the wall rows
    WALL = 1  # the last ``Spec.wall_rows`` slots (walls only)
    OUTFLOW = 2  # outflow particles: their rates replace the mobile terms'


class Contribution(NamedTuple):
    """A term's per-row results (R rows). Rates, summed over terms (the signal speed by
    max): density_rate (R,) kg m^-3 s^-1, acceleration (R, d) m/s^2, shift_velocity
    (R, d) m/s, signal_speed (R,) m/s. Fields for later stages, set on the rows:
    density (R,) kg/m^3, pressure (R,) Pa, viscous_velocity (R, d) m/s (the velocity the
    viscous term sees), stress (R, d, d) Pa (the LES sub-particle stress)."""

    density_rate: jax.Array | None = None
    acceleration: jax.Array | None = None
    shift_velocity: jax.Array | None = None
    signal_speed: jax.Array | None = None
    density: jax.Array | None = None
    pressure: jax.Array | None = None
    viscous_velocity: jax.Array | None = None
    stress: jax.Array | None = None


RATE_FIELDS = ("density_rate", "acceleration", "shift_velocity", "signal_speed")


def combine(a: Contribution, b: Contribution) -> Contribution:
    """Field by field: rates add (the signal speed takes the max), a set field is kept
    from the later term; an absent field takes the other's."""
    out = []
    for name, x, y in zip(Contribution._fields, a, b, strict=True):
        if x is None or y is None:
            out.append(y if x is None else x)
        elif name == "signal_speed":
            out.append(jnp.maximum(x, y))
        elif name in RATE_FIELDS:
            out.append(x + y)
        else:
            out.append(y)
    return Contribution(*out)


class Fields(NamedTuple):
    """Per-particle values (N, ...) the pair terms read at both ends: density (kg/m^3),
    pressure (Pa), viscous_velocity (m/s; None = the velocity), stress (Pa; None
    without LES), depth (m; the depth below the no-slip surface, where the no_slip
    term reads it per particle: ``walls.NoSlip``; else None)."""

    density: jax.Array
    pressure: jax.Array
    viscous_velocity: jax.Array | None = None
    stress: jax.Array | None = None
    depth: jax.Array | None = None


@dataclasses.dataclass(frozen=True)
class Term:
    """Base of every term (module docstring). ``name`` is the effect's name and the
    ``jax.named_scope`` its pair sums are traced under; ``reads_kind``: whether ``pair``
    reads the neighbours' kinds (``ctx.kind_b``), so kinds are gathered only when some
    term of the scene does; ``once``: whether ``pair`` sums its pairs with
    ``ctx.sum_of`` / ``max_of`` only, so it runs on a list that holds each pair once."""

    group: Group = Group.MOBILE
    name: ClassVar[str] = "term"
    stage: ClassVar[Stage] = Stage.RATES
    reads_kind: ClassVar[bool] = False
    once: ClassVar[bool] = False

    def pair(self, ctx: PairContext, params: Params) -> Contribution:
        return Contribution()

    def post(self, params: Params, rows: Particles, c: Contribution) -> Contribution:
        return c

    def fields(self, particles: Particles) -> dict:
        """``Fields`` this term's pairs read, computed once a rates call from the
        particles before the first pass (none by default)."""
        return {}


@dataclasses.dataclass(frozen=True)
class PairwiseTerm(Term):
    """A term that is a plain sum over each row's pairs: ``per_pair(ctx, params)`` gives
    per-pair values (pairs.shape + ...), ``pair`` their row sums. Several of them can be
    summed pair by pair before one reduction (``SummedPairs``). ``parity`` (+1, -1 or
    None): every per-pair value is m_b g(a, b) with g(b, a) = parity g(a, b) (the
    accelerations of eq. 10 are antisymmetric), so on a list that holds each pair once
    the other end's share is read off rather than evaluated again
    (``PairContext.sum_of``)."""

    once: ClassVar[bool] = True
    parity: ClassVar[int | None] = None

    def per_pair(self, ctx: PairContext, params: Params) -> Contribution:
        return Contribution()

    def pair(self, ctx, params):
        return row_sums_of(ctx, lambda c: self.per_pair(c, params), self.parity)


def row_sums(ctx: PairContext, c: Contribution) -> Contribution:
    """Per-pair rates reduced over each row (the signal speed by max)."""
    return c._replace(**{name: (ctx.max if name == "signal_speed" else ctx.sum)(value)
                         for name, value in zip(c._fields, c, strict=True)
                         if value is not None and name in RATE_FIELDS})


def row_sums_of(ctx: PairContext, per_pair, parity: int | None = None) -> Contribution:
    """``row_sums`` of ``per_pair(ctx)``, with the other ends' shares where the list
    holds each pair once (``PairContext.sum_of``; ``parity`` as there)."""
    if ctx.replaying:
        return ctx.tape.next()
    values = per_pair(ctx)
    values = values._replace(**{name: None for name in values._fields
                                if name not in RATE_FIELDS})
    if not ctx.once:
        return row_sums(ctx, values)
    mirror = ctx.mirror()
    if parity is None:
        other = per_pair(mirror)
        other = other._replace(**{name: None for name in other._fields
                                  if name not in RATE_FIELDS})
    else:
        other = values._replace(**{name: ctx.mirrored(v, parity)
                                   for name, v in zip(values._fields, values, strict=True)
                                   if v is not None})
    ops = values._replace(**{name: "max" if name == "signal_speed" else "sum"
                             for name, v in zip(values._fields, values, strict=True)
                             if v is not None})
    return ctx.both_ends(ops, values, mirror, other)


@dataclasses.dataclass(frozen=True)
class SummedPairs(Term):
    """Pairwise terms added pair by pair and reduced once (the momentum equation's
    pressure, artificial stress and viscosity): one pass over the pair values instead of
    one per term. Its parts keep their own names (``named_scope``)."""

    parts: tuple[PairwiseTerm, ...] = ()
    name: ClassVar[str] = "momentum"
    once: ClassVar[bool] = True

    @property
    def parity(self) -> int | None:
        """The parts' common parity, or None."""
        found = {part.parity for part in self.parts}
        return found.pop() if len(found) == 1 else None

    def pair(self, ctx, params):
        def per_pair(c):
            total = Contribution()
            for part in self.parts:
                with jax.named_scope(part.name):
                    total = combine(total, part.per_pair(c, params))
            return total

        return row_sums_of(ctx, per_pair, self.parity)


def every_term_once(terms) -> bool:
    """Whether every term (and every part of a ``SummedPairs``) runs on a list that
    holds each pair once."""
    return all(every_term_once(t.parts) if isinstance(t, SummedPairs) else t.once
               for t in terms)


def names(terms) -> set[str]:
    """The names of a term tuple, with the parts of ``SummedPairs``."""
    out = set()
    for t in terms:
        out |= names(t.parts) if isinstance(t, SummedPairs) else {t.name}
    return out


def fold(terms, ctx: PairContext, params: Params) -> Contribution:
    """The terms' contributions on the rows of ``ctx``, combined in tuple order."""
    total = Contribution()
    for term in terms:
        with jax.named_scope(term.name):
            total = combine(total, term.pair(ctx, params))
    return total


def terms_for(spec: Spec) -> tuple[Term, ...]:
    """The scene's terms, in evaluation order (``Spec.terms``)."""
    from sphjax.physics import continuity, diffusion, les, outflow, pressure, shifting, walls
    from sphjax.physics import viscosity as visc

    has = spec.has
    dense = spec.neighbors.format == "dense"
    open_ = has("open_boundaries")
    wall_group = Group.WALL if (dense and spec.wall_rows) else None
    # under summation_density no mobile row keeps eq. 9: fluid takes the kernel sum, the
    # inflow zone and parked slots are prescribed, and outflow particles take eqs. 14-17,
    # except with the convective outflow, whose density follows eq. 9, and walls not in
    # rows of their own
    eq9_on_mobile_rows = not has("summation_density") or (
        open_ and spec.open.outflow == "convective") or (has("walls") and wall_group is None)

    terms: list[Term] = []
    if has("summation_density"):
        terms.append(continuity.SummedDensity(h=spec.h, dx=spec.dx, dim=spec.dim))
    if wall_group is not None:
        if spec.wall_pressure == "extrapolated":
            terms.append(walls.ExtrapolatedPressure(group=wall_group, h=spec.h, dim=spec.dim))
        else:
            terms.append(continuity.WallContinuity(group=wall_group))
    if has("no_slip"):
        terms.append(walls.NoSlip(group=wall_group or Group.MOBILE, h=spec.h, dim=spec.dim,
                                  surface=spec.wall_surface, dx=spec.dx,
                                  depth_per_particle=not any(spec.domain.periodic)))
    if has("les"):
        terms.append(les.VelocityGradient(h=spec.h))
    if eq9_on_mobile_rows:
        terms.append(continuity.CorrectedContinuity() if has("gradient_correction")
                     else continuity.Continuity())
        if has("density_diffusion"):
            terms.append(diffusion.DensityDiffusion())
    momentum = [pressure.Pressure()]
    if has("artificial_stress"):
        momentum.append(pressure.ArtificialStress(dx=spec.dx, h=spec.h, dim=spec.dim))
    if has("viscosity"):
        momentum.append(visc.Viscosity())
    terms.append(SummedPairs(parts=tuple(momentum)))
    if has("les"):
        terms.append(les.StressDivergence())
    if has("shifting"):
        terms.append(shifting.Shifting(open=spec.open))
    if spec.time.fixed_dt is None:
        terms.append(SignalSpeed())
    if open_:
        terms.append(outflow.Outflow(group=Group.OUTFLOW, open=spec.open, h=spec.h,
                                     dim=spec.dim, viscous=has("viscosity")))
    if has("body_force"):
        terms.append(BodyForce(skip_outflow=open_))
    if open_:
        terms.append(outflow.PrescribedKinds())
    return tuple(terms)


@dataclasses.dataclass(frozen=True)
class SignalSpeed(Term):
    """max_b |h x_ab . v_ab / (r^2 + eps^2)| of eq. 20, for the adaptive dt."""

    name: ClassVar[str] = "signal_speed"
    once: ClassVar[bool] = True

    def pair(self, ctx, params):
        def xv(c):
            v = jnp.abs(jnp.sum(c.x_ab * c.v_ab, axis=-1)) * c.h_smooth / (c.r**2 + c.eps2)
            return jnp.where(c.mask, v, 0.0)

        return Contribution(signal_speed=ctx.max_of(xv, symmetric=True))


@dataclasses.dataclass(frozen=True)
class BodyForce(Term):
    """g of ``Params.body_force`` added to every mobile row's acceleration; not to outflow
    particles, whose eqs. 14-15 carry none (``skip_outflow``)."""

    skip_outflow: bool = False
    name: ClassVar[str] = "body_force"
    once: ClassVar[bool] = True  # no pair sums

    def post(self, params, rows, c):
        from sphjax.state import Kind

        g = jnp.broadcast_to(params.body_force, c.acceleration.shape)
        if self.skip_outflow:
            g = jnp.where((rows.kind == Kind.OUTFLOW)[:, None], 0.0, g)
        return c._replace(acceleration=c.acceleration + g)
