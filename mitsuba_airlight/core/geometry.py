r"""Closest-approach geometry of a ray and a point light, shared by the whole core.

For the ray :math:`x(t) = o + t d` and the light at :math:`p`: :math:`t_h = d\cdot(p-o)` (the ray
parameter of the closest point), :math:`h` (the light's distance from the ray line), the unit vector
:math:`n` from the ray toward the light, and the seed's parameters :math:`u = (t - t_h)/h`,
:math:`v = u + \sqrt{1+u^2}` (near half) and :math:`w = -1/v` (far half); at each point the direction
from the light and the scattering cosine with its complements (:class:`Cosine`). :math:`t_h` and
:math:`h` are formed in double precision even for float32 rays (:meth:`Geometry.of`).

Imports Dr.Jit only: ``dual`` (the formulation), ``angular`` (cone crossings) and ``light`` (the light
descriptor) build on it.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import drjit as dr

#: relative floor on the light–ray distance h (as a fraction of |p - o| + 1e-3): L ~ 1/h, so a light
#: on the ray line gives a large finite value (at most ~1e30 for |p - o| ~ 1), never NaN or inf
H_EPS = 1e-9
#: v (and |w| = 1/v) are kept within [V_MIN, V_MAX] where they divide or are divided (node positions,
#: breakpoints in w, the far end t = inf of a ray: u = V_MAX): finite in float32, beyond any v a
#: float32 segment reaches (v <= 2 |p - o| / h, with h >= H_EPS |p - o|)
V_MIN = 1e-30
V_MAX = 1e30


class Cosine(NamedTuple):
    r"""The scattering cosine an angular function receives from the core, with its complements.

    ``mu = dot(direction to light, ray direction)`` (Mitsuba's HG convention), ``one_minus = 1 - mu``
    and ``one_plus = 1 + mu``, each formed without cancellation: the core has them in closed form from
    its ray parameter (:meth:`Geometry.point_v`: with v, ``1 - mu = 2v^2/(1+v^2)``,
    ``1 + mu = 2/(1+v^2)``), while ``1 - mu`` rounded from a float32 ``mu`` near 1 keeps an absolute
    error of ~6e-8. Phase functions that are smooth in ``mu`` read ``.mu`` alone; a peaked one (HG
    with |g| -> 1, see :func:`hg`) needs the complement at its peak. Positional: unpacks as
    ``mu, one_minus, one_plus``."""
    mu: object
    one_minus: object
    one_plus: object

    @staticmethod
    def of_mu(mu) -> "Cosine":
        """The complements by subtraction, for callers that only have ``mu`` (cancels near ±1)."""
        return Cosine(mu, 1.0 - mu, 1.0 + mu)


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
        F = type(self.h)
        t64 = type(self.t_h64)(t)
        dt = t64 - self.t_h64
        return F(dr.sqrt(dr.fma(dt, dt, self.h64 * self.h64)))

    def v(self, t):
        """v for any finite t (near: h/(r - dt) <= 1; far: (r + dt)/h = -1/w >= 1), of the ray's
        Float type; t may be of that type or double precision (see :func:`inscatter`)."""
        F = type(self.h)
        dt = type(self.t_h64)(t) - self.t_h64
        r = dr.sqrt(dr.fma(dt, dt, self.h64 * self.h64))
        return F(dr.select(dt <= 0, self.h64 / (r - dt), (r + dt) / self.h64))

    def point_v(self, v):
        """(t, x, wl, cos) at parameter v: wl = unit direction light -> x, cos the
        :class:`Cosine` of mu = dot(to light, d) = -s, s = (v^2-1)/(v^2+1), with
        1 - mu = 2v^2/(1+v^2) and 1 + mu = 2/(1+v^2) in closed form (no cancellation at v -> 0,
        the forward peak mu -> 1, nor at v -> inf)."""
        inv = 1.0 / v
        u = 0.5 * (v - inv)
        vv = v * v
        q = 2.0 / (1.0 + vv)
        c = v * q                            # 1/sqrt(1+u^2) = 2v/(1+v^2)
        s = (vv - 1.0) / (vv + 1.0)          # u/sqrt(1+u^2)
        return self._point(u, c, s, vv * q, q)

    def point_w(self, w):
        """As :meth:`point_v` at w = -1/v: s = (1-w^2)/(1+w^2), 1 - mu = 2/(1+w^2) and
        1 + mu = 2w^2/(1+w^2) (no cancellation at w -> 0, the backward peak mu -> -1)."""
        u = 0.5 * (w - 1.0 / w)
        ww = w * w
        q = 2.0 / (1.0 + ww)
        c = -w * q
        s = (1.0 - ww) / (1.0 + ww)
        return self._point(u, c, s, q, ww * q)

    def point_far_end(self):
        """The point at t = +inf: direction from the light is d, mu = -1."""
        F = type(self.h)
        return self._point(F(V_MAX), F(0.0), F(1.0), F(2.0), F(0.0))

    def _point(self, u, c, s, one_minus_mu, one_plus_mu):
        t = self.t_h + self.h * u
        x = self.o + t * self.d
        wl = s * self.d - c * self.n
        return t, x, wl, Cosine(-s, one_minus_mu, one_plus_mu)


def _ends(geo, t_a, t_b):
    """The segment ends in both precisions: ``(t_a, t_b)`` of the ray's Float type (for the
    transmittance factors, whose exponent only needs float32 of t) and ``(t_a64, t_b64)`` in double
    (for v, the halves and the segment length). t_a, t_b may come in either: a spot's lit interval
    arrives in double (:func:`angular.cone_interval` with ``double=True``), since a float32 t ~
    |p - o| is off by ulp(t)/h in u = (t - t_h)/h, which near the apex is a large error at a hard
    cone edge. For float32 ends the double copies are exact (no change in the result)."""
    F, F64 = type(geo.h), type(geo.t_h64)
    return F(t_a), F(t_b), F64(t_a), F64(t_b)


def _any_perpendicular(d):
    A3 = type(d)
    a = dr.select(dr.abs(d.x) > 0.9, A3(0, 1, 0), A3(1, 0, 0))
    return dr.normalize(dr.cross(d, a))
