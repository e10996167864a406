r"""The exponential integral :math:`E_1` and relatives for Dr.Jit arrays.

Functions
---------
``e1(z)``         exponential integral :math:`E_1(z)=\int_z^\infty e^{-t}/t\,dt`
``e1_scaled(z)``  :math:`S(z)=e^{z}E_1(z)`, bounded, :math:`\approx 1/z` for large :math:`|z|`
                  (what the analytic fog renderer evaluates most)
``ei(z)``         exponential integral :math:`\mathrm{Ei}(z)`
``e1_scaled_diagonal(H)``  :math:`S(H(1+i))` for real :math:`H \ge 0` (the dual formulation's
                  closest point: the same value as ``e1_scaled``, cheaper where :math:`H` is small)

Each accepts a Dr.Jit JIT array of the active backend (``drjit.llvm``/``drjit.llvm.ad``; the CUDA
equivalents are handled the same way but untested): ``Float``/``Float64`` (real, e.g. ``mi.Float``,
``mi.Float64``) or ``Complex2f``/``Complex2f64`` (complex); static arrays of real arrays
(``Array3f``, ``mi.Color3f``) are mapped component-wise.  The result has the type of the input.
Anything else (Python numbers, NumPy arrays, lists, integer or half-precision arrays,
``drjit.scalar`` types) raises ``TypeError``.

Conventions
-----------
* Complex ``e1``: principal branch, cut on the negative real axis, :math:`E_1(\bar z)=\overline{E_1(z)}`.
  On the cut (``Im z == +0.0`` or ``-0.0``) the value approached from above is returned,
  :math:`E_1(-x)=-\mathrm{Ei}(x)-i\pi` (as ``mpmath.e1``).  :math:`E_1(0)=+\infty` (``inf + 0j``).
* Real ``e1(x)``: :math:`E_1(x)` for ``x > 0``; ``+inf`` at ``x == 0``; for ``x < 0`` the real part of
  the principal value, :math:`-\mathrm{Ei}(-x)` (the ``-i\pi`` is dropped).  ``e1_scaled(x)`` is
  :math:`e^{x}` times that.
* Real ``ei(x)``: :math:`\mathrm{Ei}(x)=-E_1(-x)`, the Cauchy principal value for ``x > 0``;
  ``-inf`` at 0; ``+inf`` once it overflows (x > 93.4 in float32, x > 716 in float64).
* Complex ``ei(z)``: :math:`\mathrm{Ei}(z)=-E_1(-z)+i\pi\,\mathrm{sign}(\mathrm{Im}\,z)` (cut on the
  negative real axis); on the real axis (``Im z == 0``) it equals the real ``ei``.
* Derivatives (forward and reverse AD, attached to the value by :func:`_linearized`, never through the iterations):
  :math:`E_1'=-e^{-z}/z`, :math:`S'=S-1/z`, :math:`\mathrm{Ei}'=e^{z}/z`.  Complex gradients follow
  Dr.Jit's convention for holomorphic functions (checked on ``z*z``): forward mode propagates
  :math:`\delta f=f'(z)\,\delta z`, reverse mode accumulates :math:`\overline{f'(z)}\cdot\bar\partial`
  (the adjoint of the real 2x2 Jacobian).

Algorithm and accuracy
----------------------
Let :math:`u=|z|+\mathrm{Re}\,z = 2(\mathrm{Re}\sqrt z)^2`.  ``u`` governs both the cancellation of the
power series (it loses about :math:`e^{u}` ulps) and the convergence of continued fractions and
rational approximations of S (error :math:`\sim e^{-c\sqrt{n u}}`), so the regions are split on ``u``.
By conjugate symmetry everything is computed for ``Im z >= 0``.  "Measured" is the maximum relative
error of the complex value against mpmath (30 digits) on log-polar grids, boundary bands and random
points (``|z|`` in [1e-8, 1e5]; tests/test_special.py, scripts/bench_special.py), float32 / float64.

Right half-plane (``Re z >= 0``), the fast path: no loops; each lane takes [A] or [B] by a select,
or, with :data:`BRANCH_ON_REGION` (default), under ``dr.if_stmt`` so that SIMD packets lying
entirely in one region evaluate only that region:

[A] Power series, ``u < C`` (C = 1 in float32, 4 in float64):
    :math:`E_1 = -\gamma-\ln z+z\sum_{k\ge0}(-z)^k/((k+1)(k+1)!)` in Horner form (10 / 31 terms,
    truncation < 4e-9 / 1e-17 relative), :math:`\ln|z|=\tfrac12\ln(x^2+y^2)` (rescaled for tiny
    ``|z|``), :math:`\arg z` from an own minimax arctan in float32 (1.1 ulp; Dr.Jit's float32
    ``atan2`` has 12 ulp) and ``dr.atan2`` in float64; :math:`S=e^{z}E_1` (float32: Taylor
    polynomials for :math:`e^x`, :math:`\cos y`, :math:`\sin y`, as ``x < 1/2``, ``|y| < 1``).
    Measured: 3.6e-7 / 7.7e-15 (the float64 maximum is the :math:`e^{4}`-ulp cancellation at ``u ~ 4``).
[B] Rational approximation, ``u >= C``:  :math:`S(z)\approx\sum_i a_i/(z+p_i)` with real poles
    ``-p_i < 0`` and positive weights ``a_i`` (a quadrature of :math:`S=\int_0^\infty e^{-t}/(z+t)\,dt`
    like the Laguerre continued fraction, but fitted for minimax relative error on the boundary
    ``u = C`` and on the imaginary axis up to 1e9, with :math:`\sum a_i=1` so it is exact as
    :math:`z\to\infty`): 9 terms in float32 (approximation error 9.3e-9), 18 terms in float64
    (1.2e-15).  Every term has a positive real and a negative imaginary part, so the sum cannot
    cancel; it is summed two terms at a time over a common denominator (one real division per
    pair).  :math:`E_1=e^{-z}S`.  Measured: 4.0e-7 / 4.2e-15.
    ``|z| > 1e9 / 1e60``: :math:`S=1/z` (the products of [B] would overflow).

[A1] The diagonal :math:`z = H(1+i)`, :math:`H < (\sqrt2-1)` (= [A]'s ``u < 1``), float32
    (``e1_scaled_diagonal``): :math:`z = \sqrt2 H e^{i\pi/4}`, so :math:`\ln z = \ln(\sqrt2 H) +
    i\pi/4` needs no arctangent, and :math:`S = Q(H) - \ln H\, E(H)` with the entire functions
    :math:`E = e^{z}` and :math:`Q = e^{z}(-\gamma - \ln\sqrt2 - i\pi/4 + \mathrm{Ein}(z))`, whose
    real and imaginary parts are real functions of H: each by its degree-5 Chebyshev interpolant on
    :math:`[0, \sqrt2 - 1]` (fitted by numpy to the Taylor series, whose coefficients are those of
    :math:`e^z` and Ein at :math:`(1+i)^n`; approximation error at most 5.9e-8 absolute, degree 4:
    1.9e-6): 4 x 5 fma and a logarithm, against [A]'s complex Horner, arctangent and three Taylor
    polynomials. Measured: 1.9e-7, [A] on the same points 2.0e-7
    (``tests/test_special.py::test_diagonal_vs_mpmath``; degree 4 gives 3.8e-6 and fails it).
    Derivatives attached as ``e1_scaled``'s (:func:`_linearized`, :math:`dz = (1+i)\,dH`); in
    float64 it is ``e1_scaled(H + iH)``.

Left half-plane (``Re z < 0``), masked ``dr.while_loop``\ s inside a ``dr.if_stmt``, skipped by
packets without such lanes (slower; stated accuracy 1e-5 / 1e-12 for ``|z| <= 50``):

[C] ``u >= C_L`` (2 / 4): the Laguerre continued fraction of S, modified Lentz method, iterated to
    convergence (<= 500 steps).  Measured: 1.2e-6 / 2.8e-15.
[D] ``u < C_L`` and ``|z| < R_A`` (20 / 40): the power series, summed to convergence (loses at most
    :math:`e^{C_L}` ulps near the cut).  Measured: 1.1e-6 / 2.4e-14.
[E] ``u < C_L`` and ``|z| >= R_A``: the asymptotic series :math:`S\sim\sum_k (-1)^k k!/z^{k+1}`,
    stopped at its smallest term (error < :math:`e^{-|z|}`), plus the Stokes term
    :math:`-i\pi e^{z}`.  Measured: 3e-7 / 4e-16.

Real arguments use the same regions in real arithmetic ([A] for ``x < C/2``, [B] above), also
under ``dr.if_stmt`` with :data:`BRANCH_ON_REGION`.  The float32 ``e1_scaled`` in [A] is
:math:`s(x) = Q(x) - \ln x\,e^{x}` with :math:`Q = e^{x}(-\gamma + \mathrm{Ein}(x))`, both entire, each
its degree-6 Chebyshev interpolant on :math:`[0, 1/2]` (as in [A1] above; approximation error 5.2e-10
absolute): no exponential, two 6-term Horner sums.
Real Ei(x), x > 0 (``ei``, and ``e1`` for x < 0):

[F] ``x <= 2``: :math:`\mathrm{Ei}(x)=\ln(x/x_0)+(x-x_0)Q(x-x_0)` around the zero
    :math:`x_0=0.37250741\ldots` of Ei (``log1p`` form; Q the Taylor series of the entire remainder,
    12 / 20 terms), so the relative accuracy holds through the zero.
[G] ``2 < x < R_A``: the power series :math:`\gamma+\ln x+\sum x^k/(k\,k!)` (positive terms), looped.
[H] ``x >= R_A``: :math:`e^{x}/x\sum k!/x^{k}` (asymptotic), evaluated as
    :math:`e^{x/2}(e^{x/2}\cdots)` so that it overflows only where Ei does.
Measured (real e1, e1_scaled, ei, both signs): 2.6e-7 / 2.6e-15.  Complex ``ei`` (via [C]-[E]):
1.1e-6 / 2.5e-15, except next to the zero :math:`x_0`, where only the absolute error is small.

Notes.  :math:`e^{\pm z}` factors are applied in two halves, so ``e1`` and ``ei`` under/overflow
only where the true values do.  Dr.Jit's LLVM kernels flush subnormal results to zero, so a
component of ``e1`` below the smallest normal number (1.2e-38 / 2.2e-308) comes out as 0 (e.g.
Im E1(76.6 + 4e-4 i) in float32): relative accuracy of the unscaled function is only meaningful
while both components are normal.  ``e1_scaled`` never under/overflows
on the domain.  In float32, :math:`e^{\pm iy}` uses an argument reduction in float64 (Dr.Jit's
float32 ``sincos`` loses ~1e-6 absolute for ``|y| > 8192``).  The derivative of ``e1_scaled`` in
region [B] is that of the rational approximation, :math:`-\sum a_i/(z+p_i)^2`, which avoids the
cancellation in :math:`S-1/z` at large ``|z|``; elsewhere :math:`S-1/z` is used (in the left
half-plane it loses ~``log10|z|`` digits for large ``|z|``).
"""
from __future__ import annotations

