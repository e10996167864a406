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

Hazards handled (each has a named test): :math:`H \to 0` and :math:`\sigma_t = 0` (:math:`\zeta` is
clamped to :math:`|\zeta| \ge 10^{-30}`, where :math:`\Im S = -\arg(v+i)` is exact to float rounding);
the light on the ray line (:math:`h` is clamped to :data:`H_EPS` times the light's distance: a large
finite value, never NaN); :math:`t_b=\infty`; short and narrow segments (the difference of nearly
equal endpoint terms is replaced by a 6-point Gauss rule in v of the plain integrand (one such
rule per piece between spot beam edges) when
:math:`t_b - t_a` is below :data:`SHORT` times the distance scale, or when the segment subtends less
than :data:`ALIGNED` of the angle left beyond it at optical depth below :data:`ALIGNED_DEPTH`; see
:func:`_short_fix`); lights on the ray line in thick media (every term is scaled by 1/h before its
transmittance factor, so nothing underflows float32 before the result does).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, List, Optional, Sequence

import drjit as dr

from mitsuba_airlight.core import angular
from mitsuba_airlight.core.geometry import H_EPS, Geometry, _any_perpendicular, _ends, _types  # noqa: F401
from mitsuba_airlight.core.special import e1_scaled

#: optical range of the far-half Bessel piece: beyond it (e^{-X_RANGE} of the integrand) the
#: Gauss rule in w takes over
X_RANGE = 12.0
#: the far-half Bessel piece ends at most at V_CAP * v_f (beyond: Gauss in w)
V_CAP = 3.0
#: segments shorter than SHORT * (|t_h| + h + segment scale) use a Gauss rule instead of differences
SHORT = 1e-3
#: a segment whose subtended angle at the light (in atan v) is below ALIGNED times the angle left
#: beyond it to the end of the ray line, atan(1/v_a), is integrated by the Gauss rule in v of
#: _short_fix: there the closed form's endpoint terms cancel, relative error about eps / ratio.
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
#: in this band of max(|Re zeta|, |Im zeta|), S(zeta) = e^zeta E1(zeta) is taken as -gamma - ln(zeta)
#: (see _S; neglected: |zeta| |ln zeta| < 1e-17 relative to every endpoint difference). Needed in
#: float32: special.e1_scaled returns inf for max(|Re|, |Im|) in [2^-70, 2^-63] in kernels of more
#: than 16 lanes (|zeta|^2 is subnormal and flushed in special._log_arg, whose rescaling starts only
#: below 2^-70); the vacuum clamp H = 1e-30 hits that band at v ~ 1e9..1e11 (a light 1e-9 of its
#: distance off the ray line, behind the segment start). Only the band: elsewhere e1_scaled's own
#: arctan (1 ulp) is more accurate than Dr.Jit's float32 atan (12 ulp) used here.
E1_BAND = (2.0 ** -72, 2.0 ** -62)
_EULER_GAMMA = 0.57721566490153286
#: halves shorter than this (in v or w) take no line terms (see inscatter)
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
#: default degree K of the residual fits: meets the accuracy targets (README, scripts/degree_table.py)
DEFAULT_DEGREE = 6
#: Gauss points of the short/aligned fallback rule
FALLBACK_NODES = 6
#: HG lobes with |g| above this get a residual breakpoint at their peak
G_SPLIT = 0.5

Angular = Callable[..., list]


@dataclass
class Medium:
    """Per-channel medium coefficients as lists of Float (``sigma_t`` of length 1 when grey)."""
    sigma_t: List
    sigma_s: List

    @property
    def grey(self) -> bool:
        return len(self.sigma_t) == 1

    def channels(self) -> int:
        return len(self.sigma_s)


# --------------------------------------------------------------------------------------------
# Endpoint terms
# --------------------------------------------------------------------------------------------

