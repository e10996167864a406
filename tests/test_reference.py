"""Tests of the float64 reference (mitsuba_airlight.reference): golden cases, independent brute force,
closed forms, invariances, edge cases, and the spot falloff against Mitsuba's own ``spot`` emitter."""
from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest
from scipy.integrate import quad
from scipy.optimize import brentq

from mitsuba_airlight import reference as ref
from mitsuba_airlight.reference import (inscatter, inscatter_batch, inscatter_case, phase_hg,
                                        phase_isotropic, phase_rayleigh, spot_falloff)

try:
    from golden import LOCAL_GOLDEN, load_cases, shared_golden_path
except ImportError:  # tests/ collected as a package
    from tests.golden import LOCAL_GOLDEN, load_cases, shared_golden_path

CASES = load_cases()

#: Golden cases whose stored L is off by more than the golden file's stated 1e-12: the narrow spot
#: cones (cutoff 12°, beam 6°, t_max = 6). Five quadratures here agree with each other to ~1e-15 and
#: differ from the stored L by the same amount (equiangular split quad, plain-t scipy quad with and without
#: splits, plain-t mpmath with brentq-located cone crossings): the stored values look under-resolved at the
#: falloff kinks. test_golden_deviations_are_golden_errors re-derives these independently.
GOLDEN_KNOWN_DEVIATIONS = {44: 2.4e-7, 46: 8.5e-8, 48: 2.7e-8}


# ---------------------------------------------------------------------------------------------
# golden file
# ---------------------------------------------------------------------------------------------
def test_golden_copy_matches_shared():
    shared = shared_golden_path()
    if shared is None:
        pytest.skip("no ../shared/golden in this checkout")
    assert json.loads(LOCAL_GOLDEN.read_text()) == json.loads(shared.read_text())


def test_golden_has_49_cases():
    assert len(CASES) == 49
    kinds = {c["kind"] for c in CASES}
    assert {"moderate", "thick", "thin", "near_light", "behind", "short", "hg", "spot"} <= kinds


@pytest.mark.parametrize("i", range(len(CASES)), ids=lambda i: f"{i}-{CASES[i]['kind']}")
def test_golden(i):
    c = CASES[i]
    info = {}
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        L = inscatter_case(c, info=info)
    rel = abs(L - c["L"]) / c["L"]
    assert rel <= GOLDEN_KNOWN_DEVIATIONS.get(i, 1e-9), (L, c["L"], rel)
    assert info["relerr"] < 1e-11


def test_golden_agreement_overall():
    rels = [abs(inscatter_case(c) - c["L"]) / c["L"]
            for i, c in enumerate(CASES) if i not in GOLDEN_KNOWN_DEVIATIONS]
    assert max(rels) < 1e-12