import functools
import math
import sys

import drjit as dr
import numpy as np

__all__ = ["e1", "e1_scaled", "e1_scaled_diagonal", "ei"]

_EULER = 0.57721566490153286060651209008240243
_PI = math.pi

#: E_1 power series, Ein(z) = z * sum_k _EIN[k] z^k with _EIN[k] = (-1)^k / ((k+1) (k+1)!)
_EIN = [(-1.0) ** k / ((k + 1) * math.factorial(k + 1)) for k in range(40)]

#: arctan(t) = t + t s Q(s), s = t^2, t in [0, 1]: Chebyshev fit (mpmath), |error| <= 1.1 ulp in float32
_ATAN_Q32 = (0.0014886919393047597, -0.009144629760592396, 0.026305001110062377,
             -0.04896051402709067, 0.07031914250029966, -0.08931826777381315,
             0.11088261628735159, -0.1428400379473353, 0.19999949321141888,
             -0.3333333308107325)

# Rational region [B]: S(z) ~ sum_i a_i / (z + p_i), fitted (variable projection, Levenberg-Marquardt
# with L2..L16 relative-error norms, started from scaled Gauss-Laguerre nodes) on the boundary
# |z| + Re z = C and on the imaginary axis from iC to 1e9 i, with sum(a) = 1.  Max relative error of the
# approximation, checked densely on the boundary and inside (mpmath): 9.33e-9 (float32 set, C = 1) and
# 1.22e-15 (float64 set, C = 4).
_PF32_P = (0.027408089726665006, 0.14618465380490606, 0.3690765644212796, 0.7204383946097515,
           1.2544023593129787, 2.0722469092554388, 3.3463552722057233, 5.381974011761288,
           8.868948522421634)