def _S(C, Hc, v):
    """S(H(v+i)) = e^zeta E1(zeta): one complex E1 evaluation (v > 0).

    In :data:`E1_BAND` (max(|Re|, |Im|) of zeta) the two-term expansion -gamma - ln(zeta), with
    ln(zeta) = ln H + ln|v + i| + i arg(v + i), replaces e1_scaled (whose argument is then set to a
    harmless 1 + i, so that no inf reaches the AD graph of the discarded branch).
    """
    mx = Hc * dr.maximum(v, 1.0)
    tiny = (mx >= E1_BAND[0]) & (mx < E1_BAND[1])
    S = e1_scaled(C(dr.select(tiny, 1.0, Hc * v), dr.select(tiny, 1.0, Hc)))
    vs = dr.maximum(v, 1e-30)
    iv = 1.0 / vs
    ln_vi = dr.select(vs > 1.0, dr.log(vs) + 0.5 * dr.log(dr.fma(iv, iv, 1.0)),
                      0.5 * dr.log(dr.fma(vs, vs, 1.0)))
    S_tiny = C(-_EULER_GAMMA - dr.log(Hc) - ln_vi, -dr.atan(iv))
    return _pick(tiny, S_tiny, S)


def _T(geo, sigma_t, t, finite=None):
    """T(t) = exp(-sigma_t (t + r(t))), 0 at t = inf."""
    if finite is None:
        return dr.exp(-sigma_t * (t + geo.r(t)))
    ts = dr.select(finite, t, geo.t_h)
    return dr.select(finite, dr.exp(-sigma_t * (ts + geo.r(ts))), 0.0)


def _s1(x):
    """s(x) = e^x E1(x) for real x > 0 (the J_e term)."""
    return e1_scaled(dr.maximum(x, 1e-30))


def _pick(cond, a, b):
    C = type(a)
    return C(dr.select(cond, a.real, b.real), dr.select(cond, a.imag, b.imag))


# --------------------------------------------------------------------------------------------
# Public entry points
# --------------------------------------------------------------------------------------------

def inscatter_isotropic(o, d, t_a, t_b, p, medium: Medium, intensity: Sequence):
    """Exact single scattering for an isotropic phase function and an isotropic point light.

    ``intensity``: list of Float per channel (W/sr). Returns a list of Float per channel.
    Costs 2 complex E1 per extinction channel (the one at t_b is multiplied by T = 0 when t_b = inf).
    """
    geo = Geometry.of(o, d, p)
    F = type(geo.h)
    _, C, _ = _types(F)
    t_a, t_b, t_a64, t_b64 = _ends(geo, t_a, t_b)
    fin_b = dr.isfinite(t_b64)
    v_a = geo.v(t_a64)
    v_b = geo.v(dr.select(fin_b, t_b64, geo.t_h64))
    # the prefactor sigma_s I / (2 pi h) is applied to Im S before T: for a light on the ray line
    # (h floored at H_EPS x distance) in a thick medium, T Im S ~ T h / (sigma_t u^2) alone
    # underflows float32 where the result does not
    ih = 1.0 / (2.0 * math.pi * geo.h)
    terms = []
    for st in medium.sigma_t:
        Hc = dr.maximum(st * geo.h, 1e-30)
        terms.append((_T(geo, st, t_b, fin_b), _S(C, Hc, v_b).imag * ih,
                      _T(geo, st, t_a), _S(C, Hc, v_a).imag * ih))
    out = []
    for c, (ss, I) in enumerate(zip(medium.sigma_s, intensity)):
        T_b, s_b, T_a, s_a = terms[0] if medium.grey else terms[c]
        k = ss * I
        out.append(T_b * (s_b * k) - T_a * (s_a * k))
    return _short_fix(out, geo, t_a64, t_b64, medium,
                      lambda wl, cos: [I / (4 * math.pi) for I in intensity])


