"""The analytic core (mitsuba_airlight.dual / angular) against the independent float64 reference.

float32 results are compared with the reference evaluated at the float32-rounded inputs the kernel
actually sees (positions, directions, coefficients): rounding the *inputs* alone moves L by up to
1.5e-4 for a light 1e-4 from the ray (L ~ 1/h), which no formula can undo. The float64 run of the
same Dr.Jit code separates formula error from float32 rounding.
"""
import math

import mpmath as mp
import numpy as np
import pytest

from mitsuba_airlight import angular, dual, reference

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
    """The reference at the float32-rounded inputs."""
    args = reference.case_arguments(c)
    for k in ("o", "d", "light_pos", "intensity", "sigma_t", "sigma_s"):
        args[k] = f32(args[k])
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
    bound = 1e-3 if abs(c["g"]) <= 0.9 else 1e-2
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
    o, d, p, tb = random_rays(64, seed=3)
    spot = None if g else (np.array([0.0, -1.0, 0.0]), 40.0, 25.0)
    a = dual.evaluate_numpy(o, d, 0.0, tb, p, 0.5, 0.4, 2.0, g=g, spot=spot, reduced=True)
    b = dual.evaluate_numpy(o, d, 0.0, tb, p, 0.5, 0.4, 2.0, g=g, spot=spot, reduced=False)
    lit = b > 1e-6 * b.max()
    assert np.max(np.abs(a - b)[lit] / b[lit]) < 2e-6


# ---------------------------------------------------------------------------------------------
# Random rays: many in one kernel, against the reference
# ---------------------------------------------------------------------------------------------

def random_rays(n, seed, behind=False):
    rng = np.random.default_rng(seed)
    o = rng.uniform(-2, 2, (n, 3))
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    p = np.array([0.3, -0.2, 0.5])
    tb = np.where(rng.uniform(size=n) < 0.5, np.inf, rng.uniform(0.5, 10, n))
    return f32(o), f32(d), p, tb


@pytest.mark.parametrize("g", [0.0, 0.3, -0.6, 0.9, -0.9, 0.99])
@pytest.mark.parametrize("sigma_t", [0.05, 1.0, 8.0])
def test_random_rays_hg(g, sigma_t):
    n = 40
    o, d, p, tb = random_rays(n, seed=int(1000 * g + 10 * sigma_t) % 2**31)
    got = dual.evaluate_numpy(o, d, 0.0, tb, p, sigma_t, 0.7 * sigma_t, 3.0, g=g)
    ref = np.array([reference.inscatter(o[i], d[i], 0.0, tb[i], p, 3.0, f32(sigma_t), f32(0.7 * sigma_t),
                                        phase=g) for i in range(n)])
    err = np.abs(got - ref) / ref
    bound = 1e-4 if g == 0 else (1e-3 if abs(g) <= 0.9 else 1e-2)
    assert np.all(np.isfinite(got)) and np.all(got >= 0)
    assert err.max() <= bound, (err.max(), np.argmax(err))


def test_random_rays_spot_cone_edges():
    """Rays through a narrow spot cone, many of them grazing its edges."""
    n = 60
    rng = np.random.default_rng(7)
    p = np.array([0.0, 2.0, 0.0])
    axis = np.array([0.0, -1.0, 0.0])
    o = f32(np.column_stack([rng.uniform(-3, 3, n), rng.uniform(-1, 1, n), np.full(n, 4.0)]))
    tgt = np.column_stack([rng.uniform(-1.5, 1.5, n), rng.uniform(-1, 1.5, n), np.zeros(n)])
    d = tgt - o
    d = f32(d / np.linalg.norm(d, axis=1, keepdims=True))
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
        exact = mp.quad(lambda t: mp.exp(-x * (t + 1)) * mp.polyval(list(coef), t), [-1, 0, 1])
        assert abs(approx - float(exact)) <= 1e-9 * (abs(float(exact)) + 1e-3 * math.exp(-2 * x)), x


def test_grey_and_chromatic_paths_agree():
    """Three equal channels through the per-channel path give the grey path's answer."""
    import drjit as dr
    from drjit.llvm.ad import Float, Array3f
    o, d, p = Array3f(0, 0, 0), Array3f(0, 0, 1), Array3f(0.3, 0.1, 2.0)
    st, ss = Float(0.4), Float(0.3)
    fn = lambda wl, mu: [angular.hg(mu, 0.5) * 2.0] * 3  # noqa: E731
    grey = dual.inscatter(o, d, Float(0), Float(math.inf), p, dual.Medium([st], [ss] * 3), fn, peak_g=0.5)
    chrom = dual.inscatter(o, d, Float(0), Float(math.inf), p, dual.Medium([st] * 3, [ss] * 3), fn, peak_g=0.5)
    for a, b in zip(grey, chrom):
        assert dr.allclose(a, b, rtol=1e-6)