_PF32_A = (0.06861660913930685, 0.1455314232751848, 0.19437772041202891, 0.2093620424528482,
           0.1865974055911314, 0.1270898453426074, 0.05587638266144205, 0.011882167059474875,
           0.0006664040659755122)
_PF64_P = (0.02735920764567203, 0.1443715307461815, 0.3557820604531357, 0.6632109788149718,
           1.0690235844320957, 1.576471944266364, 2.189853779369499, 2.914738812184771,
           3.7582965250237783, 4.72977967431926, 5.841257177249351, 7.108768736495126,
           8.554238578754436, 10.208872974595916, 12.119774385348586, 14.364635853840081,
           17.091872879725337, 20.68169123565983)
_PF64_A = (0.0683417079511125, 0.14194716502515864, 0.18152709762320618, 0.18349014959223983,
           0.15656726185087838, 0.1156714186529179, 0.0747807969613306, 0.04244595011132753,
           0.02112570350621288, 0.009174428699699068, 0.00344667082200818, 0.001106062010199361,
           0.0002974583119932367, 6.53810204431369e-05, 1.1202058112288336e-05,
           1.4288929299959524e-06, 1.11906846257296e-07, 5.0033841514363075e-09)

#: Taylor coefficients of e^x, cos y, sin(y)/y (in y^2), for the float32 region [A]
_EXP_T = [1.0 / math.factorial(k) for k in range(11)]
_COS_T = [(-1.0) ** k / math.factorial(2 * k) for k in range(7)]
_SIN_T = [(-1.0) ** k / math.factorial(2 * k + 1) for k in range(6)]

# Region [F]: zero of Ei, x0 = 0.372507410781366634461991866580119133535689497771654051555657
_X0 = 0.37250741078136663446
_LN_X0 = -0.9874983466453419
_X0_HI32, _X0_LO32 = 0.3725074231624603, -1.2381093692686445e-08
_X0_HI64, _X0_LO64 = 0.3725074107813666, 1.3140183414386028e-17
#: Ei(x0 + t) = log1p(t / x0) + t * sum_j _EI_ROOT[j] t^j; _EI_ROOT[j] = Ein*^(j+1)(x0) / (j+1)!,
#: Ein*(x) = sum_k x^k / (k k!) (entire), computed with mpmath.
_EI_ROOT = (1.2117053830864597, 0.3216900454331978, 0.0736491178369258, 0.014058457874600975,
            0.0022764039044718323, 0.00031888587136831017, 3.9299458146496575e-05,
            4.320007766390822e-06, 4.283877949222866e-07, 3.868228477723948e-08,
            3.2056971517296526e-09, 2.454516516119882e-10, 1.746345479752011e-11,
            1.1603046814195214e-12, 7.230669961672798e-14, 4.2424194903882885e-15,
            2.351554865570546e-16, 1.2351624913260175e-17, 6.16464773565668e-19,
            2.9307657254766304e-20)


class _Prec:
    """Per-precision constants of the regions."""

    def __init__(self, double):
        self.double = double
        if double:
            self.c, self.n_ein = 4.0, 31
            self.pf_p, self.pf_a = _PF64_P, _PF64_A
            self.c_left, self.r_asym = 4.0, 40.0
            self.eps = 2.0 ** -53
            self.x0_hi, self.x0_lo = _X0_HI64, _X0_LO64
            self.n_root = 20
            self.huge = 1e60         # above: S = 1/z; (z+p)(z+q) squared must not overflow
        else:
            self.c, self.n_ein = 1.0, 10
            self.pf_p, self.pf_a = _PF32_P, _PF32_A
            self.c_left, self.r_asym = 2.0, 20.0
            self.eps = 2.0 ** -24
            self.x0_hi, self.x0_lo = _X0_HI32, _X0_LO32
            self.n_root = 12
            self.huge = 1e9
        self.ein = _EIN[:self.n_ein]
        n2 = len(self.pf_p) // 2 * 2
        self.pf_pairs = [(p, q, a + b, a * q + b * p) for p, q, a, b in
                         zip(self.pf_p[0:n2:2], self.pf_p[1:n2:2], self.pf_a[0:n2:2], self.pf_a[1:n2:2])]
        self.pf_single = list(zip(self.pf_p[n2:], self.pf_a[n2:]))
        self.root = _EI_ROOT[:self.n_root]
        self.x_root = 2.0           # region [F] is x <= x_root
        self.maxit = 500            # loop caps of [C], [D], [E], [G], [H]


_PREC = {False: _Prec(False), True: _Prec(True)}


class _Ctx:
    """The Dr.Jit types matching an input: backend module, real/complex/bool/int, precision."""

    def __init__(self, mod, double, right_half=False):
        self.mod = mod
        self.double = double
        #: the caller guarantees Re z >= 0 (or real z >= 0): the left-half-plane regions are not traced
        self.right_half = right_half
        self.R = mod.Float64 if double else mod.Float
        self.C = mod.Complex2f64 if double else mod.Complex2f
        self.I = mod.Int32
        self.P = _PREC[double]


_TYPE_MSG = ("{fn}(): expected a Dr.Jit JIT array of the active backend -- Float/Float64 (e.g. mi.Float, "
             "mi.Float64), Complex2f/Complex2f64 (e.g. drjit.llvm.ad.Complex2f), or a static array of "
             "real ones (e.g. Array3f) -- but got {tp}")


def _classify(z, fn, right_half=False):
    """Return (kind, ctx) with kind in {'real', 'complex', 'nested'}; raise TypeError otherwise."""
    tp = type(z)
    if not (dr.is_array_v(z) and dr.is_jit_v(z)):
        raise TypeError(_TYPE_MSG.format(fn=fn, tp=f"{tp.__module__}.{tp.__qualname__}"))
    vt = dr.type_v(z)
    if vt not in (dr.VarType.Float32, dr.VarType.Float64):
        raise TypeError(_TYPE_MSG.format(fn=fn, tp=f"{tp.__module__}.{tp.__name__} (element type {vt})"))
    mod = sys.modules.get(tp.__module__)
    if mod is None or not hasattr(mod, "Complex2f64"):
        raise TypeError(_TYPE_MSG.format(fn=fn, tp=f"{tp.__module__}.{tp.__name__}"))
    ctx = _Ctx(mod, vt == dr.VarType.Float64, right_half)
    if dr.is_complex_v(z):
        if dr.depth_v(z) != 2:
            raise TypeError(_TYPE_MSG.format(fn=fn, tp=f"{tp.__module__}.{tp.__name__}"))
        return "complex", ctx
    if dr.depth_v(z) == 1:
        return "real", ctx
    if dr.is_tensor_v(z) or dr.is_matrix_v(z) or dr.is_quaternion_v(z) or dr.size_v(z) == dr.Dynamic:
        raise TypeError(_TYPE_MSG.format(fn=fn, tp=f"{tp.__module__}.{tp.__name__}"))
    return "nested", ctx


