r"""Angular fits: integrating a smooth angular residual against the exponential weight, exactly.

The dual formulation (:mod:`mitsuba_airlight.core.dual`) writes the air-light integrand on each half of a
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

Regions of the weights (float32, checked against mpmath in the tests):

* ``series`` (:math:`x \le` :data:`SERIES_X` = 0.5, thin media and short pieces: hg_halo's pieces have
  x <= 0.34): a polynomial :math:`W_j(x) \approx \sum_{m \le M} c_{jm} x^m` by Horner, traced under a
  symbolic ``if`` in passes without derivatives (SIMD packets of larger x take the moments below).
  In float32 each :math:`W_j` is its Chebyshev interpolant of degree M = 6 on :math:`[0, X]`
  (:func:`series_coefficients`), fitted to the Taylor series
  :math:`\sum_m t_{jm} x^m`, :math:`t_{jm} = (-1)^m/m! \int_{-1}^{1}(1+\tau)^m \ell_j(\tau)\,d\tau`
  (:func:`_taylor_coefficients`, 60 terms): max absolute error 0.9e-9 … 4.8e-9 for K <= 16
  (:math:`\sum_j w_j = 2`), below float32's rounding of the sum, where the truncated Taylor
  series needed M = 10 (9 for K > 6) for its tail bound :math:`2^{-26}\sum_j w_j`; float64 kernels
  keep the Taylor series to M = 17 (tail :math:`2^{-55}`). Max error in float32, Horner's rounding
  (20001 points of [0, X] against the float64 Taylor series): 1.0e-7 of :math:`\sum_j |W_j|` at
  K = 0, 2.9e-8 at K = 6, 1.3e-8 at K = 16 (the Taylor set: 8.1e-8, 2.9e-8, 1.3e-8; the moments:
  1.0e-7) (``tests/test_dual.py::test_series_region_vs_mpmath``: 8.0e-8 on its grid). No division and no exponential: 7 x 6
  fma at K = 6, against the moments' 2 divisions, an exponential and about 120 operations
  (hg_halo at 512², every piece in this region: 0.5 ms of 15.3 ms of kernels,
  ``scripts/kernel_profile.py`` variant ``weights by moments``, with the Taylor set).

Regions for the moments :math:`\tilde\imath_k(x)`, :math:`k = 0..K`, elsewhere (float32, checked
against mpmath in the tests):

* ``ratio`` (:math:`x \le x_f(K) = \max(10, (K+2)^2/4)`): Miller's backward recurrence started at
  :math:`k = K + 12..24` (:func:`miller_extra`), normalized by :math:`\tilde\imath_0 =
  -\mathrm{expm1}(-2x)/(2x)`. For K ≤ 8 (:data:`MILLER_J_MAX_K`) it runs unnormalized in
  :math:`j_k = i_k/x^k`, one fma of non-negative terms per step and a single division
  (:func:`_miller_unnormalized`); for larger K, whose unnormalized values would overflow float32, as
  the continued fraction for :math:`i_k/i_{k-1}`, a division per step (:func:`_ratio_fraction`). The
  same ratios in exact arithmetic. Max rel. error in float32 (300 points on [1e-2, 40] and 0 … 1e-3,
  against mpmath): 6.5e-7 for K ≤ 8 (the continued fraction there: 8.9e-7), 9.1e-7 at K = 9; the
  weights :math:`W_j` to 1.3e-7 of :math:`\sum_j |W_j|`; the AD derivatives in x to 3.7e-7 of
  :math:`|d\tilde\imath_k/dx| + \tilde\imath_k` (the continued fraction's: 5.5e-7)
  (``tests/test_dual.py::test_ratio_region_division_free_vs_mpmath``).
* ``forward`` (:math:`x > x_f(K)`): upward recurrence :math:`i_{k+1} = i_{k-1} - (2k+1)/x\, i_k`, stable
  there because the second solution is exponentially small. Max rel. error 1e-6 for K ≤ 16.

Derivatives: :func:`product_weights` attaches :math:`dW_j/dx` from the moments' recurrence relation
(one more moment), not by AD through either region: within 1.8e-7 of :math:`\sum_j |W_j'| + |W_j|`
for K ≤ 12, x in [1e-6, 1e4] (``tests/test_dual.py::test_product_weight_derivatives_vs_mpmath``).
"""
from __future__ import annotations