# ---------------------------------------------------------------------------------------------
# independent brute force in the plain ray parameter t
# ---------------------------------------------------------------------------------------------
def _brute_t(o, d, t_min, t_max, light_pos, intensity, sigma_t, sigma_s, g=0.0, spot=None,
             epsrel=1e-13):
    """scipy quad in t with direct geometry (r = |p - x|, μ = dot((p-x)/r, d), textbook HG), split at
    t_h + k h, at optical depths 1..256 past t_min and at the cone crossings (numpy grid + brentq);
    exponent taken relative to c0 = t_min + r(t_min)."""
    o = np.asarray(o, float); d = np.asarray(d, float); d = d / np.linalg.norm(d)
    p = np.asarray(light_pos, float)
    t_h = float((p - o) @ d)
    h = float(np.linalg.norm(p - o - t_h * d))
    c0 = t_min + float(np.linalg.norm(p - o - t_min * d))
    ax = None if spot is None else np.asarray(spot["axis"], float) / np.linalg.norm(spot["axis"])

    def f(t):
        w = p - (o + t * d)
        r = math.sqrt(float(w @ w))
        mu = float(w @ d) / r
        val = (1 - g * g) / (4 * math.pi * (1 + g * g - 2 * g * mu) ** 1.5)
        if ax is not None:
            val *= spot_falloff(float(-(w @ ax)) / r, spot["cutoff"], spot["beam"])
        return sigma_s * intensity * val * math.exp(-sigma_t * (t + r - c0)) / (r * r)

    pts = {t_h + k * h for k in (0, .125, .25, .5, 1, 2, 4, 8, 16, 32, 64)}
    pts |= {t_h - k * h for k in (.125, .25, .5, 1, 2, 4, 8, 16, 32, 64)}
    if sigma_t > 0:
        pts |= {t_min + k / sigma_t for k in (0.25, 1, 4, 16, 64, 256)}
    t_end = t_max if math.isfinite(t_max) else max(pts | {t_min}) + 1.0
    if ax is not None:
        grid = np.linspace(t_min, t_end, 40001)
        x = o + grid[:, None] * d - p
        cp = (x @ ax) / np.linalg.norm(x, axis=1)
        for cc in (math.cos(math.radians(spot["cutoff"])), math.cos(math.radians(spot["beam"]))):
            s = np.sign(cp - cc)
            for k in np.nonzero(s[:-1] != s[1:])[0]:
                def fc(t, cc=cc):
                    xx = o + t * d - p
                    return float(xx @ ax) / np.linalg.norm(xx) - cc
                pts.add(brentq(fc, grid[k], grid[k + 1], xtol=1e-14, rtol=1e-15))
    edges = sorted([t_min] + [q for q in pts if t_min < q < t_end] + [t_end])
    tot = 0.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for a, b in zip(edges[:-1], edges[1:]):
            tot += quad(f, a, b, epsabs=0, epsrel=epsrel, limit=1000)[0]
        if not math.isfinite(t_max):
            tot += quad(f, t_end, math.inf, epsabs=0, epsrel=epsrel, limit=1000)[0]
    return tot * math.exp(-sigma_t * c0)


def _brute_case(c):
    a = ref.case_arguments(c)
    return _brute_t(a["o"], a["d"], a["t_min"], a["t_max"], a["light_pos"], a["intensity"],
                    a["sigma_t"], a["sigma_s"], g=a["phase"], spot=a["spot"])


# one of each kind, plus every HG case with |g| >= 0.9 and every spot case
BRUTE_CASES = sorted({next(i for i, c in enumerate(CASES) if c["kind"] == k)
                      for k in {c["kind"] for c in CASES}}
                     | {i for i, c in enumerate(CASES) if abs(c["g"]) >= 0.9 or "axis" in c["light"]})


@pytest.mark.parametrize("i", BRUTE_CASES, ids=lambda i: f"{i}-{CASES[i]['kind']}")
def test_vs_brute_force_t(i):
    c = CASES[i]
    b = _brute_case(c)
    L = inscatter_case(c)
    assert abs(L - b) <= 1e-11 * b, (L, b)


def test_golden_deviations_are_golden_errors():
    """The stored L of the narrow-cone spot cases deviates; the independent brute force sides with us."""
    for i in GOLDEN_KNOWN_DEVIATIONS:
        c = CASES[i]
        L = inscatter_case(c)
        b = _brute_case(c)
        assert abs(L - b) <= 1e-12 * b
        assert abs(c["L"] - b) > 1e-9 * b  # if this fails, the golden file was fixed: drop the entry