# --------------------------------------------------------------------------------------------------
# small complex helpers on (re, im) pairs of real arrays


def _cmul(ar, ai, br, bi):
    return dr.fma(ar, br, -ai * bi), dr.fma(ar, bi, ai * br)


def _crcp(ar, ai):
    s = dr.rcp(dr.fma(ar, ar, ai * ai))
    return ar * s, -ai * s


def _cabs(ar, ai):
    return dr.sqrt(dr.fma(ar, ar, ai * ai))


def _horner(x, coeffs):
    """sum_k coeffs[k] x^k (real)."""
    p = dr.fma(x, coeffs[-1], coeffs[-2])
    for c in reversed(coeffs[:-2]):
        p = dr.fma(p, x, c)
    return p


def _sincos(y, ctx):
    """(sin y, cos y) with an own argument reduction in float64 (3-part pi/2, fma): accurate to an
    ulp for |y| < 2^50 (Dr.Jit's float32 sincos loses ~1e-6 beyond |y| ~ 8192, its float64 sincos
    breaks down beyond ~1e9).  For |y| >= 2^50 the phase is meaningless; y -> 0 is used there."""
    yd = y if ctx.double else ctx.mod.Float64(y)
    yd = dr.select(dr.abs(yd) < 2.0 ** 50, yd, 0.0)
    k = dr.round(yd * (2.0 / math.pi))
    r = dr.fma(k, -1.5707963267948966, yd)
    r = dr.fma(k, -6.123233995736766e-17, r)
    s, c = dr.sincos(r if ctx.double else ctx.R(r))
    q = ctx.I(k - 4.0 * dr.floor(0.25 * k))             # k mod 4, exact (|k| < 2^53)
    s1 = dr.select((q & 1) == 0, s, c)
    c1 = dr.select((q & 1) == 0, c, -s)
    neg = q >= 2
    return dr.select(neg, -s1, s1), dr.select(neg, -c1, c1)