import functools
import math
import drjit as dr
import numpy as np

from mitsuba_airlight.core.geometry import Cosine, Geometry  # noqa: F401  (Cosine: part of the angular API)
from mitsuba_airlight.core.special import _horner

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


#: floor of x = H delta in the Bessel moments (x = 0 in vacuum would divide 0 / 0): below it every
#: moment equals its x -> 0 limit to float rounding (the same clamp as ``dual.H_VACUUM``)
X_MIN = 1e-30


def scaled_sph_bessel_i(x, K: int):
    r""":math:`\tilde\imath_k(x) = e^{-x} i_k(x)` for k = 0..K, x >= 0 (a list of K+1 arrays)."""
    F = type(x)
    xs = dr.maximum(x, X_MIN)
    # i~_0 = e^{-x} sinh(x)/x = (1 - e^{-y})/y, y = 2x; below y = 1/2 the difference cancels, so
    # use its Taylor series sum_k (-y)^k/(k+1)! (9 terms: truncation < 1e-9 there)
    e2 = dr.exp(-2.0 * xs)
    y = 2.0 * xs
    series = F(1.0 / math.factorial(10))
    for k in range(8, -1, -1):
        series = dr.fma(series, -y, 1.0 / math.factorial(k + 1))
    i0 = dr.select(y < 0.5, series, (1.0 - e2) / y)
    if K == 0:
        return [i0]
    inv_x = 1.0 / xs
    back = _miller_unnormalized(xs, K, i0) if K <= MILLER_J_MAX_K else _ratio_fraction(inv_x, K, i0)
    # forward region: i~_1 = (1 + e^{-2x})/(2x) - i~_0/x, then upward
    fwd = [i0, (1.0 + e2) * 0.5 * inv_x - i0 * inv_x]
    for k in range(1, K):
        fwd.append(fwd[k - 1] - (2 * k + 1) * inv_x * fwd[k])
    use_fwd = xs > bessel_switch(K)
    return [dr.select(use_fwd, fwd[k], back[k]) for k in range(K + 1)]


#: the ratio region's Miller recurrence runs division-free in j_k = i_k / x^k up to this degree: from
#: j_N = 1 the unnormalized j_0 grows by at most 2.6e31 over x <= x_f(K) at K = 8 (N = 20; at x -> 0
#: by 41!! = 1.3e25), and by 2.7e41 at K = 9, beyond float32 (3.4e38): larger K take the ratio form
MILLER_J_MAX_K = 8
#: the largest unnormalized j_0 (at x = x_f, where it grows most): the derivative of the
#: normalization i~_0 / j_0 squares j_0, so it must stay below ~1e19 in float32 (from j_N = 1 the
#: derivative overflowed: d i~_k / dx off by up to 1e2 relative); j_0 then lies in [5e8, 1e15] at K = 8
MILLER_J0_MAX = 1e15


@functools.lru_cache(maxsize=None)
def _miller_start(K: int) -> float:
    """j_N that makes the unnormalized j_0 at x = x_f(K) equal :data:`MILLER_J0_MAX` (float64 run of
    the recurrence: j_0 grows with x, since every step adds x^2 j_{k+1} >= 0)."""
    x2 = bessel_switch(K) ** 2
    j_up, j = 0.0, 1.0
    for k in range(K + miller_extra(K), 0, -1):
        j_up, j = j, x2 * j_up + (2 * k + 1) * j
    return MILLER_J0_MAX / j


