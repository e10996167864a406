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

Anisotropic :math:`f`: on each half :math:`f` is split into the line :math:`\ell` through its values at
the half's ends (integrated exactly as above) and a smooth residual :math:`(f-\ell)/(1+v^2)` that
:mod:`mitsuba_airlight.angular` integrates with an exact exponential product rule on pieces (Gauss
nodes, :math:`K+1` evaluations of :math:`f` per piece). The residual pieces may be split anywhere
(cone edges of spot lights, the peak of a strongly forward or backward HG lobe) **without any extra
Ei evaluation**: only the half ends carry Ei terms. On the far half the residual is integrated in
:math:`v` up to :math:`v_{top}` (where :math:`e^{-H(v - v_f)}` has fallen by :math:`e^{-12}`, or
:math:`v = 3 v_f`) and beyond that, in the bounded :math:`w`, with Gauss–Legendre including the factor
:math:`T(t)`; there :math:`\ell` interpolates :math:`f` at :math:`w_b` so the residual vanishes where
:math:`e^{H/w}` steps to 0.

Hazards handled (each has a named test): :math:`H \to 0` and :math:`\sigma_t = 0` (:math:`\zeta` is
clamped to :math:`|\zeta| \ge 10^{-30}`, where :math:`\Im S = -\arg(v+i)` is exact to float rounding);
the light on the ray line (:math:`h` is clamped to :data:`H_EPS` times the light's distance: a large
finite value, never NaN); :math:`t_b=\infty`; short segments (the difference of nearly equal endpoint
terms is replaced by a 3-point Gauss rule of the plain integrand when :math:`t_b - t_a` is below
:data:`SHORT` times the distance scale).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, List, Optional, Sequence

import drjit as dr

from . import angular
from .special import e1_scaled

#: relative floor on the light–ray distance h (as a fraction of |p - o| + 1e-3): L ~ 1/h
H_EPS = 1e-9
#: optical range of the far-half Bessel piece: beyond it (e^{-X_RANGE} of the integrand) the
#: Gauss rule in w takes over
X_RANGE = 12.0
#: the far-half Bessel piece ends at most at V_CAP * v_f (beyond: Gauss in w)
V_CAP = 3.0
#: segments shorter than SHORT * (|t_h| + h + segment scale) use a Gauss rule instead of differences
SHORT = 1e-3
#: a segment on one side of the light that subtends less than this (in atan v) is integrated by a
#: Gauss rule (see _short_fix)
ALIGNED = 1e-2
#: halves shorter than this (in v or w) take no line terms (see inscatter)
LINE_MIN = 0.1
#: the "large finite value" returned where the integral diverges (a light exactly on the segment)
LARGE = 1e30
#: default degree K of the residual fits: meets the accuracy targets (README, scripts/degree_table.py)
DEFAULT_DEGREE = 6
#: Gauss points of the short/aligned fallback rule
FALLBACK_NODES = 6
#: HG lobes with |g| above this get a residual breakpoint at their peak
G_SPLIT = 0.5

Angular = Callable[..., list]


def _types(F):
    """(Float, Complex, Array3) Dr.Jit types matching the Float type ``F``."""
    import importlib
    mod = importlib.import_module(F.__module__)
    double = dr.type_v(F) == dr.VarType.Float64
    C = getattr(mod, "Complex2f64" if double else "Complex2f")
    A3 = getattr(mod, "Array3f64" if double else "Array3f")
    return F, C, A3