def test_vs_mpmath():
    """A second, unrelated quadrature engine (tanh-sinh, 25 digits) in t, on two cases."""
    import mpmath as mp
    mp.mp.dps = 25
    for i in (0, next(i for i, c in enumerate(CASES) if c["kind"] == "hg" and c["g"] == 0.6)):
        c = CASES[i]
        o = [mp.mpf(x) for x in c["o"]]
        d = [mp.mpf(x) for x in c["d"]]
        p = [mp.mpf(x) for x in c["light"]["pos"]]
        g, st, ss, I = (mp.mpf(c[k]) if k != "I" else mp.mpf(c["light"]["intensity"])
                        for k in ("g", "sigma_t", "sigma_s", "I"))
        nd = mp.sqrt(sum(x * x for x in d))
        d = [x / nd for x in d]

        def f(t):
            w = [p[k] - o[k] - t * d[k] for k in range(3)]
            r2 = sum(x * x for x in w)
            r = mp.sqrt(r2)
            mu = sum(w[k] * d[k] for k in range(3)) / r
            rho = (1 - g * g) / (4 * mp.pi * (1 + g * g - 2 * g * mu) ** mp.mpf(1.5))
            return ss * I * rho * mp.exp(-st * (t + r)) / r2

        t_h = sum((p[k] - o[k]) * d[k] for k in range(3))
        h = mp.sqrt(sum((p[k] - o[k] - t_h * d[k]) ** 2 for k in range(3)))
        t_max = mp.inf if c["t_max"] is None else mp.mpf(c["t_max"])
        pts = [mp.mpf(0)] + [t_h + k * h for k in (-4, -1, 0, 1, 4, 16) if 0 < t_h + k * h < t_max]
        pts = sorted(set(pts)) + [t_max]
        b = float(mp.quad(f, pts))
        assert abs(inscatter_case(c) - b) <= 1e-12 * b


def test_random_configurations_vs_brute_force():
    rng = np.random.default_rng(20240611)
    worst = 0.0
    for k in range(14):
        o = rng.normal(size=3)
        d = rng.normal(size=3); d /= np.linalg.norm(d)
        p = rng.normal(size=3) * 2.0
        st = float(10 ** rng.uniform(-3, 1.2))
        ss = st * rng.uniform(0.1, 1)
        g = float(rng.choice([0.0, 0.5, -0.7, 0.92, -0.95, 0.99]))
        t_max = float(rng.choice([np.inf, rng.uniform(0.1, 8)]))
        spot = None
        if k % 3 == 0:   # aim roughly along the ray so that the cone is crossed
            axis = (o + rng.uniform(0.5, 3) * d) - p + rng.normal(size=3) * 0.2
            cut = float(rng.uniform(5, 60))
            spot = {"axis": axis / np.linalg.norm(axis), "cutoff": cut, "beam": cut * rng.uniform(0, 0.9)}
        L = inscatter(o, d, 0.0, t_max, p, 3.0, st, ss, phase=g, spot=spot)
        b = _brute_t(o, d, 0.0, t_max, p, 3.0, st, ss, g=g, spot=spot)
        if b == 0.0:
            assert L == 0.0
            continue
        worst = max(worst, abs(L - b) / b)
    assert worst < 1e-10, worst


# ---------------------------------------------------------------------------------------------
# closed forms and limits
# ---------------------------------------------------------------------------------------------
def _vacuum_iso(t_a, t_b, t_h, h, ss, I):
    """σs I / (4π h) (θ_b - θ_a), θ = atan((t - t_h)/h), in 40 digits (float64 atan differences near
    ±π/2 cancel catastrophically for tiny h)."""
    import mpmath as mp
    with mp.workdps(40):
        th = lambda t: mp.pi / 2 if t == math.inf else mp.atan((mp.mpf(t) - mp.mpf(t_h)) / mp.mpf(h))
        return float(mp.mpf(ss) * I / (4 * mp.pi * h) * (th(t_b) - th(t_a)))


@pytest.mark.parametrize("seg", [(0, 3), (0, math.inf), (2, 5), (-4, 0.5), (0, 1e-4), (7, 9)])
@pytest.mark.parametrize("h", [1e-6, 0.37, 5.0])
def test_vacuum_limit(seg, h):
    # exactly representable geometry, so that h is exact even for h = 1e-6
    o = np.zeros(3); d = np.array([0.0, 0.0, 1.0])
    t_h = 1.3
    p = np.array([h, 0.0, t_h])
    ex = _vacuum_iso(seg[0], seg[1], t_h, h, 0.2, 3.0)
    L0 = inscatter(o, d, seg[0], seg[1], p, 3.0, 0.0, 0.2)
    assert L0 == pytest.approx(ex, rel=1e-12)
    # sigma_t -> 0 approaches it continuously (first order in sigma_t)
    L1 = inscatter(o, d, seg[0], seg[1], p, 3.0, 1e-9, 0.2)
    assert L1 == pytest.approx(ex, rel=1e-7 * (1 + (seg[1] if math.isfinite(seg[1]) else 0)) + 1e-8)
    assert L1 <= L0