def _miller_unnormalized(xs, K: int, i0):
    r"""The ``ratio`` region's :math:`\tilde\imath_k`, k = 0..K, by Miller's backward recurrence
    in :math:`j_k = i_k / x^k`: :math:`j_{k-1} = x^2 j_{k+1} + (2k+1) j_k` from :math:`j_{N+1} = 0`
    and :math:`j_N` of :func:`_miller_start` (:math:`N = K +` :func:`miller_extra`), normalized by
    :math:`\tilde\imath_0`. The same ratios as :func:`_ratio_fraction`'s continued fraction (the
    same truncation), but every step is one fma of non-negative terms and the whole recurrence has
    a single division (the continued fraction takes one per step, 18 at K = 6: hg_halo's kernels
    took 18.8 ms with it, 16.9 ms with this; ``scripts/kernel_profile.py``, variant ``Bessel by
    fractions``). ``xs`` is clamped to the region: larger x belongs to the forward region and would
    overflow the unnormalized values (and the derivative of the discarded lanes)."""
    xc = dr.minimum(xs, bessel_switch(K))
    x2 = xc * xc
    F = type(xs)
    j_up, j = F(0.0), F(_miller_start(K))
    js = [None] * (K + 1)
    for k in range(K + miller_extra(K), 0, -1):
        j_up, j = j, dr.fma(x2, j_up, (2 * k + 1) * j)
        if k - 1 <= K:
            js[k - 1] = j
    # i~_k = i~_0 x^k j_k / j_0: scaled first (c j_k <= i~_0 <= 1), then times x^k (<= 25^8)
    c = i0 / js[0]
    out, xk = [i0], xc
    for k in range(1, K + 1):
        out.append((c * js[k]) * xk)
        xk = xk * xc
    return out


def _ratio_fraction(inv_x, K: int, i0):
    """The ``ratio`` region's i~_k by the backward continued fraction for i_k / i_{k-1} (a division
    per step; used where :func:`_miller_unnormalized` would overflow, K > :data:`MILLER_J_MAX_K`)."""
    F = type(inv_x)
    rho = F(0.0)
    ratios = [None] * (K + 1)
    for k in range(K + miller_extra(K), 0, -1):
        rho = 1.0 / ((2 * k + 1) * inv_x + rho)
        if k <= K:
            ratios[k] = rho
    back = [i0]
    for k in range(1, K + 1):
        back.append(back[-1] * ratios[k])
    return back


def product_weights(x, K: int):
    r"""Weights :math:`W_j(x)`, j = 0..K, of the exponential product rule (see module docstring).

    Where ``x`` tracks derivatives they are attached as :math:`W_j(x_0) + W_j'(x_0)(x - x_0)`
    (:math:`x_0` = detach x, zero in value): :math:`W_j' = \sum_k A_{jk}\tilde\imath_k'` with
    :math:`\tilde\imath_k' = (k\tilde\imath_{k-1} + (k+1)\tilde\imath_{k+1})/(2k+1) - \tilde\imath_k`
    (:math:`\tilde\imath_0' = \tilde\imath_1 - \tilde\imath_0`), one more moment. AD then never
    sees the recurrences (hg_halo's reverse pass over every parameter: 4.0x -> 3.4x the primal,
    ``scripts/gradients.py``). Accuracy of W' (float32,
    against mpmath): ``tests/test_dual.py::test_product_weight_derivatives_vs_mpmath``."""
    if not dr.grad_enabled(x):
        return _plain_weights(x, K)
    x0 = dr.detach(x)
    ik = scaled_sph_bessel_i(x0, K + 1)
    d_ik = [ik[1] - ik[0]] + [(k * ik[k - 1] + (k + 1) * ik[k + 1]) * (1.0 / (2 * k + 1)) - ik[k]
                              for k in range(1, K + 1)]
    dx = x - x0
    return [dr.fma(dw, dx, w) for w, dw in zip(_weights(ik[:K + 1], K), _weights(d_ik, K))]


#: the product weights' ``series`` region: x <= SERIES_X (see the module docstring)
SERIES_X = 0.5