def inscatter(o, d, t_a, t_b, p, medium: Medium, angular_fn: Angular, degree: int = None,
              reduced: bool = True, breakpoints: Optional[Callable] = None,
              peak_g: Optional[float] = None):
    """Single scattering for an arbitrary angular function ``f = phase * intensity``.

    ``angular_fn(wl, cos)`` returns a list of Float per channel: the phase function value for
    the cosine ``cos.mu`` (Mitsuba's HG convention: dot(direction to light, d); ``cos`` is an
    :class:`angular.Cosine`, which also carries ``1 - mu`` and ``1 + mu`` formed without
    cancellation, for phase functions peaked at mu = ±1 such as :func:`angular.hg`) times the light's
    radiant intensity toward ``wl`` (unit direction light -> scattering point). It depends on
    directions only (homogeneous medium, point-like light), which keeps far points (t -> inf)
    free of overflow. ``breakpoints(geo)`` may return a
    list of ray parameters t (NaN = none) where ``f`` has kinks (spot cone edges). ``peak_g``:
    the HG asymmetry, to split the residual at the lobe's peak when ``|g| > G_SPLIT``.
    Costs 3 complex E1 (4 with ``reduced=False``) and 2 real E1 per extinction channel.
    ``t_a, t_b`` may be of the ray's Float type or in double precision (a spot's lit interval:
    see :func:`_ends`); v, the halves and the segment length are formed from the double values.
    """
    geo = Geometry.of(o, d, p)
    F = type(geo.h)
    _, C, _ = _types(F)
    K = DEFAULT_DEGREE if degree is None else int(degree)
    nc = medium.channels()
    t_a, t_b, t_a64, t_b64 = _ends(geo, t_a, t_b)
    fin_b = dr.isfinite(t_b64)

    # --- the halves: near [t_a, t_n] in v, far [t_f, t_b] in w (an absent half has length 0) ---
    has_near = t_a64 < geo.t_h64
    has_far = t_b64 > geo.t_h64        # always true for t_b = inf
    covers_h = has_near & has_far
    t_n = dr.select(has_near, dr.minimum(t_b, geo.t_h), t_a)
    t_f = dr.select(has_far, dr.maximum(t_a, geo.t_h), t_b)
    v_a = geo.v(t_a64)
    v_e = geo.v(dr.select(fin_b, t_b64, geo.t_h64))   # v at a finite t_b
    v_n = dr.select(has_near, dr.select(has_far, 1.0, v_e), v_a)
    v_f = dr.select(has_far, dr.select(has_near, 1.0, v_a), 1.0)
    v_b = dr.select(has_far, dr.select(fin_b, v_e, dr.inf), v_f)
    w_f = -1.0 / v_f
    w_b = dr.select(dr.isfinite(v_b), -1.0 / v_b, 0.0)

    # --- residual breakpoints at the peak of a narrow HG lobe (in v, per half) ---
    peak_near, peak_far = [], []
    g_py = None if peak_g is None else float(dr.detach(peak_g)[0] if dr.is_array_v(peak_g) else peak_g)
    if g_py is not None and abs(g_py) > G_SPLIT:
        # the lobe's angular width in v (or w); a forward lobe peaks at v -> 0 (near half), a
        # backward one at w -> 0 (far half, v -> inf). The Python value only chooses how many
        # breakpoints; their positions come from the array (no kernel recompile when g changes).
        g_abs = dr.abs(F(dr.detach(peak_g))) if dr.is_array_v(peak_g) else F(abs(g_py))
        width = (1.0 - g_abs) / (1.0 + g_abs)
        w_py = (1.0 - abs(g_py)) / (1.0 + abs(g_py))
        ladder = [k for k in (1.0, 4.0, 16.0, 64.0) if k == 1.0 or k * w_py < 1.0]
        for k in ladder:
            if g_py > 0:
                peak_near.append(k * width + 0.0 * geo.h)
            else:
                peak_far.append(1.0 / (k * width) + 0.0 * geo.h)

    # --- f at the half ends (the near line's first node: see below), for the lines l ---
    # near line l(v) = r0 + r1 v through (v_l, f_l), (v_n, f_n): v_l = v_a, except that for a
    # forward HG lobe (peaking at v -> 0) v_l is the top of its breakpoint ladder where v_a lies
    # below it. A line through f_a at the peak would leave a residual of the opposite sign as large
    # as f_a (the far line avoids the backward peak likewise): float32 line terms and residual then
    # cancelled to 2e-3 of the result (g = 0.99, a light 5e-5 of its distance beside the ray, H ~ 2e-3).
    v_l = dr.clip(peak_near[-1], v_a, v_n) if peak_near else v_a
    f_l = angular_fn(*geo.point_v(v_l)[2:])
    f_n = angular_fn(*geo.point_v(v_n)[2:])
    f_f = angular_fn(*geo.point_v(v_f)[2:])
    f_b_fin = angular_fn(*geo.point_v(dr.select(dr.isfinite(v_b), v_b, 1.0))[2:])
    f_b_inf = angular_fn(*geo.point_far_end()[2:])
    f_b = [dr.select(dr.isfinite(v_b), x, y) for x, y in zip(f_b_fin, f_b_inf)]

    # On a half shorter than line_min the line terms would be differences of nearly equal E1 values
    # (relative error ~ eps (|ln H| + 1.5) |df/f| / length^2): there the residual rule carries all
    # of f, exactly integrating e^{-Hv} and fitting f/(1+v^2), which is smooth on such a piece.
    # line_min is LINE_MIN, or longer where that error would exceed LINE_TOL (see LINE_CANCEL: a
    # float32 vacuum spot 9/6 lost 1.8e-3 on halves just over LINE_MIN). The ln is of H_min (the
    # line is shared by the channels); the Python test keeps float64 kernels as they were.
    H_min = medium.sigma_t[0]
    for st_ in medium.sigma_t[1:]:
        H_min = dr.minimum(H_min, st_)
    H_min = dr.maximum(H_min * geo.h, 1e-30)
    eps = 2.0 ** -53 if dr.type_v(F) == dr.VarType.Float64 else 2.0 ** -24
    k_line = LINE_CANCEL * eps / LINE_TOL
    if k_line * (-math.log(1e-30) + LINE_LN0) > LINE_MIN ** 2:
        line_min = dr.maximum(LINE_MIN, dr.sqrt(k_line * (dr.maximum(-dr.log(H_min), 0.0) + LINE_LN0)))
    else:
        line_min = LINE_MIN
    dvn = v_n - v_l
    ok_n = dvn > line_min
    r1 = [dr.select(ok_n, (fn - fl) / dr.select(ok_n, dvn, 1.0), 0.0) for fl, fn in zip(f_l, f_n)]
    r0 = [dr.select(ok_n, fl - s * v_l, 0.0) for fl, s in zip(f_l, r1)]
    # The far half's residual is integrated exactly (in v) on [v_f, v_top] and by Gauss in w
    # beyond; v_top is where e^{-H_min (v - v_f)} has fallen by e^{-X_RANGE} (or v = V_CAP).
    v_top = dr.minimum(dr.minimum(v_b, v_f + X_RANGE / H_min), V_CAP * v_f)
    w_T = -1.0 / v_top
    # far line l(w) = s0 + s1 w through (w_f, f_f), (w_m, f_m), w_m = -1/v_m: v_m = v_top, not v_b,
    # where a backward HG lobe peaks (a line through the peak would leave a huge, badly fitted
    # residual), and for a backward lobe (|g| > G_SPLIT) not beyond the bottom of its breakpoint
    # ladder either: a chord in w across its rising flank (f ~ |w|^-3) left a residual of the
    # opposite sign, larger than f, that the degree-6 rule fitted to 1e-3 (g = -0.9, a light behind
    # the camera, H ~ 4: 7.5e-4 in float64 as well; now 7e-6). No far line where v_f lies above it.
    v_m = dr.clip(peak_far[-1], v_f, v_top) if peak_far else v_top
    w_m = -1.0 / v_m
    f_m = angular_fn(*geo.point_v(v_m)[2:])
    dwf = w_m - w_f
    ok_f = dwf > line_min
    s1 = [dr.select(ok_f, (fm - ff) / dr.select(ok_f, dwf, 1.0), 0.0) for ff, fm in zip(f_f, f_m)]
    s0 = [dr.select(ok_f, ff - s * w_f, 0.0) for ff, s in zip(f_f, s1)]
    R_b = [(fb - (a + b * w_b)) / (1.0 + w_b * w_b) for fb, a, b in zip(f_b, s0, s1)]

    # --- breakpoints of the residual pieces (in v, sorted; -1 = none), per half ---
    bps = []
    if breakpoints is not None:
        for tb_ in breakpoints(geo):
            # t may come in double precision (spot cone edges: a float32 t ~ |p - o| would round
            # a kink near the apex by ulp(t)/h in u); v is formed in double either way
            ok = dr.isfinite(tb_)
            bps.append(dr.select(ok, geo.v(dr.select(ok, tb_, geo.t_h64)), -1.0))
    bps_edges = list(bps)             # the kinks of f itself (spot edges), for _short_fix
    bps_near, bps_far = _sort(bps + peak_near), _sort(bps + peak_far)

    # every term is scaled by 1/h before its T factor (see inscatter_isotropic: no float32 underflow
    # of T x (something ~ h) for lights on the ray line)
    ih = 1.0 / geo.h
    out = [F(0.0) for _ in range(nc)]
    for gi, st in enumerate(medium.sigma_t):
        H = st * geo.h
        Hc = dr.maximum(H, 1e-30)
        # the 3 complex E1: at v_a, at the shared closest point v = 1 (w = -1), at v(t_b)
        S_a = _S(C, Hc, v_a)
        S_h = _S(C, Hc, F(1.0))
        S_e = _S(C, Hc, v_e)
        # original (unreduced) method: the far half evaluates Ei at w_h itself, as Ei(H/w_h + iH)
        S_hf = S_h if reduced else dr.conj(e1_scaled(dr.conj(C(Hc, Hc))))
        S_n = _pick(has_far, S_h, S_e)
        S_f = _pick(has_near, S_hf, S_a)
        T_a = _T(geo, st, t_a)
        T_n = _T(geo, st, t_n)
        T_f = _T(geo, st, t_f)
        T_b = _T(geo, st, t_b, fin_b)
        # the real pair for J_e: s(H v_f), s(H v_b)
        je_f = _s1(Hc * v_f)
        je_b = _s1(Hc * dr.select(dr.isfinite(v_b), v_b, 1.0))

        dI0 = dr.select(has_near, T_n * (S_n.imag * ih) - T_a * (S_a.imag * ih), 0.0)
        dI1 = dr.select(has_near, T_a * (S_a.real * ih) - T_n * (S_n.real * ih), 0.0)
        dJ0 = dr.select(has_far, T_b * (S_e.imag * ih) - T_f * (S_f.imag * ih), 0.0)
        dJ1 = dr.select(has_far, T_b * ((je_b - S_e.real) * ih) - T_f * ((je_f - S_f.real) * ih), 0.0)

        near_res = _residual_v(geo, st, H, angular_fn, K, v_a, v_n, bps_near,
                               lambda v, c: r0[c] + r1[c] * v, nc, ih)
        far_res_v = _residual_v(geo, st, H, angular_fn, K, v_f, v_top, bps_far,
                                lambda v, c: s0[c] - s1[c] / v, nc, ih)
        far_res_w = _residual_w(geo, st, H, angular_fn, K, w_T, w_b, bps_far,
                                lambda w, c: s0[c] + s1[c] * w, R_b, T_b, je_b, nc, ih)
        for c in (range(nc) if medium.grey else [gi]):
            lin = r0[c] * dI0 + r1[c] * dI1 + s0[c] * dJ0 + s1[c] * dJ1
            resid = dr.select(has_near, near_res[c], 0.0) \
                + dr.select(has_far, far_res_v[c] + far_res_w[c], 0.0)
            out[c] = 2.0 * medium.sigma_s[c] * (lin + resid)
    return _short_fix(out, geo, t_a64, t_b64, medium, angular_fn, bps_edges or None)