def test_vacuum_hg_closed_form():
    """σt = 0 with HG: in θ the integrand is ρ(μ = -sin θ)/h; ∫ over θ of HG is elementary:
    ∫ (1-g²)/(4π (1+g²+2g sin θ)^{3/2}) dθ checked against a fine trapezoid in θ."""
    o = np.zeros(3); d = np.array([1.0, 0, 0]); p = np.array([2.0, 0.5, 0]); h = 0.5
    for g in (0.3, -0.6, 0.9):
        th = np.linspace(math.atan(-2 / h), math.pi / 2, 400001)
        y = phase_hg(-np.sin(th), g)
        ex = 0.1 * 2.0 / h * np.trapezoid(y, th)
        L = inscatter(o, d, 0, math.inf, p, 2.0, 0.0, 0.1, phase=g)
        assert L == pytest.approx(ex, rel=1e-8)


def test_phase_functions_normalized():
    mu = np.linspace(-1, 1, 200001)
    for g in (0.0, 0.5, -0.8, 0.9):
        assert 2 * math.pi * np.trapezoid(phase_hg(mu, g), mu) == pytest.approx(1, rel=1e-5)
    assert 2 * math.pi * np.trapezoid(phase_rayleigh(mu), mu) == pytest.approx(1, rel=1e-9)
    assert phase_isotropic() * 4 * math.pi == pytest.approx(1)
    # Mitsuba's convention: g > 0 favours mu = dot(dir to light, d) = +1
    assert phase_hg(1.0, 0.5) > phase_hg(-1.0, 0.5)


def test_phase_options_agree():
    c = CASES[0]
    a = ref.case_arguments(c); a.pop("phase")
    iso = inscatter(**a, phase=None)
    assert inscatter(**a, phase="isotropic") == iso
    assert inscatter(**a, phase=0.0) == iso
    assert inscatter(**a, phase=lambda mu: 1 / (4 * math.pi)) == pytest.approx(iso, rel=1e-13)
    hg = inscatter(**a, phase=0.7)
    assert inscatter(**a, phase=("hg", 0.7)) == hg
    assert inscatter(**a, phase=lambda mu: phase_hg(mu, 0.7)) == pytest.approx(hg, rel=1e-10)
    ray = inscatter(**a, phase="rayleigh")
    assert inscatter(**a, phase=phase_rayleigh) == pytest.approx(ray, rel=1e-13)


def test_hg_peaked_limits():
    """|g| -> 1: HG tends to a delta toward the light (g -> 1) or away from it (g -> -1); a ray
    heading away from a light that sits behind the camera sees that light only through g < 0."""
    o = np.zeros(3); d = np.array([1.0, 0, 0]); p = np.array([-1.0, 1e-3, 0])
    for g in (-0.999, -0.9999):
        L = inscatter(o, d, 0, math.inf, p, 1.0, 0.5, 0.5, phase=g)
        b = _brute_t(o, d, 0, math.inf, p, 1.0, 0.5, 0.5, g=g)
        assert L == pytest.approx(b, rel=1e-9)
    p = np.array([3.0, 0.01, 0])
    for g in (0.999, 0.9999):
        L = inscatter(o, d, 0, 10.0, p, 1.0, 0.5, 0.5, phase=g)
        b = _brute_t(o, d, 0, 10.0, p, 1.0, 0.5, 0.5, g=g)
        assert L == pytest.approx(b, rel=1e-9)


# ---------------------------------------------------------------------------------------------
# invariances
# ---------------------------------------------------------------------------------------------
def _rotation(rng):
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


@pytest.mark.parametrize("i", [0, 14, 27, 31, 40, 43, 44])
def test_rigid_motion_invariance(i):
    rng = np.random.default_rng(i)
    c = CASES[i]
    a = ref.case_arguments(c)
    R = _rotation(rng); T = rng.normal(size=3) * 3
    b = dict(a)
    b["o"] = R @ np.asarray(a["o"]) + T
    b["d"] = R @ np.asarray(a["d"])
    b["light_pos"] = R @ np.asarray(a["light_pos"]) + T
    if a["spot"] is not None:
        b["spot"] = dict(a["spot"], axis=R @ np.asarray(a["spot"]["axis"]))
    assert inscatter(**b) == pytest.approx(inscatter(**a), rel=1e-12)


