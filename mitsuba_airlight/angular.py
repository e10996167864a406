r"""Angular fits: integrating a smooth angular residual against the exponential weight, exactly.

The dual formulation (:mod:`mitsuba_airlight.dual`) writes the air-light integrand on each half of a
ray as :math:`e^{-Hv} f(v)/(1+v^2)` (near half, :math:`v\in(0,1]`; the far half maps onto
:math:`v = -1/w \ge 1`). The part of :math:`f` that is linear in the half's bounded variable is
integrated exactly with the exponential integral (the :math:`I_0, I_1, J_0, J_1, J_e` terms). What
remains is a smooth *residual* :math:`R(v) = (f - \ell)/(1+v^2)` that this module integrates against
:math:`e^{-Hv}` on a piece :math:`[v_{lo}, v_{hi}]`:

.. math::

    \int_{v_{lo}}^{v_{hi}} e^{-Hv} R(v)\,dv \approx \delta\, e^{-H v_{lo}} \sum_{j=0}^{K} W_j(x)\, R(v_j),
    \qquad v = c + \delta\tau,\ x = H\delta,

with :math:`v_j` the :math:`K+1` Gauss–Legendre nodes of the piece and product-integration weights
:math:`W_j(x) = e^{-x}\int_{-1}^{1} e^{-x\tau}\ell_j(\tau)\,d\tau`. The rule is *exact* for every
polynomial :math:`R` of degree :math:`K`, whatever :math:`H` (thin or thick media alike: the exponential
is never sampled), and each weight is a short sum of scaled modified spherical Bessel functions
:math:`\tilde\imath_k(x) = e^{-x} i_k(x)`, since :math:`\int_{-1}^1 e^{-x\tau}P_k(\tau)d\tau =
2(-1)^k i_k(x)`. This is well conditioned (Legendre basis, positive bounded moments), unlike the
reduction through monomials and a division by :math:`1+v^2`, whose coefficients grow like
:math:`\rho^K` and cancel (measured in ``tests/test_dual.py``).

Regions for :math:`\tilde\imath_k(x)`, :math:`k = 0..K` (float32, checked against mpmath in the tests):

* ``ratio`` (:math:`x \le x_f(K) = \max(10, (K+2)^2/4)`): backward continued fraction for the ratios
  :math:`i_k/i_{k-1}` started at :math:`k = K + 12..24` (Miller's algorithm without overflow), normalized by
  :math:`\tilde\imath_0 = -\mathrm{expm1}(-2x)/(2x)`. Max rel. error 4e-7 for K ≤ 16.
* ``forward`` (:math:`x > x_f(K)`): upward recurrence :math:`i_{k+1} = i_{k-1} - (2k+1)/x\, i_k`, stable
  there because the second solution is exponentially small. Max rel. error 1e-6 for K ≤ 16.
"""
from __future__ import annotations

import functools
import math

import drjit as dr
import numpy as np

def miller_extra(K: int) -> int:
    """Depth beyond K of the backward continued fraction for the Bessel ratios: measured (against
    mpmath, x up to the switch) to keep the relative error below 1e-6 for that K."""
    return 12 if K <= 8 else (16 if K <= 12 else 24)


@functools.lru_cache(maxsize=None)
def gauss_legendre(n: int):
    """Nodes and weights of the ``n``-point Gauss–Legendre rule on [-1, 1] (float64 numpy)."""
    return np.polynomial.legendre.leggauss(n)


@functools.lru_cache(maxsize=None)
def product_matrix(K: int) -> np.ndarray:
    """``A[j, k] = w_j (2k+1) P_k(tau_j) (-1)^k`` so that ``W_j(x) = sum_k A[j,k] i~_k(x)``.

    Exact because the Gauss rule with K+1 nodes integrates ``l_j P_k`` (degree <= 2K) exactly.
    """
    tau, wts = gauss_legendre(K + 1)
    A = np.zeros((K + 1, K + 1))
    for k in range(K + 1):
        c = np.zeros(k + 1)
        c[k] = 1.0
        A[:, k] = wts * (2 * k + 1) * np.polynomial.legendre.legval(tau, c) * (-1) ** k
    return A


def bessel_switch(K: int) -> float:
    return max(10.0, (K + 2) ** 2 / 4.0)


def scaled_sph_bessel_i(x, K: int):
    r""":math:`\tilde\imath_k(x) = e^{-x} i_k(x)` for k = 0..K, x >= 0 (a list of K+1 arrays)."""
    F = type(x)
    xs = dr.maximum(x, 1e-30)
    # i~_0 = e^{-x} sinh(x)/x = (1 - e^{-y})/y, y = 2x; below y = 1/2 the difference cancels, so
    # use its Taylor series sum_k (-y)^k/(k+1)! (9 terms: truncation < 1e-9 there)
    e2 = dr.exp(-2.0 * xs)
    y = 2.0 * xs
    series = F(1.0 / math.factorial(10))
    for k in range(8, -1, -1):
        series = dr.fma(series, -y, 1.0 / math.factorial(k + 1))
    i0 = dr.select(y < 0.5, series, (1.0 - e2) / y)
    out = [i0]
    if K == 0:
        return out
    # ratio region (backward CF for i_k / i_{k-1})
    inv_x = 1.0 / xs
    rho = F(0.0)
    ratios = [None] * (K + 1)
    for k in range(K + miller_extra(K), 0, -1):
        rho = 1.0 / ((2 * k + 1) * inv_x + rho)
        if k <= K:
            ratios[k] = rho
    back = [i0]
    for k in range(1, K + 1):
        back.append(back[-1] * ratios[k])
    # forward region: i~_1 = (1 + e^{-2x})/(2x) - i~_0/x, then upward
    fwd = [i0, (1.0 + e2) * 0.5 * inv_x - i0 * inv_x]
    for k in range(1, K):
        fwd.append(fwd[k - 1] - (2 * k + 1) * inv_x * fwd[k])
    use_fwd = xs > bessel_switch(K)
    return [dr.select(use_fwd, fwd[k], back[k]) for k in range(K + 1)]


