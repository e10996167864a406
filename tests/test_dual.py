"""The analytic core (mitsuba_airlight.core.dual / angular) against the independent float64 reference.

float32 results are compared with the reference evaluated at the float32-rounded inputs the kernel
actually sees (positions, directions, coefficients): rounding the *inputs* alone moves L by up to
1.5e-4 for a light 1e-4 from the ray (L ~ 1/h), which no formula can undo. The float64 run of the
same Dr.Jit code separates formula error from float32 rounding.
"""
import math

import drjit as dr
import mpmath as mp
import numpy as np
import pytest

from mitsuba_airlight.core import angular, dual
from mitsuba_airlight import reference
from mitsuba_airlight.reference import rays as hard_rays

import golden

CASES = golden.load_cases()
f32 = lambda x: np.asarray(x, dtype=np.float32).astype(float)  # noqa: E731


def _spot(c):
    l = c["light"]
    return (l["axis"], l["cutoff"], l["beam"]) if "axis" in l else None


def run_case(c, double=False, rounded=False, **kw):
    tb = math.inf if c["t_max"] is None else c["t_max"]
    return dual.evaluate_numpy([c["o"]], [c["d"]], 0.0, tb, [c["light"]["pos"]], c["sigma_t"],
                               c["sigma_s"], c["light"]["intensity"], g=c["g"], spot=_spot(c),
                               double=double, **kw)[0]


def ref_f32(c):
    """The reference at the float32-rounded inputs (the HG g included: the kernel sees it in float32)."""
    args = reference.case_arguments(c)
    for k in ("o", "d", "light_pos", "intensity", "sigma_t", "sigma_s"):
        args[k] = f32(args[k])
    args["phase"] = float(f32(args["phase"]))
    if args["spot"] is not None:
        args["spot"] = dict(args["spot"], axis=f32(args["spot"]["axis"]))
    return reference.inscatter(**args)


def rel(a, b):
    return abs(a - b) / abs(b)


# ---------------------------------------------------------------------------------------------
# Golden cases
# ---------------------------------------------------------------------------------------------

ISO = [c for c in CASES if c["g"] == 0 and "axis" not in c["light"]]
HG = [c for c in CASES if c["g"] != 0 and "axis" not in c["light"]]
SPOT = [c for c in CASES if "axis" in c["light"]]


def run_batch(cases, double=False):
    """All cases in one kernel (same phase/spot settings): per-ray geometry and coefficients."""
    col = lambda k: np.array([c[k] for c in cases], dtype=float)  # noqa: E731
    tb = np.array([math.inf if c["t_max"] is None else c["t_max"] for c in cases])
    return dual.evaluate_numpy(col("o"), col("d"), 0.0, tb, np.array([c["light"]["pos"] for c in cases]),
                               col("sigma_t"), col("sigma_s"),
                               np.array([c["light"]["intensity"] for c in cases]), double=double)


def test_golden_isotropic_float32_meets_target():
    got = run_batch(ISO)
    errs = np.array([rel(g, ref_f32(c)) for g, c in zip(got, ISO)])
    assert len(errs) == 31
    assert errs.max() <= 1e-4, errs.max()
    assert np.median(errs) <= 1e-5, np.median(errs)


def test_golden_isotropic_float64_is_exact():
    errs = [rel(g, c["L"]) for g, c in zip(run_batch(ISO, double=True), ISO)]
    assert max(errs) < 1e-11, max(errs)


@pytest.mark.parametrize("c", HG, ids=[f"g{c['g']}_st{c['sigma_t']:.2g}" for c in HG])
def test_golden_hg_float32(c):
    bound = 2e-4 if abs(c["g"]) <= 0.9 else 1e-3
    assert rel(run_case(c), ref_f32(c)) <= bound


@pytest.mark.parametrize("c", SPOT, ids=[f"spot{i}" for i in range(len(SPOT))])
def test_golden_spot_float32(c):
    assert rel(run_case(c), ref_f32(c)) <= 1e-3


def test_golden_float64_anisotropic_converges_with_degree():
    """Formula error alone (float64) falls with the fit degree on every anisotropic case, to far
    below the float32 targets. (Not to 1e-12: the far tail beyond v = 3 uses a Gauss rule in w,
    whose error for thin media is ~H^2 |R'(0)|; measured worst 1.1e-6 at K = 12, golden g = -0.5.)"""
    # one case per HG band and two spots (each distinct g or cone compiles its own kernel); the
    # reference is our quadrature (1e-13), not the golden L: three golden spot values are off by
    # up to 2.3e-7 (see tests/test_reference.py)
    subset = HG[::2] + SPOT[:2]
    for c in subset:
        ref = reference.inscatter_case(c)
        e4 = rel(run_case(c, double=True, degree=4), ref)
        e12 = rel(run_case(c, double=True, degree=12), ref)
        assert e12 <= 1e-5 and (e12 < e4 or e12 < 1e-9), (c["g"], e4, e12)


@pytest.mark.parametrize("g", [0.0, 0.7, -0.95])
def test_reduced_matches_unreduced(g):
    """The reduced (3 Ei) and original (4 Ei) evaluations agree to float32 rounding."""
    o, d, p, tb = hard_rays.uniform_rays(64, seed=3)
    spot = None if g else (np.array([0.0, -1.0, 0.0]), 40.0, 25.0)
    a = dual.evaluate_numpy(o, d, 0.0, tb, p, 0.5, 0.4, 2.0, g=g, spot=spot, reduced=True)
    b = dual.evaluate_numpy(o, d, 0.0, tb, p, 0.5, 0.4, 2.0, g=g, spot=spot, reduced=False)
    lit = b > 1e-6 * b.max()
    assert np.max(np.abs(a - b)[lit] / b[lit]) < 2e-6


@pytest.mark.parametrize("g", [0.0, 0.9, -0.6])
def test_open_fog_branches_match_the_select_path(g, monkeypatch):
    """The primal kernel's symbolic ifs on bounded segments (``dual._branches``: the cancellation test
    and rule, a bounded segment's t_b terms) give what every lane computing both sides and selecting
    gives (the derivative passes' path), to float32 rounding: a mix of bounded, unbounded, short and
    zero-length segments, ahead of and behind the light, point light and spot. (Both with the near
    half's pieces as the ladder makes them: one piece for the whole half, ``dual.ONE_PIECE_EXTRA``, is a
    primal pass's choice of rule, checked against the reference by ``test_one_piece_near_half_*``, and
    the rule in asinh(v / eps), ``dual.SINH_DERIVATIVES``, a derivative pass's, checked by
    ``tests/test_gradients.py::test_narrow_forward_lobe_*``.)"""
    monkeypatch.setattr(dual, "ONE_PIECE_EXTRA", ())
    monkeypatch.setattr(dual, "SINH_DERIVATIVES", False)
    o, d, p, tb = hard_rays.uniform_rays(96, seed=11)
    tb = np.array(tb, dtype=float)
    tb[::3] = np.inf
    tb[1::8] = 1e-4
    tb[2::16] = 0.0
    spot = None if g else (np.array([0.0, -1.0, 0.0]), 80.0, 60.0)    # wide: most rays meet its cone
    a = dual.evaluate_numpy(o, d, 0.0, tb, p, 0.5, 0.4, 2.0, g=g, spot=spot)
    monkeypatch.setattr(dual, "_branches", lambda *values: False)
    b = dual.evaluate_numpy(o, d, 0.0, tb, p, 0.5, 0.4, 2.0, g=g, spot=spot)
    assert np.all(np.isfinite(a)) and np.all(a >= 0)
    assert np.all(a[tb == 0.0] == 0.0) and np.all(b[tb == 0.0] == 0.0)
    lit = b > 1e-6 * b.max()
    assert lit.sum() > 48
    assert np.max(np.abs(a - b)[lit] / b[lit]) < 2e-6


def _ladder_rays(g, n_widths):
    """Rays whose segment begins (g > 0: the near half, v_a) or ends (g < 0: the far half, v_b) at
    ``n_widths`` HG lobe widths from the peak: camera at 0 looking along z, the light at distance 3."""
    eps = (1 - abs(g)) / (1 + abs(g))
    o, d, p, tb = [], [], [], []
    for k in n_widths:
        for t_end in (np.inf, None):
            if g > 0 or t_end is np.inf:   # v_a = tan(alpha / 2), alpha the angle to the light at 0
                alpha = 2 * math.atan(min(k * eps, 0.95))
                tb_k = np.inf if t_end is np.inf else 5.0
            else:              # the light at 60 deg; t_b where v_b = 1 / (k eps) (u = (v - 1/v) / 2)
                alpha = math.radians(60.0)
                v_b = max(1.0 / (k * eps), 1.05)
                tb_k = 3 * math.cos(alpha) + 3 * math.sin(alpha) * 0.5 * (v_b - 1 / v_b)
            o.append([0.0, 0.0, 0.0])
            d.append([0.0, 0.0, 1.0])
            p.append([3 * math.sin(alpha), 0.0, 3 * math.cos(alpha)])
            tb.append(tb_k)
    return f32(o), f32(d), f32(p), np.array(tb)