def test_rotation_of_light_about_ray_and_mirror():
    o = np.array([0.1, 0.2, 0.3]); d = np.array([0.0, 0.0, 1.0])
    base = inscatter(o, d, 0, 6, o + [0.8, 0, 2.0], 2.0, 0.4, 0.3, phase=0.6)
    for ang in (0.3, 1.7, math.pi, 4.0):
        p = o + [0.8 * math.cos(ang), 0.8 * math.sin(ang), 2.0]
        assert inscatter(o, d, 0, 6, p, 2.0, 0.4, 0.3, phase=0.6) == pytest.approx(base, rel=1e-12)


@pytest.mark.parametrize("g", [0.0, 0.5, -0.85])
def test_additivity_of_segments(g):
    o = np.zeros(3); d = np.array([0.6, 0.8, 0]); p = np.array([1.0, 2.0, 0.3])
    spot = {"axis": [0.1, -1.0, 0.05], "cutoff": 40.0, "beam": 20.0}
    for sp in (None, spot):
        cuts = [0.0, 0.7, 2.2, 2.21, 5.0, math.inf]
        whole = inscatter(o, d, 0.0, math.inf, p, 1.0, 0.3, 0.2, phase=g, spot=sp)
        parts = sum(inscatter(o, d, a, b, p, 1.0, 0.3, 0.2, phase=g, spot=sp)
                    for a, b in zip(cuts[:-1], cuts[1:]))
        assert parts == pytest.approx(whole, rel=1e-12)


def test_vacuum_reversal_symmetry():
    """σt = 0: the segment seen from its other end (d -> -d) is the same integral with μ -> -μ, g -> -g."""
    o = np.array([0.2, 0.0, -0.4]); d = np.array([0.0, 0.6, 0.8]); p = np.array([0.5, 1.0, 1.0])
    a, b = 0.5, 4.0
    for g in (0.0, 0.4, -0.9):
        L1 = inscatter(o, d, a, b, p, 1.0, 0.0, 0.3, phase=g)
        L2 = inscatter(o + (a + b) * d, -d, a, b, p, 1.0, 0.0, 0.3, phase=-g)
        assert L1 == pytest.approx(L2, rel=1e-12)


@pytest.mark.parametrize("st", [0.5, 20.0, 100.0])
def test_shift_of_camera_and_thick_media(st):
    """L(o, [ta, tb]) = e^{-σt ta} L(o + ta d, [0, tb - ta]): tests log-space handling, down to 1e-280."""
    o = np.zeros(3); d = np.array([1.0, 0, 0])
    ta = 6.3
    p = np.array([ta + 0.4, 0.2, 0.1])
    for tb in (ta + 0.05, ta + 3.0, math.inf):
        L1 = inscatter(o, d, ta, tb, p, 1.0, st, 0.9 * st, phase=0.5)
        L2 = inscatter(o + ta * d, d, 0.0, tb - ta, p, 1.0, st, 0.9 * st, phase=0.5)
        assert L1 > 0
        assert L1 == pytest.approx(L2 * math.exp(-st * ta), rel=1e-11)


def test_thick_medium_optical_depth_1000():
    """σt · distance ~ 1e3, light far ahead and behind: finite, positive, agrees with the brute force."""
    o = np.zeros(3); d = np.array([1.0, 0, 0])
    # optical distance to the light 600, 360, 360 (the result stays above the float64 range floor)
    for p, st, ss in (((20.0, 0.5, 0), 30.0, 25.0), ((-10.0, 2.0, 0.0), 35.0, 30.0),
                      ((0.3, 0.2, 0.0), 1000.0, 900.0)):
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            L = inscatter(o, d, 0, math.inf, p, 10.0, st, ss, phase=0.3)
        b = _brute_t(o, d, 0, math.inf, p, 10.0, st, ss, g=0.3)
        assert 0 < L < math.inf
        assert L == pytest.approx(b, rel=1e-10)