def product_weights(x, K: int):
    r"""Weights :math:`W_j(x)`, j = 0..K, of the exponential product rule (see module docstring)."""
    ik = scaled_sph_bessel_i(x, K)
    A = product_matrix(K)
    W = []
    for j in range(K + 1):
        acc = ik[0] * float(A[j, 0])
        for k in range(1, K + 1):
            acc = dr.fma(ik[k], float(A[j, k]), acc)
        W.append(acc)
    return W


def nodes(K: int):
    """Gauss–Legendre nodes on [-1, 1] as Python floats (traced as literals)."""
    tau, _ = gauss_legendre(K + 1)
    return [float(t) for t in tau]


# ----------------------------------------------------------------------------------------------
# Closed-form angular functions (the same conventions as Mitsuba's plugins; used by the core tests,
# the float64 path and the baselines when the scene's plugins are known to be these).
# ----------------------------------------------------------------------------------------------

INV_FOURPI = 1.0 / (4.0 * np.pi)


def hg(mu, g: float):
    """Henyey–Greenstein, Mitsuba's convention: mu = dot(direction to light, ray direction)."""
    denom = 1.0 + g * g - 2.0 * g * mu
    return INV_FOURPI * (1.0 - g * g) / (denom * dr.sqrt(denom))


def spot_falloff(cos_theta, cutoff, beam):
    """Mitsuba's spot falloff: 1 inside ``beam`` (radians), linear in angle to 0 at ``cutoff``.
    The angles may be floats or (opaque) arrays."""
    theta = dr.acos(dr.clip(cos_theta, -1.0, 1.0))
    lin = (cutoff - theta) / dr.maximum(cutoff - beam, 1e-12)
    return dr.select(theta <= beam, 1.0, dr.select(theta < cutoff, lin, 0.0))


def cone_crossings(o, d, p, axis, cos_angle):
    """Ray parameters t where the ray o + t d crosses the cone {x : angle(x - p, axis) = acos(cos_angle)}.

    Roots of a quadratic in t; a root on the mirrored nappe is rejected. Returns two Float arrays,
    NaN where there is no crossing (a ray tangent to the cone gives a double root: harmless).
    """
    F = type(o.x)
    q = o - p
    qa, da, qd, qq = dr.dot(q, axis), dr.dot(d, axis), dr.dot(q, d), dr.dot(q, q)
    c2 = cos_angle * cos_angle
    A = da * da - c2
    B = qa * da - c2 * qd            # half of the linear coefficient
    Cc = qa * qa - c2 * qq
    disc = B * B - A * Cc
    sq = dr.sqrt(dr.maximum(disc, 0.0))
    # stable roots: q = -(B + sign(B) sq); t1 = q / A, t2 = Cc / q
    qq_ = -(B + dr.copysign(sq, B))
    t1 = qq_ / A
    t2 = Cc / qq_
    lin = dr.abs(A) < 1e-12           # ray parallel to a cone generator: one root
    t_lin = -Cc / (2.0 * B)
    nan = F(dr.nan)
    out = []
    for t in (dr.select(lin, t_lin, t1), dr.select(lin, nan, t2)):
        # the nappe the cone opens on (cos_angle may be an array: the sign is taken per lane)
        side = (qa + t * da) * dr.select(cos_angle >= 0, 1.0, -1.0)
        ok = (disc >= 0) & dr.isfinite(t) & (side > 0)
        out.append(dr.select(ok, t, nan))
    return out


def cone_interval(o, d, p, axis, cos_angle, t_a, t_b):
    """The part [t_in, t_out] of [t_a, t_b] inside the convex cone {x : angle(x - p, axis) <= acos(cos_angle)}
    (half-angle < 90 deg, so the intersection with a line is one interval). Empty: t_in = t_out = t_a.
    """
    F = type(t_a)
    cands = [dr.select(dr.isfinite(c), dr.clip(c, t_a, t_b), t_a) for c in cone_crossings(o, d, p, axis, cos_angle)]
    lo, hi = dr.minimum(cands[0], cands[1]), dr.maximum(cands[0], cands[1])
    edges = [t_a, lo, hi, t_b]

    def inside(t):
        x = o + t * d - p
        return dr.dot(x, axis) >= cos_angle * dr.norm(x)

    t_in, t_out = F(dr.inf), F(-dr.inf)
    for a, b in zip(edges[:-1], edges[1:]):
        mid = dr.select(dr.isfinite(b), 0.5 * (a + b), a + dr.abs(a) + 1.0)
        ok = (b > a) & inside(mid)
        t_in = dr.select(ok, dr.minimum(t_in, a), t_in)
        t_out = dr.select(ok, dr.maximum(t_out, b), t_out)
    empty = ~(t_out > t_in)
    return dr.select(empty, t_a, t_in), dr.select(empty, t_a, t_out)