@pytest.mark.parametrize("g", [0.9, -0.9, 0.99, -0.99])
@pytest.mark.parametrize("sigma_t", [0.05, 2.0])
def test_peak_ladder_graded_from_the_segment_end(g, sigma_t):
    """An HG peak's residual breakpoints are graded from the segment's end nearest the peak
    (``dual._peak_breakpoints``): segments beginning (forward lobe) or ending (backward lobe) at 0.3 to
    30 lobe widths from the peak, beyond the peak's own ladder or inside it, keep the HG bounds
    (accuracy table) against the float64 reference, finite and bounded segments alike."""
    o, d, p, tb = _ladder_rays(g, (0.3, 1.0, 2.0, 4.5, 10.0, 30.0))
    got = np.array([dual.evaluate_numpy(o[i:i + 1], d[i:i + 1], 0.0, tb[i], p[i:i + 1], sigma_t,
                                        0.7 * sigma_t, 3.0, g=g)[0] for i in range(len(o))])
    ref = np.array([reference.inscatter(o[i], d[i], 0.0, tb[i], p[i], 3.0, f32(sigma_t), f32(0.7 * sigma_t),
                                        phase=float(f32(g))) for i in range(len(o))])
    err = np.abs(got - ref) / ref
    assert np.all(np.isfinite(got)) and np.all(got > 0)
    assert err.max() <= (2e-4 if abs(g) <= 0.9 else 1e-3), (err.max(), np.argmax(err))


def _errors_against_reference(g, n, seed, merge, monkeypatch):
    o, d, p, tb, st = hard_rays.near_light_rays(n, seed)
    ref = np.array([reference.inscatter(o[i], d[i], 0.0, tb[i], p, 1.0, st[i], 0.8 * f32(st[i]), phase=g)
                    for i in range(n)])
    with monkeypatch.context() as m:
        if not merge:
            m.setattr(dual, "ONE_PIECE_EXTRA", ())
        got = dual.evaluate_numpy(o, d, 0.0, tb, p, st, 0.8 * st, 1.0, g=g)
    assert np.all(np.isfinite(got)) and np.all(got > 0)
    return np.abs(got - ref) / ref


@pytest.mark.parametrize("g", [0.75, 0.9, 0.99])
def test_one_piece_near_half_as_accurate_as_the_ladder(g, monkeypatch):
    """Primal passes integrate a near half that :func:`dual.merge_ratio` allows as one piece of degree
    K or K + 3 (``dual.ONE_PIECE_EXTRA``): against the float64 quadrature on 300 rays near and far from
    the light (σ_t 0.02 … 3, finite and infinite), the largest error and the 99th percentile are those
    of the ladder's pieces at K to float32 rounding, and the bounds of the accuracy table hold."""
    merged = _errors_against_reference(g, 300, 11, True, monkeypatch)
    ladder = _errors_against_reference(g, 300, 11, False, monkeypatch)
    assert np.mean(merged != ladder) > 0.1           # (one piece is taken on these rays)
    assert merged.max() <= ladder.max() * 1.05 + 1e-6, (merged.max(), ladder.max())
    assert np.quantile(merged, 0.99) <= np.quantile(ladder, 0.99) * 1.05 + 1e-6
    assert merged.max() <= (2e-4 if g <= 0.9 else 1e-3)


@pytest.mark.parametrize("g", [0.9, 0.99])
def test_one_piece_near_half_fails_where_the_ratio_is_not_kept(g, monkeypatch):
    """The check above can fail: one piece whatever its ratio (a merge ratio of 1e9) puts the largest
    error of these rays far beyond the ladder's."""
    monkeypatch.setattr(dual, "merge_ratio", lambda K, K_merged: 1e9)
    merged = _errors_against_reference(g, 300, 11, True, monkeypatch)
    ladder = _errors_against_reference(g, 300, 11, False, monkeypatch)
    assert merged.max() > 1.5 * ladder.max()


@pytest.mark.parametrize("K", [2, 4, 6, 8])
def test_merge_ratio_keeps_a_rungs_error(K):
    """:func:`dual.merge_ratio` on the HG lobe's shape (eps^2 + v^2)^(-3/2) (eps = 0.0526: g = 0.9; at
    x = H delta -> 0 the product rule is the Gauss rule): the largest relative error of the
    (K+4)- and (K+7)-point Gauss rules over pieces [lo, q lo], q = merge_ratio, lo from eps/2 to
    200 eps, is at most that of the (K+1)-point rule over the rungs [lo, 4 lo]; at 1.5 q it is not
    (float64)."""
    eps = 0.0526
    R = lambda v: (eps * eps + v * v) ** -1.5                     # noqa: E731
    T, W = np.polynomial.legendre.leggauss(400)

    def worst(q, k):
        tau, wts = np.polynomial.legendre.leggauss(k + 1)
        out = 0.0
        for lo in eps * np.geomspace(0.5, 200.0, 120):
            c, h = 0.5 * (q + 1.0) * lo, 0.5 * (q - 1.0) * lo
            exact = np.sum(W * R(c + h * T))
            out = max(out, abs(np.sum(wts * R(c + h * tau)) - exact) / exact)
        return out

    rung = worst(4.0, K)
    for extra in (3, 6):
        q = dual.merge_ratio(K, K + extra)
        assert q > 4.0
        assert worst(q, K + extra) <= rung, (extra, q)
        assert worst(1.5 * q, K + extra) > rung, (extra, q)


def test_tinted_grey_shape_integrates_one_channel():
    """f = tint × shape (``LightSpec.tint``: the light's intensity spectrum, constant along each ray)
    with a grey shape in a grey medium gives per channel what f with the intensity inside gives (to
    float32 rounding), and its kernel does one channel's work: no more operations than with a
    single-channel tint, and hundreds fewer than with the intensity inside f (HG 0.9, rgb: 3869 against
    4347 operations, the residual pieces traced once in their loop)."""
    from drjit.llvm.ad import Array3f, Float
    o, d, p, tb = hard_rays.uniform_rays(64, seed=3)
    O, D = (Array3f(*(Float(dual.aligned_buffer(x[:, k], np.float32)) for k in range(3))) for x in (o, d))
    P, TB = Array3f(*(float(x) for x in p)), Float(dual.aligned_buffer(np.asarray(tb), np.float32))
    G = dr.opaque(Float, 0.9)
    I = [dr.opaque(Float, x) for x in (3.0, 2.0, 1.0)]

    def run(tint, n):
        hg = lambda wl, cos: angular.hg(cos, G)  # noqa: E731
        f = (lambda wl, cos: [hg(wl, cos)]) if tint else (lambda wl, cos: [hg(wl, cos) * i for i in I[:n]])
        spec = dual.LightSpec(P, f, dual.FitPlan.of(0.9), g=G, tint=I[:n] if tint else None)
        med = dual.Medium([dr.opaque(Float, 0.5)], [dr.opaque(Float, 0.4)] * n)
        dr.kernel_history()
        with dr.scoped_set_flag(dr.JitFlag.KernelHistory, True):
            out = dual.radiance(med, spec.lit(O, D, [(Float(0.0), TB)]))
            dr.eval(out)
            ops = [k["operation_count"] for k in dr.kernel_history() if k["type"] == dr.KernelType.JIT]
        return [x.numpy() for x in out], sum(ops)

    tinted, ops_tinted = run(True, 3)
    inside, ops_inside = run(False, 3)
    _, ops_mono = run(True, 1)
    for a, b in zip(tinted, inside):
        assert np.all(np.isfinite(a)) and np.max(np.abs(a - b) / np.maximum(b, 1e-30)) < 2e-6
    assert ops_tinted <= ops_mono + 16 and ops_inside > ops_tinted + 300, (ops_tinted, ops_mono, ops_inside)


# ---------------------------------------------------------------------------------------------
# Random rays: many in one kernel, against the reference
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("g", [0.0, 0.3, -0.6, 0.9, -0.9, 0.99])
@pytest.mark.parametrize("sigma_t", [0.05, 1.0, 8.0])
def test_random_rays_hg(g, sigma_t):
    n = 40
    o, d, p, tb = hard_rays.uniform_rays(n, seed=int(1000 * g + 10 * sigma_t) % 2**31)
    got = dual.evaluate_numpy(o, d, 0.0, tb, p, sigma_t, 0.7 * sigma_t, 3.0, g=g)
    ref = np.array([reference.inscatter(o[i], d[i], 0.0, tb[i], p, 3.0, f32(sigma_t), f32(0.7 * sigma_t),
                                        phase=float(f32(g))) for i in range(n)])
    err = np.abs(got - ref) / ref
    bound = 1e-4 if g == 0 else (2e-4 if abs(g) <= 0.9 else 1e-3)
    assert np.all(np.isfinite(got)) and np.all(got >= 0)
    assert err.max() <= bound, (err.max(), np.argmax(err))