# --------------------------------------------------------------------------------------------
# Residual integration
# --------------------------------------------------------------------------------------------

def _residual_v(geo, sigma_t, H, angular_fn, K, v_lo, v_hi, bps, line, nc, ih=1.0):
    """Sum over the pieces of [v_lo, v_hi] (split at bps) of int e^{-Hv}(f-l)/(1+v^2) dv,
    times e^{-sigma_t t_h} (carried by T at each piece's low end), times ``ih`` (applied before T)."""
    F = type(geo.h)
    edges = [v_lo] + [dr.clip(b, v_lo, v_hi) for b in bps] + [v_hi]
    tau = angular.nodes(K)
    out = [F(0.0) for _ in range(nc)]
    for lo, hi in zip(edges[:-1], edges[1:]):
        delta = 0.5 * (hi - lo)
        c = 0.5 * (hi + lo)
        x = H * delta
        W = angular.product_weights(x, K)
        t_lo = geo.point_v(lo)[0]
        T_lo = dr.exp(-sigma_t * (t_lo + geo.r(t_lo)))
        acc = [F(0.0) for _ in range(nc)]
        for j, tj in enumerate(tau):
            v = dr.fma(delta, tj, c)
            t, xpos, wl, cos = geo.point_v(v)
            fv = angular_fn(wl, cos)
            inv = 1.0 / (1.0 + v * v)
            for ch in range(nc):
                acc[ch] = dr.fma(W[j], (fv[ch] - line(v, ch)) * inv, acc[ch])
        for ch in range(nc):
            out[ch] += dr.select(delta > 0, ((delta * ih) * acc[ch]) * T_lo, 0.0)
    return out


