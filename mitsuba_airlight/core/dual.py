r"""Geometry and the (reduced) dual formulation of the air-light integral.

For a ray :math:`x(t) = o + t d` (:math:`|d| = 1`) crossing a homogeneous medium on :math:`[t_a, t_b]`
(:math:`t_b` may be :math:`\infty`) and a point light at :math:`p` inside it, single scattering toward
:math:`o` is

.. math::

    L = \int_{t_a}^{t_b} e^{-\sigma_t t}\,\sigma_s\, f(t)\, \frac{e^{-\sigma_t r(t)}}{r(t)^2}\,dt,
    \qquad f = \rho(\mu)\, I(\omega),\quad r(t) = |p - x(t)|.

Symbols (the seed paper's, explained once):

* :math:`t_h = d\cdot(p-o)`: the ray parameter of the light's closest point; :math:`h`: the distance
  from the light to the ray; :math:`H = \sigma_t h`: that distance in optical units.
* :math:`u = (t - t_h)/h`; :math:`v = u + \sqrt{1+u^2}\in(0,1]` on the *near half* (:math:`t \le t_h`),
  :math:`w = u - \sqrt{1+u^2} = -1/v \in [-1, 0)` on the *far half*. Both bounded, both computed
  without cancellation: :math:`v = h/(r + t_h - t)`, :math:`w = -h/(r + t - t_h)`.
* :math:`t + r = t_h + h v`, so :math:`e^{-\sigma_t(t+r)} = e^{-\sigma_t t_h} e^{-Hv}`, and
  :math:`dt/r^2 = (2/h)\,dv/(1+v^2)` (the factor 2).
* :math:`T(t) = e^{-\sigma_t (t + r(t))}`: transmittance camera → :math:`x(t)` → light. Every term below
  carries its own :math:`T` (one exponent per endpoint), so lights behind the camera (:math:`t_h < 0`),
  thick media and :math:`t_b=\infty` never over- or underflow before the answer does.
* :math:`S(\zeta) = e^{\zeta}E_1(\zeta)` at :math:`\zeta = H(v + i)`; then
  :math:`i_0(-H, v) = \pi\cos H + e^{-Hv}\,\Im S`, :math:`i_1(-H, v) = \pi\sin H - e^{-Hv}\,\Re S`
  (the constants cancel in every difference), :math:`j_0(H,w) = i_0(-H,v)`,
  :math:`j_1(H,w) = i_1(-H,v) - \mathrm{Ei}(-Hv)` with :math:`\mathrm{Ei}(-Hv) = -e^{-Hv}s(Hv)`,
  :math:`s(x) = e^x E_1(x)`.

So the integral of :math:`e^{-Hv}(r_0 + r_1 v)/(1+v^2)` over a near piece is
:math:`r_0 \Delta I_0 + r_1 \Delta I_1`, and of :math:`e^{H/w}(s_0 + s_1 w)/(1+w^2)` over a far piece
:math:`s_0\Delta J_0 + s_1 \Delta J_1` (:math:`\Delta J_1` contains :math:`J_e`). With the split at
:math:`t_h` (:math:`v = 1`, :math:`w = -1`) both halves share :math:`S(H(1+i))`: that is the seed's
reduction, **3 complex** :math:`E_1` per segment and channel (``reduced=False`` evaluates the shared
point twice, as the original 4-Ei method does).

Isotropic phase and light (:math:`f` constant) need no split at all and are exact:
:math:`L = \sigma_s I/(2\pi h)\,[T_b \Im S(\zeta_b) - T_a \Im S(\zeta_a)]` — 2 complex :math:`E_1`, 1 when
:math:`t_b = \infty` (:math:`T = 0`).

Anisotropic :math:`f`: on each half :math:`f` is split into a line :math:`\ell` through two of its
values (integrated exactly as above) and a smooth residual :math:`(f-\ell)/(1+v^2)` that
:mod:`mitsuba_airlight.core.angular` integrates with an exact exponential product rule on pieces (Gauss
nodes, :math:`K+1` evaluations of :math:`f` per piece). The residual pieces may be split anywhere
(cone edges of spot lights, the peak of a strongly forward or backward HG lobe) **without any extra
Ei evaluation**: only the half ends carry Ei terms. The line's nodes are the half's ends, but never
at or across the peak of a narrow HG lobe (a chord there leaves a residual of the opposite sign,
larger than :math:`f`: float32 cancellation and a poor fit): the far line ends at :math:`v_{top}`, not
at :math:`w_b`; for :math:`|g| >` :data:`G_SPLIT` the near line starts no lower than the top of a
forward lobe's breakpoint ladder, the far line ends no higher than the bottom of a backward
lobe's. On the far half the residual is integrated in :math:`v` up to :math:`v_{top}` (where
:math:`e^{-H(v - v_f)}` has fallen by :math:`e^{-12}`, or :math:`v = 3 v_f`) and beyond that, in the
bounded :math:`w`, with Gauss–Legendre including the factor :math:`T(t)`; there the residual's value at
:math:`w_b` is integrated exactly and the Gauss rule sees only the difference, which vanishes where
:math:`e^{H/w}` steps to 0. The angular function receives the cosine as an
:class:`angular.Cosine`, with :math:`1 \mp \mu` in closed form in v or w (no cancellation at the
peaks :math:`\mu \to \pm 1`).

Stages (one function each; :func:`radiance` runs them per lit interval of a
:class:`~mitsuba_airlight.core.light.LitLight`, whose :class:`~mitsuba_airlight.core.light.FitPlan`
the model decided in Python): :func:`_halves` (segment geometry: the near and far halves, v and w at
their ends) → :func:`_peak_breakpoints`, :func:`_kinks_v` (where the residual is split) →
:func:`_line_min`, :func:`_lines` (the chords of f) and :func:`_endpoint_terms` (the 3 complex E1 as
:math:`\Delta I_0, \Delta I_1, \Delta J_0, \Delta J_1` with :math:`J_e`) → :func:`_residual_v`,
:func:`_residual_w` (the residual fit) → :func:`_finalize` (:func:`_fallback`: :func:`_cancellation` and
:func:`_gauss_rule_v`, the fallback where the closed form cancels, traced under a symbolic ``if`` on
bounded segments; zero length, clamps). A constant f
(``plan.exact``) takes :func:`_exact_isotropic` instead of the middle stages: the line term
:math:`\Delta I_0` over the whole segment, no split, no fit (the general stages with a constant f
pay 3 complex E1 and the residual nodes for terms that vanish: 218 ms against 67 ms on 2^20 random
float32 rays, half of them unbounded, 2 cores: :func:`radiance` with ``FitPlan(exact=True)``
against ``FitPlan()``), and the same
:func:`_finalize`.

Hazards handled (each has a named test): :math:`H \to 0` and :math:`\sigma_t = 0` (:math:`\zeta` is
clamped to :math:`|\zeta| \ge` :data:`H_VACUUM`, where :math:`\Im S = -\arg(v+i)` is exact to float rounding);
the light on the ray line (:math:`h` is clamped to :data:`H_EPS` times the light's distance: a large
finite value, never NaN); :math:`t_b=\infty`; short and narrow segments (the difference of nearly
equal endpoint terms is replaced by a 6-point Gauss rule in v of the plain integrand (one such
rule per piece between spot beam edges) when
:math:`t_b - t_a` is below :data:`SHORT` times the distance scale, or when the segment subtends less
than :data:`ALIGNED` of the angle left beyond it at optical depth below :data:`ALIGNED_DEPTH`; see
:func:`_cancellation`, :func:`_gauss_rule_v`); lights on the ray line in thick media (every term is scaled by 1/h before its
transmittance factor, so nothing underflows float32 before the result does).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import List, NamedTuple, Optional, Sequence

import drjit as dr

from mitsuba_airlight.core import angular
from mitsuba_airlight.core.geometry import (H_EPS, V_MAX, V_MIN, Geometry, _any_perpendicular,  # noqa: F401
                                            _ends, _types)
from mitsuba_airlight.core.light import (DEFAULT_DEGREE, G_SPLIT, PEAK_RATIO, Angular, Cone,  # noqa: F401
                                         FitPlan, LightSpec, LitLight, hg_peak_width)
from mitsuba_airlight.core.special import e1_scaled, e1_scaled_diagonal

#: optical range of the far-half Bessel piece: beyond it (e^{-X_RANGE} of the integrand) the
#: Gauss rule in w takes over
X_RANGE = 12.0
#: the far-half Bessel piece ends at most at V_CAP * v_f (beyond: Gauss in w)
V_CAP = 3.0
#: where a narrow forward HG lobe's far half (g > G_SPLIT) starts optically close to the light,
#: sigma_t,max h v_f <= W_ONLY, it takes no Bessel piece and no line: the Gauss rule in w carries all
#: of f from w_f on (with the exact end piece R_b). Measured against the float64 quadrature (K = 6,
#: lights beside, behind and ahead of the camera, t_b finite and infinite; one-off runs): at
#: sigma h v_f = 1, 2, 4, 8 the Bessel piece over [v_f, 3 v_f] is off by up to 2.5e-6, 7.4e-6,
#: 3.7e-5, 3.1e-5 at g = 0.9 (x = H delta is large there: the product rule converges at the
#: interpolation rate), the w rule alone by up to 1.4e-6, 1.6e-6, 3.5e-8, 1.2e-6; at 16 the Bessel
#: piece is the better (1.1e-6 against 3.4e-6). Not for other f: at g = -0.5 (the backward peak at
#: w -> 0 with no ladder) the w rule alone was 6.2e-4 off, and for a nearly constant f (g = 1e-4)
#: 7.3e-6 against 6e-9 with the far line. The degree table's maxima at g = 0.6 ... 0.99 are unchanged
#: or lower (README). The Bessel piece is then empty and skipped in primal passes, but that bought
#: no measurable time (hg_halo, every segment there: ``scripts/kernel_profile.py`` variant ``far
#: Bessel piece``, +0.1 ms of 14.8 ms of kernels): the gain is the accuracy
W_ONLY = 8.0
#: segments shorter than SHORT * (|t_h| + h + segment scale) use a Gauss rule instead of differences
SHORT = 1e-3
#: a segment whose subtended angle at the light (in atan v) is below ALIGNED times the angle left
#: beyond it to the end of the ray line, atan(1/v_a), is integrated by the Gauss rule in v of
#: :func:`_gauss_rule_v`: there the closed form's endpoint terms cancel, relative error about eps / ratio.
#: Measured on random segments ahead of, behind and across the light (float32, isotropic): closed
#: form 5e-3 at ratios 1e-3..3e-3, 6e-5 at 3e-3..3e-2, <= 3e-5 above; the rule <= 6e-6 below 3e-2
#: (float64: closed form 1e-3 below 1e-8, the rule <= 3e-10; HG g = 0.99 across the forward peak 4e-5,
#: but 1.7e-4 on a segment along the lobe's flank, whatever the degree: the rule is not split at the
#: peak's breakpoints; README, degree table)
ALIGNED = 3e-2
#: ... but only while the optical depth across the segment, sigma_t [(t + r)(t_b) - (t + r)(t_a)],
#: is below ALIGNED_DEPTH: beyond it T(t_b) / T(t_a) < e^{-1}, so the closed form does not cancel,
#: while a 6-point rule loses accuracy on a steeper exponential (the earlier rule in s = 1/|t - t_h|
#: applied to every narrow segment was 35 % off for a light on the ray line 1 behind the camera,
#: sigma_t = 30, t_b = inf: there e^{-sigma_t (t + r)} ~ e^{-2 sigma_t / s}). Unbounded segments
#: (depth inf) always keep the closed form: a single endpoint term, nothing to cancel
ALIGNED_DEPTH = 1.0
#: the vacuum clamp of the optical distance H = sigma_t h (and of H v in the J_e term): sigma_t = 0
#: gives zeta = 1e-30 (v + i), where S = -gamma - ln zeta to float rounding and Im S = -arg(v + i)
#: is exact; e1_scaled is accurate there in float32 kernels of any width (special._log_arg rescales
#: |zeta| below 2^-40; tests/test_special.py::test_e1_scaled_at_the_vacuum_clamp)
H_VACUUM = 1e-30
#: halves shorter than this (in v or w) take no line terms (see _line_min)
LINE_MIN = 0.1
#: ... nor halves shorter than sqrt(LINE_CANCEL eps (max(-ln H, 0) + LINE_LN0)) (eps: the float
#: type's epsilon, H = sigma_t h, the smallest over channels): the line terms are differences of
#: endpoint values of size |Re S| ~ |ln H| + LINE_LN0 (H clamped at 1e-30 in vacuum: ln H = -69), so
#: their rounding, relative to the result, is about 4 eps (|ln H| + 1.5) |df / f| / dv^2 (fitted on
#: spot 9/6 halves just over LINE_MIN, float32: 8e-5 at H = 0.1, 3e-4 at 1e-3, 4e-4 at 1e-9,
#: 1.8e-3 at 1e-30). The threshold keeps that below LINE_TOL: float32 vacuum gets no line terms on
#: halves below 1.3 (the residual rule then carries all of f), H ~ 1 below 0.19; float64 keeps
#: LINE_MIN everywhere (the Python-level test below drops the term from its kernels).
LINE_CANCEL = 4.2
LINE_LN0 = 1.5
LINE_TOL = 1e-5
#: the "large finite value" returned where the integral diverges (a light exactly on the segment)
LARGE = 1e30
#: Gauss points of the short/aligned fallback rule
FALLBACK_NODES = 6
#: primal passes integrate the near half of a forward HG ladder (rungs only, no kinks) as one piece
#: where the whole half keeps a rung's rate at a degree of K + ``ONE_PIECE_EXTRA`` or less
#: (:func:`merge_ratio`), else as two pieces of one ratio at K where it spans two rungs at most: a
#: half that starts beyond the peak is mostly a rung and a sliver up to v = 1, and so it needs no
#: loop over pieces and no edges picked per iteration. hg_halo at 512^2, both together: 1.880x ->
#: 1.791x the floor (``scripts/frame_replay.py --also ladder``); ad hoc, paired medians of 40-60
#: interleaved frames replayed whole: 3.7 % and 3.0 % less frame time with one piece at (3,), 1.4 %
#: with (3, 6), 0.8 % more with the two pieces; as a merge of the ladder's last two pieces inside its
#: loop, 1 %. ``()``: always the ladder
ONE_PIECE_EXTRA = (3,)
#: ... for K >= 2 and a one-piece degree up to 16, where :func:`merge_ratio` and the product rule's
#: weights are measured (K = 2 ... 10; weights to K = 16, :mod:`~mitsuba_airlight.core.angular`)
ONE_PIECE_MAX_DEGREE = 16
#: derivative passes integrate a forward HG lobe's near half (rungs only: no kinks, no light path G)
#: by one Gauss–Legendre rule in u = asinh(v / eps) (:func:`_sinh_rule_v`) of :func:`sinh_nodes`
#: nodes (K = 6: 13 at g = 0.9, where the ladder has 4 pieces of 7 nodes) instead of the ladder's
#: pieces (they cannot branch: the adjoint of a symbolic ``if`` was 10 kernels, docs/gradients.md).
#: Against the float64 quadrature's central differences (``tests/test_gradients.py``, thin, thick up
#: to sigma_t = 10, lights 1e-4 from the ray, infinite segments), the worst derivative at g = 0.9,
#: 0.99, 0.999 is 6.7e-6, 2.2e-6, 3.8e-6 (the ladder: 2.2e-4, 2.3e-4, 3.1e-4), and the pass's value
#: is closer to the quadrature than the primal's (3.2e-7 against 1.2e-6 at g = 0.9). hg_halo's reverse
#: pass over every parameter at 256^2, 1 spp: 4.07-4.37x -> 3.67-3.95x the primal
#: (``scripts/gradients.py``). False: the ladder's pieces
SINH_DERIVATIVES = True
#: "no kink here" in v (v > 0 on both halves): clipped to a piece's low end, it adds a zero-width piece
NO_KINK_V = -1.0
#: "no kink here" in w (w in [-1, 0)): likewise below every far piece
NO_KINK_W = -2.0


@dataclass
class Medium:
    """Per-channel medium coefficients as lists of Float (``sigma_t`` of length 1 when grey).

    ``sigma_t_ad``: in a derivative pass that differentiates sigma_t per channel while its channels
    are equal in value (a grey medium being optimized), those per-channel values; ``sigma_t`` then
    holds the grey value, detached, and :func:`radiance` integrates once (:func:`_linearized`)."""
    sigma_t: List
    sigma_s: List
    sigma_t_ad: Optional[List] = None

    @property
    def grey(self) -> bool:
        return len(self.sigma_t) == 1

    def channels(self) -> int:
        return len(self.sigma_s)

    def sigma_t_max(self):
        out = self.sigma_t[0]
        for st in self.sigma_t[1:]:
            out = dr.maximum(out, st)
        return out

    def sigma_t_min(self):
        out = self.sigma_t[0]
        for st in self.sigma_t[1:]:
            out = dr.minimum(out, st)
        return out


# --------------------------------------------------------------------------------------------
# Endpoint terms
# --------------------------------------------------------------------------------------------

def _S(C, Hc, v):
    """S(H(v+i)) = e^zeta E1(zeta): one complex E1 evaluation (v > 0, Hc >= :data:`H_VACUUM`: Re zeta
    > 0, so the left half-plane's regions are not traced)."""
    return e1_scaled(C(Hc * v, Hc), right_half=True)


def _T_v(geo, sigma_t, v):
    """T(t) = exp(-sigma_t (t + r(t))) at the point of parameter v (near or far half, v = -1/w; v = inf:
    0): t + r = t_h + h v, so no distance is formed (v is, in double precision, once per segment
    end, and the residual's nodes form none). The sum has no cancellation: t + r >= |p - o| >= |t_h|."""
    return dr.exp(-sigma_t * dr.fma(geo.h, v, geo.t_h))


def _s1(x):
    """s(x) = e^x E1(x) for real x > 0 (the J_e term)."""
    return e1_scaled(dr.maximum(x, H_VACUUM), right_half=True)


def _pick(cond, a, b):
    C = type(a)
    return C(dr.select(cond, a.real, b.real), dr.select(cond, a.imag, b.imag))


# --------------------------------------------------------------------------------------------
# Public entry points
# --------------------------------------------------------------------------------------------

def radiance(medium: Medium, light: LitLight) -> list:
    """Single scattering from ``light`` (a :class:`~.light.LitLight`: the light on one ray batch)
    toward the rays' origins, summed over its lit intervals. A list of Float per channel.

    Per interval: 3 complex E1 (4 with ``plan.reduced=False``) and 2 real E1 per extinction channel,
    or, with ``plan.exact`` (f constant), 2 complex E1 (1 where t_b = inf). The ends of an interval may
    be of the ray's Float type or in double precision (a spot's lit interval: see :func:`_ends`)."""
    if medium.sigma_t_ad is not None:
        return _linearized(medium, light)
    if light.spec.tint is not None:
        return _tinted(medium, light)
    out = None
    for t_a, t_b in light.intervals:
        seg = _segment(medium, light, t_a, t_b)
        out = seg if out is None else [a + b for a, b in zip(out, seg)]
    return out


def _linearized(medium: Medium, light: LitLight) -> list:
    """:func:`radiance` of a grey-valued sigma_t differentiated per channel (``medium.sigma_t_ad``):
    the grey medium's radiance L (one set of E1 and residual nodes, at the grey value s, a leaf of
    its own), plus per channel c the term (dL_c/ds) (sigma_t,c - detach(sigma_t,c)), zero in value
    and exact in the first derivative; the other parameters' derivatives flow through L. The
    per-channel path instead integrates once per channel, and its adjoint once more.

    dL_c/ds (sigma_s held) is L's tangent from s alone: forward mode through L's own graph, which
    keeps its edges for the pass that follows (traced once, not twice: hg_halo's reverse pass over
    all parameters 5.1x -> 4.5x the primal, ``scripts/gradients.py``)."""
    s = type(medium.sigma_t[0])(dr.detach(medium.sigma_t[0]))
    dr.enable_grad(s)
    L = radiance(replace(medium, sigma_t=[s], sigma_t_ad=None), light)
    # (no dependence where the caller suspended derivatives: a light that reaches no ray)
    dr.forward_from(s, flags=dr.ADFlag.ClearInterior | dr.ADFlag.ClearInput | dr.ADFlag.AllowNoGrad)
    dL = [dr.grad(x) for x in L]
    for x in L:
        dr.clear_grad(x)        # (else the tangent joins the adjoint or tangent of the pass that follows)
    return [x + dr.detach(g) * (st - dr.detach(st)) for x, g, st in zip(L, dL, medium.sigma_t_ad)]


def _tinted(medium: Medium, light: LitLight) -> list:
    """:func:`radiance` of f = tint × shape (``spec.tint``: constant along each ray): the shape's
    integral with sigma_s = 1, times sigma_s tint per channel (every stage is linear in sigma_s f). A
    grey medium with a grey shape (one channel, no light path G) integrates one channel: the line
    terms and the residual nodes' per-channel work once, not once per colour."""
    spec = light.spec
    F = type(light.geo.h)
    nc = medium.channels()
    n_a = len(spec.angular(*light.geo.point_v(F(1.0))[2:]))     # traced only to count channels
    one = medium.grey and n_a == 1 and spec.transmit is None
    angular = spec.angular
    if not one and n_a != nc:
        angular = lambda wl, cos: spec.angular(wl, cos) * nc   # noqa: E731  (a grey shape, per channel)
    shape = replace(spec, angular=angular, tint=None)
    R = radiance(Medium(medium.sigma_t, [F(1.0)] * (1 if one else nc)),
                 LitLight(shape, light.geo, light.intervals, light.kinks))
    return [dr.minimum((ss * tc) * R[0 if one else c], LARGE)
            for c, (ss, tc) in enumerate(zip(medium.sigma_s, spec.tint))]


def _segment(medium: Medium, light: LitLight, t_a, t_b) -> list:
    """One lit interval [t_a, t_b]: the closed form (:func:`_exact_isotropic` for a constant f, else
    :func:`_anisotropic`), then :func:`_finalize` (the cancellation fallback, zero length, clamps)."""
    spec, geo = light.spec, light.geo
    ends = _ends(geo, t_a, t_b)
    if spec.plan.exact:
        # a separate stage, not the general one with a constant f: 3.3x less kernel time (module doc)
        f0 = spec.angular(*geo.point_v(type(geo.h)(1.0))[2:])     # constant: any point serves
        assert spec.transmit is None, "a light path leaving the medium makes f G vary: no exact plan"
        closed, kinks_v = _exact_isotropic(geo, ends, medium, f0), []
    else:
        kinks_v = _kinks_v(geo, light.kinks)
        closed = _anisotropic(geo, ends, medium, spec, kinks_v)
    return _finalize(closed, geo, ends, medium, spec.f, kinks_v)


def _at(point):
    """(wl, cos, x) of a :meth:`Geometry.point_v`-style (t, x, wl, cos): the arguments of ``spec.f``."""
    t, x, wl, cos = point
    return wl, cos, x


def inscatter_isotropic(o, d, t_a, t_b, p, medium: Medium, intensity: Sequence):
    """:func:`radiance` of an isotropic point light of ``intensity`` (list of Float per channel, W/sr)
    in an isotropic medium, on [t_a, t_b] (exact)."""
    spec = LightSpec(p, lambda wl, cos: [I * angular.INV_FOURPI for I in intensity], FitPlan(exact=True))
    return radiance(medium, spec.lit(o, d, [(t_a, t_b)]))


def inscatter(o, d, t_a, t_b, p, medium: Medium, angular_fn: Angular, degree: int = None,
              reduced: bool = True, peak_g=None):
    """:func:`radiance` of a light at ``p`` with angular function ``angular_fn`` (f = phase x
    intensity, :data:`~.light.Angular`) and no kinks, on [t_a, t_b]; ``peak_g``: the HG asymmetry
    (float or array), to split the residual at the lobe's peak when ``|g| >`` :data:`G_SPLIT`."""
    g_py = None
    if peak_g is not None:
        g_py = float(dr.detach(peak_g)[0]) if dr.is_array_v(peak_g) else float(peak_g)
    spec = LightSpec(p, angular_fn, FitPlan.of(g_py, degree, reduced), g=peak_g)
    return radiance(medium, spec.lit(o, d, [(t_a, t_b)]))


# --------------------------------------------------------------------------------------------
# The stages of one segment
# --------------------------------------------------------------------------------------------

class _Halves(NamedTuple):
    """The segment split at the closest point t_h: the near half [t_a, t_n] in v, the far half
    [t_f, t_b] in w = -1/v (an absent half has length 0). Ends in the ray's Float type (t_*), v at
    them (v_e: v at a finite t_b; v_b = inf for t_b = inf), w at the far half's ends."""
    t_a: object
    t_b: object
    fin_b: object
    has_near: object
    has_far: object
    t_n: object
    t_f: object
    v_a: object
    v_e: object
    v_n: object
    v_f: object
    v_b: object
    w_f: object
    w_b: object


def _halves(geo, ends) -> _Halves:
    """Segment geometry: where [t_a, t_b] lies relative to t_h, and v / w at the half ends (formed from
    the double-precision ends: a float32 t ~ |p - o| would be off by ulp(t)/h in u)."""
    t_a, t_b, t_a64, t_b64 = ends
    fin_b = dr.isfinite(t_b64)
    has_near = t_a64 < geo.t_h64
    # always true for t_b = inf; a literal where t_b = inf is one (v_b = inf, w_b = 0 then fold)
    has_far = type(fin_b)(True) if _never(fin_b) else t_b64 > geo.t_h64
    t_n = dr.select(has_near, dr.minimum(t_b, geo.t_h), t_a)
    t_f = dr.select(has_far, dr.maximum(t_a, geo.t_h), t_b)
    v_a = geo.v(t_a64)
    v_e = geo.v(dr.select(fin_b, t_b64, geo.t_h64))
    v_n = dr.select(has_near, dr.select(has_far, 1.0, v_e), v_a)
    v_f = dr.select(has_far, dr.select(has_near, 1.0, v_a), 1.0)
    v_b = dr.select(has_far, dr.select(fin_b, v_e, dr.inf), v_f)
    w_f = -1.0 / v_f
    w_b = dr.select(dr.isfinite(v_b), -1.0 / v_b, 0.0)
    return _Halves(t_a, t_b, fin_b, has_near, has_far, t_n, t_f, v_a, v_e, v_n, v_f, v_b, w_f, w_b)


def _exact_isotropic(geo, ends, medium: Medium, f0) -> list:
    r"""The closed form for a constant f = f0 (isotropic phase and light): the line term
    :math:`2\sigma_s f_0 \Delta I_0` over the whole segment, no split at t_h,
    :math:`L = \sigma_s I/(2\pi h)\,[T_b \Im S(\zeta_b) - T_a \Im S(\zeta_a)]` (T_b = 0 at t_b = inf:
    the t_b term runs under a symbolic ``if`` on bounded segments, see :func:`_branches`).
    Hazard: the prefactor (with 1/h) is applied to Im S before T: for a light on the ray line (h
    floored at H_EPS x distance) in a thick medium, T Im S ~ T h / (sigma_t u^2) alone underflows
    float32 where the result does not."""
    F = type(geo.h)
    _, C, _ = _types(F)
    t_a, t_b, t_a64, t_b64 = ends
    fin_b = dr.isfinite(t_b64)
    v_a = geo.v(t_a64)
    ih = 1.0 / geo.h
    Hcs = tuple(dr.maximum(st * geo.h, H_VACUUM) for st in medium.sigma_t)

    def far_end(geo, fin_b, t_b, t_b64, sigma_t, Hcs, ih):
        """(T_b, Im S(zeta_b) / h) per extinction channel (0 at t_b = inf)."""
        v_b = geo.v(dr.select(fin_b, t_b64, geo.t_h64))
        return tuple((dr.select(fin_b, _T_v(geo, st, v_b), 0.0), _S(C, Hc, v_b).imag * ih)
                     for st, Hc in zip(sigma_t, Hcs))

    ends_b = _bounded_only(fin_b, (geo, fin_b, t_b, t_b64, tuple(medium.sigma_t), Hcs, ih), far_end,
                           lambda *a: tuple((F(0.0), F(0.0)) for _ in medium.sigma_t),
                           geo.h, medium.sigma_t, t_b, t_b64)
    terms = [(T_b, s_b, _T_v(geo, st, v_a), _S(C, Hc, v_a).imag * ih)
             for st, Hc, (T_b, s_b) in zip(medium.sigma_t, Hcs, ends_b)]
    out = []
    for c, (ss, f) in enumerate(zip(medium.sigma_s, f0)):
        T_b, s_b, T_a, s_a = terms[0] if medium.grey else terms[c]
        k = 2.0 * ss * f
        out.append(T_b * (s_b * k) - T_a * (s_a * k))
    return out


def _branches(*values) -> bool:
    """Whether a stage may be traced under ``dr.if_stmt`` (SIMD packets with no lane needing it skip
    it): not in a derivative pass, i.e. when none of ``values`` (what the stage reads) tracks a
    gradient. The adjoint of a symbolic ``if`` reduces each width-1 parameter it reads over the ray
    width (4 extra kernels on hg_halo:
    ``tests/test_gradients.py::test_reverse_pass_is_one_adjoint_kernel``); there every lane computes
    both sides and selects."""
    return not dr.grad_enabled(values)


def _never(mask) -> bool:
    """Whether ``mask`` is the literal False: no lane can take the stage it gates, which is then not
    traced at all (t_b = inf as a literal, a scene without shapes: ``common.FOLD_UNBOUNDED``; Dr.Jit
    would fold its selects away, but only after tracing it, with its AD graph in derivative passes:
    hg_halo's reverse pass 36.7 -> 32.0 ms and its primal 8.6 -> 7.7 ms at 256^2)."""
    return mask.state == dr.VarState.Literal and not mask[0]


def _bounded_only(fin_b, args, bounded, unbounded, *reads):
    """``bounded(*args)`` on the lanes of bounded segments (``fin_b``), ``unbounded(*args)`` on the
    others, for a stage that only bounded segments need: not traced where no segment is bounded
    (:func:`_never`), under a symbolic ``if`` where it may branch (:func:`_branches` of ``reads``,
    what the stage reads), else evaluated on every lane (``bounded`` selects by ``fin_b`` itself)."""
    if _never(fin_b):
        return unbounded(*args)
    if _branches(*reads):
        return dr.if_stmt(args, fin_b, bounded, unbounded)
    return bounded(*args)


def _peak_breakpoints(geo, hv: _Halves, plan: FitPlan, g):
    """Residual breakpoints (in v) at the peak of a narrow HG lobe, graded from the segment's end
    nearest the peak, and where the lines start: ``(near, far, v_line_near, v_line_far)``.

    The lobe's angular width in v (or w) is eps = (1 - |g|)/(1 + |g|) (:func:`~.light.hg_peak_width`):
    f/(1+v^2) ~ (eps^2 + v^2)^(-3/2) has poles at v = ±i eps. A forward lobe (peak at v -> 0) gets
    rungs s 4^k on the near half from s = max(v_a, eps); a backward one (w -> 0) rungs s / 4^k in v
    on the far half from s = min(v_b, 1/eps); ``len(plan.ladder)`` of them (Python: enough to reach the
    closest point from eps). Each piece between rungs spans a ratio 4 (at most) at distance >= eps
    from the pole, so the product rule converges alike on every piece (Bernstein ellipse rho >= 3).
    Graded from the segment's end, not from the peak (``k eps``), a segment that starts beyond the
    peak leaves its top pieces empty, and :func:`_residual_v` skips empty pieces in primal passes.
    The lines start (near) / end (far) at the top / bottom of the ladder graded from the peak
    itself (:func:`_lines`), whatever the segment. The positions come from the detached ``g`` array,
    so a new g within a rung count compiles no new kernel."""
    if not plan.ladder:
        return [], [], None, None
    F = type(geo.h)
    width = _peak_width(F, g)
    n = len(plan.ladder)
    if plan.forward:
        s = dr.maximum(hv.v_a, width)
        return [s * PEAK_RATIO ** k for k in range(n)], [], plan.ladder[-1] * width, None
    s = dr.minimum(hv.v_b, 1.0 / width)                  # v_b = inf: the far half is unbounded
    return [], [s * PEAK_RATIO ** -k for k in range(n)], None, 1.0 / (plan.ladder[-1] * width)


def _kinks_v(geo, kinks) -> list:
    """The kinks of f (ray parameters, possibly in double precision, NaN = none) as v, with
    :data:`NO_KINK_V` where there is none (v is formed in double either way)."""
    out = []
    for t in kinks:
        ok = dr.isfinite(t)
        out.append(dr.select(ok, geo.v(dr.select(ok, t, geo.t_h64)), NO_KINK_V))
    return out


def _line_min(geo, medium: Medium):
    """(line_min, H_min): the shortest half (in v or w) that takes line terms, and the smallest
    optical distance over channels, H_min = min sigma_t h (>= :data:`H_VACUUM`). Hazard: on a shorter
    half the line terms are differences of nearly equal E1 values (relative error ~ eps (|ln H| + 1.5)
    |df/f| / length^2, see :data:`LINE_CANCEL`); there the residual rule carries all of f. The Python
    test keeps float64 kernels at :data:`LINE_MIN`."""
    F = type(geo.h)
    H_min = dr.maximum(medium.sigma_t_min() * geo.h, H_VACUUM)
    eps = 2.0 ** -53 if dr.type_v(F) == dr.VarType.Float64 else 2.0 ** -24
    k_line = LINE_CANCEL * eps / LINE_TOL
    if k_line * (-math.log(H_VACUUM) + LINE_LN0) > LINE_MIN ** 2:
        return dr.maximum(LINE_MIN, dr.sqrt(k_line * (dr.maximum(-dr.log(H_min), 0.0) + LINE_LN0))), H_min
    return LINE_MIN, H_min


class _Lines(NamedTuple):
    """The lines through two values of f per half: near l(v) = r0 + r1 v on [v_l, v_n], far
    l(w) = s0 + s1 w on [w_f, w_m] (lists per channel; 0 on a half below line_min); v_top, w_T: where
    the far residual's v piece ends and its w piece starts (v_top = v_f where the w rule takes the
    whole far half, :data:`W_ONLY`); R_b: the far residual at w_b."""
    r0: list
    r1: list
    s0: list
    s1: list
    v_top: object
    w_T: object
    R_b: list


def _chord(x0, f0, x1, f1, line_min):
    """(a, b) of the line a + b x through (x0, f0), (x1, f1) per channel; 0 where x1 - x0 is not
    above ``line_min`` (see :func:`_line_min`)."""
    dx = x1 - x0
    ok = dx > line_min
    b = [dr.select(ok, (y1 - y0) / dr.select(ok, dx, 1.0), 0.0) for y0, y1 in zip(f0, f1)]
    a = [dr.select(ok, y0 - s * x0, 0.0) for y0, s in zip(f0, b)]
    return a, b


def _lines(geo, hv: _Halves, f: Angular, line_near, line_far, line_min, H_min, w_only=None) -> _Lines:
    """Closed-form line terms' coefficients: the chord of f on each half, integrated exactly by the
    I/J terms. Hazard: a chord at or across the peak of a narrow HG lobe leaves a residual of the
    opposite sign, larger than f (float32 cancellation of line and residual, 2e-3 at g = 0.99 near
    the ray; a poor degree-6 fit across a backward lobe's flank, 7.5e-4 at g = -0.9, now 7e-6). So
    the near line starts at v_l = v_a but not below the top of a forward lobe's ladder, and the far
    line ends at v_m = v_top (where e^{-H_min (v - v_f)} has fallen by e^{-X_RANGE}, or V_CAP v_f),
    not at v_b, and not beyond the bottom of a backward lobe's ladder. ``w_only``: the lanes whose far
    half the w rule takes whole (:data:`W_ONLY`; None: none), without a far line (v_m = v_f)."""
    v_l = dr.clip(line_near, hv.v_a, hv.v_n) if line_near is not None else hv.v_a
    f_l = f(*_at(geo.point_v(v_l)))
    f_n = f(*_at(geo.point_v(hv.v_n)))
    f_f = f(*_at(geo.point_v(hv.v_f)))
    fin = dr.isfinite(hv.v_b)
    f_b = f(*_at(geo.point_far_end()))
    if not _never(fin):
        f_b_fin = f(*_at(geo.point_v(dr.select(fin, hv.v_b, 1.0))))
        f_b = [dr.select(fin, x, y) for x, y in zip(f_b_fin, f_b)]
    r0, r1 = _chord(v_l, f_l, hv.v_n, f_n, line_min)
    v_top = dr.minimum(dr.minimum(hv.v_b, hv.v_f + X_RANGE / H_min), V_CAP * hv.v_f)
    if w_only is not None:
        v_top = dr.select(w_only, hv.v_f, v_top)
    w_T = -1.0 / v_top
    v_m = dr.clip(line_far, hv.v_f, v_top) if line_far is not None else v_top
    w_m = -1.0 / v_m
    f_m = f(*_at(geo.point_v(v_m)))
    s0, s1 = _chord(hv.w_f, f_f, w_m, f_m, line_min)
    w_b = hv.w_b
    R_b = [(fb - (a + b * w_b)) / (1.0 + w_b * w_b) for fb, a, b in zip(f_b, s0, s1)]
    return _Lines(r0, r1, s0, s1, v_top, w_T, R_b)


class _Ends(NamedTuple):
    """The closed-form terms of one extinction channel: the seed's Delta I0, I1, J0, J1 (J1 with J_e),
    each already times 1/h, T(t_b), s(H v_b) for the far residual's exact end piece, and
    s(H v_f) and T_f, J_e's values where the far half starts."""
    dI0: object
    dI1: object
    dJ0: object
    dJ1: object
    T_b: object
    je_b: object
    je_f: object
    T_f: object


def _endpoint_terms(geo, hv: _Halves, st, ih, reduced: bool) -> _Ends:
    """The 3 complex E1 (at v_a, at the shared closest point v = 1 / w = -1, at v(t_b); 4 with
    ``reduced=False``, the far half evaluating Ei at w_h itself) and 2 real E1 of one channel, as the
    differences I0..Je over the halves. Hazards: every term carries its own T (no over/underflow for
    lights behind the camera, thick media, t_b = inf) and is scaled by ``ih`` = 1/h before T (no
    float32 underflow of T x (something ~ h) for lights on the ray line); H >= :data:`H_VACUUM`."""
    F = type(geo.h)
    _, C, _ = _types(F)
    Hc = dr.maximum(st * geo.h, H_VACUUM)
    S_a = _S(C, Hc, hv.v_a)
    S_h = e1_scaled_diagonal(Hc)      # v = 1: S(H(1+i)), no arctangent (special.py region [A1])

    def bounded_end(geo, hv, Hc, S_h):
        """S(H(v_e + i)), s(H v_b), T(t_b): a bounded segment's end terms"""
        return (_S(C, Hc, hv.v_e), _s1(Hc * dr.select(dr.isfinite(hv.v_b), hv.v_b, 1.0)),
                dr.select(hv.fin_b, _T_v(geo, st, hv.v_e), 0.0))

    # at t_b = inf, T_b = 0 multiplies them (and v_e = 1: S_e = S_h): only bounded segments evaluate
    # them, under a symbolic if (:func:`_branches`), saving 1 complex and 1 real E1 in open fog
    S_e, je_b, T_b = _bounded_only(hv.fin_b, (geo, hv, Hc, S_h), bounded_end,
                                   lambda geo, hv, Hc, S_h: (S_h, F(0.0), F(0.0)), geo.h, st, hv)
    S_hf = S_h if reduced else dr.conj(e1_scaled(dr.conj(C(Hc, Hc)), right_half=True))
    S_n = _pick(hv.has_far, S_h, S_e)
    S_f = _pick(hv.has_near, S_hf, S_a)
    # the halves meet at the closest point, where t + r = t_h + h (no distance formed; t_h > t_a >= 0
    # there, so no cancellation): T_n and T_f are T_h, or the segment's own ends where a half is the
    # whole segment
    T_a = _T_v(geo, st, hv.v_a)
    T_h = dr.exp(-st * (geo.t_h + geo.h))
    T_n = dr.select(hv.has_far, T_h, T_b)
    T_f = dr.select(hv.has_near, T_h, T_a)
    je_f = _s1(Hc * hv.v_f)
    near, far = hv.has_near, hv.has_far
    dI0 = dr.select(near, T_n * (S_n.imag * ih) - T_a * (S_a.imag * ih), 0.0)
    dI1 = dr.select(near, T_a * (S_a.real * ih) - T_n * (S_n.real * ih), 0.0)
    dJ0 = dr.select(far, T_b * (S_e.imag * ih) - T_f * (S_f.imag * ih), 0.0)
    dJ1 = dr.select(far, T_b * ((je_b - S_e.real) * ih) - T_f * ((je_f - S_f.real) * ih), 0.0)
    return _Ends(dI0, dI1, dJ0, dJ1, T_b, je_b, je_f, T_f)


def _anisotropic(geo, ends, medium: Medium, spec: LightSpec, kinks_v) -> list:
    """The closed form for any f: per channel 2 sigma_s (line terms + residuals). The line terms
    (:func:`_lines`, :func:`_endpoint_terms`) integrate the chords exactly; the residual
    (f - l)/(1+v^2) is integrated by the exact exponential product rule on pieces split at the kinks
    of f and the HG peak's breakpoints (no extra E1): near half in v (:func:`_residual_v`), far half in
    v up to v_top and beyond in w (:func:`_residual_w`), or all in w where it starts optically close
    to the light (:data:`W_ONLY`: the v piece is then empty, and skipped in primal passes)."""
    F = type(geo.h)
    f, plan, nc = spec.f, spec.plan, medium.channels()
    hv = _halves(geo, ends)
    peak_near, peak_far, line_near, line_far = _peak_breakpoints(geo, hv, plan, spec.g)
    line_min, H_min = _line_min(geo, medium)
    # only a narrow forward lobe's far half (W_ONLY): a backward lobe peaks there, and a nearly
    # constant f is better served by the far line
    w_only = medium.sigma_t_max() * (geo.h * hv.v_f) <= W_ONLY if plan.ladder and plan.forward else None
    ln = _lines(geo, hv, f, line_near, line_far, line_min, H_min, w_only)
    bps_near, bps_far = _sort(kinks_v + peak_near), _sort(kinks_v + peak_far)
    ih = 1.0 / geo.h
    K = plan.degree
    # (the ladder's rungs alone split the near half, and f G has no other singularity: merge_ratio)
    one = bool(plan.ladder) and plan.forward and not kinks_v and spec.transmit is None
    # pieces between breakpoints may be empty: skipped under symbolic ifs in primal passes (f's
    # values stand for every parameter f reads)
    skip = _branches(geo.h, medium.sigma_t, medium.sigma_s, ln.r0, ln.r1, ln.s0, ln.s1, ln.R_b)
    # derivative passes: such a near half in one rule in u = asinh(v / eps) (:func:`_sinh_rule_v`)
    sinh = (sinh_nodes(K, len(plan.ladder)), _peak_width(F, spec.g)) if one and not skip and SINH_DERIVATIVES \
        else None
    out = [F(0.0) for _ in range(nc)]
    for gi, st in enumerate(medium.sigma_t):
        H = st * geo.h
        e = _endpoint_terms(geo, hv, st, ih, plan.reduced)
        near = _residual_v(geo, st, H, f, K, hv.v_a, hv.v_n, bps_near,
                           lambda v, c: ln.r0[c] + ln.r1[c] * v, nc, ih, skip, hold=not skip, one=one, sinh=sinh)
        far_v = _maybe_empty(lambda lo, hi: _residual_v(geo, st, H, f, K, lo, hi, bps_far,
                                                        lambda v, c: ln.s0[c] - ln.s1[c] / v, nc, ih, skip),
                             hv.v_f, ln.v_top, nc, skip and w_only is not None)
        far_w = _residual_w(geo, st, H, f, K, ln.w_T, hv.w_b, bps_far,
                            lambda w, c: ln.s0[c] + ln.s1[c] * w, ln.R_b, e.T_b, e.je_b, nc, ih, skip,
                            None if w_only is None else (hv.w_f, e.je_f, e.T_f))
        ends = None if skip else _near_ends(geo, hv, f, st, ih, ln)
        for c in (range(nc) if medium.grey else [gi]):
            lin = ln.r0[c] * e.dI0 + ln.r1[c] * e.dI1 + ln.s0[c] * e.dJ0 + ln.s1[c] * e.dJ1
            n_c = near[c] if ends is None else near[c] + ends[c]
            resid = dr.select(hv.has_near, n_c, 0.0) + dr.select(hv.has_far, far_v[c] + far_w[c], 0.0)
            out[c] = 2.0 * medium.sigma_s[c] * (lin + resid)
    return out


# --------------------------------------------------------------------------------------------
# Derivative passes: the near half's pieces at fixed v, its ends by the Leibniz rule
# --------------------------------------------------------------------------------------------
#
# The near half's exact residual integral ih int_{v_a}^{v_n} T(v) R(v) dv does not depend on where
# it is split. So derivative passes hold its piece edges (ladder rungs, kinks) at their values:
# d/dtheta of each piece is then the rule applied to d/dtheta (T R) at fixed nodes, and the half's
# outer ends add their Leibniz terms, ih [T R dv] from v_a to v_n (:func:`_near_ends`). AD of the rule
# with moving nodes differentiates the same integral to the rule's accuracy, through every node's
# position: hg_halo's reverse pass over every parameter at 256^2, 16 spp, 4.35x -> 3.95x the primal
# (``scripts/gradients.py``). Against central differences of the float64 quadrature the light
# position's derivative is 8e-6 of |grad L| where moving nodes gave 2.5e-5 (g = 0.99; per component,
# 2.1e-4 of a component 55x smaller than |grad L|, against 3.4e-5). Not the far half: there the
# natural scale moves with the geometry (v_f ~ 1/h for a light next to the ray line, the tail's
# e^{H/w} as w -> 0), and nodes held in v or w resolve the derivative poorly (d/dp 6.5e-3 off for a
# light 1e-4 from the ray behind the camera, 0.21 at g = -0.99: tests/test_gradients.py's core rays).
# The lines stay differentiated: held, they leave the rule the whole of f's derivative to integrate
# (d/dI 4e-3 off at g = -0.99). A forward HG lobe's near half (its ladder's rungs alone) is held as
# one piece in u = asinh(v / eps), integrated by :func:`_sinh_rule_v` (:data:`SINH_DERIVATIVES`).

def _near_ends(geo, hv: _Halves, f: Angular, st, ih, ln: _Lines):
    """The near residual's Leibniz terms, zero in value: per channel ih [T R dv] from v_a to v_n
    (R = (f - r0 - r1 v)/(1+v^2)), with coefficients that carry no derivative; None where neither end
    has one. An end without one (v_n = 1 where the segment spans the closest point) adds nothing."""
    def term(v, sign):
        if not dr.grad_enabled(v):
            return None
        with dr.suspend_grad():
            fv = f(*_at(geo.point_v(v)))
            k = (sign * ih * _T_v(geo, st, v)) / (1.0 + v * v)
            coef = [k * (y - (r0 + r1 * v)) for y, r0, r1 in zip(fv, ln.r0, ln.r1)]
        dv = v - dr.detach(v)
        return [c * dv for c in coef]

    terms = [t for t in (term(hv.v_a, -1.0), term(hv.v_n, 1.0)) if t is not None]
    if not terms:
        return None
    return [sum(t[c] for t in terms[1:]) + terms[0][c] for c in range(len(terms[0]))]


# --------------------------------------------------------------------------------------------
# Residual integration
# --------------------------------------------------------------------------------------------

def _residual_v(geo, sigma_t, H, angular_fn, K, v_lo, v_hi, bps, line, nc, ih=1.0, skip=False, hold=False,
                one=False, sinh=None):
    """Sum over the pieces of [v_lo, v_hi] (split at bps) of int e^{-Hv}(f-l)/(1+v^2) dv,
    times e^{-sigma_t t_h} (carried by T at each piece's low end), times ``ih`` (applied before T).
    ``skip``: the pieces in a symbolic loop, each under a symbolic ``if`` on being non-empty
    (:func:`_sum_pieces`). ``hold``: the edges without derivatives (the near half in derivative
    passes, whose ends' terms :func:`_near_ends` adds). ``one``: the breakpoints are an HG ladder's
    rungs alone; in primal passes, lanes whose whole [v_lo, v_hi] :func:`merge_ratio` allows take it
    as one piece, those it spans two rungs at most as two (:data:`ONE_PIECE_EXTRA`), the others the
    ladder's pieces. ``sinh``: (N, eps), the held half in one N-node rule in u = asinh(v/eps)
    instead (:func:`_sinh_rule_v`, derivative passes)."""
    edges = [v_lo] + [dr.clip(b, v_lo, v_hi) for b in bps] + [v_hi]
    if hold:
        edges = [dr.detach(e) for e in edges]
    if hold and sinh is not None:
        return _sinh_rule_v(geo, sigma_t, angular_fn, sinh[0], edges[0], edges[-1], sinh[1], line, nc, ih)

    def rule(KK, lo, hi):
        return _piece_v(geo, sigma_t, H, angular_fn, KK, lo, hi, line, nc, ih)

    def pieces(lo, hi):
        return _sum_pieces(lambda a, b, last: rule(K, a, b), edges, nc, skip)

    degrees = (K,) + tuple(K + e for e in ONE_PIECE_EXTRA if K >= 2 and K + e <= ONE_PIECE_MAX_DEGREE)
    if not (one and skip and LOOP_PIECES and len(degrees) > 1 and len(edges) > 2):
        return pieces(v_lo, v_hi)
    level = _one_piece_level(v_lo, v_hi, degrees)
    two = v_hi <= (PEAK_RATIO * PEAK_RATIO) * v_lo
    return dr.if_stmt((v_lo, v_hi), level > 0, lambda lo, hi: _by_degree(level - 1, degrees, rule, lo, hi),
                      lambda lo, hi: dr.if_stmt((lo, hi), two, lambda lo, hi: _two_pieces(rule, K, lo, hi),
                                                pieces))


def _sinh_rule_v(geo, sigma_t, angular_fn, N, lo, hi, eps, line, nc, ih):
    """ih int_lo^hi T(v) (f - l)/(1+v^2) dv by the N-node Gauss–Legendre rule in u = asinh(v/eps)
    (dv = sqrt(eps^2 + v^2) du): a forward lobe's near half in derivative passes, where ``lo``, ``hi``
    and ``eps`` are held (the nodes carry no derivative; :func:`_near_ends` adds the ends'). The map
    puts the lobe's poles v = ±i eps at u = ±i pi/2 whatever eps, and turns T's e^{-Hv} into a
    smooth step of width O(1) in u, so one rule spans what the ladder splits into rungs
    (:func:`sinh_nodes`)."""
    F = type(geo.h)
    u_lo, u_hi = dr.asinh(lo / eps), dr.asinh(hi / eps)
    a, c = 0.5 * (u_hi - u_lo), 0.5 * (u_hi + u_lo)
    tau, weights = angular.gauss_legendre(N)
    acc = [F(0.0) for _ in range(nc)]
    for tj, wj in zip(tau, weights):
        v = eps * dr.sinh(dr.fma(a, float(tj), c))
        _, xpos, wl, cos = geo.point_v(v)
        fv = angular_fn(wl, cos, xpos)
        k = (float(wj) * dr.sqrt(dr.fma(v, v, eps * eps))) * (0.5 * cos.one_plus) * _T_v(geo, sigma_t, v)
        for ch in range(nc):
            acc[ch] = dr.fma(k, fv[ch] - line(v, ch), acc[ch])
    return [dr.select(hi > lo, (a * ih) * x, 0.0) for x in acc]


def sinh_nodes(K: int, rungs: int) -> int:
    r"""Nodes of :func:`_sinh_rule_v` for a plan of ``rungs`` ladder rungs at degree K. The plan's lobe
    width is eps > 4^-rungs, so a near half (v in (0, 1]) spans at most a = asinh(4^rungs)/2 each side
    of its centre in u. Its integrand's singularities lie on Im u = ±pi/2 (f's poles v = ±i eps; those
    of 1/(1+v^2), v = ±i, at Re u >= asinh(1/eps), beyond the half's end): the Bernstein ellipse of
    semi-minor axis pi/2, :math:`
ho = q + \sqrt{1 + q^2}`, q = (pi/2)/a, and N is the least with
    :math:`
ho^N \ge 
ho(4)^{K+1}` = 3^{K+1}, a ladder rung's rate (:func:`merge_ratio`). K = 6: 13
    nodes at 3 rungs (g = 0.9; the ladder: 4 pieces of 7), 16 at 4 (g = 0.99: 5 of 7), 23 at 6."""
    a = 0.5 * math.asinh(4.0 ** rungs)
    q = 0.5 * math.pi / a
    rho = q + math.sqrt(1.0 + q * q)
    return max(1, math.ceil((K + 1) * math.log(3.0) / math.log(rho) - 1e-9))


def _peak_width(F, g):
    """The HG lobe's width eps in v (:func:`~.light.hg_peak_width`) from the detached g (an array, or
    a Python float)."""
    return hg_peak_width(F(dr.detach(g)) if dr.is_array_v(g) else F(float(g)))


def _two_pieces(rule, K, lo, hi):
    """``rule`` at K on [lo, m] and [m, hi], m = sqrt(lo hi): two pieces of one ratio, each at most a
    rung's where hi / lo <= PEAK_RATIO^2 (:func:`_residual_v`)."""
    mid = dr.sqrt(lo * hi)
    return [a + b for a, b in zip(rule(K, lo, mid), rule(K, mid, hi))]


def merge_ratio(K: int, K_merged: int) -> float:
    r"""The largest ratio q = hi/lo of a piece [lo, hi] (lo > 0) whose product rule at degree
    ``K_merged`` converges at least as fast as a full ladder rung's (ratio :data:`PEAK_RATIO`) at
    degree K. The residual's singularities are the lobe's poles at :math:`\pm i\epsilon` and those of
    :math:`1/(1+v^2)` at :math:`\pm i` (the exponential weight is entire and integrated exactly). A pole
    at 0 lies on a smaller Bernstein ellipse of [lo, q lo] than either (the ellipse's parameter grows
    with the sum of the distances to its foci lo and q lo): :math:`\rho(q) = (\sqrt q + 1)/(\sqrt q -
    1)`, and :math:`\rho(q)^{K_m} \ge \rho(4)^{K + 1}`, the merged piece credited with one node less
    than it has for the prefactor of its error: on the lobe's shape :math:`(\epsilon^2 + v^2)^{-3/2}`
    the largest error over pieces starting at eps/2 … 200 eps is at most a rung's for K = 2 … 10
    (K = 6: q = 6.16 at K + 3, 10.4 at K + 6; the rate alone allowed 7.44 and 12.1, where the limit
    measured is 7.0 and 11.2: ``tests/test_dual.py::test_merge_ratio_keeps_a_rungs_error``)."""
    root = math.sqrt(PEAK_RATIO)
    rho = ((root + 1.0) / (root - 1.0)) ** ((K + 1) / K_merged)
    return ((rho + 1.0) / (rho - 1.0)) ** 2


def _one_piece_level(v_lo, v_hi, degrees):
    """Per lane, 1 + the index into ``degrees`` of the least degree that takes [v_lo, v_hi] as one
    piece (a full rung's ratio at ``degrees[0]``, :func:`merge_ratio` beyond), 0 where none does."""
    U = dr.uint32_array_t(type(v_lo))
    q = v_hi / dr.maximum(v_lo, V_MIN)
    level = U(0)
    for i in range(len(degrees), 0, -1):
        limit = PEAK_RATIO if i == 1 else merge_ratio(degrees[0], degrees[i - 1])
        level = dr.select(q <= limit, U(i), level)
    return level


def _by_degree(level, degrees, rule, lo, hi):
    """``rule(K, lo, hi)`` at K = ``degrees[level]``, under symbolic ifs."""
    if len(degrees) == 1:
        return rule(degrees[0], lo, hi)
    return dr.if_stmt((lo, hi), level == 0, lambda lo, hi: rule(degrees[0], lo, hi),
                      lambda lo, hi: _by_degree(level - 1, degrees[1:], rule, lo, hi))


#: primal passes integrate a half's residual pieces in one symbolic loop (:func:`_sum_pieces`)
LOOP_PIECES = True


def _sum_pieces(piece, edges, nc, skip):
    """Σ over the pieces [edges[k], edges[k+1]] of ``piece(lo, hi, last)`` (a list of nc Float, 0
    where hi <= lo; ``last``: the piece is the last one, a Python bool or, in the loop, a Bool).

    With ``skip`` (primal passes) and more than one piece: one symbolic loop over the pieces, each
    under a symbolic ``if`` on being non-empty, so the piece's K+1 nodes are traced once, however many
    pieces the breakpoints make (tracing was a quarter of hg_halo's frame), and SIMD packets whose piece
    is empty skip it (a segment starting beyond an HG peak leaves the peak's pieces empty). Otherwise
    (derivative passes: Dr.Jit differentiates symbolic loops in reverse mode only by storing every
    iteration) the pieces are unrolled and every lane evaluates each."""
    n = len(edges) - 1
    if not skip or n == 1:
        parts = [piece(lo, hi, k == n - 1) for k, (lo, hi) in enumerate(zip(edges[:-1], edges[1:]))]
    elif not LOOP_PIECES:
        parts = [_maybe_empty(lambda lo, hi: piece(lo, hi, k == n - 1), lo, hi, nc, True)
                 for k, (lo, hi) in enumerate(zip(edges[:-1], edges[1:]))]
    else:
        return _loop_pieces(piece, edges, nc)
    return [sum(p[ch] for p in parts[1:]) + parts[0][ch] for ch in range(nc)]


def _loop_pieces(piece, edges, nc):
    """:func:`_sum_pieces`' symbolic loop: the piece's ends picked from ``edges`` by a select chain.
    Each lane runs from its first non-empty piece to its last (the edges are sorted, and clipped to
    the ends, so the empty pieces lead or trail): its empty pieces cost no iteration at all, not
    even the skipped ``if`` (hg_halo: 2 of 4 near-half pieces per lane)."""
    F = type(edges[0])
    U = dr.uint32_array_t(F)
    n = len(edges) - 1
    width = max(dr.width(e) for e in edges)
    k0, k1 = U(0), U(n)
    for e in edges[1:-1]:
        k0 += dr.select(e <= edges[0], U(1), U(0))
        k1 -= dr.select(e >= edges[-1], U(1), U(0))

    def pick(k, xs):
        out = xs[0]
        for j, x in enumerate(xs[1:], 1):
            out = dr.select(k == j, x, out)
        return out

    def body(k, acc):
        lo, hi = pick(k, edges[:-1]), pick(k, edges[1:])
        part = _maybe_empty(lambda lo, hi: piece(lo, hi, k == n - 1), lo, hi, nc, True)
        return k + 1, [a + b for a, b in zip(acc, part)]

    state = (k0 + dr.zeros(U, width), [dr.zeros(F, width) for _ in range(nc)])
    return dr.while_loop(state, lambda k, acc: k < k1, body, label="airlight residual pieces")[1]


def _maybe_empty(piece, lo, hi, nc, skip):
    """``piece(lo, hi)`` (a list of nc Float, 0 where hi <= lo), under a symbolic ``if`` on hi > lo
    when ``skip``: SIMD packets whose pieces are all empty skip its nodes."""
    if not skip:
        return piece(lo, hi)
    return dr.if_stmt((lo, hi), hi > lo, piece, lambda lo, hi: [type(lo)(0.0) for _ in range(nc)])


def _piece_v(geo, sigma_t, H, angular_fn, K, lo, hi, line, nc, ih):
    """One piece [lo, hi] of :func:`_residual_v`: the exponential product rule, K+1 nodes."""
    F = type(geo.h)
    delta = 0.5 * (hi - lo)
    c = 0.5 * (hi + lo)
    W = angular.product_weights(H * delta, K)
    T_lo = _T_v(geo, sigma_t, lo)
    acc = [F(0.0) for _ in range(nc)]
    for j, tj in enumerate(angular.nodes(K)):
        v = dr.fma(delta, tj, c)
        t, xpos, wl, cos = geo.point_v(v)
        fv = angular_fn(wl, cos, xpos)
        inv = 0.5 * cos.one_plus                 # 1/(1+v^2), formed by point_v
        for ch in range(nc):
            acc[ch] = dr.fma(W[j], (fv[ch] - line(v, ch)) * inv, acc[ch])
    return [dr.select(delta > 0, ((delta * ih) * a) * T_lo, 0.0) for a in acc]


def _residual_w(geo, sigma_t, H, angular_fn, K, w_lo, w_hi, bps, line, R_b, T_b, s_b, nc, ih=1.0,
                skip=False, start=None):
    """Gauss–Legendre in w of T(t) R(w), R = (f - l)/(1+w^2), on [w_lo, w_hi] (the far tail),
    split at ``bps``. On the last piece (touching w_hi, where e^{H/w} steps to 0 as w -> 0 in thin
    media) the residual's end value R_b is integrated exactly,
    int e^{H/w} dw = [e^{H/w}(w + H s(Hv))] (s(x) = e^x E1(x), ``s_b`` = s(H v_b)), and the Gauss
    rule only sees R - R_b, which vanishes where the step is. Every term is times ``ih``, applied
    before T. ``skip``: as :func:`_residual_v`'s."""
    bw = [dr.select(b > 0, -1.0 / dr.maximum(b, V_MIN), NO_KINK_W) for b in bps]
    edges = [w_lo] + [dr.clip(b, w_lo, w_hi) for b in bw] + [w_hi]

    def piece(lo, hi, last):
        # the last piece's rule sees R - R_b (in the loop: R_b on the last piece, 0 before it)
        R_end = (R_b if last else None) if isinstance(last, bool) else [dr.select(last, r, 0.0) for r in R_b]
        return _piece_w(geo, sigma_t, angular_fn, K, lo, hi, line, R_end, nc, ih)

    out = _sum_pieces(piece, edges, nc, skip)
    lo = edges[-2]
    Hc = dr.maximum(H, H_VACUUM)
    v_lo = -1.0 / dr.minimum(lo, -V_MIN)
    s_lo, T_lo = _low_end(geo, sigma_t, Hc, lo, v_lo, start, skip)
    B0 = T_b * ((w_hi + Hc * s_b) * ih) - T_lo * ((lo + Hc * s_lo) * ih)
    return [o + dr.select(w_hi > lo, r * B0, 0.0) for o, r in zip(out, R_b)]


def _low_end(geo, sigma_t, Hc, lo, v_lo, start, skip):
    """(s(H v_lo), T(v_lo)) at the low end of the far residual's last w piece: ``start`` =
    (w_f, s(H v_f), T_f), J_e's values where the far half starts, serves lanes whose piece starts
    there (a far half that the w rule takes whole, :data:`W_ONLY`: the w piece begins at w_T = w_f
    bit for bit, where v_lo = -1/w_f is v_f to rounding); the others evaluate one
    more real E1 and exponential, under a symbolic ``if`` where ``skip`` (hg_halo, every lane
    served: that E1 was 0.8 ms of its 14.6 ms of kernels at 512², an ad-hoc timing with it
    removed)."""
    def evaluate(Hc, v, s, T):
        return _s1(Hc * v), _T_v(geo, sigma_t, v)

    if start is None:
        return evaluate(Hc, v_lo, None, None)
    w_f, s_f, T_f = start
    other = lo != w_f
    if skip:
        return dr.if_stmt((Hc, v_lo, s_f, T_f), other, evaluate, lambda Hc, v, s, T: (s, T))
    s_o, T_o = evaluate(Hc, v_lo, s_f, T_f)
    return dr.select(other, s_o, s_f), dr.select(other, T_o, T_f)


def _piece_w(geo, sigma_t, angular_fn, K, lo, hi, line, R_end, nc, ih):
    """One piece [lo, hi] of :func:`_residual_w`: Gauss–Legendre, K+1 nodes, of T R (of T (R - R_end)
    on the last piece)."""
    F = type(geo.h)
    delta = 0.5 * (hi - lo)
    c = 0.5 * (hi + lo)
    tau, wts = angular.gauss_legendre(K + 1)
    acc = [F(0.0) for _ in range(nc)]
    for tj, wj in zip(tau, wts):
        w = dr.minimum(dr.fma(delta, float(tj), c), -V_MIN)
        t, xpos, wl, cos = geo.point_w(w)
        T = _T_v(geo, sigma_t, -1.0 / w)
        fv = angular_fn(wl, cos, xpos)
        inv = 0.5 * cos.one_minus                # 1/(1+w^2), formed by point_w
        for ch in range(nc):
            R = (fv[ch] - line(w, ch)) * inv
            if R_end is not None:
                R = R - R_end[ch]
            acc[ch] += ((float(wj) * delta * ih) * R) * T      # ih before T: no float32 underflow
    return [dr.select(delta > 0, a, 0.0) for a in acc]


def _sort(xs: list) -> list:
    """Sorting network (bubble) for a short list of Dr.Jit arrays."""
    xs = list(xs)
    n = len(xs)
    for i in range(n):
        for j in range(n - 1 - i):
            a, b = xs[j], xs[j + 1]
            xs[j], xs[j + 1] = dr.minimum(a, b), dr.maximum(a, b)
    return xs


def _hypot(a, b):
    """sqrt(a^2 + b^2) without overflow or underflow of the squares (b > 0)."""
    a = dr.abs(a)
    m, n = dr.maximum(a, b), dr.minimum(a, b)
    q = n / m
    return m * dr.sqrt(dr.fma(q, q, 1.0))


def _r_plus_dt(dt, r, h):
    """r + (t - t_h) without cancellation (= h^2 / (r - dt) for dt < 0); it equals h v."""
    return dr.select(dt < 0, h * (h / (r - dt)), r + dt)



# --------------------------------------------------------------------------------------------
# Where the closed form cancels: the Gauss rule in v, and the final clamps
# --------------------------------------------------------------------------------------------

class _Fallback(NamedTuple):
    """Which lanes take the Gauss rule in v (``use``), its width ``DV`` = v_b - v_a there (0
    elsewhere), v_a and t + r at t_a (``P_a``)."""
    use: object
    DV: object
    v_a: object
    P_a: object


def _cancellation(geo, ends, medium: Medium) -> _Fallback:
    r"""Where the closed form's endpoint differences cancel catastrophically:

    * ``short``: a segment shorter than :data:`SHORT` times its distance scale;
    * ``aligned`` (narrow): the segment subtends less than :data:`ALIGNED` times the angle left
      beyond it to the end of the ray line, both in atan v (the light near the ray *line*, ahead of or
      behind the segment, or far from a short segment), while its optical depth
      :math:`\sigma_t h (v_b - v_a)` is below :data:`ALIGNED_DEPTH` (beyond it T(t_b)/T(t_a) < e^{-1}:
      no cancellation; unbounded segments never take the rule).

    Precision: :math:`v_b - v_a = (t_b - t_a)(q_a + q_b)/((r_a + r_b) h)` (q = r + t - t_h = h v) comes
    from the exact length and double-precision ends, not from a difference of nearly equal v. Lanes
    that keep the closed form get DV = 0: every value stays finite in the discarded branch, which
    reverse-mode AD would otherwise turn into NaN gradients."""
    F = type(geo.h)
    h = geo.h
    _, _, t_a, t_b = ends
    fin_b = dr.isfinite(t_b)
    length64 = t_b - t_a                 # formed in double (as Geometry.r); t_a stands in for inf
    length = F(length64)
    dt_a = F(t_a - geo.t_h64)
    dt_b = F(dr.select(fin_b, t_b, t_a) - geo.t_h64)
    short = fin_b & (length < SHORT * (dr.abs(dt_a) + h))
    len_fin = dr.select(fin_b, length, 0.0)
    r_a, r_b = _hypot(dt_a, h), _hypot(dt_b, h)
    q_a, q_b = _r_plus_dt(dt_a, r_a, h), _r_plus_dt(dt_b, r_b, h)
    v_a = geo.v(t_a)
    # v_b - v_a >= 0; for absurd lengths the product may overflow, but no inf is then divided
    dv = len_fin * (((q_a + q_b) / (r_a + r_b)) / h)
    # atan(v_b) - atan(v_a) without cancellation at large v, against atan(1/v_a) = pi/2 - atan(v_a)
    # (dv / (1 + v_a v_b), the product formed without overflow for v up to V_MAX)
    iv_a = 1.0 / v_a
    rest = dr.atan(iv_a)
    tan_span = dr.select(v_a > 1.0, (dv * iv_a) / (iv_a + (v_a + dv)), dv / dr.fma(v_a, v_a + dv, 1.0))
    span = dr.select(fin_b, dr.atan(tan_span), rest)
    depth = dr.select(fin_b, medium.sigma_t_max() * (h * dv), dr.inf)
    aligned = ~short & (span < ALIGNED * rest) & (depth < ALIGNED_DEPTH)
    use = short | aligned
    return _Fallback(use, dr.select(use, dv, 0.0), v_a, F(t_a) + r_a)


def _gauss_rule_v(geo, fb: _Fallback, f: Angular, kinks_v, medium: Medium, loop: bool = False) -> list:
    r"""The fallback rule: Gauss–Legendre (:data:`FALLBACK_NODES`) in v itself of
    :math:`(2/h) \int_{v_a}^{v_b} e^{-H(v - v_a)} f(v)/(1+v^2)\,dv` (times T(t_a), applied by
    :func:`_finalize`), composite at the kinks of f inside (v_a, v_b): a 6-point rule across a kink of
    the spot falloff was 1.6e-3 off. Piece edges in x = v - v_a are clipped to [0, DV], so a lane
    without interior kinks has zero-width pieces (adding exactly 0). The exponent is sigma_t h x,
    relative to T(t_a): full float32 precision however short the segment, however far from the origin.
    ``loop`` (primal passes): the pieces in one symbolic loop, each under an ``if`` on being
    non-empty (:func:`_sum_pieces`: a spot's 3 pieces traced once, and the empty ones skipped)."""
    F = type(geo.h)
    v_a, DV = fb.v_a, fb.DV
    edges = [F(0.0)]
    if kinks_v:
        xs = []
        for b in kinks_v:
            xb = b - v_a
            xs.append(dr.select(xb > 0.0, dr.minimum(xb, DV), 0.0))
        edges += _sort(xs)
    edges.append(DV)
    return _sum_pieces(lambda lo, hi, last: _rule_piece_v(geo, v_a, f, medium, lo, hi), edges,
                       len(medium.sigma_s), loop)


def _rule_piece_v(geo, v_a, f: Angular, medium: Medium, lo, hi) -> list:
    """One piece [lo, hi] (in x = v - v_a) of :func:`_gauss_rule_v`: :data:`FALLBACK_NODES` nodes."""
    F, h = type(geo.h), geo.h
    tau, wts = angular.gauss_legendre(FALLBACK_NODES)
    acc = [F(0.0) for _ in medium.sigma_s]
    width = hi - lo
    for tj, wj in zip(tau, wts):
        x = dr.fma(0.5 * (1.0 + float(tj)), width, lo)     # v - v_a at the node
        v = dr.clip(v_a + x, V_MIN, V_MAX)
        iv = 1.0 / v
        den = v + iv
        s_ = (v - iv) / den                                  # u/sqrt(1+u^2) = (v^2-1)/(v^2+1)
        c_ = 2.0 / den                                       # 1/sqrt(1+u^2) = 2v/(1+v^2)
        wl = s_ * geo.d - c_ * geo.n                         # direction light -> x(t)
        x_at = geo.o + geo.d * (geo.t_h + 0.5 * h * (v - iv))  # u = (v - 1/v)/2
        # mu = -s_; 1 - mu = 2v^2/(1+v^2) = c_ v, 1 + mu = 2/(1+v^2) = c_/v (as Geometry.point_v)
        fv = f(wl, angular.Cosine(-s_, c_ * v, c_ * iv), x_at)
        # dt/r^2 = (2/h) dv/(1+v^2), 1/(1+v^2) = c_/(2v); half-width width/2
        weight = float(wj) * (width / h) * (0.5 * c_ * iv)
        hx = h * x                                           # (t + r) - (t_a + r_a)
        for c in range(len(acc)):
            st = medium.sigma_t[0 if medium.grey else c]
            acc[c] = dr.fma(weight * fv[c], dr.exp(-st * hx), acc[c])
    return acc


def _finalize(closed, geo, ends, medium: Medium, f: Angular, kinks_v) -> list:
    """Both entry points end here: the closed form, or the Gauss rule in v where it cancels
    (:func:`_fallback`), then the clamps. A zero-length segment scatters exactly 0; radiance is never
    negative; non-finite values (only where the integral diverges, a light on the segment, or where a
    flushed denormal divides) and values above :data:`LARGE` become LARGE, the documented large
    finite value.

    Only a bounded, non-empty segment can cancel, so the test and the rule run under ``dr.if_stmt`` on
    that: SIMD packets of unbounded segments (a camera in open fog) skip both. The test alone, in
    double precision with two atan and two hypot, was 5 ms of point_fog's 21 ms frame at 512²
    (``scripts/kernel_profile.py``). Not in a derivative pass (:func:`_branches`)."""
    _, _, t_a, t_b = ends
    length64 = t_b - t_a
    bounded = dr.isfinite(t_b)
    if _never(bounded):
        out = closed
    elif not _branches(closed):
        out = _fallback(closed, geo, ends, medium, f, kinks_v)
    else:
        out = dr.if_stmt((tuple(closed), geo, ends, medium, kinks_v), bounded & (length64 > 0),
                         lambda closed, geo, ends, medium, kinks_v: _fallback(closed, geo, ends, medium, f,
                                                                              kinks_v, branch=True),
                         lambda closed, *rest: closed)
    empty = ~(length64 > 0)
    res = []
    for v in out:
        v = dr.select(dr.isfinite(v), dr.maximum(v, 0.0), LARGE)
        res.append(dr.select(empty, 0.0, dr.minimum(v, LARGE)))
    return res


def _fallback(closed, geo, ends, medium: Medium, f: Angular, kinks_v, branch: bool = False) -> tuple:
    """The closed form ``closed``, replaced by the Gauss rule in v on the lanes where it cancels
    (:func:`_cancellation`, :func:`_gauss_rule_v`). ``branch`` (primal passes): the rule under a
    symbolic ``if`` on those lanes, so SIMD packets where the closed form holds skip its nodes (a
    spot's rule is composite at its beam edges: 18 evaluations of f)."""
    fb = _cancellation(geo, ends, medium)
    if branch:
        F = type(geo.h)
        acc = dr.if_stmt((geo, fb, medium, kinks_v), fb.use,
                         lambda geo, fb, medium, kinks_v: tuple(_gauss_rule_v(geo, fb, f, kinks_v, medium,
                                                                              loop=True)),
                         lambda geo, fb, medium, kinks_v: tuple(F(0.0) for _ in medium.sigma_s))
    else:
        acc = _gauss_rule_v(geo, fb, f, kinks_v, medium)
    res = []
    for c, (a, o) in enumerate(zip(acc, closed)):
        st = medium.sigma_t[0 if medium.grey else c]
        # T(t_a) applied in two halves: T alone may be below the float32 range (e^{-87}) while
        # T x acc is not (acc ~ span / h is large for a light near the ray line)
        T_half = dr.exp(-0.5 * st * fb.P_a)
        res.append(dr.select(fb.use, (T_half * (medium.sigma_s[c] * a)) * T_half, o))
    return tuple(res)


# --------------------------------------------------------------------------------------------
# A numpy front end (tests, benchmarks, the float64 path)
# --------------------------------------------------------------------------------------------

def aligned_buffer(x, dtype):
    """A copy of ``x`` in a 64-byte aligned numpy buffer. Dr.Jit maps numpy memory without copying
    and the buffer's alignment enters the kernel hash: aligned copies keep one kernel for every call
    with the same settings."""
    import numpy as np
    x = np.ascontiguousarray(x, dtype=dtype).ravel()
    buf = np.empty(x.size + 64, dtype=dtype)
    off = (-buf.ctypes.data % 64) // buf.itemsize
    out = buf[off:off + x.size]
    out[...] = x
    return out


def evaluate_numpy(o, d, t_a, t_b, p, sigma_t, sigma_s, intensity, g: float = 0.0, spot=None,
                   degree: int = None, reduced: bool = True, double: bool = False,
                   isotropic_path: bool = True):
    """Evaluate the core on N rays given as numpy arrays, with closed-form angular functions.

    ``o, d, p``: (N, 3); ``t_a, t_b, sigma_t, sigma_s, intensity``: (N,) or scalars (``t_b`` may be
    inf); ``g``: HG asymmetry (0 = isotropic), ``spot``: None or ``(axis (N,3), cutoff_deg,
    beam_deg)``. ``double`` runs the same Dr.Jit code in float64 (to separate formula error from
    float32 rounding). Returns a float64 numpy array (N,).
    """
    import numpy as np
    from drjit.llvm.ad import Float, Float64, Array3f, Array3f64
    F, A3 = (Float64, Array3f64) if double else (Float, Array3f)
    o, d, p = (np.atleast_2d(np.asarray(a, dtype=float)) for a in (o, d, p))
    n = max(len(o), len(d), len(p))

    dt = np.float64 if double else np.float32

    def arr(x):
        return F(aligned_buffer(np.broadcast_to(np.asarray(x, dtype=float), (n,)), dt))

    def vec(x):
        x = np.broadcast_to(x, (n, 3))
        return A3(*(F(aligned_buffer(x[:, k], dt)) for k in range(3)))

    O, D, P = vec(o), vec(d), vec(p)
    med = Medium([arr(sigma_t)], [arr(sigma_s)])
    I = arr(intensity)
    ta, tb = arr(t_a), arr(t_b)
    if g == 0.0 and spot is None and isotropic_path:
        return np.asarray(inscatter_isotropic(O, D, ta, tb, P, med, [I])[0].numpy(), dtype=float)
    G = dr.opaque(F, float(g))  # an opaque g: one kernel for every g (the split is Python-level)
    cutoff = beam = None
    if spot is not None:
        axis, cut_deg, beam_deg = spot
        AX = dr.normalize(vec(np.asarray(axis, dtype=float)))  # as LightModel.spot_axis
        cut, bm = math.radians(cut_deg), math.radians(beam_deg)
        cutoff = Cone(AX, math.cos(cut))
        beam = Cone(AX, math.cos(bm)) if bm < cut else None

    def fn(wl, cos):
        val = angular.hg(cos, G) * I
        if spot is not None:
            val = val * angular.spot_falloff(dr.dot(wl, AX), cut, bm)
        return [val]

    spec = LightSpec(P, fn, FitPlan.of(float(g) if g != 0.0 else None, degree, reduced), g=G,
                     cutoff=cutoff, beam=beam)
    geo = spec.geometry(O, D)
    # a spot's lit part of the segment, solved relative to the closest point, in double precision
    L = radiance(med, spec.lit(O, D, [spec.lit_interval(geo, ta, tb)], geo))[0]
    return np.asarray(L.numpy(), dtype=float)