def test_random_rays_spot_cone_edges():
    """Rays through a narrow spot cone, many of them grazing its edges."""
    n = 60
    o, d, p, axis = hard_rays.spot_cone_edge_rays(n, seed=7)
    for g in (0.0, 0.6):
        got = dual.evaluate_numpy(o, d, 0.0, np.inf, p, 0.4, 0.3, 5.0, g=g, spot=(axis, 20.0, 12.0))
        ref = np.array([reference.inscatter(o[i], d[i], 0.0, np.inf, p, 5.0, f32(0.4), f32(0.3),
                                            phase=g, spot=(axis, 20.0, 12.0)) for i in range(n)])
        lit = ref > 1e-6 * ref.max()
        err = np.abs(got - ref)[lit] / ref[lit]
        assert err.max() <= 1e-3, err.max()
        assert np.all(np.abs(got[~lit]) <= 1e-6 * ref.max())


# ---------------------------------------------------------------------------------------------
# Named hard cases
# ---------------------------------------------------------------------------------------------

O = [[0.0, 0.0, 0.0]]
D = [[0.0, 0.0, 1.0]]


def one(p, sigma_t, t_b=math.inf, t_a=0.0, g=0.0, double=False, **kw):
    return dual.evaluate_numpy(O, D, t_a, t_b, [p], sigma_t, max(sigma_t, 1e-3) * 0.5 if sigma_t else 0.5,
                               2.0, g=g, double=double, **kw)[0]


def ref_one(p, sigma_t, t_b=math.inf, t_a=0.0, g=0.0):
    return reference.inscatter(O[0], D[0], t_a, t_b, p, 2.0, sigma_t,
                               max(sigma_t, 1e-3) * 0.5 if sigma_t else 0.5, phase=g)


@pytest.mark.parametrize("g", [0.0, 0.8])
def test_vacuum_sigma_t_zero(g):
    p = [0.4, 0.0, 2.0]
    assert rel(one(p, 0.0, g=g), ref_one(p, 0.0, g=g)) < 1e-4


@pytest.mark.parametrize("sigma_t", [1e-7, 1e-4, 1e-2])
def test_thin_media(sigma_t):
    p = [0.2, 0.1, 3.0]
    for g in (0.0, -0.5):
        assert rel(one(p, sigma_t, g=g), ref_one(p, sigma_t, g=g)) < 1e-4


@pytest.mark.parametrize("sigma_t", [20.0, 300.0, 1e4])
def test_thick_media_finite_and_accurate(sigma_t):
    """e^{-H} far below float32 range, yet the answer is representable: no underflow to 0."""
    p = [0.01, 0.0, 0.05]
    for g in (0.0, 0.5):
        got, ref = one(p, sigma_t, g=g), ref_one(p, sigma_t, g=g)
        assert np.isfinite(got)
        if ref > 1e-30:
            assert rel(got, ref) < 1e-3, (got, ref)


@pytest.mark.parametrize("t_b", [math.inf, 4.0])
def test_light_behind_camera(t_b):
    """t_h < 0: e^{-sigma_t t_h} alone would overflow for thick media."""
    for sigma_t in (0.3, 3.0, 30.0):
        p = [0.5, 0.0, -4.0]
        got, ref = one(p, sigma_t, t_b=t_b, g=0.3), ref_one(p, sigma_t, t_b=t_b, g=0.3)
        assert np.isfinite(got) and got >= 0
        if ref > 1e-35:
            assert rel(got, ref) < 1e-3, (sigma_t, got, ref)
        else:  # below float32 range: the answer underflows, it must not blow up
            assert got <= 1e-35


@pytest.mark.parametrize("h", [1e-2, 1e-4, 1e-6])
def test_light_near_the_ray(h):
    p = [h, 0.0, 2.0]
    for g in (0.0, 0.9):
        got, ref = one(p, 0.5, g=g), ref_one(p, 0.5, g=g)
        assert rel(got, ref) < 2e-3, (h, g, got, ref)


def test_light_on_the_ray_is_large_and_finite():
    """The integral diverges (L ~ 1/h); h is floored at H_EPS * distance: documented, not NaN."""
    got = one([0.0, 0.0, 2.0], 0.5)
    assert np.isfinite(got) and got > 1e4
    # a light on the ray line but outside the segment: finite and correct
    got, ref = one([0.0, 0.0, 5.0], 0.5, t_b=3.0), ref_one([0.0, 0.0, 5.0], 0.5, t_b=3.0)
    assert np.isfinite(got) and rel(got, ref) < 1e-3


def test_light_at_the_camera_is_finite():
    for g in (0.0, 0.5):
        got = one([0.0, 0.0, 0.0], 0.5, g=g)
        assert np.isfinite(got) and got > 0


@pytest.mark.parametrize("length", [1e-6, 1e-4, 1e-2])
def test_short_segments(length):
    for g in (0.0, 0.7):
        p = [0.3, 0.0, 1.0]
        t_b = float(f32(0.5 + length))  # the segment the float32 kernel actually sees
        got = one(p, 1.0, t_a=0.5, t_b=t_b, g=g)
        ref = ref_one(p, 1.0, t_a=0.5, t_b=t_b, g=g)
        assert rel(got, ref) < 1e-3, (length, g, got, ref)


@pytest.mark.parametrize("g", [0.999, -0.999])
def test_hg_near_one_finite(g):
    p = [0.3, 0.0, 2.0]
    got = one(p, 0.4, g=g)
    ref = ref_one(p, 0.4, g=g)
    assert np.isfinite(got) and got > 0
    assert rel(got, ref) < 5e-2


@pytest.mark.parametrize("g", [0.99, -0.99])
def test_hg_near_the_peak_float32(g):
    """HG |g| = 0.99 on rays through the lobe's peak (float32 against the reference at the float32 g),
    within the |g| <= 0.99 bound, and with a median error at float32 rounding level (measured: max
    2.8e-6 / 1.7e-5 for g = 0.99 / -0.99, median 4.5e-7 / 5.6e-7).

    Two float32 cancellations are at stake here: 1 + g^2 - 2 g mu, which is (1 - g)^2 = 1e-4 at the
    peak and loses ~1e-7 absolute when formed from mu (angular.hg gets 1 -/+ mu in closed form,
    angular.Cosine), and, for the forward lobe, a near line through f at the segment start, i.e. at
    the peak, whose line terms and residual cancel (dual.inscatter starts the line at the top of the
    peak's breakpoint ladder). Left in, the two give max 2.5e-3 / 1.1e-3 and median 2.1e-4 / 4.1e-4
    on these rays."""
    o, d, p, tb, st, ss = hard_rays.hg_peak_rays(400, seed=3)
    got = dual.evaluate_numpy(o, d, 0.0, tb, p, st, ss, 1.0, g=g)
    ref = np.array([reference.inscatter(o[i], d[i], 0.0, tb[i], p[i], 1.0, st[i], ss[i], phase=float(f32(g)))
                    for i in range(len(o))])
    err = np.abs(got - ref) / ref
    assert np.all(np.isfinite(got)) and np.all(got > 0)
    assert err.max() <= 1e-3, (err.max(), int(np.argmax(err)))
    assert np.median(err) <= 1e-5, np.median(err)


def test_zero_length_segment_is_zero():
    assert one([0.3, 0.0, 1.0], 1.0, t_a=0.5, t_b=0.5) == 0.0


def test_symmetric_rays_give_symmetric_results():
    """Mirror the light across the ray: same radiance."""
    for g in (0.0, 0.6):
        a = one([0.4, 0.0, 1.5], 0.5, g=g)
        b = one([-0.4, 0.0, 1.5], 0.5, g=g)
        c = one([0.0, 0.4, 1.5], 0.5, g=g)
        assert rel(a, b) < 1e-6 and rel(a, c) < 1e-6


# ---------------------------------------------------------------------------------------------
# The product rule and its Bessel moments
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("K", [0, 2, 4, 8, 16])
def test_scaled_sph_bessel_vs_mpmath(K):
    from drjit.llvm.ad import Float
    xs = np.concatenate([[0.0, 1e-6, 1e-3], np.logspace(-2, 4, 40)])
    got = angular.scaled_sph_bessel_i(Float(xs), K)
    mp.mp.dps = 30
    for k in range(K + 1):
        g = np.asarray(got[k].numpy(), dtype=float)
        for x, gv in zip(xs, g):
            if x == 0:
                ref = 1.0 if k == 0 else 0.0
                assert abs(gv - ref) < 1e-7
                continue
            ref = float(mp.exp(-x) * mp.sqrt(mp.pi / (2 * x)) * mp.besseli(k + 0.5, x))
            if ref > 1e-30:
                assert abs(gv - ref) <= 2e-6 * ref, (K, k, x, gv, ref)