def _residual_w(geo, sigma_t, H, angular_fn, K, w_lo, w_hi, bps, line, R_b, T_b, s_b, nc, ih=1.0):
    """Gauss–Legendre in w of T(t) R(w), R = (f - l)/(1+w^2), on [w_lo, w_hi] (the far tail),
    split at ``bps``. On the last piece (touching w_hi, where e^{H/w} steps to 0 as w -> 0 in thin
    media) the residual's end value R_b is integrated exactly,
    int e^{H/w} dw = [e^{H/w}(w + H s(Hv))] (s(x) = e^x E1(x), ``s_b`` = s(H v_b)), and the Gauss
    rule only sees R - R_b, which vanishes where the step is. Every term is times ``ih``, applied
    before T."""
    F = type(geo.h)
    bw = [dr.select(b > 0, -1.0 / dr.maximum(b, 1e-30), -2.0) for b in bps]
    edges = [w_lo] + [dr.clip(b, w_lo, w_hi) for b in bw] + [w_hi]
    tau, wts = angular.gauss_legendre(K + 1)
    out = [F(0.0) for _ in range(nc)]
    n_pieces = len(edges) - 1
    for i, (lo, hi) in enumerate(zip(edges[:-1], edges[1:])):
        last = i == n_pieces - 1
        delta = 0.5 * (hi - lo)
        c = 0.5 * (hi + lo)
        for tj, wj in zip(tau, wts):
            w = dr.minimum(dr.fma(delta, float(tj), c), -1e-30)
            t, xpos, wl, cos = geo.point_w(w)
            T = dr.exp(-sigma_t * (t + geo.r(t)))
            fv = angular_fn(wl, cos)
            inv = 1.0 / (1.0 + w * w)
            for ch in range(nc):
                R = (fv[ch] - line(w, ch)) * inv
                if last:
                    R = R - R_b[ch]
                out[ch] += dr.select(delta > 0, ((float(wj) * delta * ih) * R) * T, 0.0)
        if last:
            Hc = dr.maximum(H, 1e-30)
            v_lo = -1.0 / dr.minimum(lo, -1e-30)
            T_lo = dr.exp(-sigma_t * (geo.point_w(lo)[0] + geo.r(geo.point_w(lo)[0])))
            B0 = T_b * ((w_hi + Hc * s_b) * ih) - T_lo * ((lo + Hc * _s1(Hc * v_lo)) * ih)
            for ch in range(nc):
                out[ch] += dr.select(delta > 0, R_b[ch] * B0, 0.0)
    return out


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