@dataclass
class Geometry:
    """Closest approach of the ray to the light, and the ray parameterization helpers."""
    o: object
    d: object
    p: object
    t_h: object
    h: object
    n: object  # unit vector ray -> light, perpendicular to d
    t_h64: object = None  # t_h and h in double precision
    h64: object = None

    @staticmethod
    def of(o, d, p) -> "Geometry":
        # t_h and h in double precision even for float32 rays: h = |delta - t_h d| cancels
        # catastrophically when the light is far and close to the ray (h << |p - o|), and L ~ 1/h.
        A3 = type(o)
        F = type(o.x)
        _, _, A3d = _types(dr.float64_array_t(F))
        od, dd, pd = A3d(o), A3d(d), A3d(p)
        dd = dd / dr.norm(dd)
        delta = pd - od
        t_h = dr.dot(delta, dd)
        e = delta - t_h * dd
        h_raw = dr.norm(e)
        scale = dr.norm(delta) + 1e-3
        h = dr.maximum(h_raw, H_EPS * scale)
        # if the light is on the ray line, any unit vector perpendicular to d serves as n
        n = dr.select(h_raw > 0.5 * H_EPS * scale, e / dr.maximum(h_raw, 1e-300),
                      _any_perpendicular(dd))
        geo = Geometry(o, A3(dd), p, F(t_h), F(h), A3(n))
        geo.t_h64, geo.h64 = t_h, h
        return geo

    def r(self, t):
        """Distance to the light at ray parameter t (t - t_h formed in double precision: a light
        very close to the ray near a segment end needs t - t_h to far better than float32 of t)."""
        F = type(t)
        t64 = type(self.t_h64)(t)
        dt = t64 - self.t_h64
        return F(dr.sqrt(dr.fma(dt, dt, self.h64 * self.h64)))

    def v(self, t):
        """v for any finite t (near: h/(r - dt) <= 1; far: (r + dt)/h = -1/w >= 1)."""
        F = type(t)
        dt = type(self.t_h64)(t) - self.t_h64
        r = dr.sqrt(dr.fma(dt, dt, self.h64 * self.h64))
        return F(dr.select(dt <= 0, self.h64 / (r - dt), (r + dt) / self.h64))

    def point_v(self, v):
        """(t, x, wl, mu) at parameter v: wl = unit direction light -> x, mu = dot(to light, d)."""
        inv = 1.0 / v
        u = 0.5 * (v - inv)
        c = 2.0 * v / (1.0 + v * v)          # 1/sqrt(1+u^2)
        s = (v * v - 1.0) / (v * v + 1.0)    # u/sqrt(1+u^2)
        return self._point(u, c, s)

    def point_w(self, w):
        u = 0.5 * (w - 1.0 / w)
        c = -2.0 * w / (1.0 + w * w)
        s = (1.0 - w * w) / (1.0 + w * w)
        return self._point(u, c, s)

    def point_far_end(self):
        """The point at t = +inf: direction from the light is d, mu = -1."""
        F = type(self.h)
        return self._point(F(1e30), F(0.0), F(1.0))

    def _point(self, u, c, s):
        t = self.t_h + self.h * u
        x = self.o + t * self.d
        wl = s * self.d - c * self.n
        mu = -s
        return t, x, wl, mu


def _any_perpendicular(d):
    A3 = type(d)
    a = dr.select(dr.abs(d.x) > 0.9, A3(0, 1, 0), A3(1, 0, 0))
    return dr.normalize(dr.cross(d, a))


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
    """S(H(v+i)) = e^zeta E1(zeta): one complex E1 evaluation."""
    return e1_scaled(C(Hc * v, Hc))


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
    fin_b = dr.isfinite(t_b)
    v_a = geo.v(t_a)
    v_b = geo.v(dr.select(fin_b, t_b, geo.t_h))
    diffs = []
    for st in medium.sigma_t:
        Hc = dr.maximum(st * geo.h, 1e-30)
        diffs.append(_T(geo, st, t_b, fin_b) * _S(C, Hc, v_b).imag
                     - _T(geo, st, t_a) * _S(C, Hc, v_a).imag)
    out = []
    for c, (ss, I) in enumerate(zip(medium.sigma_s, intensity)):
        diff = diffs[0] if medium.grey else diffs[c]
        out.append(ss * I * diff / (2.0 * math.pi * geo.h))
    return _short_fix(out, geo, t_a, t_b, medium,
                      lambda wl, mu: [I / (4 * math.pi) for I in intensity])