@pytest.mark.parametrize("K", range(1, angular.MILLER_J_MAX_K + 2))
def test_ratio_region_division_free_vs_mpmath(K):
    """The ratio region of the Bessel moments (x <= x_f(K), 300 points on [1e-2, x_f] and 0 ... 1e-3),
    float32: each i~_k within 1e-6 relative of mpmath (measured 6.4e-7 at K <= 8 by the division-free
    recurrence, 9.1e-7 at K = 9 by the continued fraction), the product weights W_j within 3e-7 of
    sum |W_j| (measured 1.5e-7), their x-derivatives within 1e-6 of |d i~_k/dx| + i~_k (measured 3.7e-7),
    the continued fraction no closer to mpmath than 1.5x the division-free
    form's error where both are defined; finite values and x-derivatives beyond the region (x up to
    1e6, where the recurrence's clamp keeps the discarded lanes from overflowing)."""
    import drjit as dr
    from drjit.llvm.ad import Float
    xf = angular.bessel_switch(K)
    xs = np.concatenate([[0.0, 1e-30, 1e-6, 1e-3], np.geomspace(1e-2, xf, 300)])
    got = angular.scaled_sph_bessel_i(Float(xs), K)
    got = np.array([np.asarray(g.numpy(), dtype=float) for g in got])
    cf = angular._ratio_fraction(1.0 / dr.maximum(Float(xs), angular.X_MIN), K,
                                 angular.scaled_sph_bessel_i(Float(xs), 0)[0])
    cf = np.array([np.asarray(g.numpy(), dtype=float) for g in cf])
    A = angular.product_matrix(K)
    mp.mp.dps = 30
    err = err_cf = err_w = 0.0
    for i, x in enumerate(xs):
        if x == 0:
            assert abs(got[0, i] - 1.0) < 1e-7 and np.all(np.abs(got[1:, i]) < 1e-7)
            continue
        ref = np.array([float(mp.exp(-x) * mp.sqrt(mp.pi / (2 * x)) * mp.besseli(k + 0.5, x))
                        for k in range(K + 1)])
        m = ref > 1e-30
        err = max(err, float(np.max(np.abs(got[m, i] - ref[m]) / ref[m])))
        err_cf = max(err_cf, float(np.max(np.abs(cf[m, i] - ref[m]) / ref[m])))
        W = A @ ref
        err_w = max(err_w, float(np.max(np.abs(A @ got[:, i] - W)) / np.abs(W).sum()))
    assert err <= 1e-6 and err_w <= 3e-7, (err, err_w)
    assert err <= 1.5 * err_cf, (err, err_cf)
    # d i~_k / dx by AD on a coarser grid, relative to |d i~_k / dx| + i~_k (the derivative crosses
    # zero): within 1e-6 (measured 3.7e-7; the continued fraction's 5.5e-7). The normalization's
    # derivative squares j_0: started from j_N = 1 it overflowed (errors ~1e2; _miller_start)
    xd = np.geomspace(1e-2, xf, 40)
    for k in range(K + 1):
        x = Float(xd)
        dr.enable_grad(x)
        dr.backward(angular.scaled_sph_bessel_i(x, K)[k])      # lane i depends on x[i] alone
        d = np.asarray(dr.grad(x).numpy(), dtype=float)
        bk = lambda t: mp.exp(-t) * mp.sqrt(mp.pi / (2 * t)) * mp.besseli(k + 0.5, t)  # noqa: E731
        ref = np.array([float(mp.diff(bk, mp.mpf(float(v)))) for v in f32(xd)])
        scale = np.abs(ref) + np.array([float(bk(mp.mpf(float(v)))) for v in f32(xd)])
        assert np.max(np.abs(d - ref) / scale) <= 1e-6, (k, np.max(np.abs(d - ref) / scale))
    big = Float(np.geomspace(xf, 1e6, 50))
    dr.enable_grad(big)
    W = angular.product_weights(big, K)
    dr.backward(sum(W[1:], W[0]))
    vals = np.array([np.asarray(w.numpy()) for w in W] + [np.asarray(dr.grad(big).numpy())])
    assert np.all(np.isfinite(vals))


@pytest.mark.parametrize("K", [0, 1, 2, 4, 6, 8, 9, 12, 16])
def test_series_region_vs_mpmath(K):
    """The product weights' series region (x <= SERIES_X): the float32 set's coefficients (degree-6
    Chebyshev interpolants), summed in float64, within 3e-8 of sum |W_j| of mpmath's A @ i~(x) and
    the float64 set (the Taylor series) within 1e-14; the float32 kernel's weights (the series by
    Horner under its symbolic if, the moments beyond, both regions in one array) within 3e-7 of
    sum |W_j| (measured 8.0e-8 in the series region, at K = 0: float32 rounding) on [0, 10]."""
    from drjit.llvm.ad import Float
    X = angular.SERIES_X
    xs = np.concatenate([[0.0, 1e-30, 1e-6, 1e-3], np.geomspace(1e-2, X, 30), np.geomspace(X * 1.001, 10.0, 10)])
    A = angular.product_matrix(K)
    mp.mp.dps = 30
    bk = lambda k, t: (mp.mpf(1) if k == 0 else mp.mpf(0)) if t == 0 else \
        mp.exp(-t) * mp.sqrt(mp.pi / (2 * t)) * mp.besseli(k + 0.5, t)  # noqa: E731
    ref = np.array([A @ np.array([float(bk(k, mp.mpf(float(x)))) for k in range(K + 1)]) for x in f32(xs)])
    scale = np.abs(ref).sum(1)
    series = xs <= X
    for double, tol in ((False, 3e-8), (True, 1e-14)):
        c = angular.series_coefficients(K, double)
        W = np.array([[np.polyval(row[::-1], x) for row in c] for x in f32(xs)[series]])
        err = np.max(np.abs(W - ref[series]).max(1) / scale[series])
        assert err <= tol, (double, err)
    got = np.array([np.asarray(w.numpy(), dtype=float) for w in angular.product_weights(Float(xs), K)]).T
    err = np.abs(got - ref).max(1) / scale
    assert np.max(err) <= 3e-7, (np.argmax(err), np.max(err))


@pytest.mark.parametrize("g", [0.6, 0.75, 0.9])
def test_far_half_of_a_forward_lobe_near_the_light(g):
    """A narrow forward lobe's far half starting optically close to the light (sigma_t h v_f from
    0.01 to 16, on both sides of dual.W_ONLY): lights beside, ahead of and behind the camera, t_b
    finite and infinite, float32 and float64, against the float64 quadrature: within 1e-5 (measured
    4.6e-6 at g = 0.9; the far half's Bessel piece over [v_f, 3 v_f], which converges at the
    interpolation rate where H delta is large, gave 3.7e-5, the gate only at sigma_t h v_f > 8)."""
    rows = []
    for th, h in ((-0.3, 1.0), (0.0, 1.0), (-3.0, 0.5), (2.0, 0.3)):
        v_f = 1.0 if th > 0 else (math.hypot(th, h) - th) / h
        for Hv in (0.01, 0.3, 1.0, 2.0, 4.0, 8.0, 12.0, 16.0):
            for tb in (math.inf, max(th, 0.0) + 3.0):
                rows.append(([h, 0.0, th], Hv / (h * v_f), tb))
    o, d = np.zeros(3), np.array([0.0, 0.0, 1.0])
    for p, st, tb in rows:
        ref = reference.inscatter(o, d, 0.0, tb, p, 1.0, st, 0.8 * f32(st), phase=g)
        for double in (False, True):
            got = dual.evaluate_numpy(o, d, 0.0, tb, p, st, 0.8 * st, 1.0, g=g, double=double)[0]
            if ref > 1e-25 or double:     # (float32 transmittance underflows below)
                assert abs(got - ref) <= 1e-5 * ref, (p, st, tb, double, got, ref)


@pytest.mark.parametrize("K", [1, 2, 4, 6, 8, 9, 12])
def test_product_weight_derivatives_vs_mpmath(K):
    """d W_j / dx of the product weights in a derivative pass (attached by the moments' recurrence
    relation, not by AD through the moments' regions), float32, x on [1e-6, 1e4] across both
    regions, against mpmath's derivative of A @ i~(x): within 5e-7 of sum_j |W_j'| + |W_j| (measured 1.8e-7)
    (the weights vary over their sum's scale); the weights' values equal those of a pass without
    derivatives to 2e-7 of sum |W_j|."""
    from drjit.llvm.ad import Float
    xs = np.concatenate([[1e-6, 1e-3], np.geomspace(1e-2, 1e4, 60)])
    plain = angular.product_weights(Float(xs), K)
    A = angular.product_matrix(K)
    mp.mp.dps = 30
    bk = lambda k, t: mp.exp(-t) * mp.sqrt(mp.pi / (2 * t)) * mp.besseli(k + 0.5, t)  # noqa: E731
    xs32 = f32(xs)
    ref_d = np.array([[float(mp.diff(lambda t: bk(k, t), mp.mpf(float(v)))) for v in xs32] for k in range(K + 1)])
    ref_w = np.array([[float(bk(k, mp.mpf(float(v)))) for v in xs32] for k in range(K + 1)])
    worst = 0.0
    for j in range(K + 1):
        x = Float(xs)
        dr.enable_grad(x)
        W = angular.product_weights(x, K)
        dr.backward(W[j])                     # lane i depends on x[i] alone
        d = np.asarray(dr.grad(x).numpy(), dtype=float)
        ref = A[j] @ ref_d
        scale = np.abs(A @ ref_d).sum(0) + np.abs(A @ ref_w).sum(0)
        worst = max(worst, float(np.max(np.abs(d - ref) / scale)))
        w_ad, w_plain = np.asarray(dr.detach(W[j]).numpy(), dtype=float), np.asarray(plain[j].numpy(), dtype=float)
        assert np.max(np.abs(w_ad - w_plain) / np.abs(A @ ref_w).sum(0)) <= 2e-7, j
    assert worst <= 5e-7, (K, worst)