@functools.lru_cache(maxsize=None)
def _taylor_coefficients(K: int, m_max: int = 60) -> np.ndarray:
    r"""``t[j, m]``, m = 0..m_max: the Taylor coefficients of :math:`W_j(x)`,
    :math:`t_{jm} = (-1)^m/m! \int_{-1}^{1}(1+\tau)^m \ell_j(\tau)\,d\tau` by a 64-point Gauss rule
    in float64 (exact for these polynomials). For m <= K + 1 the (K+1)-point rule is exact too and
    :math:`t_{jm} = w_j (-(1+\tau_j))^m/m!`: the series is that of :math:`w_j e^{-x(1+\tau_j)}` up to
    there."""
    tau, _ = gauss_legendre(K + 1)
    T, Wt = gauss_legendre(64)
    ell = np.ones((K + 1, T.size))
    for j in range(K + 1):
        for i in range(K + 1):
            if i != j:
                ell[j] *= (T - tau[i]) / (tau[j] - tau[i])
    return np.array([[(-1) ** m / math.factorial(m) * float((ell[j] * (1.0 + T) ** m) @ Wt)
                      for m in range(m_max + 1)] for j in range(K + 1)])


def taylor_truncated(K: int, tol: float) -> np.ndarray:
    r"""The Taylor series of the weights (:func:`_taylor_coefficients`) to the first order M whose tail
    bound :math:`\max_j \sum_{m > M} |t_{jm}|\,X^m` is at most ``tol`` times :math:`\sum_j w_j = 2`
    (the float32 set was this with ``tol`` = :math:`2^{-26}`: M = 10, 9 for K > 6)."""
    t = _taylor_coefficients(K)
    powers = SERIES_X ** np.arange(t.shape[1])
    for M in range(t.shape[1] - 1):
        if np.max(np.sum(np.abs(t[:, M + 1:]) * powers[M + 1:], axis=1)) <= 2.0 * tol:
            return t[:, :M + 1]
    raise ValueError(f"series region: no order below {t.shape[1] - 1} for K = {K}")


def taylor_set(K: int, double: bool = False) -> np.ndarray:
    r"""The series region's coefficients as they were before the Chebyshev fit (the "Taylor set" of
    the accuracy statements above): :func:`taylor_truncated` to :math:`2^{-26}` (``double``:
    :math:`2^{-55}`, what float64 kernels still use), with the signature of
    :func:`series_coefficients` (the benchmark scripts swap one for the other)."""
    return taylor_truncated(K, 2.0 ** (-55 if double else -26))


#: the float32 set's approximation error bound, times sum_j w_j = 2: far below float32's rounding of
#: the Horner sum (~3e-8 of sum |W_j|), so the set's error is that rounding
SERIES_TOL32 = 2.0 ** -28


@functools.lru_cache(maxsize=None)
def series_coefficients(K: int, double: bool = False) -> np.ndarray:
    r"""``c[j, m]``, m = 0..M, of the ``series`` region: :math:`W_j(x) \approx \sum_m c_{jm} x^m` on
    :math:`0 \le x \le` :data:`SERIES_X`.

    float32 kernels: each :math:`W_j` by its Chebyshev interpolant on :math:`[0, X]` (near-minimax),
    as monomials, of the least degree M whose max error on a 4097-point grid is at most
    :data:`SERIES_TOL32` times :math:`\sum_j w_j = 2`: M = 6 for every K <= 16 (the Taylor series
    needed 10 terms for the same bound, 9 for K > 6). float64 kernels: the Taylor series itself,
    truncated where its tail bound :math:`\max_j \sum_{m > M} |t_{jm}|\,X^m` is below
    :math:`2^{-55} \cdot 2` (M = 17)."""
    if double:
        return taylor_set(K, double=True)
    t = _taylor_coefficients(K)
    P = np.polynomial
    xs = np.linspace(0.0, SERIES_X, 4097)
    exact = [P.polynomial.polyval(xs, row) for row in t]
    for M in range(1, 20):
        c = np.zeros((K + 1, M + 1))
        for j, row in enumerate(t):
            fit = P.Chebyshev.interpolate(lambda x, row=row: P.polynomial.polyval(x, row), M,
                                          domain=[0.0, SERIES_X]).convert(kind=P.Polynomial).coef
            c[j, :fit.size] = fit
        err = max(np.max(np.abs(P.polynomial.polyval(xs, c[j]) - exact[j])) for j in range(K + 1))
        if err <= 2.0 * SERIES_TOL32:
            return c
    raise ValueError(f"series region: no degree below 20 for K = {K}")