def inscatter(o, d, t_a, t_b, p, medium: Medium, angular_fn: Angular, degree: int = None,
              reduced: bool = True, breakpoints: Optional[Callable] = None,
              peak_g: Optional[float] = None):
    """Single scattering for an arbitrary angular function ``f = phase * intensity``.

    ``angular_fn(wl, mu)`` returns a list of Float per channel: the phase function value for
    the cosine ``mu`` (Mitsuba's HG convention: dot(direction to light, d)) times the light's
    radiant intensity toward ``wl`` (unit direction light -> scattering point). It depends on
    directions only (homogeneous medium, point-like light), which keeps far points (t -> inf)
    free of overflow. ``breakpoints(geo)`` may return a
    list of ray parameters t (NaN = none) where ``f`` has kinks (spot cone edges). ``peak_g``:
    the HG asymmetry, to split the residual at the lobe's peak when ``|g| > G_SPLIT``.
    Costs 3 complex E1 (4 with ``reduced=False``) and 2 real E1 per extinction channel.
    """
    geo = Geometry.of(o, d, p)
    F = type(geo.h)
    _, C, _ = _types(F)
    K = DEFAULT_DEGREE if degree is None else int(degree)
    nc = medium.channels()
    fin_b = dr.isfinite(t_b)

    # --- the halves: near [t_a, t_n] in v, far [t_f, t_b] in w (an absent half has length 0) ---
    has_near = t_a < geo.t_h
    has_far = t_b > geo.t_h            # always true for t_b = inf
    covers_h = has_near & has_far
    t_n = dr.select(has_near, dr.minimum(t_b, geo.t_h), t_a)
    t_f = dr.select(has_far, dr.maximum(t_a, geo.t_h), t_b)
    v_a = geo.v(t_a)
    v_e = geo.v(dr.select(fin_b, t_b, geo.t_h))       # v at a finite t_b
    v_n = dr.select(has_near, dr.select(has_far, 1.0, v_e), v_a)
    v_f = dr.select(has_far, dr.select(has_near, 1.0, v_a), 1.0)
    v_b = dr.select(has_far, dr.select(fin_b, v_e, dr.inf), v_f)
    w_f = -1.0 / v_f
    w_b = dr.select(dr.isfinite(v_b), -1.0 / v_b, 0.0)

    # --- f at the half ends, for the lines l ---
    f_a = angular_fn(*geo.point_v(v_a)[2:])
    f_n = angular_fn(*geo.point_v(v_n)[2:])
    f_f = angular_fn(*geo.point_v(v_f)[2:])
    f_b_fin = angular_fn(*geo.point_v(dr.select(dr.isfinite(v_b), v_b, 1.0))[2:])
    f_b_inf = angular_fn(*geo.point_far_end()[2:])
    f_b = [dr.select(dr.isfinite(v_b), x, y) for x, y in zip(f_b_fin, f_b_inf)]

    # near line l(v) = r0 + r1 v through (v_a, f_a), (v_n, f_n)
    # On a half shorter than LINE_MIN the line terms would be differences of nearly equal E1 values
    # (relative error ~ eps |ln H| / length): there the residual rule carries all of f, exactly
    # integrating e^{-Hv} and fitting f/(1+v^2), which is smooth on such a short piece.
    dvn = v_n - v_a
    ok_n = dvn > LINE_MIN
    r1 = [dr.select(ok_n, (fn - fa) / dr.select(ok_n, dvn, 1.0), 0.0) for fa, fn in zip(f_a, f_n)]
    r0 = [dr.select(ok_n, fa - s * v_a, 0.0) for fa, s in zip(f_a, r1)]
    # The far half's residual is integrated exactly (in v) on [v_f, v_top] and by Gauss in w
    # beyond; v_top is where e^{-H_min (v - v_f)} has fallen by e^{-X_RANGE} (or v = V_CAP).
    H_min = medium.sigma_t[0]
    for st_ in medium.sigma_t[1:]:
        H_min = dr.minimum(H_min, st_)
    H_min = dr.maximum(H_min * geo.h, 1e-30)
    v_top = dr.minimum(dr.minimum(v_b, v_f + X_RANGE / H_min), V_CAP * v_f)
    w_T = -1.0 / v_top
    f_T = angular_fn(*geo.point_v(v_top)[2:])
    # far line l(w) = s0 + s1 w through (w_f, f_f), (w_T, f_T): not through w_b, where a
    # backward HG lobe peaks (a line through the peak would leave a huge, badly fitted residual)
    dwf = w_T - w_f
    ok_f = dwf > LINE_MIN
    s1 = [dr.select(ok_f, (ft - ff) / dr.select(ok_f, dwf, 1.0), 0.0) for ff, ft in zip(f_f, f_T)]
    s0 = [dr.select(ok_f, ff - s * w_f, 0.0) for ff, s in zip(f_f, s1)]
    R_b = [(fb - (a + b * w_b)) / (1.0 + w_b * w_b) for fb, a, b in zip(f_b, s0, s1)]

    # --- breakpoints of the residual pieces (in v, sorted; -1 = none), per half ---
    bps = []
    if breakpoints is not None:
        for tb_ in breakpoints(geo):
            ok = dr.isfinite(tb_)
            bps.append(dr.select(ok, geo.v(dr.select(ok, tb_, geo.t_h)), -1.0))
    bps_near, bps_far = list(bps), list(bps)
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
                bps_near.append(k * width + 0.0 * geo.h)
            else:
                bps_far.append(1.0 / (k * width) + 0.0 * geo.h)
    bps_near, bps_far = _sort(bps_near), _sort(bps_far)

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

        dI0 = dr.select(has_near, T_n * S_n.imag - T_a * S_a.imag, 0.0)
        dI1 = dr.select(has_near, T_a * S_a.real - T_n * S_n.real, 0.0)
        dJ0 = dr.select(has_far, T_b * S_e.imag - T_f * S_f.imag, 0.0)
        dJ1 = dr.select(has_far, T_b * (je_b - S_e.real) - T_f * (je_f - S_f.real), 0.0)

        near_res = _residual_v(geo, st, H, angular_fn, K, v_a, v_n, bps_near,
                               lambda v, c: r0[c] + r1[c] * v, nc)
        far_res_v = _residual_v(geo, st, H, angular_fn, K, v_f, v_top, bps_far,
                                lambda v, c: s0[c] - s1[c] / v, nc)
        far_res_w = _residual_w(geo, st, H, angular_fn, K, w_T, w_b, bps_far,
                                lambda w, c: s0[c] + s1[c] * w, R_b, T_b, je_b, nc)
        for c in (range(nc) if medium.grey else [gi]):
            lin = r0[c] * dI0 + r1[c] * dI1 + s0[c] * dJ0 + s1[c] * dJ1
            resid = dr.select(has_near, near_res[c], 0.0) \
                + dr.select(has_far, far_res_v[c] + far_res_w[c], 0.0)
            out[c] = 2.0 * medium.sigma_s[c] * (lin + resid) / geo.h
    return _short_fix(out, geo, t_a, t_b, medium, angular_fn)