@pytest.mark.parametrize("g", [0.9, 0.99, 0.999, -0.99, -0.999])
def test_hg_at_the_core_nodes_vs_mpmath(g):
    """angular.hg in float32 at the cosines the core forms (Geometry.point_v / point_w: 1 -/+ mu in
    closed form), v in [1e-6, 1] and w in [-1, -1e-6] (the forward and the backward peak), against
    mpmath at the same float32 v, w and g: relative error <= 1e-6 (measured 3e-7). From mu alone
    (the complements by subtraction, angular.Cosine.of_mu) it is 1.6e-1 at |g| = 0.999, 1.7e-3 at
    0.99 (checked here too); the textbook form 1 + g^2 - 2 g mu gives 1.4e-1, 1.8e-3."""
    from drjit.llvm.ad import Float, Array3f
    n = 80
    x = f32(np.geomspace(1e-6, 1.0, n))
    geo = dual.Geometry.of(Array3f(0.0, 0.0, 0.0), Array3f(0.0, 0.0, 1.0), Array3f(1.0, 0.0, 0.0))
    G = Float(float(f32(g)))
    gm = mp.mpf(float(f32(g)))
    mp.mp.dps = 40
    err, err_old = 0.0, 0.0
    for far in (False, True):
        cos = (geo.point_w(Float(-x)) if far else geo.point_v(Float(x)))[3]
        got = np.asarray(angular.hg(cos, G).numpy(), dtype=float)
        old = np.asarray(angular.hg(cos.mu, G).numpy(), dtype=float)
        for xi, a, b in zip(x, got, old):
            xx = mp.mpf(float(xi)) ** 2
            mu = (xx - 1) / (1 + xx) if far else (1 - xx) / (1 + xx)   # -s of point_w / point_v
            ref = (1 - gm * gm) / (4 * mp.pi) / (1 + gm * gm - 2 * gm * mu) ** 1.5
            err = max(err, float(abs(a - ref) / ref))
            err_old = max(err_old, float(abs(b - ref) / ref))
    assert err <= 1e-6, err
    if abs(g) == 0.999:
        assert err_old > 1e-1, err_old


@pytest.mark.parametrize("K", [2, 5, 8])
def test_product_rule_exact_for_polynomials(K):
    """int_{-1}^{1} e^{-x tau} P(tau) dtau = e^{x} sum_j W_j(x) P(tau_j) for deg P <= K, any x."""
    from drjit.llvm.ad import Float64
    rng = np.random.default_rng(K)
    coef = rng.normal(size=K + 1)
    tau = angular.nodes(K)
    for x in (1e-4, 0.3, 3.0, 40.0, 900.0):
        W = [float(w.numpy()[0]) for w in angular.product_weights(Float64(x), K)]
        approx = sum(w * np.polyval(coef, t) for w, t in zip(W, tau))
        mp.mp.dps = 30
        exact = mp.quad(lambda t: mp.exp(-x * (t + 1)) * mp.polyval(list(coef[::-1]), t, asc=True), [-1, 0, 1])
        assert abs(approx - float(exact)) <= 1e-9 * (abs(float(exact)) + 1e-3 * math.exp(-2 * x)), x


def test_grey_and_chromatic_paths_agree():
    """Three equal channels through the per-channel path give the grey path's answer."""
    import drjit as dr
    from drjit.llvm.ad import Float, Array3f
    o, d, p = Array3f(0, 0, 0), Array3f(0, 0, 1), Array3f(0.3, 0.1, 2.0)
    st, ss = Float(0.4), Float(0.3)
    fn = lambda wl, cos: [angular.hg(cos, 0.5) * 2.0] * 3  # noqa: E731
    grey = dual.inscatter(o, d, Float(0), Float(math.inf), p, dual.Medium([st], [ss] * 3), fn, peak_g=0.5)
    chrom = dual.inscatter(o, d, Float(0), Float(math.inf), p, dual.Medium([st] * 3, [ss] * 3), fn, peak_g=0.5)
    for a, b in zip(grey, chrom):
        assert dr.allclose(a, b, rtol=1e-6)


# ---------------------------------------------------------------------------------------------
# Spot lights: cone crossings solved relative to the light's closest point (issue 8)
# ---------------------------------------------------------------------------------------------

def _spot_compare(rows, cone, g, sigma_t):
    o, d, p, ax = (np.array([r[k] for r in rows]) for k in range(4))
    st = float(f32(sigma_t))
    got = {dbl: dual.evaluate_numpy(o, d, 0.0, np.inf, p, st, 0.7 * st, 2.0, g=g,
                                    spot=(ax, cone[0], cone[1]), double=dbl) for dbl in (False, True)}
    ref = np.array([reference.inscatter(o[i], d[i], 0.0, np.inf, p[i], 2.0, st, f32(0.7 * st), phase=g,
                                        spot=(ax[i], cone[0], cone[1])) for i in range(len(rows))])
    return got[False], got[True], ref


def _rel_err(got, ref, floor):
    """Relative error where the reference is above floor x its largest value (below: absolute)."""
    big = ref > floor * ref.max()
    err = np.where(big, np.abs(got - ref) / np.where(big, ref, 1.0), np.abs(got - ref) / ref.max())
    return err


@pytest.mark.parametrize("D", [1e4, 1e5])
@pytest.mark.parametrize("cone", [(20.0, 12.0), (45.0, 45.0)])
def test_spot_light_far_from_the_origin(D, cone):
    """The light 1e4 / 1e5 from the camera (near the origin), the ray passing 1e-4 .. 1 x that distance
    from it. Absolute-coordinate crossings (q = o - p, |q|^2 ~ D^2 in the quadratic) and a quadratic
    that assumed |d| = 1 for the float32 input d gave O(1) errors here, in float64 too."""
    rows = hard_rays.spot_rays(D, [1e-4, 1e-3, 1e-2, 0.1, 1.0], 9, seed=int(D) % 97 + int(cone[0]))
    g32, g64, ref = _spot_compare(rows, cone, 0.5, 2.0 / D)
    assert np.all(np.isfinite(g32)) and np.all(g32 >= 0) and np.all(np.isfinite(g64))
    # rays that barely touch the cone (L below 1e-6 of the batch's largest) are ill-conditioned in
    # float32 (the direction itself is rounded): compared absolutely there
    e32, e64 = _rel_err(g32, ref, 1e-6), _rel_err(g64, ref, 1e-6)
    assert e64.max() <= 1e-4, (e64.max(), rows[int(np.argmax(e64))])
    assert e32.max() <= 1e-3, (e32.max(), rows[int(np.argmax(e32))])


def test_spot_camera_and_light_far_from_the_origin():
    """Camera and light both ~1e5 from the origin, 10 apart (float32 positions have ulp 8e-3 there:
    the reference sees the rounded ones)."""
    rows = hard_rays.spot_rays(10.0, [1e-3, 1e-2, 0.1, 1.0], 9, seed=11, o_scale=1e5)
    g32, g64, ref = _spot_compare(rows, (20.0, 12.0), 0.0, 0.2)
    e32, e64 = _rel_err(g32, ref, 1e-6), _rel_err(g64, ref, 1e-6)
    assert e64.max() <= 1e-4, e64.max()
    assert e32.max() <= 1e-3, e32.max()