def _log_pos(x, ctx):
    """ln x for x > 0, also for subnormal x (Dr.Jit's log flushes them)."""
    e = 600 if ctx.double else 100
    tiny = x < 2.0 ** (-e // 2 - 20)
    return dr.log(dr.select(tiny, x * 2.0 ** e, x)) - dr.select(tiny, e * math.log(2.0), 0.0)


def _log_arg(x, y, ctx):
    """(ln|z|, arg z, max(|x|, |y|)) for y >= 0 (any x)."""
    ax = dr.abs(x)
    mx = dr.maximum(ax, y)
    mn = dr.minimum(ax, y)
    t = mn / mx
    # rescale tiny |z| so that |z|^2 cannot underflow: float32 squares go subnormal below
    # |z| = 2^-63 and vectorized kernels flush subnormals to 0 (ln 0 = -inf), so the float32
    # threshold sits well above that (2^-40: the scaled square stays below 2^120)
    e = 600 if ctx.double else 100
    tiny = mx < (2.0 ** (-e // 2 - 20) if ctx.double else 2.0 ** -40)
    xs, ys = dr.select(tiny, x * 2.0 ** e, x), dr.select(tiny, y * 2.0 ** e, y)
    lnr = 0.5 * dr.log(dr.fma(xs, xs, ys * ys)) - dr.select(tiny, e * math.log(2.0), 0.0)
    if ctx.double:
        th = dr.atan2(y, x)
    else:
        s = t * t
        a = dr.fma(t, s * _horner(s, _ATAN_Q32[::-1]), t)
        a = dr.select(y > ax, (1.5707963705062866 - a) - 4.371139000186241e-08, a)
        th = dr.select(x < 0, (3.1415927410125732 - a) - 8.742278000372482e-08, a)
    return lnr, th, mx


# --------------------------------------------------------------------------------------------------
# complex kernels (inputs detached, y >= 0); return (re, im)


def _series_e1(x, y, lnr, th, P):
    """[A] E_1 = -gamma - ln z + z sum_k b_k z^k (fixed-degree Horner)."""
    b = P.ein
    pr = dr.fma(x, b[-1], b[-2])
    pi = y * b[-1]
    for c in reversed(b[:-2]):
        pr, pi = dr.fma(pr, x, dr.fma(-pi, y, c)), dr.fma(pr, y, pi * x)
    er, ei_ = _cmul(x, y, pr, pi)
    return (er - lnr) - _EULER, ei_ - th


def _pf_scaled(x, y, P):
    """[B] S = sum_i a_i / (z + p_i), two terms at a time over a common denominator:
    a/(z+p) + b/(z+q) = (alpha z + beta) / ((z+p)(z+q)), one real division per pair."""
    y2 = y * y
    sr = si = None
    for p, q, alpha, beta in P.pf_pairs:
        dp, dq = x + p, x + q
        d_r = dr.fma(dp, dq, -y2)                 # (z+p)(z+q)
        d_i = y * (dp + dq)
        n_r = dr.fma(alpha, x, beta)
        n_i = alpha * y
        g = dr.rcp(dr.fma(d_r, d_r, d_i * d_i))
        t_r = dr.fma(n_r, d_r, n_i * d_i) * g
        t_i = dr.fma(n_i, d_r, -n_r * d_i) * g
        sr, si = (t_r, t_i) if sr is None else (sr + t_r, si + t_i)
    for p, a in P.pf_single:
        dx = x + p
        g = a / dr.fma(dx, dx, y2)
        sr, si = dr.fma(dx, g, sr), dr.fma(-y, g, si)
    return sr, si


def _pf_scaled_deriv(x, y, P):
    """Derivative of the rational approximation [B]: -sum_i a_i / (z + p_i)^2."""
    y2 = y * y
    d_r = d_i = 0.0
    for p, a in zip(P.pf_p, P.pf_a):
        dx = x + p
        g = dr.rcp(dr.fma(dx, dx, y2))
        w_r, w_i = dx * g, -y * g                     # 1 / (z + p)
        d_r = dr.fma(-a, dr.fma(w_r, w_r, -w_i * w_i), d_r)
        d_i = dr.fma(-2.0 * a, w_r * w_i, d_i)
    return d_r, d_i


def _exp_mul(sgn, x, y, ar, ai, ctx, small_y=False):
    """exp(sgn * z) * a, with e^{sgn x} applied last and in two halves, so that neither a subnormal
    intermediate nor e^{sgn x} itself under/overflows before the product does."""
    half = dr.exp(0.5 * sgn * x)
    if small_y:
        s, c = dr.sincos(y)
    else:
        s, c = _sincos(y, ctx)
    pr, pi = _cmul(c, sgn * s, ar, ai)
    return half * (half * pr), half * (half * pi)


def _lentz(x, y, act, ctx):
    """[C] S by the modified Lentz algorithm on the Laguerre continued fraction
    S = 1/(z+1- 1/(z+3- 4/(z+5- ...))); first step unrolled (C_0 = infinity)."""
    R, P = ctx.R, ctx.P
    br, bi = x + 1.0, R(y)
    dr_, di = _crcp(br, bi)
    hr, hi = dr_, di
    br = br + 2.0
    dr_, di = _crcp(br - dr_, bi - di)
    cr, ci = R(br), R(bi)
    dlr, dli = _cmul(cr, ci, dr_, di)
    hr, hi = _cmul(hr, hi, dlr, dli)
    i = R(2.0)
    tol = 2.0 * P.eps

    def cond(i, br, dr_, di, cr, ci, hr, hi, act):
        return act

    def body(i, br, dr_, di, cr, ci, hr, hi, act):
        an = -i * i
        br = br + 2.0
        dr_, di = _crcp(dr.fma(an, dr_, br), dr.fma(an, di, bi))
        qr, qi = _crcp(cr, ci)
        cr, ci = dr.fma(an, qr, br), dr.fma(an, qi, bi)
        dlr, dli = _cmul(cr, ci, dr_, di)
        hr, hi = _cmul(hr, hi, dlr, dli)
        act = act & (dr.abs(dlr - 1.0) + dr.abs(dli) > tol) & (i < P.maxit)
        return i + 1.0, br, dr_, di, cr, ci, hr, hi, act

    act = act & (dr.abs(dlr - 1.0) + dr.abs(dli) > tol)
    st = dr.while_loop((i, br, dr_, di, cr, ci, hr, hi, act), cond, body)
    return st[6], st[7]


def _series_loop(x, y, act, ctx):
    """[D] Ein(z) = -sum_{k>=1} (-z)^k / (k k!), summed until the terms are negligible."""
    R, P = ctx.R, ctx.P
    h = _cabs(x, y)

    def cond(k, qr, qi, sr, si, act):
        return act

    def body(k, qr, qi, sr, si, act):
        k = k + 1.0
        rk = dr.rcp(k)
        qr, qi = _cmul(qr, qi, -x * rk, -y * rk)
        sr, si = dr.fma(-qr, rk, sr), dr.fma(-qi, rk, si)
        small = _cabs(qr, qi) * rk <= P.eps * 0.5 * _cabs(sr, si)
        act = act & ~(small & (k > h)) & (k < 4.0 * P.maxit)
        return k, qr, qi, sr, si, act

    st = dr.while_loop((R(0.0), R(1.0), R(0.0), R(0.0), R(0.0), act), cond, body)
    return st[3], st[4]


def _asym_loop(x, y, act, ctx):
    """[E] S ~ sum_k (-1)^k k! / z^(k+1), stopped at the smallest term (or when negligible)."""
    R, P = ctx.R, ctx.P
    wr, wi = _crcp(x, y)
    h = _cabs(x, y)

    def cond(k, tr, ti, sr, si, act):
        return act

    def body(k, tr, ti, sr, si, act):
        k = k + 1.0
        tr, ti = _cmul(tr, ti, -k * wr, -k * wi)
        sr, si = sr + tr, si + ti
        act = act & (_cabs(tr, ti) > P.eps * 0.25 * _cabs(sr, si)) & (k + 1.0 < h)
        return k, tr, ti, sr, si, act

    st = dr.while_loop((R(0.0), R(wr), R(wi), R(wr), R(wi), act), cond, body)
    return st[3], st[4]


def _huge(x, y, mx, scaled, ctx):
    """S = 1/z (scaled to avoid overflow) for |z| > P.huge, E_1 = e^{-z} / z; 0 at infinity."""
    g = dr.rcp(mx)
    xs, ys = x * g, y * g
    n = dr.rcp(dr.fma(xs, xs, ys * ys)) * g
    w_r, w_i = xs * n, -ys * n
    if not scaled:
        w_r, w_i = _exp_mul(-1.0, x, y, w_r, w_i, ctx)
    inf = dr.isinf(mx)
    return dr.select(inf, 0.0, w_r), dr.select(inf, 0.0, w_i)


def _left_half_plane(x, y, lnr, th, left, scaled, ctx):
    """[C]-[E] for the lanes ``left`` (Re z < 0, y >= 0); each loop runs only for its lanes."""
    P = ctx.P
    h = _cabs(x, y)
    u = y * y / (h - x)                                 # |z| + Re z without cancellation
    cf = left & (u >= P.c_left)
    ls = left & (u < P.c_left) & (h < P.r_asym)
    la = left & (u < P.c_left) & (h >= P.r_asym)
    c_r, c_i = _lentz(x, y, cf, ctx)
    q_r, q_i = _series_loop(x, y, ls, ctx)
    l_r, l_i = (q_r - lnr) - _EULER, q_i - th          # E_1 from [D]
    a_r, a_i = _asym_loop(x, y, la, ctx)
    ex = dr.exp(x)
    ss, cc = _sincos(y, ctx)
    a_r = dr.fma(_PI * ex, ss, a_r)                     # Stokes term -i pi e^z
    a_i = dr.fma(-_PI * ex, cc, a_i)
    sl_r, sl_i = dr.select(cf, c_r, a_r), dr.select(cf, c_i, a_i)
    if scaled:
        t_r, t_i = _exp_mul(1.0, x, y, l_r, l_i, ctx)
        return dr.select(ls, t_r, sl_r), dr.select(ls, t_i, sl_i)
    t_r, t_i = _exp_mul(-1.0, x, y, sl_r, sl_i, ctx)
    return dr.select(ls, l_r, t_r), dr.select(ls, l_i, t_i)


def _rhp_series(x, y, lnr, th, scaled, ctx):
    """[A] for Re z >= 0: E_1 or e^z E_1."""
    e_r, e_i = _series_e1(x, y, lnr, th, ctx.P)
    if not scaled:
        return e_r, e_i
    if ctx.double:
        return _exp_mul(1.0, x, y, e_r, e_i, ctx, small_y=True)
    # float32: here 0 <= x < 1/2, |y| < 1, so e^z = e^x (cos y + i sin y) by Taylor polynomials
    # (truncation < 3e-10), cheaper and more accurate than dr.exp + dr.sincos
    y2 = y * y
    pr, pi = _cmul(_horner(y2, _COS_T), y * _horner(y2, _SIN_T), e_r, e_i)
    ex = _horner(x, _EXP_T)
    return ex * pr, ex * pi


def _rhp_rational(x, y, scaled, ctx):
    """[B] for Re z >= 0: e^z E_1 or E_1 = e^{-z} (e^z E_1)."""
    s_r, s_i = _pf_scaled(x, y, ctx.P)
    if scaled:
        return s_r, s_i
    return _exp_mul(-1.0, x, y, s_r, s_i, ctx)


#: Evaluate the right-half-plane regions [A] and [B] (complex and real) under ``dr.if_stmt`` instead
#: of computing both in every lane and selecting (real s(x), ``scripts/stage_bench.py``: 3.2x faster
#: for x in [B], 1.2x in [A]).  A SIMD packet whose lanes all lie in one region then evaluates
#: only that region: ~1.3-1.5x faster for coherent inputs (e.g. image-ordered rays), ~15% slower
#: for incoherent ones (random order, where every packet needs both).  Read at trace time.
BRANCH_ON_REGION = True


def _complex_core(x, y, scaled, ctx):
    """E_1(z) (scaled: e^z E_1(z)) for real arrays x, y (detached), any quadrant."""
    P = ctx.P
    flip = y < 0
    y = dr.abs(y)
    lnr, th, mx = _log_arg(x, y, ctx)

    # right half-plane: [A] iff |z| + x < C, i.e. y^2 + 2 C x < C^2, else [B]
    ser = dr.fma(2.0 * P.c, x, y * y) < P.c * P.c
    if BRANCH_ON_REGION:
        out_r, out_i = dr.if_stmt((x, y, lnr, th), ser,
                                  lambda x, y, lnr, th: _rhp_series(x, y, lnr, th, scaled, ctx),
                                  lambda x, y, lnr, th: _rhp_rational(x, y, scaled, ctx))
    else:
        a_r, a_i = _rhp_series(x, y, lnr, th, scaled, ctx)
        b_r, b_i = _rhp_rational(x, y, scaled, ctx)
        out_r, out_i = dr.select(ser, a_r, b_r), dr.select(ser, a_i, b_i)

    # left half-plane [C]-[E]: inside a conditional, skipped by packets without such lanes (and
    # not traced at all where the caller guarantees Re z >= 0: its loops are most of the trace)
    if not ctx.right_half:
        left = x < 0
        out_r, out_i = dr.if_stmt(
            (x, y, lnr, th, left, out_r, out_i), left,
            lambda *a: _left_half_plane(*a[:5], scaled, ctx),
            lambda *a: (a[5], a[6]))

    # |z| huge (products in [B] would overflow): S = 1/z
    out_r, out_i = dr.if_stmt(
        (x, y, mx, out_r, out_i), mx > P.huge,
        lambda *a: _huge(*a[:3], scaled, ctx),
        lambda *a: (a[3], a[4]))
    zero = mx == 0
    out_r, out_i = dr.select(zero, dr.inf, out_r), dr.select(zero, 0.0, out_i)
    return out_r, dr.select(flip, -out_i, out_i)


def _complex_scaled_deriv(x, y, s_r, s_i, ctx):
    """d/dz e^z E_1(z) = S - 1/z, or the derivative of [B] where that is used."""
    P = ctx.P
    flip = y < 0
    ya = dr.abs(y)
    h = _cabs(x, ya)
    wr, wi = _crcp(x, ya)
    sr, si = s_r, dr.select(flip, -s_i, s_i)
    d_r, d_i = sr - wr, si - wi
    p_r, p_i = _pf_scaled_deriv(x, ya, P)
    use_pf = (x >= 0) & (h + x >= P.c)
    d_r, d_i = dr.select(use_pf, p_r, d_r), dr.select(use_pf, p_i, d_i)
    return d_r, dr.select(flip, -d_i, d_i)


# --------------------------------------------------------------------------------------------------
# real kernels (inputs detached)


def _ei_pos(t, act, scaled, ctx):
    """Ei(t) for t > 0 (scaled: e^{-t} Ei(t)); lanes outside ``act`` are unspecified."""
    R, P = ctx.R, ctx.P
    # [F] around the zero x0
    tau = (t - P.x0_hi) - P.x0_lo
    v = tau * (1.0 / _X0)
    one_v = 1.0 + v
    l1p = dr.select(one_v == 1.0, v, dr.log(one_v) * v / (one_v - 1.0))     # log1p(v), Kahan
    l1p = dr.select(v < -0.5, dr.log(t) - _LN_X0, l1p)                           # ln(t / x0)
    root = dr.fma(tau, _horner(tau, P.root), l1p)
    # [G] gamma + ln t + sum t^k / (k k!)
    mid = act & (t > P.x_root) & (t < P.r_asym)

    def cond(k, q, s, act):
        return act

    def body(k, q, s, act):
        k = k + 1.0
        rk = dr.rcp(k)
        q = q * t * rk
        s = dr.fma(q, rk, s)
        act = act & ~((q * rk <= P.eps * 0.5 * s) & (k > t)) & (k < 4.0 * P.maxit)
        return k, q, s, act

    st = dr.while_loop((R(0.0), R(1.0), R(0.0), mid), cond, body)
    series = (st[2] + dr.log(t)) + _EULER
    # [H] asymptotic: (1/t) sum k! / t^k
    far = act & (t >= P.r_asym)
    w = dr.rcp(t)

    def cond2(k, q, s, act):
        return act

    def body2(k, q, s, act):
        k = k + 1.0
        q = q * k * w
        s = s + q
        act = act & (q > P.eps * 0.25 * s) & (k + 1.0 < t)
        return k, q, s, act

    st2 = dr.while_loop((R(0.0), R(w), R(w), far), cond2, body2)
    asym = st2[2]                                   # e^{-t} Ei(t)
    near = t <= P.x_root
    val = dr.select(near, root, series)
    if scaled:
        return dr.select(t >= P.r_asym, asym, dr.exp(-t) * val)
    half = dr.exp(0.5 * t)
    big = dr.select(dr.isinf(t), dr.inf, half * (half * asym))
    return dr.select(t >= P.r_asym, big, val)


def _real_e1_core(x, scaled, ctx):
    """E_1(x) (scaled: e^x E_1(x)), real x; principal-value real part for x < 0."""
    P = ctx.P
    ax = dr.abs(x)

    def series(ax):                                       # [A]
        lnx = _log_pos(ax, ctx)
        if scaled and not ctx.double:   # Q(x) - ln(x) e^x: no exponential (module docstring)
            qr, _, er, _ = _ray_coefficients(1.0, 0.5 * P.c, 6)
            return _horner(ax, qr) - lnx * _horner(ax, er)
        e_ser = (ax * _horner(ax, P.ein) - lnx) - _EULER
        return dr.exp(ax) * e_ser if scaled else e_ser

    def rational(ax):                                     # [B] in pairs, as in _pf_scaled
        s = None
        for p, q, alpha, beta in P.pf_pairs:
            t = dr.fma(alpha, ax, beta) / ((ax + p) * (ax + q))
            s = t if s is None else s + t
        for p, a in P.pf_single:
            s = s + a / (ax + p)
        return s if scaled else dr.exp(-ax) * s

    ser = ax + ax < P.c
    if BRANCH_ON_REGION:    # (SIMD packets in one region evaluate it alone: 3.2x faster in [B])
        pos = dr.if_stmt((ax,), ser, series, rational, label="e1 real region")
    else:
        pos = dr.select(ser, series(ax), rational(ax))
    if ctx.right_half:
        out = pos
    else:
        neg = x < 0
        out = dr.if_stmt((ax, pos, neg), neg,
                         lambda ax, pos, neg: -_ei_pos(ax, neg, scaled, ctx),
                         lambda ax, pos, neg: pos)
    out = dr.select(ax > P.huge, dr.rcp(x) if scaled else dr.select(x > 0, 0.0, -dr.inf), out)
    return dr.select(x == 0, dr.inf, out)


def _real_ei_core(x, ctx):
    """Ei(x), real x (principal value for x > 0)."""
    pos = x > 0
    v = dr.if_stmt((x, pos), pos, lambda x, pos: _ei_pos(x, pos, False, ctx), lambda x, pos: x)
    w = -_real_e1_core(-x, False, ctx)
    return dr.select(pos, v, dr.select(x == 0, -dr.inf, w))


def _real_scaled_deriv(x, s, ctx):
    P = ctx.P
    d = s - dr.rcp(x)
    p = None
    for pp, a in zip(P.pf_p, P.pf_a):
        q = dr.rcp(x + pp)
        q = -a * q * q
        p = q if p is None else p + q
    return dr.select((x > 0) & (x + x >= P.c), p, d)


# --------------------------------------------------------------------------------------------------
# evaluation + custom derivative


def _evaluate(z, fn, kind, ctx):
    if kind == "real":
        x = ctx.R(z)
        if fn == "ei":
            return _real_ei_core(x, ctx)
        return _real_e1_core(x, fn == "e1_scaled", ctx)
    x, y = ctx.R(z.real), ctx.R(z.imag)
    if fn == "ei":
        # Ei(z) = -conj(E_1(-x + i|y|)) + i pi  (y != 0), real part only on the real axis
        ya = dr.abs(y)
        er, ei_ = _complex_core(-x, ya, False, ctx)
        im = dr.select(ya > 0, ei_ + _PI, 0.0)
        return ctx.C(-er, dr.select(y < 0, -im, im))
    r, i = _complex_core(x, y, fn == "e1_scaled", ctx)
    return ctx.C(r, i)


def _derivative(z, out, fn, kind, ctx):
    """f'(z) as an array of the input type (detached)."""
    if kind == "real":
        x = ctx.R(z)
        if fn == "e1":
            return -dr.exp(-x) * dr.rcp(x)
        if fn == "ei":
            return dr.exp(x) * dr.rcp(x)
        return _real_scaled_deriv(x, ctx.R(out), ctx)
    x, y = ctx.R(z.real), ctx.R(z.imag)
    if fn == "e1_scaled":
        d_r, d_i = _complex_scaled_deriv(x, y, ctx.R(out.real), ctx.R(out.imag), ctx)
        return ctx.C(d_r, d_i)
    wr, wi = _crcp(x, y)
    if fn == "e1":                                   # -e^{-z} / z
        d_r, d_i = _exp_mul_signed(-1.0, x, y, -wr, -wi, ctx)
    else:                                            # e^{z} / z
        d_r, d_i = _exp_mul_signed(1.0, x, y, wr, wi, ctx)
    return ctx.C(d_r, d_i)


def _exp_mul_signed(sgn, x, y, ar, ai, ctx):
    """exp(sgn * z) * a for any sign of Im z."""
    half = dr.exp(0.5 * sgn * x)
    s, c = _sincos(dr.abs(y), ctx)
    s = dr.select(y < 0, -s, s) * sgn
    pr, pi = _cmul(c, s, ar, ai)
    return half * (half * pr), half * (half * pi)


def _linearized(z, fn, kind, ctx, value=None, derivative=None):
    """f(z) with its derivative attached: f(z0) + f'(z0) (z - z0), z0 = detach(z), zero in value and
    exact in the first derivative, so AD never sees the regions' iterations, only this one product
    (forward and reverse mode alike, in Dr.Jit's complex convention, as its own z*z). Not a
    ``drjit.CustomOp``: one traversed forward (a grey sigma_t's tangent, ``dual._linearized``) and then
    again crashed Dr.Jit 1.5, and every traversal called back into Python. A non-finite f'(z0) (only
    at the poles, z -> 0) is taken as 0: the value stays f(z0), never NaN. ``value``,
    ``derivative``: f(z0) and f'(z0) where the caller has them (``e1_scaled_diagonal``'s own
    regions), else evaluated here."""
    z0 = dr.detach(z)
    out = _evaluate(z0, fn, kind, ctx) if value is None else value
    d = _derivative(z0, out, fn, kind, ctx) if derivative is None else derivative
    if kind == "complex":
        ok = dr.isfinite(d.real) & dr.isfinite(d.imag)
        d = ctx.C(dr.select(ok, d.real, 0.0), dr.select(ok, d.imag, 0.0))
    else:
        d = dr.select(dr.isfinite(d), d, 0.0)
    return out + d * (z - z0)


def _apply(z, fn, right_half=False):
    kind, ctx = _classify(z, fn, right_half)
    if kind == "nested":
        return type(z)(*[_apply(z[i], fn, right_half) for i in range(len(z))])
    tp = type(z)
    if dr.is_diff_v(z) and dr.grad_enabled(z):
        out = _linearized(z, fn, kind, ctx)
    else:
        out = _evaluate(dr.detach(z) if dr.is_diff_v(z) else z, fn, kind, ctx)
    if type(out) is not tp:
        out = tp(out)
    return out


def e1(z):
    r"""Exponential integral :math:`E_1(z)` (principal branch; see the module docstring)."""
    return _apply(z, "e1")


def e1_scaled(z, right_half: bool = False):
    r""":math:`e^{z}E_1(z)` without under/overflow (:math:`\approx 1/z` for large :math:`|z|`).

    ``right_half=True``: the caller guarantees :math:`\Re z \ge 0` (real ``z >= 0``); the
    left-half-plane regions [C]-[E] are then not traced (a smaller kernel and less tracing). Lanes that
    break the promise get region [A]/[B]'s value there, which is wrong: only for arguments that hold by
    construction (the dual formulation's :math:`H(v+i)`, :math:`Hv` with :math:`v > 0`)."""
    return _apply(z, "e1_scaled", right_half)


def ei(z):
    r"""Exponential integral :math:`\mathrm{Ei}(z)`; principal value on the positive real axis."""
    return _apply(z, "ei")


#: region [A1]: H below this (u = (1 + sqrt 2) H < 1, region [A]'s float32 bound)
DIAGONAL_H = math.sqrt(2.0) - 1.0


@functools.lru_cache(maxsize=None)
def _ray_coefficients(omega: complex, x_max: float, degree: int) -> tuple:
    """Regions [A1] and the real [A] in float32: S(omega x) = Q(x) - ln(x) E(x) on [0, x_max], with
    E = e^{omega x} and Q = e^{omega x} (-gamma - ln omega + Ein(omega x)) entire: the monomial
    coefficients (low to high) of Re Q, Im Q, Re E, Im E, each the Chebyshev interpolant of the
    Taylor series (40 terms in complex float64; Ein's are (-1)^(m-1) omega^m / (m m!))."""
    n = 40
    E = np.array([omega ** k / math.factorial(k) for k in range(n)])
    b = np.array([-_EULER - np.log(complex(omega))] +
                 [(-1) ** (m - 1) * omega ** m / (m * math.factorial(m)) for m in range(1, n)])
    Q = np.convolve(E, b)[:n]
    P = np.polynomial
    out = []
    for series in (Q.real, Q.imag, E.real, E.imag):
        c = P.Chebyshev.interpolate(lambda x, s=series: P.polynomial.polyval(x, s), degree,
                                    domain=[0.0, x_max]).convert(kind=P.Polynomial).coef
        out.append(tuple(float(v) for v in c))
    return tuple(out)


def _diagonal_series(H):
    """[A1]: S(H(1+i)) = Q(H) - ln(H) E(H), H in (0, DIAGONAL_H)."""
    qr, qi, er, ei_ = _ray_coefficients(1 + 1j, DIAGONAL_H, 5)
    lnH = dr.log(H)
    return (_horner(H, qr) - lnH * _horner(H, er), _horner(H, qi) - lnH * _horner(H, ei_))


def _diagonal(H, ctx, derivative: bool):
    """S(H(1+i)) (float32, H >= 0 detached) and, with ``derivative``, S'(z) as ``e1_scaled``'s:
    [A1] with S - 1/z (1/z = (1-i)/(2H)), or beyond it [B] with [B]'s own derivative (S - 1/z
    cancels at large |z|), under one symbolic ``if``; |z| huge: S = 1/z; H = 0: S = inf + 0j."""
    def series(H):
        r, i = _diagonal_series(H)
        q = 0.5 / H
        return (r, i, r - q, i + q) if derivative else (r, i)

    def rational(H):          # beyond [A1], u = (1 + sqrt 2) H >= 1: [B] (no region test of its own)
        r, i = _rhp_rational(H, H, True, ctx)
        return (r, i) + _pf_scaled_deriv(H, H, ctx.P) if derivative else (r, i)

    out = dr.if_stmt((H,), H < DIAGONAL_H, series, rational, label="e1_scaled diagonal")
    huge, inv = H > ctx.P.huge, 0.5 / H
    zero = H == 0.0
    S = ctx.C(dr.select(zero, dr.inf, dr.select(huge, inv, out[0])),
              dr.select(zero, 0.0, dr.select(huge, -inv, out[1])))
    return (S, ctx.C(out[2], out[3])) if derivative else S


def e1_scaled_diagonal(H):
    r""":math:`S(H(1+i)) = e^{z}E_1(z)` at :math:`z = H + iH`, for a real Dr.Jit array ``H >= 0``
    (the dual formulation's closest point, where :math:`v = 1`): a complex array of ``H``'s
    precision, the value of ``e1_scaled(H + iH)``. In float32: region [A1] (module docstring) or
    [B], under one symbolic ``if`` (SIMD packets with lanes on both sides evaluate both), and where
    ``H`` tracks derivatives that value with ``e1_scaled``'s derivative attached
    (:math:`dS/dH = (1+i)S'(z)`, from the same branch: :func:`_diagonal`); float64: ``e1_scaled``.
    ``H = 0``: ``inf + 0j``, as ``e1_scaled(0)``."""
    kind, ctx = _classify(H, "e1_scaled_diagonal")
    if kind != "real":
        raise TypeError(_TYPE_MSG.format(fn="e1_scaled_diagonal", tp=f"{type(H).__module__}."
                                         f"{type(H).__name__} (a real array is expected)"))
    C = ctx.C
    if ctx.double:
        return e1_scaled(C(H, H), right_half=True)
    if dr.is_diff_v(H) and dr.grad_enabled(H):
        # attached by _linearized (z = H + iH carries dz = (1+i) dH)
        S0, d = _diagonal(dr.detach(H), ctx, True)
        return _linearized(C(H, H), "e1_scaled", "complex", ctx, value=S0, derivative=d)
    return _diagonal(H, ctx, False)