# --------------------------------------------------------------------------------------------
# Residual integration
# --------------------------------------------------------------------------------------------

def _residual_v(geo, sigma_t, H, angular_fn, K, v_lo, v_hi, bps, line, nc):
    """Sum over the pieces of [v_lo, v_hi] (split at bps) of int e^{-Hv}(f-l)/(1+v^2) dv,
    times e^{-sigma_t t_h} (carried by T at each piece's low end)."""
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
            t, xpos, wl, mu = geo.point_v(v)
            fv = angular_fn(wl, mu)
            inv = 1.0 / (1.0 + v * v)
            for ch in range(nc):
                acc[ch] = dr.fma(W[j], (fv[ch] - line(v, ch)) * inv, acc[ch])
        for ch in range(nc):
            out[ch] += dr.select(delta > 0, delta * T_lo * acc[ch], 0.0)
    return out


def _residual_w(geo, sigma_t, H, angular_fn, K, w_lo, w_hi, bps, line, R_b, T_b, s_b, nc):
    """Gauss–Legendre in w of T(t) R(w), R = (f - l)/(1+w^2), on [w_lo, w_hi] (the far tail),
    split at ``bps``. On the last piece (touching w_hi, where e^{H/w} steps to 0 as w -> 0 in thin
    media) the residual's end value R_b is integrated exactly,
    int e^{H/w} dw = [e^{H/w}(w + H s(Hv))] (s(x) = e^x E1(x), ``s_b`` = s(H v_b)), and the Gauss
    rule only sees R - R_b, which vanishes where the step is."""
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
            t, xpos, wl, mu = geo.point_w(w)
            T = dr.exp(-sigma_t * (t + geo.r(t)))
            fv = angular_fn(wl, mu)
            inv = 1.0 / (1.0 + w * w)
            for ch in range(nc):
                R = (fv[ch] - line(w, ch)) * inv
                if last:
                    R = R - R_b[ch]
                out[ch] += dr.select(delta > 0, (float(wj) * delta) * T * R, 0.0)
        if last:
            Hc = dr.maximum(H, 1e-30)
            v_lo = -1.0 / dr.minimum(lo, -1e-30)
            T_lo = dr.exp(-sigma_t * (geo.point_w(lo)[0] + geo.r(geo.point_w(lo)[0])))
            B0 = T_b * (w_hi + Hc * s_b) - T_lo * (lo + Hc * _s1(Hc * v_lo))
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