@pytest.mark.parametrize("cone", [(20.0, 12.0), (45.0, 45.0), (80.0, 30.0)])
def test_spot_ray_through_the_apex(cone):
    """The ray passes 1e-9 .. 1e-5 x distance from the spot (or through it, outside the segment).
    The crossings' coefficients in u = (t - t_h)/h do not depend on h, so float64 stays accurate as
    h -> 0; float32 is limited by its t (ulp(t)/h in u, see tests/test_properties.py) and is only
    checked to be finite there."""
    rows = hard_rays.spot_rays(1.0, [1e-9, 1e-7, 1e-5], 9, seed=5)
    g32, g64, ref = _spot_compare(rows, cone, 0.3, 0.4)
    assert np.all(np.isfinite(g32)) and np.all(g32 >= 0)
    e64 = _rel_err(g64, ref, 1e-9)
    assert e64.max() <= 1e-5, (e64.max(), rows[int(np.argmax(e64))])
    # exactly through the apex (h = 0), the segment beyond the light or before it: finite, and the
    # reference's on-line limit (the core floors h at H_EPS x distance)
    o, d, p = np.zeros(3), np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 2.0])
    for ax, t_a, t_b in (([0, 0, 1.0], 3.0, math.inf), ([0, 0, -1.0], 0.0, 1.5),
                         ([0, 0, -1.0], 3.0, math.inf), ([0.0, 1.0, 0.0], 3.0, 9.0)):
        for dbl in (False, True):
            got = dual.evaluate_numpy([o], [d], t_a, t_b, [p], 0.4, 0.3, 2.0, g=0.3, spot=([ax], *cone),
                                      double=dbl)[0]
            r = reference.inscatter(o, d, t_a, t_b, p, 2.0, f32(0.4), f32(0.3), phase=0.3, spot=(ax, *cone))
            assert np.isfinite(got) and got >= 0
            assert abs(got - r) <= 1e-5 * r + 1e-30, (ax, t_a, t_b, dbl, got, r)
    # the apex on the segment, the ray along the axis: the integral diverges, large and finite
    got = dual.evaluate_numpy([o], [d], 0.0, math.inf, [p], 0.4, 0.3, 2.0, g=0.3,
                              spot=([[0, 0, 1.0]], *cone))[0]
    assert np.isfinite(got) and got > 1e3


@pytest.mark.parametrize("double", [False, True])
def test_spot_cone_crossings_relative_vs_angles(double):
    """The crossings themselves, in u = (t - t_h)/h, against the reference's closed form in angle
    space (R sin(theta - phi) = cos(angle)), for lights 1 .. 1e5 away and h from 1e-6 to 1 x distance."""
    from drjit.llvm.ad import Float, Float64, Array3f, Array3f64
    F, A3 = (Float64, Array3f64) if double else (Float, Array3f)
    rows = []
    for D in (1.0, 1e3, 1e5):
        rows += hard_rays.spot_rays(D, [1e-6, 1e-3, 1.0], 6, seed=int(math.log10(D)) + 20)
    o, d, p, ax = (np.array([r[k] for r in rows]) for k in range(4))
    vec = lambda x: A3(*(F(x[:, k]) for k in range(3)))  # noqa: E731
    O, Dv, P, AX = vec(o), vec(d), vec(p), vec(ax)
    geo = dual.Geometry.of(O, Dv, P)
    for angle in (20.0, 12.0, 45.0):
        c = math.cos(math.radians(angle))
        u1, u2, ok1, ok2 = angular.cone_crossings_u(geo, AX, c)
        got = [sorted(float(u) for u, k in ((a, b), (e, f)) if k)
               for a, b, e, f in zip(u1.numpy(), ok1.numpy(), u2.numpy(), ok2.numpy())]
        for i in range(len(rows)):
            t_h, h, nn, dd = reference.closest_approach(o[i], d[i], p[i])
            a_ = hard_rays.unit(ax[i])
            A, B = float(a_ @ dd), float(a_ @ nn)
            # direction from the light: sin(theta) d - cos(theta) n, theta = atan(u); cos psi = c
            R, phi = math.hypot(A, B), math.atan2(B, A)
            want = []
            if abs(c / R) < 1:
                for th in (phi + math.asin(c / R), phi + math.pi - math.asin(c / R)):
                    th = (th + math.pi / 2) % (2 * math.pi) - math.pi / 2
                    if -math.pi / 2 < th < math.pi / 2 and abs(math.cos(th)) > 1e-12:
                        want.append(math.tan(th))
            if abs(abs(c / R) - 1.0) < 1e-4:
                continue  # (nearly) tangent: whether it touches at all is ill-conditioned
            # compared in theta = atan(u) (a root far out, u -> inf for a ray parallel to a
            # generator, is as well determined as the direction itself there, not in u)
            want = sorted(want)
            tol = 1e-9 if double else 1e-5
            assert len(got[i]) == len(want), (i, angle, got[i], want)
            for gu, wu in zip(got[i], want):
                assert abs(math.atan(gu) - math.atan(wu)) <= tol, (i, angle, gu, wu)


@pytest.mark.parametrize("angle", [3.0, 20.0, 60.0, 89.0])
def test_cone_may_meet_is_conservative_and_sharp(angle):
    """``angular.cone_may_meet`` (the light loop's float32 pre-test) against the largest cosine to the
    axis over the segment seen from the light, brute force in float64 (20001 directions spaced evenly in
    angle along the arc, 1e-8 from the maximum): true wherever the segment meets the cone (also where
    ``cone_interval`` finds it lit), false wherever it misses by more than twice ``MEET_SLACK``, except
    segments that pass within 1e-2 rad of the light (seen from it), which it keeps; rays near the
    light, through it, grazing the cone, bounded and unbounded."""
    from drjit.llvm.ad import Array3f, Array3f64, Float, Float64
    rng = np.random.default_rng(int(angle))
    n = 400
    p = np.array([0.3, -0.2, 0.5])
    axis = hard_rays.unit(np.array([0.2, -1.0, 0.3]))
    o = rng.uniform(-3, 3, (n, 3))
    d = rng.normal(size=(n, 3))
    d[::7] = p - o[::7] + rng.normal(size=(len(d[::7]), 3)) * 1e-4    # close to (or through) the light
    k = len(d[1::3])                                                  # toward the cone's rim at 2
    rim = hard_rays.unit(np.cross(axis, rng.normal(size=(k, 3)))) * (2 * math.tan(math.radians(angle)))
    d[1::3] = p + 2 * axis + rim * rng.uniform(0.5, 1.5, (k, 1)) - o[1::3]
    o[3::11] = p + rng.normal(size=(len(o[3::11]), 3)) * 1e-3           # the camera next to it
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o, d = f32(o), f32(d)
    tb = np.where(rng.uniform(size=n) < 0.5, np.inf, rng.uniform(0.1, 6, n))
    c = math.cos(math.radians(angle))
    vec = lambda x, A, F: A(*(F(np.ascontiguousarray(x[:, k])) for k in range(3)))  # noqa: E731
    got = angular.cone_may_meet(vec(o, Array3f, Float), vec(d, Array3f, Float), Float(0.0),
                                Float(tb.astype(np.float32)), Array3f(*map(float, p)), Array3f(*map(float, axis)),
                                c).numpy()
    t_in, t_out = angular.cone_interval(vec(o, Array3f64, Float64), vec(d, Array3f64, Float64),
                                        Array3f64(*map(float, p)), Array3f64(*map(float, axis)), c, Float64(0.0),
                                        Float64(tb))
    lit = t_out.numpy() > t_in.numpy()
    best, arc = np.empty(n), np.empty(n)
    for i in range(n):
        e_a = hard_rays.unit(o[i] - p)
        e_b = d[i] if np.isinf(tb[i]) else hard_rays.unit(o[i] + tb[i] * d[i] - p)
        om = arc[i] = math.acos(np.clip(e_a @ e_b, -1, 1))
        s = np.linspace(0.0, 1.0, 20001)[:, None]
        dirs = e_a * (1 - s) + e_b * s if om < 1e-9 else \
            (np.sin((1 - s) * om) * e_a + np.sin(s * om) * e_b) / math.sin(om)
        best[i] = np.max(dirs @ axis / np.linalg.norm(dirs, axis=1))
    meets = best >= c - 1e-7
    misses = (best < c - 2 * angular.MEET_SLACK) & (arc < math.pi - 1e-2)
    assert meets.sum() >= 20 and misses.sum() >= 20, (meets.sum(), misses.sum())
    assert np.all(got[meets]) and np.all(got[lit])
    assert not np.any(got[misses]), np.flatnonzero(got & misses)


def test_spot_ray_parallel_to_a_generator_and_tangent():
    """A ray parallel to a cone generator (one root at infinity) and rays tangent to the cone (double
    root): finite, and as the reference."""
    cut = math.radians(20.0)
    gen = np.array([math.sin(cut), 0.0, math.cos(cut)])
    o = np.zeros(3)
    p_in, p_out = np.array([0.5, 0.0, 0.0]), np.array([-0.5, 0.0, 0.0])  # the ray enters / never does
    rows = [(o, gen, p_in), (o, gen, p_out), (o, f32(hard_rays.unit(gen + [0, 1e-6, 0])), p_in)]
    # tangent: a ray in the plane z = 2 touching the cone circle of radius 2 tan(20 deg) at (0, r, 2)
    r = 2.0 * math.tan(cut)
    for eps in (0.0, 1e-4, -1e-4):
        rows.append((np.array([-1.0, r * (1 + eps), 2.0]), np.array([1.0, 0.0, 0.0]), np.zeros(3)))
    for cone in ((20.0, 12.0), (20.0, 20.0)):
        for dbl in (False, True):
            o_, d_, p_ = (np.array([f32(x[k]) for x in rows]) for k in range(3))
            got = dual.evaluate_numpy(o_, d_, 0.0, np.inf, p_, 0.2, 0.1, 2.0, g=0.0,
                                      spot=([[0, 0, 1.0]] * len(rows), *cone), double=dbl)
            ref = np.array([reference.inscatter(o_[i], d_[i], 0.0, np.inf, p_[i], 2.0, f32(0.2), f32(0.1),
                                                spot=([0, 0, 1.0], *cone)) for i in range(len(rows))])
            assert np.all(np.isfinite(got)) and np.all(got >= 0)
            # float32: a tangent ray's lit chord ~ sqrt(penetration) is as ill-conditioned as the
            # rounded direction itself (hard edge: 1.5e-3 at a penetration of 1e-4): compared to the
            # batch's scale; float64 relative to the value
            scale = np.maximum(ref, (1e-3 if dbl else 1.0) * ref.max())
            err = np.abs(got - ref) / scale
            assert err.max() <= (1e-5 if dbl else 1e-3), (cone, dbl, got, ref)