def test_light_behind_camera_no_overflow():
    o = np.zeros(3); d = np.array([1.0, 0, 0])
    p = np.array([-250.0, 1.0, 0.0])          # e^{-σt t_h} = e^{+500} alone would be huge
    L = inscatter(o, d, 0, math.inf, p, 1.0, 2.0, 1.5)
    b = _brute_t(o, d, 0, math.inf, p, 1.0, 2.0, 1.5)
    assert 0 < L < 1e-200
    assert L == pytest.approx(b, rel=1e-10)


# ---------------------------------------------------------------------------------------------
# light on / near the ray line
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("g", [0.0, 0.6])
@pytest.mark.parametrize("st", [0.0, 0.3])
@pytest.mark.parametrize("seg,lx", [((0, 3), 5.0), ((6, math.inf), 5.0), ((6, 9), 5.0),
                                    ((0, math.inf), -2.0)])
def test_light_on_line_outside_segment(seg, lx, st, g):
    o = np.zeros(3); d = np.array([1.0, 0, 0])
    L0 = inscatter(o, d, seg[0], seg[1], (lx, 0, 0), 2.0, st, 0.1, phase=g)
    assert 0 < L0 < math.inf
    # closed form in t: μ = ±1, ρ const; ∫ e^{-σt (t + |t - lx|)} / (t - lx)² dt
    mu = 1.0 if seg[1] <= lx else -1.0   # segment before the light: looking toward it
    rho = phase_hg(mu, g)
    if st == 0:
        a, b = seg
        ex = 0.1 * 2.0 * rho * abs(1 / (a - lx) - (1 / (b - lx) if math.isfinite(b) else 0.0))
        assert L0 == pytest.approx(ex, rel=1e-12)
    # continuity: a light 1e-9 off the line gives the same value
    L1 = inscatter(o, d, seg[0], seg[1], (lx, 1e-9, 0), 2.0, st, 0.1, phase=g)
    assert L1 == pytest.approx(L0, rel=1e-12)
    b = _brute_t(o, d, seg[0], seg[1], (lx, 0, 0), 2.0, st, 0.1, g=g)
    assert L0 == pytest.approx(b, rel=1e-10)


def test_light_on_segment_diverges():
    o = np.zeros(3); d = np.array([1.0, 0, 0])
    assert inscatter(o, d, 0, 10, (5, 0, 0), 1.0, 0.2, 0.1) == math.inf
    assert inscatter(o, d, 5, 10, (5, 0, 0), 1.0, 0.2, 0.1) == math.inf   # endpoint counts
    assert inscatter(o, d, 0, 5, (5, 0, 0), 1.0, 0.2, 0.1) == math.inf
    assert inscatter(o, d, 0, 10, (5, 0, 0), 1.0, 0.2, 0.0) == 0.0        # σs = 0: nothing scatters
    # a spot that does not shine along the line
    sp = {"axis": [0, 1, 0], "cutoff": 30, "beam": 20}
    assert inscatter(o, d, 0, 10, (5, 0, 0), 1.0, 0.2, 0.1, spot=sp) == 0.0
    # light exactly at the camera, ray through it: documented inf, never NaN
    assert inscatter(o, d, 0, math.inf, o, 1.0, 0.2, 0.1) == math.inf
    # near the line the value is large, finite, ~1/h
    v1 = inscatter(o, d, 0, 10, (5, 1e-6, 0), 1.0, 0.0, 0.1)
    v2 = inscatter(o, d, 0, 10, (5, 1e-8, 0), 1.0, 0.0, 0.1)
    assert math.isfinite(v2) and v2 / v1 == pytest.approx(100, rel=1e-6)


def test_empty_and_zero():
    o = np.zeros(3); d = np.array([1.0, 0, 0])
    assert inscatter(o, d, 2.0, 2.0, (1, 1, 0), 1.0, 0.2, 0.1) == 0.0
    assert inscatter(o, d, 0.0, 2.0, (1, 1, 0), 0.0, 0.2, 0.1) == 0.0