def _short_fix(out, geo, t_a, t_b, medium, angular_fn):
    """Where the endpoint differences cancel catastrophically, use a Gauss rule instead.

    * ``short``: a segment shorter than :data:`SHORT` times its distance scale; Gauss–Legendre in t.
    * ``aligned``: the segment lies on one side of the light and subtends less than
      :data:`ALIGNED` (half-angle units of atan v) as seen from it (the light near the ray *line*, or
      far from a short segment): every endpoint term is ~π/2 and their difference is lost to
      rounding. The integrand is smooth in s = 1/|t - t_h| (dt/r² ≈ ds), so a few Gauss points
      in s are exact to float rounding (this also covers t_b = ∞: s runs to 0).
    """
    F = type(geo.h)
    length = t_b - t_a
    scale = dr.abs(geo.t_h - t_a) + geo.h
    short = dr.isfinite(t_b) & (length < SHORT * scale)
    near_side = t_b < geo.t_h
    far_side = t_a > geo.t_h
    # the angle the segment subtends at the light: atan(v) spans it (dt/r^2 = 2 dv/(1+v^2)/h)
    v_lo, v_hi = geo.v(t_a), geo.v(dr.select(dr.isfinite(t_b), t_b, geo.t_h))
    span = dr.abs(dr.atan(dr.select(dr.isfinite(t_b), v_hi, dr.inf)) - dr.atan(v_lo))
    aligned = ~short & (near_side | far_side) & (span < ALIGNED)
    # s-range: near side s = 1/(t_h - t) on [1/(t_h - t_a), 1/(t_h - t_b)]; far side s = 1/(t - t_h)
    # on [1/(t_b - t_h), 1/(t_a - t_h)] (0 for t_b = inf)
    s_lo = dr.select(near_side, 1.0 / dr.maximum(geo.t_h - t_a, 1e-30),
                     dr.select(dr.isfinite(t_b), 1.0 / dr.maximum(t_b - geo.t_h, 1e-30), 0.0))
    s_hi = dr.select(near_side, 1.0 / dr.maximum(geo.t_h - t_b, 1e-30),
                     1.0 / dr.maximum(t_a - geo.t_h, 1e-30))
    # one Gauss rule, its nodes placed per lane: in t (short) or in s (aligned)
    tau, wts = angular.gauss_legendre(FALLBACK_NODES)
    L = dr.select(short, length, 0.0)
    hs = 0.5 * (s_hi - s_lo)
    acc = [F(0.0) for _ in out]
    for tj, wj in zip(tau, wts):
        sv = dr.maximum(s_lo + hs * (1.0 + float(tj)), 1e-30)
        t_s = dr.select(near_side, geo.t_h - 1.0 / sv, geo.t_h + 1.0 / sv)
        # lanes that keep the closed form get harmless nodes (t_a, weight 0): no inf/NaN even in
        # the discarded branch, which reverse-mode AD would otherwise turn into NaN gradients
        t = dr.select(short, t_a + 0.5 * L * (1.0 + float(tj)), dr.select(aligned, t_s, t_a))
        weight = float(wj) * dr.select(short, 0.5 * L, dr.select(aligned, hs / (sv * sv), 0.0))
        # relative to the closest point (absolute positions round away short segments far from
        # the origin): p - x(t) = h n - (t - t_h) d
        dt_ = t - geo.t_h
        r = dr.maximum(geo.r(t), 1e-30)
        to_l = (geo.h * geo.n - dt_ * geo.d) / r
        fv = angular_fn(-to_l, -dt_ / r)
        for c, ss in enumerate(medium.sigma_s):
            st = medium.sigma_t[0 if medium.grey else c]
            acc[c] += weight * ss * fv[c] * dr.exp(-st * (t + r)) / (r * r)
    # A zero-length segment scatters nothing; radiance is never negative (a light exactly on the
    # segment, where the integral diverges, gives a large finite value or, if rounding drove the
    # closed form below zero, 0 — documented in the README's accuracy table).
    empty = ~(length > 0)
    res = []
    for a, o in zip(acc, out):
        v = dr.select(short | aligned, a, o)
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
            AX = vec(np.asarray(axis, dtype=float))
            cut, bm = math.radians(cutoff), math.radians(beam)

        G = dr.opaque(F, float(g))  # an opaque g: one kernel for every g (the split is Python-level)

        def fn(wl, mu):
            val = angular.hg(mu, G) * I
            if spot is not None:
                val = val * angular.spot_falloff(dr.dot(wl, AX), cut, bm)
            return [val]

        bp, ta, tb = None, arr(t_a), arr(t_b)
        if spot is not None:
            # the lit part of the segment (the cutoff cone), then the beam edges as breakpoints
            ta, tb = angular.cone_interval(O, D, P, AX, math.cos(cut), ta, tb)
            if bm < cut:
                bp = lambda geo: angular.cone_crossings(O, D, P, AX, math.cos(bm))  # noqa: E731
        L = inscatter(O, D, ta, tb, P, med, fn, degree=degree, reduced=reduced,
                      breakpoints=bp, peak_g=G if g != 0.0 else None)[0]
    return np.asarray(L.numpy(), dtype=float)