def test_spot_gradients_are_finite_at_degenerate_geometry():
    """Reverse-mode AD through the lit interval, the beam crossings and the falloff: no NaN or inf
    for a ray parallel to a generator, through the apex, exactly along the axis (acos at cos = 1),
    tangent to the cone, or missing it. The core's own terms are not differentiated here (a backward
    pass through inscatter for these 6 rays took 4 minutes on the 2-core machine)."""
    import drjit as dr
    from drjit.llvm.ad import Float, Array3f
    cut, beam = math.radians(20.0), math.radians(12.0)
    gen = [math.sin(cut), 0.0, math.cos(cut)]
    r = 2.0 * math.tan(cut)
    o = Array3f([0, 0, 0, 0, -1, 0], [0, 0, 0, 0, r, 0], [0, 0, 0, 0, 2, 0])
    d = dr.normalize(Array3f([gen[0], 0, 0, 0.3, 1, 1], [0, 0, 0, 0, 0, 0], [gen[2], 1, 1, 1, 0, 0]))
    p = Array3f([0.5, 0, 0, 0.5, 0, 0], [0, 0, 0, 0, 0, 0], [0, 2, -1, 2, 0, 3])
    axis = Array3f(0.0, 0.0, 1.0)
    dr.enable_grad(p, axis)
    ax = dr.normalize(axis)
    geo = dual.Geometry.of(o, d, p)
    t_in, t_out = angular.cone_interval(o, d, p, ax, math.cos(cut), Float(0.0), Float(math.inf), geo=geo)
    xs = [t_in, t_out] + angular.cone_crossings(o, d, p, ax, math.cos(beam), geo=geo)
    total = Float(0.0)
    for x in xs:
        total += dr.select(dr.isfinite(x), x, 0.0)
    # the falloff along the ray (directions from the light), on the axis itself, and opposite to it
    for u in (-3.0, 0.0, 0.5, 3.0, 1e6):
        wl = dr.normalize(u * geo.d - geo.n)
        total += angular.spot_falloff(dr.dot(wl, ax), cut, beam)
    for wl in (ax, -ax):
        total += angular.spot_falloff(dr.dot(wl, ax), cut, beam)
    dr.backward(dr.sum(total))
    vals = [total, *dr.grad(p), *dr.grad(axis)]
    assert all(np.all(np.isfinite(np.asarray(v.numpy()))) for v in vals), vals


def test_spot_short_segment_far_from_the_light():
    """Found by scripts/fuzz.py: segments of length 1e-3 and 3e-5, well inside the cone of a spot 1e5
    away, are lit (float32 and float64 within 1e-4 of the reference). In u = (t - t_h)/h both ends
    round to the same float32 value, so whether the segment is empty is decided on t."""
    cases = [  # (o, d, p, axis, t_a, t_b, sigma_t, sigma_s, I, cone)
        ([-4.985712528, 1.282986879, 0.372981101], [0.853909748, -0.402225681, 0.330231196],
         [-31684.0546875, 83830.15625, -47176.703125], [0.313003629, -0.827667773, 0.465827018],
         27.485061646, 27.486154556, 0.0, 0.047017392, 0.070074908, (20.0, 12.0)),
        ([4.784595013, 2.041006804, -5.917207718], [-0.664688477, -0.216001767, -0.715214978],
         [23426.587890625, -53458.95703125, 97122.1328125], [-0.592503846, 0.580613077, -0.558415353],
         0.0, 2.633076292e-05, 2.723590478e-05, 6.933608802e-06, 0.349783897, (45.0, 45.0)),
    ]
    for o, d, p, ax, t_a, t_b, st, ss, I, cone in cases:
        o, d, p, ax = f32(o), f32(d), f32(p), f32(ax)
        t_a, t_b, st, ss, I = (float(f32(x)) for x in (t_a, t_b, st, ss, I))
        ref = reference.inscatter(o, d, t_a, t_b, p, I, st, ss, spot=(ax, *cone))
        for dbl in (False, True):
            got = dual.evaluate_numpy([o], [d], t_a, t_b, [p], st, ss, I, spot=([ax], *cone), double=dbl)[0]
            assert abs(got - ref) <= 1e-4 * ref, (cone, dbl, got, ref)


# ---------------------------------------------------------------------------------------------
# Narrow segments: the light near the ray *line* off the segment, or far from a short segment
# (dual._finalize: closed form, or the Gauss rule in v where the closed form cancels)
# ---------------------------------------------------------------------------------------------

def _batch_errors(p, t_a, t_b, sigma_t, g, double):
    """Relative errors of one batch (camera at 0, ray +z) against the reference at float32 inputs."""
    p, t_a, t_b, sigma_t = (np.atleast_1d(np.asarray(x, dtype=float)) for x in (p, t_a, t_b, sigma_t))
    n = len(p)
    p, t_a, t_b, sigma_t = f32(p), f32(np.broadcast_to(t_a, n)), f32(np.broadcast_to(t_b, n)), f32(sigma_t)
    ss = f32(np.maximum(sigma_t, 1e-3) * 0.5)
    got = dual.evaluate_numpy(np.zeros((n, 3)), np.tile([0.0, 0.0, 1.0], (n, 1)), t_a, t_b, p, sigma_t, ss, 2.0,
                              g=g, double=double)
    ref = np.array([reference.inscatter(np.zeros(3), np.array([0, 0, 1.0]), t_a[i], t_b[i], p[i], 2.0, sigma_t[i],
                                        ss[i], phase=g or None) for i in range(n)])
    assert np.all(np.isfinite(got)) and np.all(got >= 0)
    ok = ref > (1e-300 if double else 1.2e-38)
    return np.abs(got - ref)[ok] / ref[ok]


@pytest.mark.parametrize("g", [0.0, 0.5])
def test_light_behind_camera_near_the_ray_line_sweep(g):
    """The light 1 behind the camera, 0 / 1e-6 / 1e-4 / 1e-2 off the ray line, sigma_t 1e-3 .. 1e3,
    t in [0, 3] and [0, inf) (measured: isotropic <= 8e-7 float32, 2e-10 float64, HG <= 3e-6; a Gauss
    rule in s = 1/(t - t_h) does not resolve e^{-2 sigma_t/s} here and is off by up to 0.3)."""
    hs, sts, tbs = [0.0, 1e-6, 1e-4, 1e-2], [1e-3, 1e-2, 0.1, 1.0, 10.0, 30.0, 100.0, 1e3], [3.0, math.inf]
    grid = [(h, s, tb) for h in hs for s in sts for tb in tbs]
    p = [[h, 0.0, -1.0] for h, _, _ in grid]
    for double in (False, True):
        err = _batch_errors(p, 0.0, [c[2] for c in grid], [c[1] for c in grid], g, double)
        bound = (1e-5 if not double else 1e-9) if g == 0 else 1e-5
        assert len(err) >= 40 and err.max() <= bound, (double, err.max())


@pytest.mark.parametrize("g", [0.0, -0.4])
def test_vacuum_light_on_the_ray_line_batch(g):
    """More than 16 lanes (Dr.Jit's LLVM kernels flush subnormals there): vacuum, the light on or
    1e-9 .. 1e-7 of its distance off the ray line, behind the segment start, t_b finite or inf.
    zeta = 1e-30 (v + i) with v ~ 1e9 lay in special.e1_scaled's former float32 failure band (inf),
    which special._log_arg now rescales (tests/test_special.py::test_e1_scaled_at_the_vacuum_clamp)."""
    n = 40
    p, t_a, t_b = hard_rays.vacuum_on_line_rays(n, seed=5)
    for double in (False, True):
        err = _batch_errors(p, t_a, t_b, np.zeros(n), g, double)
        bound = 1e-5 if not double else (1e-9 if g == 0 else 1e-6)   # HG: the residual fit's degree
        assert len(err) == n and err.max() <= bound, (double, err.max())


