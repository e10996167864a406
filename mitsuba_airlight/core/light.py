r"""One light as the core sees it: what the model layer hands the dual formulation, once per light and
ray batch (no callbacks into the model).

:class:`LightSpec` describes the light: its position, its angular function
:math:`f(\omega_l, \mu) = \rho(\mu)\, I(\omega_l)` (phase function × radiant intensity), the spot's cones
(:class:`Cone`: the cutoff cone bounds the lit part of a ray, the beam cone is where :math:`f` has kinks)
and the fit plan (:class:`FitPlan`), decided in Python from the scene model. :meth:`LightSpec.lit` turns
it, for one ray batch, into a :class:`LitLight`: the core's own :class:`~.geometry.Geometry` (built once
and passed along), the lit interval(s) of each ray as a list of ``(t_in, t_out)`` and the kinks of
:math:`f` as ray parameters. A light lit on several intervals (volumetric shadows) only adds intervals.

Imports the core only (``geometry``, ``angular``).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, List, Optional, Tuple

import drjit as dr

from mitsuba_airlight.core import angular
from mitsuba_airlight.core.geometry import Geometry

#: default degree K of the residual fits: meets the accuracy targets (README, scripts/degree_table.py)
DEFAULT_DEGREE = 6
#: HG lobes with |g| above this get residual breakpoints at their peak (:meth:`FitPlan.of`)
G_SPLIT = 0.5
#: the peak's breakpoint ladder, in multiples of the lobe's angular width in v, (1 - |g|)/(1 + |g|):
#: each rung kept while it lies below v = 1 (the closest point), the first always
PEAK_LADDER = (1.0, 4.0, 16.0, 64.0)
#: the ratio between successive rungs of the ladder
PEAK_RATIO = 4.0

#: the angular function: ``f(wl, cos) -> list of Float per channel`` (``wl``: unit direction light ->
#: scattering point, ``cos``: the :class:`~.geometry.Cosine` of mu = dot(direction to light, d))
Angular = Callable[..., list]
#: a light path's transmittance relative to the medium's own: ``G(x) -> list of Float per channel`` with
#: T_light(x) = e^{-sigma_t |x - p|} G(x) (``x``: the scattering point; see :attr:`LightSpec.transmit`)
Transmit = Callable[..., list]


@dataclass(frozen=True)
class FitPlan:
    """How the dual formulation integrates one light, decided in Python (it shapes the traced kernel).

    ``exact``: f is constant (isotropic phase and light): the closed form alone, no fit, no split.
    ``degree``: K of the residual fits. ``reduced``: 3 complex E1 per segment and channel (``False``:
    the original 4). ``ladder``: multiples of the HG lobe width where the residual is split at a narrow
    lobe's peak (empty: no split); ``forward``: the lobe peaks forward (g > 0: near half, v -> 0) or
    backward (far half, w -> 0)."""
    exact: bool = False
    degree: int = DEFAULT_DEGREE
    reduced: bool = True
    ladder: Tuple[float, ...] = ()
    forward: bool = True

    @staticmethod
    def of(g: Optional[float] = None, degree: Optional[int] = None, reduced: bool = True,
           exact: bool = False) -> "FitPlan":
        """The plan for an HG asymmetry ``g`` (a Python float; None: not HG). The value only chooses
        how many breakpoints the peak gets; their positions come from the light's ``g`` array (no
        recompilation when g changes within a rung)."""
        K = DEFAULT_DEGREE if degree is None else int(degree)
        ladder = ()
        if g is not None and abs(g) > G_SPLIT:
            width = (1.0 - abs(g)) / (1.0 + abs(g))
            ladder = tuple(k for k in PEAK_LADDER if k == 1.0 or k * width < 1.0)
        return FitPlan(exact=exact, degree=K, reduced=reduced, ladder=ladder, forward=not (g is not None and g < 0))


@dataclass
class Cone:
    """A cone around ``axis`` (unit, Array3) at the light, of half-angle acos(``cos_angle``) <= 90 deg."""
    axis: object
    cos_angle: object


@dataclass
class LightSpec:
    """One point-like light for one ray batch (per-lane Dr.Jit values of the batch's width).

    ``p``: position; ``angular``: f = phase × intensity (:data:`Angular`); ``plan``: the
    :class:`FitPlan`; ``g``: the HG asymmetry array (positions of the peak breakpoints; only read when
    ``plan.ladder``); ``cutoff``: the spot's lit cone (None: lit everywhere); ``beam``: the spot's beam
    cone, where the falloff has kinks (None: f smooth). ``transmit``: for a light whose path to the
    segment leaves the segment's medium (a light in another medium, in vacuum, or across a nested
    medium), G(x) = T_light(x) e^{sigma_t |x - p|} (:data:`Transmit`), carried by the residual fit with
    f (None: G = 1); ``crossings``: ``geo -> list of ray parameters`` (NaN = none) where G has kinks
    (the light path crossing a boundary's edge). ``tint``: per-channel factors of f constant along
    each ray (the light's intensity spectrum; a spot's on its axis): f = tint × angular × G, and
    ``angular`` is then the shape alone, of one channel where it is grey (HG or isotropic phase), so
    a grey medium integrates one channel, not one per colour (None: ``angular`` is all of f)."""
    p: object
    angular: Angular
    plan: FitPlan = field(default_factory=FitPlan)
    g: object = None
    cutoff: Optional[Cone] = None
    beam: Optional[Cone] = None
    transmit: Optional[Transmit] = None
    crossings: Optional[Callable[..., list]] = None
    tint: Optional[list] = None

    def f(self, wl, cos, x):
        """f G at the scattering point ``x`` (direction ``wl`` from the light, cosine ``cos``)."""
        fv = self.angular(wl, cos)
        if self.transmit is None:
            return fv
        return [a * b for a, b in zip(fv, _channels(self.transmit(x), len(fv)))]

    def geometry(self, o, d) -> Geometry:
        """The closest approach of the rays (o, d) to the light (built once per batch)."""
        return Geometry.of(o, d, self.p)

    def lit_interval(self, geo: Geometry, t_a, t_b):
        """The part ``(t_in, t_out)`` of [t_a, t_b] this light reaches (:func:`lit_interval`)."""
        return lit_interval(geo, self.p, self.cutoff, t_a, t_b)

    def kinks(self, geo: Geometry) -> list:
        """Ray parameters (double precision, NaN = none) where f G has kinks: the beam cone's crossings
        and the light path's (``crossings``)."""
        out = [] if self.crossings is None else list(self.crossings(geo))
        if self.beam is None:
            return out
        return out + angular.cone_crossings(geo.o, geo.d, self.p, self.beam.axis, self.beam.cos_angle,
                                            geo=geo, double=True)

    def lit(self, o, d, intervals: List[tuple], geo: Optional[Geometry] = None) -> "LitLight":
        """This light on the rays (o, d), lit on ``intervals`` (a list of ``(t_in, t_out)``, e.g. from
        :meth:`lit_interval`); ``geo``: the batch's geometry if already built."""
        geo = self.geometry(o, d) if geo is None else geo
        return LitLight(self, geo, list(intervals), self.kinks(geo))


@dataclass
class LitLight:
    """A :class:`LightSpec` on one ray batch: its geometry, lit intervals and kinks of f."""
    spec: LightSpec
    geo: Geometry
    intervals: List[tuple]
    kinks: list


def _channels(g, n):
    """A transmit factor's channels broadcast to ``n`` (a grey G serves every channel)."""
    return g if len(g) == n else [g[0]] * n


def lit_interval(geo: Geometry, p, cutoff: Optional[Cone], t_a, t_b):
    """The part ``(t_in, t_out)`` of [t_a, t_b] a light at ``p`` reaches: inside its ``cutoff`` cone
    (one interval, the cone being convex; solved relative to the closest point, in double precision:
    :func:`angular.cone_interval`), or the whole segment (``cutoff`` None)."""
    if cutoff is None:
        return t_a, t_b
    return angular.cone_interval(geo.o, geo.d, p, cutoff.axis, cutoff.cos_angle, t_a, t_b, geo=geo,
                                 double=True)


def hg_peak_width(g):
    """The HG lobe's angular width in v (or w), (1 - |g|)/(1 + |g|), of an array g."""
    g_abs = dr.abs(g)
    return (1.0 - g_abs) / (1.0 + g_abs)