def _short_fix(out, geo, t_a, t_b, medium, angular_fn, bps=None):
    r"""Where the endpoint differences cancel catastrophically, use a Gauss rule instead.

    * ``short``: a segment shorter than :data:`SHORT` times its distance scale.
    * ``aligned`` (narrow): the segment subtends less than :data:`ALIGNED` times the angle left
      beyond it to the end of the ray line, both in atan v (the light near the ray *line*, ahead of
      or behind the segment, or far from a short segment). Every endpoint term of the closed form is
      then about :math:`-\arg(v+i)` and their difference, the subtended angle, is lost to rounding
      (relative error ~ eps / ratio). Only while the optical depth across the segment,
      :math:`\sigma_t [(t + r)(t_b) - (t + r)(t_a)] = \sigma_t h (v_b - v_a)`, is below
      :data:`ALIGNED_DEPTH`: beyond it :math:`T(t_b)/T(t_a) < e^{-1}` and the closed form does not
      cancel (unbounded segments never take this rule).

    The rule is Gauss–Legendre in v itself, :math:`\int = (2/h)\,T(t_a) \int_{v_a}^{v_b}
    e^{-H(v - v_a)} f(v)/(1+v^2)\,dv`: the exponential is a plain exponential of depth below 1, and
    on such a segment v_b / v_a - 1 is below about :data:`ALIGNED` for v >= 1 and v_b - v_a below
    0.1 for v <= 1, so :math:`f/(1+v^2)` is smooth there (the earlier variable s = 1/|t - t_h| saw
    :math:`e^{-2\sigma_t/s}` on the far side and a weight 1/(1 + h^2 s^2) that is not polynomial-like
    where the segment reaches the closest point). Precision: the increment
    :math:`v_b - v_a = (t_b - t_a)(q_a + q_b)/((r_a + r_b) h)` (q = r + t - t_h = h v) comes from the
    exact segment length and double-precision ends, not from a difference of nearly equal v; the
    exponent is :math:`\sigma_t h (v - v_a)` relative to T(t_a), and T(t_a) is applied in two halves
    after the sum: float32 keeps full relative precision however short the segment, however far
    from the origin, and down to results near the float32 range limit. Cost: the same 6 nodes
    (:data:`FALLBACK_NODES`) as before, for both rules.

    ``t_a, t_b``: the segment ends in double precision (:func:`_ends`): the length and t - t_h at
    the ends are formed from them before rounding to the ray's Float type.

    ``bps``: the kinks of f in v (spot beam edges; -1 = none), or None. The rule is then composite,
    split at the kinks inside (v_a, v_b) (a 6-point rule across a kink of the spot falloff was 1.6e-3
    off, float32 and float64 alike): one more piece of 6 nodes per breakpoint, paid by spot kernels
    only. The piece edges are clipped to [0, v_b - v_a] in x = v - v_a, so a lane without interior
    kinks has zero-width pieces (adding exactly 0) and one piece that is today's rule, bit for bit.
    """
    F = type(geo.h)
    h = geo.h
    T64 = type(geo.t_h64)
    t_a, t_b = T64(t_a), T64(t_b)
    fin_b = dr.isfinite(t_b)
    # the length and t - t_h at the ends, formed in double (as Geometry.r); t_a stands in for an
    # infinite t_b
    length64 = t_b - t_a
    length = F(length64)
    dt_a = F(t_a - geo.t_h64)
    dt_b = F(dr.select(fin_b, t_b, t_a) - geo.t_h64)
    scale = dr.abs(dt_a) + h
    short = fin_b & (length < SHORT * scale)
    len_fin = dr.select(fin_b, length, 0.0)
    r_a, r_b = _hypot(dt_a, h), _hypot(dt_b, h)
    q_a, q_b = _r_plus_dt(dt_a, r_a, h), _r_plus_dt(dt_b, r_b, h)
    v_a = geo.v(t_a)
    # v_b - v_a >= 0 (v grows along the ray); for absurd lengths the product may overflow, but no
    # inf is then divided (its AD adjoint would be 0 x inf = NaN even where dv is not used)
    dv = len_fin * (((q_a + q_b) / (r_a + r_b)) / h)
    # the angle subtended, atan(v_b) - atan(v_a) (formed without cancellation at large v), against
    # the angle left to the end of the ray line, atan(1/v_a) = pi/2 - atan(v_a)
    # (dv / (1 + v_a v_b), the product formed without overflow for v up to 1e30)
    iv_a = 1.0 / v_a
    rest = dr.atan(iv_a)
    tan_span = dr.select(v_a > 1.0, (dv * iv_a) / (iv_a + (v_a + dv)), dv / dr.fma(v_a, v_a + dv, 1.0))
    span = dr.select(fin_b, dr.atan(tan_span), rest)
    sig_max = medium.sigma_t[0]
    for st_ in medium.sigma_t[1:]:
        sig_max = dr.maximum(sig_max, st_)
    depth = dr.select(fin_b, sig_max * (h * dv), dr.inf)
    aligned = ~short & (span < ALIGNED * rest) & (depth < ALIGNED_DEPTH)
    use = short | aligned
    # lanes that keep the closed form get a zero-width rule at v_a: every value stays finite even
    # in the discarded branch, which reverse-mode AD would otherwise turn into NaN gradients
    DV = dr.select(use, dv, 0.0)
    # piece edges in x = v - v_a, sorted, clipped to [0, DV] (NaN or absent -> 0)
    edges = [F(0.0)]
    if bps:
        xs = []
        for b in bps:
            xb = b - v_a
            xs.append(dr.select(xb > 0.0, dr.minimum(xb, DV), 0.0))
        edges += _sort(xs)
    edges.append(DV)
    tau, wts = angular.gauss_legendre(FALLBACK_NODES)
    acc = [F(0.0) for _ in out]
    for lo, hi in zip(edges[:-1], edges[1:]):
        width = hi - lo
        for tj, wj in zip(tau, wts):
            x = dr.fma(0.5 * (1.0 + float(tj)), width, lo)     # v - v_a at the node
            v = dr.clip(v_a + x, 1e-30, 1e30)
            iv = 1.0 / v
            den = v + iv
            s_ = (v - iv) / den                                  # u/sqrt(1+u^2) = (v^2-1)/(v^2+1)
            c_ = 2.0 / den                                       # 1/sqrt(1+u^2) = 2v/(1+v^2)
            wl = s_ * geo.d - c_ * geo.n                         # direction light -> x(t)
            # mu = -s_; 1 - mu = 2v^2/(1+v^2) = c_ v, 1 + mu = 2/(1+v^2) = c_/v (as Geometry.point_v)
            fv = angular_fn(wl, angular.Cosine(-s_, c_ * v, c_ * iv))
            # dt/r^2 = (2/h) dv/(1+v^2), 1/(1+v^2) = c_/(2v); half-width width/2
            weight = float(wj) * (width / h) * (0.5 * c_ * iv)
            hx = h * x                                           # (t + r) - (t_a + r_a)
            for c in range(len(out)):
                st = medium.sigma_t[0 if medium.grey else c]
                acc[c] = dr.fma(weight * fv[c], dr.exp(-st * hx), acc[c])
    # A zero-length segment scatters nothing; radiance is never negative (a light exactly on the
    # segment, where the integral diverges, gives a large finite value or, if rounding drove the
    # closed form below zero, 0 — documented in the README's accuracy table).
    empty = ~(length64 > 0)
    P_a = F(t_a) + r_a                                       # t + r at t_a
    res = []
    for c, (a, o) in enumerate(zip(acc, out)):
        st = medium.sigma_t[0 if medium.grey else c]
        # T(t_a) applied in two halves: T alone may be below the float32 range (e^{-87}) while
        # T x acc is not (acc ~ span / h is large for a light near the ray line)
        T_half = dr.exp(-0.5 * st * P_a)
        v = dr.select(use, (T_half * (medium.sigma_s[c] * a)) * T_half, o)
        # non-finite only where the integral diverges (light on the segment) or a flushed
        # denormal divides: report the documented large finite value
        v = dr.select(dr.isfinite(v), dr.maximum(v, 0.0), LARGE)
        res.append(dr.select(empty, 0.0, dr.minimum(v, LARGE)))
    return res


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
    if g == 0.0 and spot is None and isotropic_path:
        L = inscatter_isotropic(O, D, arr(t_a), arr(t_b), P, med, [I])[0]
    else:
        if spot is not None:
            axis, cutoff, beam = spot
            AX = dr.normalize(vec(np.asarray(axis, dtype=float)))  # as LightModel.spot_axis
            cut, bm = math.radians(cutoff), math.radians(beam)

        G = dr.opaque(F, float(g))  # an opaque g: one kernel for every g (the split is Python-level)

        def fn(wl, cos):
            val = angular.hg(cos, G) * I
            if spot is not None:
                val = val * angular.spot_falloff(dr.dot(wl, AX), cut, bm)
            return [val]

        bp, ta, tb = None, arr(t_a), arr(t_b)
        if spot is not None:
            # the lit part of the segment (the cutoff cone), then the beam edges as breakpoints,
            # both solved relative to the light's closest point on the ray (the core's Geometry:
            # inscatter's own is the same trace, shared by Dr.Jit's value numbering)
            geo0 = Geometry.of(O, D, P)
            # (in double precision: float32 ends t ~ |p - o| would be off by ulp(t)/h in u)
            ta, tb = angular.cone_interval(O, D, P, AX, math.cos(cut), ta, tb, geo=geo0, double=True)
            if bm < cut:
                bp = lambda geo: angular.cone_crossings(O, D, P, AX, math.cos(bm), geo=geo,  # noqa: E731
                                                        double=True)
        L = inscatter(O, D, ta, tb, P, med, fn, degree=degree, reduced=reduced,
                      breakpoints=bp, peak_g=G if g != 0.0 else None)[0]
    return np.asarray(L.numpy(), dtype=float)