# ---------------------------------------------------------------------------------------------
# channels, batch, linearity
# ---------------------------------------------------------------------------------------------
def test_channels_and_batch():
    c = CASES[40]
    a = ref.case_arguments(c)
    st = np.array([0.5, 1.0, 2.0]) * a["sigma_t"]
    ss = np.array([0.4, 1.0, 1.5]) * a["sigma_s"]
    I = np.array([1.0, 2.0, 0.5]) * a["intensity"]
    v = inscatter(**dict(a, sigma_t=st, sigma_s=ss, intensity=I))
    assert v.shape == (3,)
    for k in range(3):
        assert v[k] == inscatter(**dict(a, sigma_t=st[k], sigma_s=ss[k], intensity=I[k]))
    # linear in σs and I
    assert inscatter(**dict(a, sigma_s=2 * a["sigma_s"], intensity=3 * a["intensity"])) \
        == pytest.approx(6 * c["L"], rel=1e-9)
    # batch over rays
    rng = np.random.default_rng(3)
    dirs = rng.normal(size=(5, 3)); dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    tm = np.array([1.0, np.inf, 3.0, 0.5, np.inf])
    B = inscatter_batch(a["o"], dirs, 0.0, tm, a["light_pos"], a["intensity"], a["sigma_t"],
                        a["sigma_s"], phase=a["phase"], spot=a["spot"], rtol=1e-12)
    for k in range(5):
        assert B[k] == inscatter(a["o"], dirs[k], 0.0, tm[k], a["light_pos"], a["intensity"],
                                 a["sigma_t"], a["sigma_s"], phase=a["phase"], spot=a["spot"])
    B3 = inscatter_batch(a["o"], dirs, 0.0, tm, a["light_pos"], I, st, ss, phase=a["phase"])
    assert B3.shape == (5, 3)


# ---------------------------------------------------------------------------------------------
# spot falloff vs Mitsuba
# ---------------------------------------------------------------------------------------------
def test_spot_falloff_shape():
    cut, beam = 30.0, 20.0
    deg = np.array([0, 10, 20, 21, 22.5, 25, 27.5, 29, 30, 31, 90, 180])
    f = spot_falloff(np.cos(np.radians(deg)), cut, beam)
    ex = np.clip((cut - deg) / (cut - beam), 0, 1)
    np.testing.assert_allclose(f, ex, rtol=0, atol=1e-12)
    # hard edge when beam >= cutoff
    assert spot_falloff(math.cos(math.radians(19)), 20, 25) == 1.0
    assert spot_falloff(math.cos(math.radians(21)), 20, 25) == 0.0


@pytest.fixture
def mitsuba_variant():
    import mitsuba as mi
    prev = mi.variant()
    chosen = None
    for v in ("llvm_ad_rgb", "scalar_rgb"):
        try:
            mi.set_variant(v)
            chosen = v
            break
        except Exception:  # pragma: no cover - variant unavailable
            continue
    if chosen is None:
        pytest.fail("neither llvm_ad_rgb nor scalar_rgb is available")
    yield mi
    if prev is not None and prev != mi.variant():
        mi.set_variant(prev)