def _plain_weights(x, K: int):
    """The weights in a pass without derivatives: the ``series`` region by Horner under a symbolic
    ``if`` on x <= :data:`SERIES_X`, else the Bessel moments (SIMD packets with a lane in the other
    region evaluate both)."""
    c = series_coefficients(K, dr.type_v(type(x)) == dr.VarType.Float64)

    def series(x):
        return [_horner(x, [float(cm) for cm in row]) for row in c]

    def moments(x):
        return _weights(scaled_sph_bessel_i(x, K), K)

    return list(dr.if_stmt((x,), x <= SERIES_X, series, moments, label="airlight product weights"))


def _weights(ik, K: int):
    r"""The weights from the moments: ``A @ ik``. The nodes are symmetric, :math:`\tau_{K-j} =
    -\tau_j`, so :math:`A_{K-j,k} = (-1)^k A_{j,k}`: each pair of weights is the sum and the
    difference of the even-k and the odd-k parts (and the middle node of an even K has no odd
    part): about half the multiplications of the full product."""
    A = product_matrix(K)

    def part(j, ks):
        acc = None
        for k in ks:
            acc = ik[k] * float(A[j, k]) if acc is None else dr.fma(ik[k], float(A[j, k]), acc)
        return acc

    W = [None] * (K + 1)
    for j in range(K // 2 + 1):
        even = part(j, range(0, K + 1, 2))
        if j == K - j:                       # tau = 0: P_k(0) = 0 for odd k
            W[j] = even
            continue
        odd = part(j, range(1, K + 1, 2))
        W[j], W[K - j] = even + odd, even - odd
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


def hg(cos, g):
    r"""Henyey–Greenstein, Mitsuba's convention: ``mu = dot(direction to light, ray direction)``.

    ``cos``: a :class:`Cosine` (or a plain ``mu``, whose complements are then formed by subtraction).
    ``g``: a float or an array (opaque or differentiable). The denominator
    :math:`1 + g^2 - 2g\mu` is written as a sum of two non-negative terms, :math:`(1-g)^2 + 2g(1-\mu)`
    for :math:`g \ge 0` and :math:`(1+g)^2 - 2g(1+\mu)` for :math:`g < 0`, and
    :math:`1 - g^2 = (1-g)(1+g)`: no cancellation at the peak. Formed as :math:`1 + g^2 - 2g\mu` in
    float32 it lost ~1e-7 absolute against :math:`(1-g)^2`; at the core's nodes (v, w in
    [1e-6, 1]) that was 1.8e-3 of the value at |g| = 0.99 and 1.4e-1 at 0.999, now <= 3e-7
    (``tests/test_dual.py::test_hg_at_the_core_nodes_vs_mpmath``)."""
    c = cos if isinstance(cos, Cosine) else Cosine.of_mu(cos)
    a, b = 1.0 - g, 1.0 + g
    if dr.is_array_v(g):
        two_g = 2.0 * g
        denom = dr.select(g >= 0.0, dr.fma(two_g, c.one_minus, a * a), dr.fma(-two_g, c.one_plus, b * b))
    elif g >= 0.0:
        denom = (2.0 * g) * c.one_minus + a * a
    else:
        denom = (-2.0 * g) * c.one_plus + b * b
    return INV_FOURPI * (a * b) / (denom * dr.sqrt(denom))


def spot_falloff(cos_theta, cutoff, beam, cosines=None):
    """Mitsuba's spot falloff: 1 inside ``beam`` (radians), linear in angle to 0 at ``cutoff``.
    The angles may be floats or (opaque) arrays; ``cosines``: their (cos cutoff, cos beam) if the
    caller has them (the core evaluates f at every node: formed once, they are traced once).

    The regions are decided on the cosine (as Mitsuba's plugin and the reference do, and as
    :func:`cone_interval` clips), and the angle of the linear part is taken of the cosine clipped
    to ``[cos cutoff, cos beam]``, where it is used: ``acos`` has an infinite derivative at ±1, and
    every lane's derivative stays finite this way, also in the lanes the select discards."""
    cos_cut, cos_beam = (dr.cos(cutoff), dr.cos(beam)) if cosines is None else cosines
    lo = dr.maximum(cos_cut, -1.0 + 1e-7)
    c_lin = dr.clip(cos_theta, lo, dr.maximum(dr.minimum(cos_beam, 1.0 - 1e-7), lo))
    lin = (cutoff - dr.acos(c_lin)) / dr.maximum(cutoff - beam, 1e-12)
    return dr.select(cos_theta >= cos_beam, 1.0, dr.select(cos_theta > cos_cut, lin, 0.0))


#: crossings farther than this (in units of h from the closest point) count as none: a ray
#: (almost) parallel to a cone generator has one root at infinity
U_MAX = 1e30
#: floor of the cone quadratic's discriminant under its square root: lanes with rad < 0 (no crossing)
#: are masked out, but sqrt(0) would give them an infinite derivative and NaN adjoints
RAD_MIN = 1e-30


def _geometry(o, d, p, geo):
    if geo is None:
        geo = Geometry.of(o, d, p)
    return geo


def cone_crossings_u(geo, axis, cos_angle):
    r"""Cone crossings relative to the light's closest point on the ray: ``(u1, u2, ok1, ok2)``,
    ``t = t_h + h u`` (``geo``: :class:`mitsuba_airlight.core.geometry.Geometry`).

    With ``x(t) - p = h (u d - n)``, ``A = axis·d``, ``B = axis·n`` the cone
    ``(axis·(x-p))^2 = c^2 |x-p|^2`` is the quadratic ``(A^2 - c^2) u^2 - 2AB u + (B^2 - c^2) = 0``
    with coefficients of order 1 (not of order ``|p - o|^2``, as in absolute coordinates, and not
    of order ``h^2`` either: a ray grazing the apex keeps well-scaled roots), and discriminant
    ``c^2 (A^2 + B^2 - c^2)``. The roots are taken in the stable form (``q = b ± sqrt``,
    ``u1 = q/a``, ``u2 = c_0/q``); a root at infinity (the ray parallel to a generator) and a root on
    the mirrored nappe (``A u - B`` of the other sign than ``c``) are flagged invalid. Every lane
    stays finite (invalid roots are 0, no division by 0), with finite derivatives, also where the
    masks discard it."""
    F = type(geo.h)
    ax = axis / dr.norm(axis)
    A = dr.dot(ax, geo.d)
    B = dr.dot(ax, geo.n)
    c = F(cos_angle) if not dr.is_array_v(cos_angle) else cos_angle
    c2 = c * c
    a = (A - c) * (A + c)
    b = A * B
    c0 = (B - c) * (B + c)
    rad = dr.fma(A, A, B * B) - c2
    ok = rad >= 0.0
    sq = dr.abs(c) * dr.sqrt(dr.maximum(rad, RAD_MIN))
    q = b + dr.copysign(sq, b)
    ok1 = ok & (dr.abs(q) < U_MAX * dr.abs(a))
    ok2 = ok & (dr.abs(c0) < U_MAX * dr.abs(q))
    u1 = dr.select(ok1, q / dr.select(ok1, a, 1.0), 0.0)
    u2 = dr.select(ok2, c0 / dr.select(ok2, q, 1.0), 0.0)
    out = []
    for u, k in ((u1, ok1), (u2, ok2)):
        # the nappe the cone opens on: A u - B has the sign of c (the mirrored root has
        # A u - B = -c sqrt(1+u^2); half of that margin decides, also for c -> 0, cutoff -> 90 deg)
        side = dr.fma(A * u - B, c, 0.5 * c2 * dr.sqrt(dr.fma(u, u, 1.0)))
        out.append(k & (side >= 0.0))
    return u1, u2, out[0], out[1]


def _t_of_u(geo, u, double=False):
    """t = t_h + h u, formed in double precision (t_h ~ |p - o| may dwarf h u); rounded to the
    ray's Float unless ``double``."""
    F64 = type(geo.t_h64)
    t = dr.fma(geo.h64, F64(u), geo.t_h64)
    return t if double else type(geo.h)(t)


def cone_crossings(o, d, p, axis, cos_angle, geo=None, double=False):
    """Ray parameters t where the ray o + t d crosses the cone {x : angle(x - p, axis) = acos(cos_angle)}.

    Solved relative to the light's closest point on the ray (:func:`cone_crossings_u`; ``geo``, the
    core's :class:`mitsuba_airlight.core.geometry.Geometry` of the ray and light, is computed if not given:
    ``d`` is normalized there, in double precision). Returns two arrays, NaN where there is no
    crossing (a ray tangent to the cone gives a double root: harmless): of the ray's Float type, or
    of double precision with ``double`` (kinks for :func:`mitsuba_airlight.core.dual.radiance`,
    which forms v = v(t) in double: a float32 t ~ |p - o| is off by ulp(t)/h in u)."""
    geo = _geometry(o, d, p, geo)
    u1, u2, ok1, ok2 = cone_crossings_u(geo, axis, cos_angle)
    out = []
    for u, ok in ((u1, ok1), (u2, ok2)):
        t = _t_of_u(geo, u, double)
        out.append(dr.select(ok, t, type(t)(dr.nan)))
    return out


#: slack of :func:`cone_may_meet` on the cosine: float32 rounding of its unit vectors is ~1e-7
MEET_SLACK = 1e-4
#: ... and below this squared sine of the arc (seen from the light) its plane is not resolved in float32
ARC_SIN2 = 1e-5


def cone_may_meet(o, d, t_a, t_b, p, axis, cos_angle):
    """Whether the segment [t_a, t_b] of the ray o + t d may meet the cone {x : angle(x - p, axis) <=
    acos(cos_angle)} (unit ``axis``, half-angle <= 90 deg): a conservative float32 test (false only
    where the segment misses the cone by more than :data:`MEET_SLACK` in cosine), to skip a spot's
    double-precision cone interval (:func:`cone_interval`) for SIMD packets its cone does not reach.

    Seen from p the segment is an arc of the great circle in the plane of p and the ray line, from
    e_a = (x(t_a) - p)/|.| to e_b (d for t_b = inf), shorter than pi. The largest cosine to the axis
    on it is that of the axis projected into the plane, q, where q lies on the arc, else the larger
    of its ends'. A ray line through p or the camera at the light (no arc) is kept."""
    x_a = o + t_a * d - p
    fin = dr.isfinite(t_b)
    x_b = dr.select(fin, o + dr.select(fin, t_b, 0.0) * d - p, d)
    n_a, n_b = dr.norm(x_a), dr.norm(x_b)
    e_a = x_a / dr.maximum(n_a, 1e-30)
    e_b = x_b / dr.maximum(n_b, 1e-30)
    m = dr.cross(e_a, e_b)
    sin2 = dr.squared_norm(m)
    am = dr.dot(axis, m)
    a_p = axis * sin2 - am * m                         # axis projected into the plane, times |m|^2
    on_arc = (dr.dot(dr.cross(e_a, a_p), m) >= 0.0) & (dr.dot(dr.cross(a_p, e_b), m) >= 0.0)
    # cos to q = |a_p| / |m|^2 = sqrt(1 - (a.m)^2 / |m|^2)
    cos_q = dr.sqrt(dr.maximum(1.0 - am * am / dr.maximum(sin2, 1e-30), 0.0))
    best = dr.maximum(dr.dot(axis, e_a), dr.dot(axis, e_b))
    # below ARC_SIN2 the plane's normal m (rounding ~1.2e-7 / sin) is too uncertain for q: a short
    # arc's interior exceeds its ends' cosine by at most sin^2 / 8 (added, generously), a near-pi
    # arc (the ray passing within ~3e-3 rad of the light, seen from it) is kept
    wide = sin2 >= ARC_SIN2
    best = dr.select(wide & on_arc, dr.maximum(best, cos_q), dr.select(wide, best, best + 0.25 * sin2))
    degenerate = (n_a < 1e-6 * (dr.abs(t_a) + 1.0)) | (~wide & (dr.dot(e_a, e_b) < 0.0))
    return degenerate | (best >= cos_angle - MEET_SLACK)


def cone_interval(o, d, p, axis, cos_angle, t_a, t_b, geo=None, double=False):
    """The part [t_in, t_out] of [t_a, t_b] inside the convex cone {x : angle(x - p, axis) <= acos(cos_angle)}
    (half-angle <= 90 deg, so the intersection with a line is one interval). Empty: t_in = t_out = t_a.

    Decided in ``u = (t - t_h)/h`` (see :func:`cone_crossings_u`): the crossings inside the segment
    split it into at most three pieces, each tested at an interior point with
    ``cos psi = (A u - B)/sqrt(1+u^2)`` (relative coordinates: no ``o + t d - p`` cancellation far
    from the origin). An end of the segment that is not clipped is returned unchanged.

    With ``double`` the ends come back in double precision (t = t_h + h u formed and kept in double),
    as :func:`mitsuba_airlight.core.dual.radiance` accepts them: rounded to a float32 t ~ |p - o| they
    would be off by ulp(t)/h in u, for a ray grazing the apex a large error at a hard cone edge."""
    geo = _geometry(o, d, p, geo)
    F = type(geo.h)
    F64 = type(geo.t_h64)
    ax = axis / dr.norm(axis)
    A = dr.dot(ax, geo.d)
    B = dr.dot(ax, geo.n)
    fin_b = dr.isfinite(t_b)
    if double:
        t_a, t_b = F64(t_a), F64(t_b)
    u_a = F((F64(t_a) - geo.t_h64) / geo.h64)
    u_b = dr.select(fin_b, F((F64(dr.select(fin_b, t_b, t_a)) - geo.t_h64) / geo.h64), dr.inf)
    u1, u2, ok1, ok2 = cone_crossings_u(geo, axis, cos_angle)
    cands = []
    for u, ok in ((u1, ok1), (u2, ok2)):
        within = ok & (u > u_a) & (u < u_b)
        cands.append((dr.select(within, u, u_a),
                      dr.select(within, dr.clip(_t_of_u(geo, u, double), t_a, t_b), t_a)))
    swap = cands[1][0] < cands[0][0]
    lo = (dr.select(swap, cands[1][0], cands[0][0]), dr.select(swap, cands[1][1], cands[0][1]))
    hi = (dr.select(swap, cands[0][0], cands[1][0]), dr.select(swap, cands[0][1], cands[1][1]))
    edges = [(u_a, t_a), lo, hi, (u_b, t_b)]

    def inside(u):
        uc = dr.clip(u, -1e15, 1e15)
        return (A * uc - B) >= cos_angle * dr.sqrt(dr.fma(uc, uc, 1.0))

    T = F64 if double else F
    t_in, t_out = T(dr.inf), T(-dr.inf)
    for (ua, ta), (ub, tb) in zip(edges[:-1], edges[1:]):
        mid = dr.select(dr.isfinite(ub), 0.5 * (ua + ub), ua + dr.abs(ua) + 1.0)
        # non-empty in t (u of a short segment far from the light may round to one float32 value)
        ok = (tb > ta) & inside(mid)
        t_in = dr.select(ok, dr.minimum(t_in, ta), t_in)
        t_out = dr.select(ok, dr.maximum(t_out, tb), t_out)
    empty = ~(t_out > t_in)
    return dr.select(empty, t_a, t_in), dr.select(empty, t_a, t_out)