def test_narrow_segments_float32_precision():
    """Segments that subtend < 3e-2 of the angle left beyond them (the Gauss rule in v): ahead of a
    light far down the ray, far from the origin (t ~ 700, ulp 6e-5), behind the camera, beside a
    light 1e4 away, starting at the closest point; vacuum to thick. The rule's nodes come from the
    exact segment length and double-precision ends (nodes x = t_h - 1/s rounded to float32 give 7e-4
    at t ~ 700)."""
    cases = [  # (p, t_a, t_b, sigma_t)
        ([1e-3, 0, 700.0], 680.0, 680.01, 0.003), ([1e-3, 0, 700.0], 690.0, 699.0, 0.1),
        ([0.5, 0, 700.0], 0.0, 10.0, 0.0), ([1e-5, 0, 3.0], 0.0, 2.9, 30.0),
        ([1e-3, 0, -5.0], 0.0, 0.1, 3.0), ([0.0, 0, -5.0], 1.0, 1.05, 0.5),
        ([1e4, 0, 0.0], 1e-3, 200.0, 0.0), ([1e4, 0, 0.0], 1e-3, 200.0, 1e-4),
        ([1.0, 0, -1e-6], 0.0, 0.0085, 0.0), ([1.0, 0, -1e-6], 0.0, 0.02, 10.0),
    ]
    for g in (0.0, 0.6):
        err = _batch_errors([c[0] for c in cases], [c[1] for c in cases], [c[2] for c in cases],
                            [c[3] for c in cases], g, False)
        assert len(err) == len(cases) and err.max() <= 1e-5, (g, err.max(), np.argmax(err))


def test_narrow_segments_are_differentiable():
    """Reverse-mode AD through the Gauss rule in v (float64) against central differences of the
    reference, for sigma_t and the light position: narrow segments behind the camera, ahead of the
    light, beside a far light, starting at the closest point."""
    import drjit as dr
    from drjit.llvm.ad import Array3f64, Float64
    rays = [  # (p, t_a, t_b, sigma_t)
        ([1e-3, 0.0, -5.0], 0.0, 0.1, 3.0), ([1e-2, 0.0, 20.0], 0.0, 0.3, 0.3),
        ([100.0, 0.0, 5.0], 0.0, 2.0, 0.3), ([1.0, 0.0, 1.0], 1.0 + 1e-6, 1.01, 0.3)]
    for g in (0.0, 0.4):
        P = Array3f64(*(Float64([r[0][i] for r in rays]) for i in range(3)))
        st = Float64([r[3] for r in rays])
        dr.enable_grad(P, st)
        n = len(rays)
        med = dual.Medium([st], [0.8 * st])
        o, d = Array3f64([0.0] * n, [0.0] * n, [0.0] * n), Array3f64([0.0] * n, [0.0] * n, [1.0] * n)
        ta, tb = Float64([r[1] for r in rays]), Float64([r[2] for r in rays])
        L = dual.inscatter(o, d, ta, tb, P, med, lambda wl, cos: [angular.hg(cos, g) * 10.0], peak_g=g or None)[0]
        dr.backward(dr.sum(L))
        grads = [dr.grad(st).numpy()] + [dr.grad(P)[i].numpy() for i in range(3)]

        def ref(r, dp=(0.0, 0.0, 0.0), dst=0.0):
            return reference.inscatter(np.zeros(3), np.array([0, 0, 1.0]), r[1], r[2], np.add(r[0], dp), 10.0,
                                       r[3] + dst, 0.8 * (r[3] + dst), phase=g or None, rtol=1e-12)

        for i, r in enumerate(rays):
            L0 = ref(r)
            step = 1e-4 * r[3]
            fds = [(ref(r, dst=step) - ref(r, dst=-step)) / (2 * step)]
            hstep = 1e-4 * min(1.0, max(abs(r[0][0]), 1e-3))
            for k in range(3):
                e = np.zeros(3)
                e[k] = hstep
                fds.append((ref(r, dp=e) - ref(r, dp=-e)) / (2 * hstep))
            scales = [r[3]] + [hstep * 1e4] * 3
            for ad_, fd, sc in zip([gr[i] for gr in grads], fds, scales):
                assert np.isfinite(ad_)
                assert abs(ad_ - fd) * sc <= 1e-4 * abs(fd) * sc + 1e-6 * L0, (g, i, ad_, fd)


# ---------------------------------------------------------------------------------------------
# Regressions: the Gauss fallback across a spot beam edge; line terms on short halves in vacuum
# ---------------------------------------------------------------------------------------------

def test_short_fix_splits_at_spot_beam_edges():
    """A far spot (distance ~1e3) whose beam edge (6 deg, cutoff 9 deg) crosses a narrow segment that
    takes the aligned Gauss rule of dual._gauss_rule_v. The rule is composite, split at the beam edges
    (one 6-point rule across the kink of the falloff is 1.6e-3 off, in float32 and float64 alike)."""
    o = f32([0.8426, 0.6428, -0.5350])
    d = np.array([0.1587, 0.5175, -0.8409])
    d = f32(d / np.linalg.norm(d))
    p = f32([213.80, 581.55, -786.15])
    ax = f32(-d / np.linalg.norm(d))
    st, ss = float(f32(2e-3)), float(f32(1.6e-3))
    ref = reference.inscatter(o, d, 0.0, np.inf, p, 1.0, st, ss, phase=0.6, spot=(ax, 9.0, 6.0))
    for dbl, tol in ((False, 2e-5), (True, 1e-10)):
        got = dual.evaluate_numpy([o], [d], 0.0, np.inf, [p], st, ss, 1.0, g=0.6, spot=([ax], 9.0, 6.0),
                                  double=dbl)[0]
        assert abs(got - ref) <= tol * ref, (dbl, got, ref)


def test_line_terms_in_vacuum_like_media_float32():
    """Spot 9/6 lights 1e3..1e5 away (among them scripts/fuzz.py's light at (42334, 89281, 61330)) in
    vacuum-like media, within 1.5e-4 in float32. The line terms on a half just over LINE_MIN are
    differences of endpoint values ~ |ln H| (H clamped at 1e-30 in vacuum) and lose 1.8e-3 in float32
    (3e-4 at sigma_t = 1e-6): halves below the cancellation threshold (dual.LINE_CANCEL) leave all of
    f to the residual."""
    rng = np.random.default_rng(11)
    n = 100
    base = np.array([42334.0, 89281.0, 61330.0])
    for st in (0.0, 1e-12, 1e-6, 1e-3):
        for D in (1e3, 1e4, np.linalg.norm(base)):
            if st * D > 50:   # e^{-2 sigma_t D} below the float32 range: the result underflows to 0
                continue
            o, P, ax, d = hard_rays.far_spot_rays(n, rng, base, D)   # one stream for all (st, D)
            ss = float(f32(0.8 * st if st else 0.5))
            got = dual.evaluate_numpy(o, d, 0.0, np.inf, P, st, ss, 1e6, spot=(ax, 9.0, 6.0))
            ref = np.array([reference.inscatter(o[i], d[i], 0.0, np.inf, P[i], 1e6, float(f32(st)), ss,
                                                spot=(ax[i], 9.0, 6.0)) for i in range(n)])
            m = ref > 1e-36
            assert np.isfinite(got).all() and m.sum() > n // 2
            err = np.abs(got - ref)[m] / ref[m]
            assert err.max() <= 1.5e-4, (st, D, err.max(), np.argmax(err))


def test_spot_apex_grazing_float32_lit_interval():
    """float32 rays passing within 1e-6..1e-4 x distance of a spot's apex, lights 1 .. 1e4 away, hard
    (45/45) and soft (20/12) edges: within 1e-3 in float32 and float64. The cone crossings are solved
    relative to the closest point and the lit interval reaches the core in double precision
    (angular.cone_interval(double=True)); as float32 ray parameters t ~ distance it would be rounded
    by ulp(t) ~ 6e-8 t, i.e. by 6e-8 distance/h in u = (t - t_h)/h: up to 6e-2 at a hard edge."""
    rng = np.random.default_rng(808)
    n = 24
    worst = {}
    for cone in ((45.0, 45.0), (20.0, 12.0)):
        for D in (1.0, 1e2, 1e4):
            # one stream for all (cone, D); finite segments end inside the lit stretch
            o, d, P, ax, t_b, st = hard_rays.apex_grazing_rays(n, rng, D)
            ss, I = 0.5, 3.0
            ref = np.array([reference.inscatter(o[i], d[i], 0.0, t_b[i], P[i], I, float(st[i]), ss,
                                                spot=(ax[i], *cone)) for i in range(n)])
            for dbl in (False, True):
                got = dual.evaluate_numpy(o, d, 0.0, t_b, P, st, ss, I, spot=(ax, *cone), double=dbl)
                assert np.isfinite(got).all() and (got >= 0).all()
                m = ref > 0
                assert m.sum() >= n // 3, (cone, D, m.sum())
                err = np.abs(got - ref)[m] / ref[m]
                worst[cone, D, dbl] = err.max()
    bad = {key: e for key, e in worst.items() if not e <= 1e-3}
    assert not bad, bad