def _mitsuba_spot_values(mi, pos, axis, cutoff, beam, points, intensity=1.0):
    """Mitsuba's ``intensity × falloff / r²`` at ``points`` (N, 3) from a spot at ``pos`` along ``axis``."""
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    up = np.array([0.0, 0.0, 1.0]) if abs(axis[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    props = {"type": "spot", "cutoff_angle": float(cutoff),
             "intensity": {"type": "rgb", "value": [intensity] * 3},
             "to_world": mi.ScalarTransform4f().look_at(origin=list(map(float, pos)),
                                                        target=list(map(float, pos + axis)),
                                                        up=list(map(float, up)))}
    if beam is not None:
        props["beam_width"] = float(beam)
    em = mi.load_dict(props)
    pts = np.asarray(points, float)
    it = mi.Interaction3f()
    if mi.variant().startswith("scalar"):
        out = []
        for q in pts:
            it.p = mi.Point3f(*map(float, q))
            _, v = em.sample_direction(it, mi.Point2f(0.5, 0.5))
            out.append(float(v[0]))
        return np.array(out)
    it.p = mi.Point3f(*[mi.Float(pts[:, k].astype(np.float32)) for k in range(3)])
    _, v = em.sample_direction(it, mi.Point2f(0.5, 0.5))
    return np.array(v[0], dtype=float)


def test_spot_falloff_vs_mitsuba(mitsuba_variant):
    mi = mitsuba_variant
    pos = np.array([0.0, 0.0, 0.0])
    r = 2.0
    for cutoff, beam in ((30.0, 20.0), (12.0, 6.0), (60.0, 0.0), (20.0, 25.0), (40.0, None)):
        deg = np.linspace(0, 180, 721)
        pts = np.stack([r * np.sin(np.radians(deg)), 0 * deg, r * np.cos(np.radians(deg))], axis=1)
        v = _mitsuba_spot_values(mi, pos, [0, 0, 1], cutoff, beam, pts) * r * r
        b = 0.75 * cutoff if beam is None else beam     # Mitsuba's default beam_width
        ours = spot_falloff(np.cos(np.radians(deg)), cutoff, b)
        # skip float32 rounding right at the edge, and near the axis, where Mitsuba's float32
        # acos(cos) is ill-conditioned (matters only when the transition reaches the axis)
        ok = (np.abs(deg - cutoff) > 0.01) & (deg > 2.0)
        np.testing.assert_allclose(v[ok], ours[ok], rtol=0, atol=3e-6)
        assert np.all(np.abs(v[deg <= 2.0] - ours[deg <= 2.0]) < 1e-4)
        # linear in angle, not smoothstep: at the middle of the transition the value is exactly 1/2
        if b < cutoff:
            mid = 0.5 * (cutoff + b)
            vm = _mitsuba_spot_values(mi, pos, [0, 0, 1], cutoff, beam,
                                      [[math.sin(math.radians(mid + 0.25 * (cutoff - b))), 0,
                                        math.cos(math.radians(mid + 0.25 * (cutoff - b)))]])
            assert vm[0] == pytest.approx(0.25, abs=2e-6)   # smoothstep would give 0.156


def test_spot_along_golden_rays_vs_mitsuba(mitsuba_variant):
    """Axis and direction conventions: Mitsuba's spot evaluated at points of the golden spot rays equals
    intensity × spot_falloff(axis · (x - p)/r) / r², which is what the reference integrates."""
    mi = mitsuba_variant
    for c in CASES:
        L = c["light"]
        if "axis" not in L:
            continue
        o = np.asarray(c["o"]); d = np.asarray(c["d"]); p = np.asarray(L["pos"])
        t = np.linspace(0.0, c["t_max"] or 8.0, 401)
        x = o + t[:, None] * d
        v = _mitsuba_spot_values(mi, p, L["axis"], L["cutoff"], L["beam"], x, L["intensity"])
        w = x - p
        rr = np.linalg.norm(w, axis=1)
        ax = np.asarray(L["axis"]) / np.linalg.norm(L["axis"])
        ours = L["intensity"] * spot_falloff((w @ ax) / rr, L["cutoff"], L["beam"]) / rr ** 2
        assert np.count_nonzero(ours) > 10
        np.testing.assert_allclose(v, ours, rtol=0, atol=1e-5 * ours.max())


def test_spot_crossings_split():
    """A narrow cone crossed by the ray: the result is stable under tiny shifts of the cone (no missed
    kinks) and equals the brute force with brentq-located crossings."""
    o = np.zeros(3); d = np.array([1.0, 0, 0]); p = np.array([2.0, 1.0, 0.0])
    for cut, beam in ((3.0, 1.0), (1.0, 0.999), (0.2, 0.0)):
        sp = {"axis": [0.0, -1.0, 0.0], "cutoff": cut, "beam": beam}
        L = inscatter(o, d, 0, 6.0, p, 5.0, 0.4, 0.3, phase=0.5, spot=sp)
        b = _brute_t(o, d, 0, 6.0, p, 5.0, 0.4, 0.3, g=0.5, spot=sp)
        assert L == pytest.approx(b, rel=1e-10)
