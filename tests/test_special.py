"""Accuracy, AD and API tests of mitsuba_airlight.core.special (E1, e^z E1, Ei) against mpmath.

The reference values are computed once per module with mpmath at 30 digits on inputs that are
exactly representable in float32, so the same references serve the float32 and float64 checks.
Run with ``-s`` to see the per-region accuracy tables.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

import mpmath as mp  # noqa: E402
import drjit as dr  # noqa: E402
import mitsuba as mi  # noqa: E402

import drjit.llvm as dl                                   # noqa: E402
import drjit.llvm.ad as da                                # noqa: E402
from drjit.llvm.ad import Complex2f, Complex2f64, Float, Float64  # noqa: E402

from mitsuba_airlight.core import special as sp  # noqa: E402

mp.mp.dps = 30
TOL = {  # (max, median) relative error of the complex value
    "f32": (5e-6, 2e-7),
    "f64": (1e-12, 1e-14),
}
LEFT_TOL = {"f32": 1e-5, "f64": 1e-12}                   # left half-plane, |z| <= 50
RNG = np.random.default_rng(12345)


# --------------------------------------------------------------------------------------------------
# grids (float32-representable) and cached mpmath references


def _f32(a):
    return np.asarray(a, dtype=np.float32).astype(np.float64)


def _quadrant_grid():
    """Closed first quadrant, |z| in [1e-8, 1e5]: log-spaced radii x angles (both axes, diagonal,
    near-axis rays), a denser band around the region boundaries, and random points."""
    r = np.logspace(-8, 5, 66)
    t = np.concatenate([np.linspace(0, np.pi / 2, 9), [1e-6, 1e-3, np.pi / 2 - 1e-3, np.pi / 2 - 1e-6]])
    z = (r[:, None] * np.exp(1j * t[None, :])).ravel()
    rb = np.geomspace(0.2, 20, 40)                       # around u = C (C = 1, 4) and the axes
    tb = np.linspace(0, np.pi / 2, 7)
    zb = (rb[:, None] * np.exp(1j * tb[None, :])).ravel()
    n = 400
    zr = np.exp(RNG.uniform(math.log(1e-8), math.log(1e5), n)) * np.exp(1j * RNG.uniform(0, np.pi / 2, n))
    z = np.concatenate([z, zb, zr])
    x, y = _f32(np.abs(z.real)), _f32(np.abs(z.imag))
    x[z.real == 0] = 0.0
    y[np.abs(z.imag) < 1e-300] = 0.0
    return x + 1j * y


def _region(z, prec):
    """Name of the region a point falls in (for the tables): [A] iff |z| + Re z < C."""
    u = np.abs(z) + z.real
    return np.where(u < (4.0 if prec == "f64" else 1.0), "A series", "B rational")


_CACHE: dict = {}


def refs_quadrant():
    if "quad" not in _CACHE:
        z = _quadrant_grid()
        e1 = [mp.e1(mp.mpc(v.real, v.imag)) for v in z]
        sc = [mp.exp(mp.mpc(v.real, v.imag)) * e for v, e in zip(z, e1)]
        _CACHE["quad"] = (z, e1, sc)
    return _CACHE["quad"]


def refs_ei_quadrant():
    if "eiq" not in _CACHE:
        z, _, _ = refs_quadrant()
        sel = z[::4]
        sel = sel[np.abs(sel) <= 80]                     # Ei(z) ~ e^z / z overflows float32 beyond
        _CACHE["eiq"] = (sel, [mp.ei(mp.mpc(v.real, v.imag)) for v in sel])
    return _CACHE["eiq"]


def refs_left():
    if "left" not in _CACHE:
        n = 300
        r = np.exp(RNG.uniform(math.log(1e-6), math.log(50), n))
        t = RNG.uniform(np.pi / 2, np.pi, n)
        z = r * np.exp(1j * t)
        cut = -np.geomspace(1e-6, 50, 40)
        z = np.concatenate([z, cut + 0j, cut + 1e-3j, cut + 0.5j, -1e-4 + 1j * np.geomspace(1e-6, 50, 20)])
        z = _f32(z.real) + 1j * _f32(z.imag)
        e1 = [mp.e1(mp.mpc(v.real, v.imag)) for v in z]
        _CACHE["left"] = (z, e1, [mp.exp(mp.mpc(v.real, v.imag)) * e for v, e in zip(z, e1)])
    return _CACHE["left"]


def refs_real():
    if "real" not in _CACHE:
        x = np.concatenate([np.logspace(-8, 5, 150), np.exp(RNG.uniform(math.log(1e-8), math.log(1e5), 60)),
                            np.linspace(0.3, 0.45, 15)])          # around the zero of Ei
        x = _f32(x)
        e1p = [mp.e1(mp.mpf(v)) for v in x]                       # E1(x), x > 0
        eip = [mp.ei(mp.mpf(v)) for v in x]                       # Ei(x), x > 0
        _CACHE["real"] = (x, e1p, eip)
    return _CACHE["real"]


# --------------------------------------------------------------------------------------------------
# helpers


def _complex_in(z, prec):
    T, R, dt = (Complex2f64, Float64, np.float64) if prec == "f64" else (Complex2f, Float, np.float32)
    return T(R(z.real.astype(dt)), R(z.imag.astype(dt)))


def _np_complex(w):
    out = np.empty(len(w.real), dtype=np.complex128)
    out.real, out.imag = w.real.numpy(), w.imag.numpy()
    return out


def _rel_err(got, ref, lo, hi=math.inf):
    """|got - ref| / |ref| per point; NaN where |ref| is outside [lo, hi] or a non-zero component
    of ref is subnormal (not representable: Dr.Jit's kernels flush subnormals to zero)."""
    out = np.full(len(got), np.nan)
    for k, (g, r) in enumerate(zip(got, ref)):
        a = abs(r)
        parts = [abs(mp.re(r)), abs(mp.im(r))]
        if lo < a < hi and all(p == 0 or p > lo for p in parts):
            out[k] = float(abs(mp.mpc(complex(g)) - r) / a)
    return out


def _limits(prec):
    return (2.3e-308, 1e308) if prec == "f64" else (1.2e-38, 3e38)


def _table(title, names, err):
    lines = [f"\n{title}", "| region | points | max rel | median rel |", "|---|---|---|---|"]
    for name in sorted(set(names)) + ["all"]:
        m = (names == name) if name != "all" else np.ones(len(err), bool)
        e = err[m & np.isfinite(err)]
        if len(e):
            lines.append(f"| {name} | {len(e)} | {e.max():.2e} | {np.median(e):.2e} |")
    print("\n".join(lines))


# --------------------------------------------------------------------------------------------------
# accuracy


@pytest.mark.parametrize("prec", ["f32", "f64"])
@pytest.mark.parametrize("fn", ["e1", "e1_scaled"])
def test_complex_first_quadrant(fn, prec):
    z, e1r, scr = refs_quadrant()
    got = _np_complex(getattr(sp, fn)(_complex_in(z, prec)))
    assert np.all(np.isfinite(got)), f"{fn} {prec}: non-finite values at {z[~np.isfinite(got)][:5]}"
    ref = scr if fn == "e1_scaled" else e1r
    err = _rel_err(got, ref, *_limits(prec))
    _table(f"{fn} complex {prec}, first quadrant", _region(z, prec), err)
    mx, med = TOL[prec]
    assert np.nanmax(err) <= mx, f"max rel err {np.nanmax(err):.2e} at z={z[np.nanargmax(err)]}"
    assert np.nanmedian(err) <= med
    if fn == "e1_scaled":
        assert np.all(np.isfinite(err)), "e^z E1(z) must be representable on the whole domain"


@pytest.mark.parametrize("prec", ["f32", "f64"])
def test_right_half_plane_promise_gives_the_same_values(prec):
    """``e1_scaled(z, right_half=True)`` (the left-half-plane regions not traced) returns bit for bit
    what the full evaluation does on the closed right half-plane: both quadrants, the imaginary axis,
    the real axis (complex and real inputs), and it is checked against mpmath there too."""
    z, _, scr = refs_quadrant()
    zz = np.concatenate([z, np.conj(z)])
    full = _np_complex(sp.e1_scaled(_complex_in(zz, prec)))
    right = _np_complex(sp.e1_scaled(_complex_in(zz, prec), right_half=True))
    np.testing.assert_array_equal(right, full)
    err = _rel_err(right[:len(z)], scr, *_limits(prec))
    assert np.nanmax(err) <= TOL[prec][0]
    x, e1p, _ = refs_real()
    R, dt = (Float64, np.float64) if prec == "f64" else (Float, np.float32)
    xs = np.concatenate([[0.0], x])
    a = sp.e1_scaled(R(xs.astype(dt))).numpy()
    b = sp.e1_scaled(R(xs.astype(dt)), right_half=True).numpy()
    np.testing.assert_array_equal(a, b)
    ref = np.array([float(mp.exp(mp.mpf(v)) * e) for v, e in zip(x, e1p)])
    assert np.max(np.abs(b[1:] - ref) / ref) <= TOL[prec][0]


@pytest.mark.parametrize("prec", ["f32", "f64"])
def test_complex_conjugate_symmetry(prec):
    z, e1r, _ = refs_quadrant()
    zs = z[::3]
    a = _np_complex(sp.e1(_complex_in(zs, prec)))
    b = _np_complex(sp.e1(_complex_in(np.conj(zs), prec)))
    on_axis = zs.imag == 0
    np.testing.assert_array_equal(a[~on_axis], np.conj(b[~on_axis]))
    np.testing.assert_array_equal(a[on_axis].real, b[on_axis].real)


@pytest.mark.parametrize("prec", ["f32", "f64"])
@pytest.mark.parametrize("fn", ["e1", "e1_scaled"])
def test_left_half_plane(fn, prec):
    z, e1r, scr = refs_left()
    got = _np_complex(getattr(sp, fn)(_complex_in(z, prec)))
    assert np.all(np.isfinite(got))
    err = _rel_err(got, scr if fn == "e1_scaled" else e1r, *_limits(prec))
    names = np.where(np.abs(z) + z.real >= (2.0 if prec == "f32" else 4.0), "C cont. fraction",
                     np.where(np.abs(z) < (20 if prec == "f32" else 40), "D series", "E asymptotic"))
    _table(f"{fn} complex {prec}, left half-plane |z| <= 50", names, err)
    assert np.nanmax(err) <= LEFT_TOL[prec], f"max {np.nanmax(err):.2e} at {z[np.nanargmax(err)]}"


def test_negative_real_axis_convention():
    x = np.array([0.5, 2.0, 30.0])
    for T, R in ((Complex2f64, Float64), (Complex2f, Float)):
        for im in (0.0, -0.0):
            w = _np_complex(sp.e1(T(R(-x), R([im] * 3))))
            ref = np.array([complex(mp.e1(-v)) for v in x])               # -Ei(x) - i pi
            np.testing.assert_allclose(w, ref, rtol=2e-6)
    # real input: principal-value real part
    np.testing.assert_allclose(sp.e1(Float64(-x)).numpy(), [float(mp.re(mp.e1(-v))) for v in x], rtol=1e-14)


@pytest.mark.parametrize("prec", ["f32", "f64"])
def test_ei_complex(prec):
    z, ref = refs_ei_quadrant()
    got = _np_complex(sp.ei(_complex_in(z, prec)))
    err = _rel_err(got, ref, *_limits(prec))
    # near the zero x0 = 0.3725 of Ei on the real axis only absolute accuracy is meaningful
    near_zero = np.abs(z - 0.37250741078136663) < 0.05
    err[near_zero] = np.nan
    names = np.where(z.imag == 0, "real axis", "off axis")
    _table(f"ei complex {prec}, first quadrant |z| <= 80", names, err)
    assert np.nanmax(err) <= (LEFT_TOL[prec] if prec == "f32" else 1e-12)
    # conjugate symmetry and the real-axis value
    zz = np.array([2.0 + 1.0j, 0.5 - 3.0j, -4.0 + 0.25j, 3.0 + 0j, -3.0 + 0j])
    got = _np_complex(sp.ei(_complex_in(zz, prec)))
    ref = np.array([complex(mp.ei(mp.mpc(v.real, v.imag))) for v in zz])
    np.testing.assert_allclose(got, ref, rtol=2e-6 if prec == "f32" else 1e-13)


@pytest.mark.parametrize("prec", ["f32", "f64"])
def test_real(prec):
    x, e1p, eip = refs_real()
    R, dt = (Float64, np.float64) if prec == "f64" else (Float, np.float32)
    lo, hi = _limits(prec)
    X = R(x.astype(dt))
    cases = {
        "e1(x), x>0": (sp.e1(X), e1p),
        "e1_scaled(x), x>0": (sp.e1_scaled(X), [mp.exp(v) * e for v, e in zip(x, e1p)]),
        "ei(x), x>0": (sp.ei(X), eip),
        "ei(-x) = -E1(x)": (sp.ei(-X), [-e for e in e1p]),
        "e1(-x) = -Ei(x)": (sp.e1(-X), [-e for e in eip]),
        "e1_scaled(-x)": (sp.e1_scaled(-X), [-mp.exp(-v) * e for v, e in zip(x, eip)]),
    }
    lines = [f"\nreal {prec}", "| function | points | max rel | median rel |", "|---|---|---|---|"]
    for name, (got, ref) in cases.items():
        g = got.numpy().astype(np.float64)
        err = _rel_err(g, ref, lo, hi)
        lines.append(f"| {name} | {np.isfinite(err).sum()} | {np.nanmax(err):.2e} "
                     f"| {np.nanmedian(err):.2e} |")
        rep = np.array([lo < abs(r) < hi for r in ref])
        assert np.all(np.isfinite(g[rep])), name
        mx, med = TOL[prec]
        assert np.nanmax(err) <= mx, f"{name}: max {np.nanmax(err):.2e} at x={x[np.nanargmax(err)]}"
        assert np.nanmedian(err) <= med, name
    print("\n".join(lines))


def test_special_values():
    for R in (Float, Float64):
        v = R([0.0, -0.0, math.inf, -math.inf])
        assert sp.e1(v).numpy().tolist() == [math.inf, math.inf, 0.0, -math.inf]
        assert sp.ei(v).numpy().tolist() == [-math.inf, -math.inf, math.inf, 0.0]
        assert sp.e1_scaled(R([0.0])).numpy()[0] == math.inf
        assert math.isnan(sp.e1(R([math.nan])).numpy()[0])
        # Ei overflows only where the true value does (float32: x ~ 93.4)
        big = 90.0 if R is Float else 700.0
        assert np.isfinite(sp.ei(R([big])).numpy()[0])
    for T, R in ((Complex2f, Float), (Complex2f64, Float64)):
        w = sp.e1(T(R([0.0]), R([0.0])))
        assert w.real.numpy()[0] == math.inf and w.imag.numpy()[0] == 0.0
        w = _np_complex(sp.e1_scaled(T(R([1e30, 0.0, -1e30]), R([1e30, 1e30, 1.0]))))
        np.testing.assert_allclose(w, 1 / np.array([1e30 + 1e30j, 1e30j, -1e30 + 1j]), rtol=1e-6)


@pytest.mark.parametrize("prec", ["f32", "f64"])
def test_no_nan_inf_on_domain(prec):
    n = 1 << 16
    r = np.exp(RNG.uniform(math.log(1e-8), math.log(1e5), n))
    t = RNG.uniform(0, np.pi / 2, n)
    t[: n // 8] = 0.0
    t[n // 8: n // 4] = np.pi / 2
    z = r * np.exp(1j * t)
    z = z.real * (t != np.pi / 2) + 1j * z.imag * (t != 0)
    zin = _complex_in(z, prec)
    for fn in ("e1", "e1_scaled", "ei"):
        w = _np_complex(getattr(sp, fn)(zin))
        if fn == "ei":                                    # e^z / z overflows for large Re z
            w = w[np.abs(z) < (80 if prec == "f32" else 700)]
        assert np.all(np.isfinite(w)), fn
    R, dt = (Float64, np.float64) if prec == "f64" else (Float, np.float32)
    for fn in ("e1", "e1_scaled"):
        assert np.all(np.isfinite(getattr(sp, fn)(R(r.astype(dt))).numpy())), fn
    s = _np_complex(sp.e1_scaled(zin))
    assert np.all(np.abs(s) > 0)


# --------------------------------------------------------------------------------------------------
# derivatives (float64, central finite differences)


def test_drjit_complex_gradient_convention():
    """Dr.Jit: forward mode gives f'(z) dz, reverse mode conj(f'(z)) * adjoint (checked on z*z)."""
    z = Complex2f64(1.0, 2.0)
    dr.enable_grad(z)
    dr.set_grad(z, Complex2f64(1.0, 0.0))
    w = z * z
    dr.forward_to(w)
    assert dr.allclose(dr.grad(w), Complex2f64(2.0, 4.0))
    z = Complex2f64(1.0, 2.0)
    dr.enable_grad(z)
    w = z * z
    dr.set_grad(w, Complex2f64(0.0, 1.0))
    dr.backward_to(z)
    assert dr.allclose(dr.grad(z), Complex2f64(4.0, 2.0))          # conj(2+4i) * i


_AD_POINTS = [0.3 + 0.2j, 2.0 + 3.0j, 0.01 + 5.0j, 40.0 + 0.1j, 300.0 + 2000.0j, 1e-5 + 1e-6j,
              3.0 - 4.0j, 0.9 + 0.0j, 0.0 + 7.0j, -2.0 + 1.0j, -0.5 + 0.01j, -30.0 + 0.3j]


def _fd(f, z, h):
    return (f(z + h) - f(z - h)) / (2 * h)


def _close(a, b, tol):
    """|a - b| <= rtol |b| + atol elementwise (atol: the finite-difference round-off)."""
    rtol, atol = tol
    bad = np.abs(a - b) > rtol * np.abs(b) + atol
    assert not np.any(bad), f"mismatch at {np.nonzero(bad)[0]}: {a[bad]} vs {b[bad]}"


@pytest.mark.parametrize("fn", ["e1", "e1_scaled", "ei"])
def test_ad_complex(fn):
    f = getattr(sp, fn)
    zs = np.array(_AD_POINTS)

    def fnp(v):
        return _np_complex(f(Complex2f64(Float64(v.real), Float64(v.imag))))

    h = 1e-5 * np.minimum(np.abs(zs), 1.0)              # e^{+-z} varies on the scale 1
    fd = _fd(fnp, zs, h)
    tol = (1e-6, 1e-13 * np.abs(fnp(zs)) / h)
    _close(fd, _fd(fnp, zs, 1j * h), tol)                 # holomorphic: both directions agree
    analytic = {"e1": -np.exp(-zs) / zs, "e1_scaled": fnp(zs) - 1 / zs, "ei": np.exp(zs) / zs}[fn]
    _close(fd, analytic, tol)

    # forward mode
    z = Complex2f64(Float64(zs.real), Float64(zs.imag))
    dr.enable_grad(z)
    dr.set_grad(z, Complex2f64(1.0, 0.0))
    w = f(z)
    dr.forward_to(w)
    _close(_np_complex(dr.grad(w)), fd, tol)
    # reverse mode, adjoint 1 and i
    for adj in (1.0 + 0j, 1j):
        z = Complex2f64(Float64(zs.real), Float64(zs.imag))
        dr.enable_grad(z)
        w = f(z)
        dr.set_grad(w, Complex2f64(adj.real, adj.imag))
        dr.backward_to(z)
        _close(_np_complex(dr.grad(z)), np.conj(fd) * adj, tol)


@pytest.mark.parametrize("fn", ["e1", "e1_scaled", "ei"])
def test_ad_real(fn):
    f = getattr(sp, fn)
    xs = np.array([1e-4, 0.3, 0.9, 2.5, 17.0, 300.0, -0.2, -3.0, -25.0, -60.0])

    def fnp(v):
        return f(Float64(v)).numpy()

    fd = _fd(fnp, xs, 1e-6 * np.abs(xs))
    x = Float64(xs)
    dr.enable_grad(x)
    y = f(x)
    dr.forward_from(x)
    np.testing.assert_allclose(dr.grad(y).numpy(), fd, rtol=1e-6)
    x = Float64(xs)
    dr.enable_grad(x)
    y = f(x)
    dr.backward_from(y)
    np.testing.assert_allclose(dr.grad(x).numpy(), fd, rtol=1e-6)


def test_ad_scaled_large_argument():
    """d/dz e^z E1 = S - 1/z ~ -1/z^2: no cancellation at large |z| (rational-region derivative)."""
    zs = np.array([1e3 + 1e3j, 5e4 + 10.0j, 3.0 + 8e4j])
    z = Complex2f64(Float64(zs.real), Float64(zs.imag))
    dr.enable_grad(z)
    w = sp.e1_scaled(z)
    dr.set_grad(z, Complex2f64(1.0, 0.0))
    dr.forward_to(w)
    ref = np.array([complex(mp.exp(mp.mpc(v)) * mp.e1(mp.mpc(v)) - 1 / mp.mpc(v)) for v in zs])
    np.testing.assert_allclose(_np_complex(dr.grad(w)), ref, rtol=1e-9)
    # float32 as well
    z = Complex2f(Float(zs.real), Float(zs.imag))
    dr.enable_grad(z)
    w = sp.e1_scaled(z)
    dr.set_grad(z, Complex2f(1.0, 0.0))
    dr.forward_to(w)
    np.testing.assert_allclose(_np_complex(dr.grad(w)), ref, rtol=1e-5)


def test_ad_float32_and_mitsuba_types():
    mi.set_variant("llvm_ad_rgb")
    x = mi.Float([0.5, 3.0])
    dr.enable_grad(x)
    y = sp.e1_scaled(x)
    assert type(y) is mi.Float
    dr.backward_from(y)
    xs = np.array([0.5, 3.0])
    ref = [float(mp.exp(v) * mp.e1(v) - 1 / mp.mpf(v)) for v in xs]
    np.testing.assert_allclose(dr.grad(x).numpy(), ref, rtol=1e-5)


# --------------------------------------------------------------------------------------------------
# API / types


def test_types_preserved():
    mi.set_variant("llvm_ad_rgb")
    cases = [da.Float([1.0]), da.Float64([1.0]), dl.Float([1.0]), dl.Float64([1.0]), mi.Float([1.0]),
             mi.Float64([1.0]), da.Complex2f(1.0, 1.0), da.Complex2f64(1.0, 1.0), dl.Complex2f(1.0, 1.0),
             dl.Complex2f64(1.0, 1.0)]
    for fn in (sp.e1, sp.e1_scaled, sp.ei):
        for v in cases:
            assert type(fn(v)) is type(v)
    ref = float(mp.e1(1))
    assert abs(sp.e1(dl.Float([1.0])).numpy()[0] - ref) < 1e-6 * ref
    c = mi.Color3f(0.5, 1.0, 2.0)
    out = sp.e1_scaled(c)
    assert type(out) is mi.Color3f
    np.testing.assert_allclose([out[i].numpy()[0] for i in range(3)],
                               [float(mp.exp(v) * mp.e1(v)) for v in (0.5, 1.0, 2.0)], rtol=1e-6)


@pytest.mark.parametrize("bad", [1.0, 2, 1 + 1j, np.array([1.0, 2.0]), [1.0, 2.0], None, "x",
                                 "int_array", "scalar_drjit", "half"])
@pytest.mark.parametrize("fn", ["e1", "e1_scaled", "ei"])
def test_type_error(fn, bad):
    if isinstance(bad, str) and bad == "int_array":
        bad = da.Int32([1, 2])
    elif isinstance(bad, str) and bad == "scalar_drjit":
        import drjit.scalar as ds
        bad = ds.Complex2f(1.0, 2.0)
    elif isinstance(bad, str) and bad == "half":
        bad = da.Float16([1.0])
    with pytest.raises(TypeError, match=rf"{fn}\(\).*Float/Float64.*Complex2f"):
        getattr(sp, fn)(bad)


def test_rational_coefficients():
    """The stored rational approximations meet their stated accuracy (float64 check vs mpmath)."""
    for c, P, A, tol in ((1.0, sp._PF32_P, sp._PF32_A, 9.4e-9), (4.0, sp._PF64_P, sp._PF64_A, 1.3e-15)):
        assert abs(sum(A) - 1.0) < 1e-15 and min(A) > 0 and min(P) > 0
        y = np.linspace(0, c, 40)
        z = np.concatenate([(c * c - y * y) / (2 * c) + 1j * y, 1j * np.geomspace(c, 1e7, 40)])
        approx = (1 / (z[:, None] + np.array(P)[None, :])) @ np.array(A)
        ref = np.array([complex(mp.exp(mp.mpc(v)) * mp.e1(mp.mpc(v))) for v in z])
        assert np.max(np.abs(approx / ref - 1)) <= tol


@pytest.mark.parametrize("fn", ["e1", "e1_scaled"])
def test_tiny_arguments_in_wide_float32_kernels(fn):
    """|z| in [2^-72, 2^-36]: |z|^2 is subnormal in float32, and kernels wider than one SIMD packet
    flush subnormals to zero, so ln|z| must not be taken from |z|^2 there (it returned inf for
    |z| in [2^-70, 2^-63] in kernels of more than 16 lanes). 64 lanes, each checked against mpmath."""
    rng = np.random.default_rng(5)
    mag = 2.0 ** rng.uniform(-72, -36, 64)
    ang = rng.uniform(-math.pi, math.pi, 64)
    z = (mag * np.exp(1j * ang)).astype(np.complex64)
    got = _np_complex(getattr(sp, fn)(_complex_in(z, "f32")))
    f = (lambda w: mp.e1(w)) if fn == "e1" else (lambda w: mp.exp(w) * mp.e1(w))
    ref = [f(mp.mpc(complex(w))) for w in z.astype(np.complex128)]
    err = _rel_err(got, ref, *_limits("f32"))
    assert np.all(np.isfinite(got)), got[~np.isfinite(got)]
    assert np.nanmax(err) < 1e-6, np.nanmax(err)


def test_e1_scaled_at_the_vacuum_clamp():
    """zeta = H (v + i) at the core's vacuum clamp H = dual.H_VACUUM (1e-30) and v up to 1e12 (a light
    1e-9 of its distance off the ray line, behind the segment start): max(|Re|, |Im|) spans
    [2^-100, 2^-60], where float32 |zeta|^2 is subnormal and flushed in kernels wider than one SIMD
    packet. e1_scaled there needs no guard (dual once replaced it by -gamma - ln zeta in that band):
    Re and Im each against mpmath, each relative to itself (Im S = -arg(v + i) ~ -1/v is tiny next to
    Re S ~ 69), in one 64-lane float32 kernel."""
    from mitsuba_airlight.core import dual
    rng = np.random.default_rng(7)
    v = np.float32(10.0 ** rng.uniform(-3, 12, 64))
    H = np.float32(dual.H_VACUUM)
    z = np.float32(H * v) + 1j * np.float32(np.full(64, H))
    got = _np_complex(sp.e1_scaled(_complex_in(z, "f32")))
    ref = [complex(mp.exp(w) * mp.e1(w)) for w in (mp.mpc(float(a.real), float(a.imag)) for a in z)]
    ref = np.array(ref)
    assert np.all(np.isfinite(got))
    assert np.max(np.abs(got.real / ref.real - 1)) < 1e-6
    assert np.max(np.abs(got.imag / ref.imag - 1)) < 1e-6     # measured 7e-8 (Re and Im)


def test_ad_at_the_pole_is_finite():
    """At z = 0 (E1 = +inf, documented) the attached derivative is 0, not inf or NaN (it is taken
    as 0 where it is not finite: ``special._linearized``), in both modes, real and complex; just
    off the pole it is the analytic S' = S - 1/z, finite in float32."""
    mi.set_variant("llvm_ad_rgb")
    x = mi.Float([0.0, 1e-30, 1e-3])
    dr.enable_grad(x)
    y = sp.e1_scaled(x)
    dr.backward_from(y)
    g = dr.grad(x).numpy()
    assert np.all(np.isfinite(g)) and g[0] == 0.0
    np.testing.assert_allclose(g[2], float(mp.exp(1e-3) * mp.e1(1e-3) - 1e3), rtol=1e-5)
    z = Complex2f(Float([0.0, 0.0]), Float([0.0, 1e-3]))
    dr.enable_grad(z)
    dr.set_grad(z, Complex2f(1.0, 0.0))
    w = sp.e1(z)
    dr.forward_to(w)
    t = _np_complex(dr.grad(w))
    assert np.all(np.isfinite(t)) and t[0] == 0
    np.testing.assert_allclose(t[1], complex(-mp.exp(-1e-3j) / mp.mpc(0, 1e-3)), rtol=1e-5)


def test_diagonal_vs_mpmath():
    """e1_scaled_diagonal(H) = S(H(1+i)): region [A1] (float32, H < sqrt 2 - 1) within 4e-7 of
    mpmath (relative, complex value), the region beyond ([B], and 1/z past |z| = 1e9) and float64
    within the module's bounds; the
    same values as e1_scaled(H + iH) to 4e-7 in float32 and 1e-14 in float64; H = 0 gives inf + 0j;
    with derivatives tracked, those of e1_scaled (S' (1+i)), to 1e-5 also at H = 1e5 (S - 1/z
    there cancels: 1.8e-2 off)."""
    H = _f32(np.concatenate([[1e-30, 1e-20, 1e-8], np.geomspace(1e-6, sp.DIAGONAL_H, 400),
                             [sp.DIAGONAL_H * (1 - 1e-7), sp.DIAGONAL_H * (1 + 1e-7)],
                             np.geomspace(0.5, 1e6, 60), [1e8, 1e9, 2e9, 1e12, 1e30]]))
    ref = np.array([complex(mp.exp(mp.mpc(h, h)) * mp.e1(mp.mpc(h, h))) for h in H])
    small = H < sp.DIAGONAL_H
    for F, C, tol in ((Float, Complex2f, 4e-7), (Float64, Complex2f64, 1e-14)):
        S = sp.e1_scaled_diagonal(F(H))
        assert type(S) is C
        got = np.asarray(S.real, dtype=float) + 1j * np.asarray(S.imag, dtype=float)
        err = np.abs(got - ref) / np.abs(ref)
        assert np.all(np.isfinite(got))
        assert err[small].max() <= tol, (F, err[small].max())
        assert err[~small].max() <= (5e-6 if F is Float else 1e-12), (F, err[~small].max())
        G = sp.e1_scaled(C(F(H), F(H)), right_half=True)
        gen = np.asarray(G.real, dtype=float) + 1j * np.asarray(G.imag, dtype=float)
        assert np.max(np.abs(got - gen) / np.abs(ref)) <= tol
        zero = sp.e1_scaled_diagonal(F(0.0))
        assert math.isinf(float(zero.real[0])) and float(zero.imag[0]) == 0.0
    hs = (0.01, 0.3, 2.0, 1e3, 1e5)       # large H: S' from [B]'s own form, not S - 1/z (cancels)
    dS = [(mp.exp(w) * mp.e1(w) - 1 / w) * mp.mpc(1, 1) for w in (mp.mpc(x, x) for x in hs)]
    for part in ("real", "imag"):               # each part alone (their sum cancels at large H)
        h = Float(hs)
        dr.enable_grad(h)
        dr.backward(getattr(sp.e1_scaled_diagonal(h), part))
        want = [float(getattr(d, part)) for d in dS]
        assert np.allclose(np.asarray(dr.grad(h), dtype=float), want, rtol=1e-5, atol=0.0), part
    with pytest.raises(TypeError, match="e1_scaled_diagonal"):
        sp.e1_scaled_diagonal(Complex2f(1.0, 1.0))
