"""Derivatives of airlight renders w.r.t. medium and light parameters (issue 6).

* Core, per ray, float64: ``dual.inscatter`` / ``dual.inscatter_isotropic`` differentiated by Dr.Jit
  (reverse mode; special.py's E1 has analytic derivatives) against central finite differences of the
  independent quadrature reference ``reference.inscatter`` (rtol 1e-12), for sigma_t, sigma_s, the
  intensity, HG g and the light position; including g = ±0.99, sigma_t = 1e-6 and lights 1e-4
  from the ray. Required: 1e-3 relative where the derivative is not tiny.
* Image, float32, 16x16, through ``mi.render(scene, params)``: forward mode (``dr.forward_to``, one
  gradient image per parameter component) against Richardson-extrapolated central differences of
  the render, and reverse mode (``dr.backward``) against forward mode. The sampler is stratified
  without jitter: Mitsuba renders the differential pass with another seed than the primal, and
  only fixed pixel positions make the two passes (and the FD renders) see the same rays.
* Statistics: the image gradient of a fixed linear functional of the image against Mitsuba's own
  ``prbvolpath`` (max_depth 2) over independent seeds (mean and standard error).
"""
import math

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

import mitsuba_airlight
from mitsuba_airlight.core import angular, dual
from mitsuba_airlight.tools import fit
from mitsuba_airlight import reference
from mitsuba_airlight.model.params import matrix_of

mi.set_variant("llvm_ad_rgb")
mitsuba_airlight.register()

from drjit.llvm.ad import Array3f64, Float64  # noqa: E402


# ---------------------------------------------------------------------------------------------
# core, per ray
# ---------------------------------------------------------------------------------------------
def _f64(a):
    return Float64(dual.aligned_buffer(np.asarray(a, dtype=float), np.float64))


def core_gradients(rays, g, isotropic_path=False):
    """Per-ray value and reverse-mode gradients of the float64 core. ``rays``: list of dicts
    (o, d, ta, tb, p, st, ss, I). Every parameter is a per-ray array, so the gradient of the sum of
    the outputs is the per-ray gradient. ``g`` is one value for all rays (its sign and size choose
    the HG peak split, a Python-level decision)."""
    col = lambda k: np.array([r[k] for r in rays], dtype=float)  # noqa: E731
    vec = lambda k: Array3f64(*(_f64(col(k)[:, i]) for i in range(3)))  # noqa: E731
    O, D, P = vec("o"), vec("d"), vec("p")
    st, ss, I, G = _f64(col("st")), _f64(col("ss")), _f64(col("I")), _f64(np.full(len(rays), g))
    ta, tb = _f64(col("ta")), _f64(col("tb"))
    dr.enable_grad(st, ss, I, G, P)
    med = dual.Medium([st], [ss])
    if isotropic_path:
        L = dual.inscatter_isotropic(O, D, ta, tb, P, med, [I])[0]
    else:
        L = dual.inscatter(O, D, ta, tb, P, med, lambda wl, cos: [angular.hg(cos, G) * I],
                           peak_g=G if g != 0 else None)[0]
    dr.backward(dr.sum(L))
    grads = {"sigma_t": dr.grad(st).numpy(), "sigma_s": dr.grad(ss).numpy(), "I": dr.grad(I).numpy(),
             "g": dr.grad(G).numpy(), "p": np.stack([dr.grad(P)[i].numpy() for i in range(3)], 1)}
    return np.asarray(L.numpy()), grads


def ref_value(r, g):
    return reference.inscatter(r["o"], r["d"], r["ta"], r["tb"], r["p"], r["I"], r["st"], r["ss"],
                               phase=g if g != 0 else None, rtol=1e-12)


def ref_fd(r, g, name, comp=None):
    """Central difference of the reference (steps small against every length scale of the ray)."""
    key = {"sigma_t": "st", "sigma_s": "ss", "I": "I"}.get(name)
    h_ray = np.linalg.norm(np.cross(np.subtract(r["p"], r["o"]), r["d"]))

    def f(delta):
        r2, g2 = dict(r), g
        if name == "g":
            g2 = g + delta
        elif name == "p":
            p = list(r["p"])
            p[comp] += delta
            r2["p"] = p
        else:
            r2[key] = r[key] + delta
        return ref_value(r2, g2)

    if name == "g":
        step = 1e-4 * (1 - abs(g))
    elif name == "p":
        step = 1e-4 * min(1.0, h_ray)
    else:
        step = 1e-4 * r[key]
    return (f(step) - f(-step)) / (2 * step)


def random_rays(n, seed, st=0.3, h=None, t_b=None):
    rng = np.random.default_rng(seed)
    rays = []
    for _ in range(n):
        o = rng.normal(size=3)
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        nrm = rng.normal(size=3)
        nrm -= (nrm @ d) * d
        nrm /= np.linalg.norm(nrm)
        t_h = rng.uniform(-1.0, 6.0)
        hh = rng.uniform(0.05, 2.0) if h is None else h
        tb = t_b if t_b is not None else float(rng.choice([np.inf, rng.uniform(1.0, 10.0)]))
        rays.append(dict(o=o.tolist(), d=d.tolist(), ta=0.0, tb=tb, p=(o + t_h * d + hh * nrm).tolist(),
                         st=st, ss=0.8 * st, I=10.0))
    return rays


def _hard_rays(seed):
    """Moderate rays plus the hard cases: thin (sigma_t 1e-6), thick (3), light 1e-4 from the ray."""
    return (random_rays(4, seed) + random_rays(3, seed + 1, st=1e-6) + random_rays(3, seed + 2, st=3.0)
            + random_rays(3, seed + 3, h=1e-4) + random_rays(2, seed + 4, h=1e-4, t_b=math.inf))


CORE_CASES = [  # (label, g, isotropic_path, rays)
    ("isotropic exact path", 0.0, True, _hard_rays(10)),
    ("HG g=0.4", 0.4, False, _hard_rays(20)),
    ("HG g=-0.3", -0.3, False, _hard_rays(30)),
    ("HG g=0.9", 0.9, False, _hard_rays(60) + random_rays(2, 65, st=10.0)),
    ("HG g=0.99", 0.99, False, random_rays(4, 40) + random_rays(2, 41, h=1e-4) + random_rays(2, 42, st=1e-6)),
    ("HG g=0.999", 0.999, False, _hard_rays(80)),
    ("HG g=-0.99", -0.99, False, random_rays(4, 50) + random_rays(2, 51, h=1e-4) + random_rays(2, 52, st=1e-6)),
]


def _check_core(label, g, iso, rays, tol):
    L, gr = core_gradients(rays, g, isotropic_path=iso)
    for name, v in gr.items():
        assert np.all(np.isfinite(v)), f"{label}: non-finite d/d{name}"
    names = ["sigma_t", "sigma_s", "I", "p"] + (["g"] if g != 0 else [])
    worst = {}
    for i, r in enumerate(rays):
        # "not tiny": the derivative moves L by more than 1e-6 of itself over the parameter's scale
        scale = {"sigma_t": r["st"], "sigma_s": r["ss"], "I": r["I"], "g": 1 - abs(g),
                 "p": min(1.0, np.linalg.norm(np.cross(np.subtract(r["p"], r["o"]), r["d"])))}
        for name in names:
            for c in (range(3) if name == "p" else [None]):
                ad = gr[name][i] if c is None else gr[name][i, c]
                fd = ref_fd(r, g, name, c)
                if abs(fd) * scale[name] < 1e-6 * abs(L[i]):
                    assert abs(ad - fd) * scale[name] <= 1e-5 * abs(L[i]) + 1e-300, (label, i, name, c, ad, fd)
                    continue
                e = abs(ad - fd) / abs(fd)
                worst[name] = max(worst.get(name, 0.0), e)
                assert e < tol, f"{label}: ray {i} d/d{name}{'' if c is None else c}: AD {ad!r} FD {fd!r} ({e:.1e})"
    print(label, {k: f"{v:.1e}" for k, v in worst.items()})
    return worst


@pytest.mark.parametrize("label,g,iso,rays", CORE_CASES, ids=[c[0] for c in CORE_CASES])
def test_core_gradients_match_reference_finite_differences(label, g, iso, rays):
    _check_core(label, g, iso, rays, 1e-3)


NARROW_LOBES = {0.9: _hard_rays(60) + random_rays(2, 65, st=10.0), 0.99: _hard_rays(70) + random_rays(2, 75, st=10.0),
                0.999: _hard_rays(80)}


@pytest.mark.parametrize("g", sorted(NARROW_LOBES))
def test_narrow_forward_lobe_gradients_within_1e_5(g):
    """A forward lobe's near half in derivative passes: one rule in u = asinh(v/eps)
    (``dual._sinh_rule_v``) on hard rays (thin, thick up to sigma_t = 10, lights 1e-4 from the ray,
    infinite segments): every derivative within 1e-5 of the reference's central differences
    (measured worst 6.7e-6, d/dp at g = 0.9; the ladder's pieces: 3.1e-4, d/dg at g = 0.999)."""
    _check_core(f"HG g={g}", g, False, NARROW_LOBES[g], 1e-5)


@pytest.mark.parametrize("g", sorted(NARROW_LOBES))
def test_derivative_pass_value_as_accurate_as_the_primal(g):
    """The value a derivative pass integrates (its near half by ``dual._sinh_rule_v``) is no further
    from the float64 quadrature than the primal's (the ladder, or one or two pieces), on the rays
    above: measured 3.2e-7 / 1.2e-6 (g = 0.9), 1.3e-8 / 2.4e-5 (0.99), 1.6e-6 / 7.7e-5 (0.999)."""
    rays = NARROW_LOBES[g]
    ref = np.array([ref_value(r, g) for r in rays])
    L_derivative, _ = core_gradients(rays, g)
    col = lambda k: np.array([r[k] for r in rays], dtype=float)  # noqa: E731
    vec = lambda k: Array3f64(*(_f64(col(k)[:, i]) for i in range(3)))  # noqa: E731
    G, I = _f64(np.full(len(rays), g)), _f64(col("I"))
    L_primal = dual.inscatter(vec("o"), vec("d"), _f64(col("ta")), _f64(col("tb")), vec("p"),
                              dual.Medium([_f64(col("st"))], [_f64(col("ss"))]),
                              lambda wl, cos: [angular.hg(cos, G) * I], peak_g=G)[0].numpy()
    err = lambda L: float(np.max(np.abs(np.asarray(L) - ref) / np.abs(ref)))  # noqa: E731
    assert np.all(ref > 0) and err(L_derivative) <= err(L_primal), (err(L_derivative), err(L_primal))


ALIGNED_RAY = dict(o=[1.0168262786662374, -1.4567682446941592, 0.263589274161203],
                   d=[0.3071531752681009, -0.9415216416381912, 0.13854214250418095], ta=0.0, tb=math.inf,
                   p=[0.8643586235681844, -0.98926697817831, 0.19470880593756723], st=0.3, ss=0.24, I=10.0)


def test_core_gradients_aligned_light_infinite_segment():
    """The light 0.5 behind the camera, 1e-4 off the ray line, t_b = inf (a Gauss rule in
    s = 1/(t - t_h) is off by 1.3e-3 in the primal and 6e-3 in d/d sigma_t here)."""
    t_h = float(np.dot(np.subtract(ALIGNED_RAY["p"], ALIGNED_RAY["o"]), ALIGNED_RAY["d"]))
    h = float(np.linalg.norm(np.cross(np.subtract(ALIGNED_RAY["p"], ALIGNED_RAY["o"]), ALIGNED_RAY["d"])))
    assert t_h < 0 and h < 1e-3 * abs(t_h)   # behind the camera, next to the ray line
    _check_core("aligned, t_b = inf", -0.3, False, [ALIGNED_RAY], 1e-3)


# ---------------------------------------------------------------------------------------------
# image level: forward, reverse, finite differences
# ---------------------------------------------------------------------------------------------
KEYS = {"sigma_t": "fog.sigma_t.value.value", "albedo": "fog.albedo.value.value",
        "g": "fog.phase_function.g", "intensity": "lamp.intensity.value", "position": "lamp.position"}
RES = 16


def _opaque(T, v):
    v = [float(a) for a in np.atleast_1d(v)]
    x = T(*v) if len(v) > 1 else T(v[0])
    dr.make_opaque(x)
    return x


@pytest.fixture(scope="module")
def image_setup():
    """The fit scene (fog box, point light, floor) at 16x16, 1 stratum-centre sample per pixel, with
    HG g = 0.6 (so the peak split is exercised) and a coloured light."""
    xml = fit.demo_scene_xml(res=RES, spp=1, sampler="stratified", g=0.6).replace(
        '<rgb name="intensity" value="30.0"/>', '<rgb name="intensity" value="30, 24, 18"/>')
    scene = mi.load_string(xml)
    params = mi.traverse(scene)
    base = {k: np.atleast_1d(np.asarray(params[key], dtype=float)).ravel() for k, key in KEYS.items()}
    return scene, params, base


def _set(params, values, grad=False):
    for k, key in KEYS.items():
        params[key] = _opaque(type(params[key]), values[k])
        if grad:
            dr.enable_grad(params[key])
    params.update()


def _tangents(params, base, which=None, comp=0):
    for k, key in KEYS.items():
        t = np.zeros(len(base[k]))
        if k == which:
            t[comp] = 1.0
        dr.set_grad(params[key], _opaque(type(params[key]), t))


def _forward(scene, params, base, which, comp):
    _tangents(params, base, which, comp)
    img = mi.render(scene, params, spp=1)
    dr.forward_to(img)
    return np.asarray(dr.grad(img), dtype=np.float64)


def _render(scene, params, values):
    _set(params, values)
    return np.asarray(mi.render(scene, spp=1), dtype=np.float64)


def _fd(scene, params, base, which, comp, step, levels=4):
    """Per-pixel finite-difference derivative with an error estimate: Richardson-extrapolated central
    differences R_j at steps step * 2^j (j < levels, renders shared), and per pixel the R_j that
    agrees best with R_{j+1} (small steps for pixels where the render curves fast, e.g. next to the
    light; large ones where float32 rounding of the render would dominate)."""
    cache = {}

    def f(m):
        if m not in cache:
            v = {k: a.copy() for k, a in base.items()}
            v[which][comp] += m * step
            cache[m] = _render(scene, params, v)
        return cache[m]

    D = [(f(2 ** j) - f(-2 ** j)) / (2 * step * 2 ** j) for j in range(levels + 1)]
    R = np.array([(4 * D[j] - D[j + 1]) / 3 for j in range(levels)])
    E = np.abs(R[1:] - R[:-1])
    j = np.argmin(E, axis=0)[None]
    return np.take_along_axis(R[:-1], j, 0)[0], np.take_along_axis(E, j, 0)[0]


FD_STEPS = {"sigma_t": 0.005, "albedo": 0.005, "g": 0.0025, "intensity": 0.005, "position": 1e-3}


def test_image_gradients_forward_reverse_and_finite_differences(image_setup):
    scene, params, base = image_setup
    rng = np.random.default_rng(7)
    W = rng.uniform(0.0, 1.0, (RES, RES, 3)).astype(np.float32)
    try:
        _set(params, base, grad=True)
        img = mi.render(scene, params, spp=1)
        dr.backward(dr.sum(img * mi.TensorXf(W), axis=None))
        rev = {k: np.atleast_1d(np.asarray(dr.grad(params[key]), dtype=float)).ravel()
               for k, key in KEYS.items()}
        fwd = {}
        for k in KEYS:
            for c in range(len(base[k])):
                fwd[(k, c)] = _forward(scene, params, base, k, c)
    finally:
        for key in KEYS.values():
            dr.disable_grad(params[key])
        params.update()
    primal = _render(scene, params, base)
    report = {}
    for (k, c), gi in fwd.items():
        assert np.all(np.isfinite(gi)), (k, c)
        # reverse == forward (the same derivative, contracted with W)
        dot = float(np.sum(gi * W))
        assert abs(rev[k][c] - dot) <= 1e-4 * max(abs(dot), 1e-3 * np.sum(np.abs(gi) * W)), (k, c, rev[k][c], dot)
        # forward == finite differences of the render, pixel by pixel where not tiny
        step = FD_STEPS[k] * (abs(base[k][c]) if k not in ("g", "position") else 1.0)
        D, _ = _fd(scene, params, base, k, c, step)
        big = np.abs(D) > 1e-2 * np.abs(D).max()   # "not tiny"
        # where float32 finite differences can resolve 1e-3: the float32 render of a pixel wobbles by
        # ~2.5e-6 of its value as a parameter moves (measured on a pixel-centre ray of this scene),
        # so the FD reference is good to ~2.5e-6 |L| / (|D| span); over the largest FD span that is
        # < 2.5e-4 where the parameter moves the pixel by >= 1 % (elsewhere it reached 7e-4..5e-3
        # relative whatever the step, for a derivative that float64 AD and FD agree on to 3e-7)
        span = step * 2 ** 4
        resolved = big & (np.abs(D) * span >= 1e-2 * np.abs(primal))
        err_all = np.abs(gi - D)[big] / np.abs(D)[big]
        err = np.abs(gi - D)[resolved] / np.abs(D)[resolved]
        within = float(np.mean(err < 1e-3))
        report[f"{k}[{c}]"] = (float(err_all.max()), within, int(resolved.sum()), int(big.sum()))
        # 1e-3 on >= 99 % of the resolved pixels, 3e-3 on every pixel that is not tiny
        assert resolved.sum() >= 0.2 * big.sum(), (k, c, int(resolved.sum()), int(big.sum()))
        assert within >= 0.99 and err_all.max() < 3e-3, \
            f"d image/d {k}[{c}]: {100 * within:.1f} % of pixels within 1e-3, max rel. error {err_all.max():.2e}"
    _set(params, base)
    print({k: f"max {v[0]:.1e}, {100 * v[1]:.1f} % of {v[2]} resolved px ({v[3]} not tiny) < 1e-3"
           for k, v in report.items()})


@pytest.mark.parametrize("case", ["sigma_t=1e-6", "light 1e-4 from a pixel ray"])
def test_image_gradients_finite_in_hard_cases(image_setup, case):
    scene, params, base = image_setup
    v = {k: a.copy() for k, a in base.items()}
    if case == "sigma_t=1e-6":
        v["sigma_t"][:] = 1e-6
    else:
        # the ray through the centre of pixel (5, 9) of the 16x16 film, and the light 1e-4 off it
        sensor = scene.sensors()[0]
        ray, _ = sensor.sample_ray(0.0, 0.5, mi.Point2f((9 + 0.5) / RES, (5 + 0.5) / RES), mi.Point2f(0.5))
        o, d = np.array(ray.o).ravel(), np.array(ray.d).ravel()
        perp = np.cross(d, [0.0, 1.0, 0.0])
        v["position"] = o + 3.0 * d + 1e-4 * perp / np.linalg.norm(perp)
    rng = np.random.default_rng(3)
    W = rng.uniform(0.0, 1.0, (RES, RES, 3)).astype(np.float32)
    try:
        _set(params, v, grad=True)
        img = mi.render(scene, params, spp=1)
        assert np.all(np.isfinite(np.asarray(img)))
        dr.backward(dr.sum(img * mi.TensorXf(W), axis=None))
        rev = {k: np.asarray(dr.grad(params[key]), dtype=float) for k, key in KEYS.items()}
        base_v = {k: a.copy() for k, a in v.items()}
        fwd = _forward(scene, params, base_v, "sigma_t", 0)
    finally:
        for key in KEYS.values():
            dr.disable_grad(params[key])
        _set(params, base)
    for k, gr in rev.items():
        assert np.all(np.isfinite(gr)), (case, k, gr)
    assert np.all(np.isfinite(fwd))
    assert abs(float(np.sum(fwd * W)) - float(np.ravel(rev["sigma_t"])[0])) <= \
        1e-4 * float(np.sum(np.abs(fwd) * W)) + 1e-6


# ---------------------------------------------------------------------------------------------
# statistics: airlight's gradient == prbvolpath's (Mitsuba's own) in expectation
# ---------------------------------------------------------------------------------------------
FIT_KEYS = ["fog.sigma_t.value.value", "fog.albedo.value.value", "fog.phase_function.g"]


def _functional_weights():
    """Fixed positive weights of the functional J = sum W * image, zero on the 5x5 pixels around
    the light's image: the pixel containing a point light integrates L ~ 1/h over its area, a
    heavy-tailed Monte Carlo estimate for every integrator (it would dominate J's noise)."""
    W = np.random.default_rng(11).uniform(0.5, 1.0, (RES, RES, 3)).astype(np.float32)
    W[4:9, 9:14] = 0.0
    return W


def _gradient_of_functional(integrator, spp, seed, W, sampler="independent", sigma_t=fit.DEMO["sigma_t"]):
    scene = mi.load_string(fit.demo_scene_xml(res=RES, spp=spp, integrator=integrator, sampler=sampler,
                                              sigma_t=sigma_t))
    params = mi.traverse(scene)
    for k in FIT_KEYS:
        dr.enable_grad(params[k])
    params.update()
    img = mi.render(scene, params, spp=spp, seed=seed)
    J = dr.sum(img * mi.TensorXf(W), axis=None)
    dr.backward(J)
    # colour parameters are grey: the derivative along (1, 1, 1)
    return np.array([float(np.sum(np.asarray(dr.grad(params[k])))) for k in FIT_KEYS])


def _functional(integrator, spp, seed, W, sigma_t):
    scene = mi.load_string(fit.demo_scene_xml(res=RES, spp=spp, integrator=integrator, sigma_t=sigma_t))
    return float(np.sum(np.asarray(mi.render(scene, spp=spp, seed=seed)) * W))


@pytest.fixture(scope="module")
def statistics():
    W = _functional_weights()
    air = _gradient_of_functional("airlight", 4, 0, W, sampler="stratified")
    prb = np.array([_gradient_of_functional("prbvolpath", 128, 2000 + s, W) for s in range(8)])
    return W, air, prb


def test_image_gradient_matches_prbvolpath_statistically(statistics):
    """albedo and g: airlight (4 stratum centres per pixel, deterministic) against the mean of 8
    prbvolpath runs (128 spp each, independent seeds); 4 standard errors (t, 7 degrees of freedom:
    P(|t| > 4) ~ 0.5 %), plus 0.5 % for airlight's pixel integration by 4 points."""
    W, air, prb = statistics
    m, se = prb.mean(0), prb.std(0, ddof=1) / np.sqrt(len(prb))
    print("airlight", air, "prbvolpath", m, "+-", se, "z", (m - air) / se)
    for i, name in ((1, "albedo"), (2, "g")):
        assert se[i] < 0.02 * abs(air[i]), f"{name}: prbvolpath noise too large for the check"
        assert abs(m[i] - air[i]) < 4 * se[i] + 5e-3 * abs(air[i]), \
            f"d J/d {name}: airlight {air[i]:.5g}, prbvolpath {m[i]:.5g} +- {se[i]:.2g}"


def test_sigma_t_gradient_matches_volpath_finite_differences(statistics):
    """sigma_t: against central differences (+-5 %) of volpath renders (common random numbers per
    seed), since prbvolpath's sigma_t gradient is biased (next test)."""
    W, air, _ = statistics
    st = fit.DEMO["sigma_t"]
    fd = np.array([(_functional("volpath", 1024, s, W, st * 1.05) - _functional("volpath", 1024, s, W, st * 0.95))
                   / (0.1 * st) for s in range(4)])
    m, se = fd.mean(), fd.std(ddof=1) / np.sqrt(len(fd))
    print("airlight", air[0], "volpath FD", m, "+-", se)
    # the +-5 % difference quotient's own truncation error is ~0.1 % here (airlight's FD vs AD)
    assert abs(m - air[0]) < 4 * se + 5e-3 * abs(air[0]), (air[0], m, se)


@pytest.mark.xfail(strict=True, reason="Mitsuba 3.9.1 prbvolpath: a homogeneous medium's sampling "
                   "and transmittance use dr::detach(combined_extinction), so the attenuation's "
                   "dependence on sigma_t is not differentiated (its d/d sigma_t has the wrong sign here)")
def test_prbvolpath_sigma_t_gradient(statistics):
    W, air, prb = statistics
    m, se = prb[:, 0].mean(), prb[:, 0].std(ddof=1) / np.sqrt(len(prb))
    assert abs(m - air[0]) < 4 * se + 5e-3 * abs(air[0]), (air[0], m, se)


# ---------------------------------------------------------------------------------------------
# the integrator's own render_forward / render_backward against Mitsuba's default
# ---------------------------------------------------------------------------------------------
def _through_the_render(integ, scene, params, grad_in, sensor, seed, spp):
    """What Mitsuba's default derivative passes compute (its ``Integrator::render_backward`` and
    ``render_forward``): AD through a whole render, the film included. (Called as
    ``mi.SamplingIntegrator.render_backward(integ, ...)``, Mitsuba dispatches to the integrator's
    own Python override: not a reference.) Returns the reverse pass's contraction with ``grad_in``
    as an image whose adjoint is set (the caller traverses), or the render (the caller
    propagates a tangent)."""
    with dr.resume_grad():
        img = integ.render(scene, sensor, seed, spp)
    return img if grad_in is None else img * grad_in


@pytest.mark.parametrize("rfilter", ["gaussian", "box"])
def test_own_derivative_passes_match_mitsuba_default(rfilter):
    """AnalyticBase.render_forward/render_backward skip Mitsuba's second primal evaluation (they
    differentiate the splat of a stand-in and the radiance apart; reverse mode defers the lights it
    integrates on compacted rays, :meth:`AnalyticBase._backward_lights`). They must give what AD
    through a full re-render and the film gives, also with a filter whose footprint covers several
    pixels."""
    xml = fit.demo_scene_xml(res=12, spp=4, sampler="stratified", g=0.6).replace(
        '<rfilter type="box"/>', f'<rfilter type="{rfilter}"/>')
    scene = mi.load_string(xml)
    integ = scene.integrator()
    params = mi.traverse(scene)
    keys = [KEYS[k] for k in ("sigma_t", "albedo", "g", "intensity")]
    rng = np.random.default_rng(3)
    grad_in = mi.TensorXf(rng.uniform(-1, 1, (12, 12, 3)).astype(np.float32))

    def backward_through(integ, scene, params, grad_in, sensor, seed, spp):
        dr.backward(dr.sum(_through_the_render(integ, scene, params, grad_in, sensor, seed, spp), axis=None))

    def forward_through(integ, scene, params, sensor, seed, spp):
        img = _through_the_render(integ, scene, params, None, sensor, seed, spp)
        dr.forward_to(img)
        return dr.grad(img)

    got = {}
    for name, backward, forward in (("own", type(integ).render_backward, type(integ).render_forward),
                                    ("mitsuba", backward_through, forward_through)):
        for _ in range(2):      # (the second call replays the reverse pass)
            for k in keys:
                dr.enable_grad(params[k])
            params.update()
            backward(integ, scene, params, grad_in, 0, 5, 4)
            rev = [np.asarray(dr.grad(params[k]), dtype=float).ravel() for k in keys]
            for k in keys:
                dr.disable_grad(params[k])
            params.update()
        p = params[KEYS["sigma_t"]]
        dr.enable_grad(p)
        params.update()
        dr.set_grad(p, type(p)(1.0, 0.5, 0.25))
        fwd = np.asarray(forward(integ, scene, params, 0, 5, 4), dtype=float)
        dr.disable_grad(p)
        params.update()
        got[name] = (rev, fwd)
    assert integ.backward_recordings() >= 1 and integ.backward_unfrozen_because is None
    for a, b, k in zip(got["own"][0], got["mitsuba"][0], keys):
        assert np.all(np.abs(b) > 0), k
        np.testing.assert_allclose(a, b, rtol=2e-5, err_msg=k)
    fa, fb = got["own"][1], got["mitsuba"][1]
    assert np.abs(fb).max() > 0
    np.testing.assert_allclose(fa, fb, rtol=2e-5, atol=2e-6 * np.abs(fb).max())


# ---------------------------------------------------------------------------------------------
# the reverse pass's kernels (issue 15): one adjoint kernel, no reduction per use of a parameter
# ---------------------------------------------------------------------------------------------
def _backward_kernels(scene, params, keys, n_rays):
    """The kernels ``dr.backward`` launches (Dr.Jit kernel history, second call: cached), as
    (operation counts of the JIT kernels over >= n_rays lanes, the reductions over n_rays lanes: one
    per camera sample, as an arithmetic broadcast's adjoint makes them; the film's adjoint reduces
    over pixels x channels), and the gradients."""
    rng = np.random.default_rng(5)
    w, h = scene.sensors()[0].film().size()
    W = mi.TensorXf(rng.uniform(0.0, 1.0, (h, w, 3)).astype(np.float32))
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        for _ in range(2):
            for k in keys:
                dr.enable_grad(params[k])
            params.update()
            img = mi.render(scene, params, spp=1)
            loss = dr.sum(img * W, axis=None)
            dr.eval(loss)
            dr.sync_thread()
            dr.kernel_history()
            dr.backward(loss)
            grads = [dr.grad(params[k]) for k in keys]
            dr.eval([matrix_of(g) for g in grads])
            dr.sync_thread()
            hist = dr.kernel_history()
            for k in keys:
                dr.disable_grad(params[k])
            params.update()
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    jit = [e["operation_count"] for e in hist if e["type"] == dr.KernelType.JIT and e["size"] >= n_rays]
    reductions = [e for e in hist if e["type"] == dr.KernelType.BlockReduce and e["size"] == n_rays]
    return jit, reductions, [np.asarray(matrix_of(g), dtype=float).ravel() for g in grads]


def _halo(res=RES):
    """scenes/hg_halo.xml (camera in the fog, HG g = 0.9, a point light; no surfaces) at res x res."""
    from pathlib import Path
    from mitsuba_airlight.tools.render import load_scene
    return load_scene(Path(__file__).resolve().parent.parent / "scenes" / "hg_halo.xml", spp=1, res=(res, res))


def test_reverse_pass_is_one_adjoint_kernel():
    """Width-1 parameters widened by scene.broadcast (HG g, the light's intensity and position):
    their gathers' adjoints are scatter-adds into stand-in leaves (``broadcast.deferred``), so the
    radiance's adjoint is one kernel, not one per place where the traversal met a width-1 value
    derived from a parameter (which split it, each part recomputing the radiance); the gradients
    are those of a plain traversal (tests above: reverse = forward, own passes = Mitsuba's)."""
    from mitsuba_airlight.model.scene import broadcast
    scene = _halo()
    params = mi.traverse(scene)
    keys = [KEYS[k] for k in ("g", "intensity", "position")]
    jit, reductions, grads = _backward_kernels(scene, params, keys, RES * RES)
    assert not reductions, f"{len(reductions)} reductions over the ray width in dr.backward"
    big = [n for n in jit if n > 2000]      # the film's adjoint kernels have < 1000 operations
    assert len(big) == 1, f"the adjoint took {len(big)} kernels of {big} operations"
    assert all(np.all(np.isfinite(g)) and np.any(g != 0) for g in grads)
    assert broadcast.deferred is None       # (only set while render_backward traces the radiance)


def test_spot_reverse_pass_scatters_no_radiance_value():
    """A spot light's radiance is integrated on the compacted lanes its cone reaches and scattered
    back (``airlight._add_light``). In dr.backward only its derivatives are used, so the scatter
    carries a zero value with the radiance's derivatives: one kernel of the radiance over the lit
    lanes (its adjoint), not a forward-only kernel that computes the radiance to scatter it first
    (scenes/spot_floor.xml: 18k operations of 40k); the gradients are those of the render (tests
    above and tests/test_light_paths.py::test_sigma_t_gradient_through_the_camera_transmittance)."""
    from pathlib import Path
    from mitsuba_airlight.tools.render import load_scene
    scene = load_scene(Path(__file__).resolve().parent.parent / "scenes" / "spot_floor.xml", spp=1, res=(RES, RES))
    params = mi.traverse(scene)
    keys = [KEYS[k] for k in ("sigma_t", "albedo", "g")] + [k for k in params.keys() if k.endswith("intensity.value")]
    jit, _, grads = _backward_kernels(scene, params, keys, 1)
    big = [n for n in jit if n > 5000]      # the film's, the surface's and the compaction's are smaller
    assert len(big) == 1, f"the lit lanes' radiance took {len(big)} kernels of {big} operations"
    assert all(np.all(np.isfinite(g)) and np.any(g != 0) for g in grads)


def test_spot_pose_reverse_mode_matches_finite_differences():
    """A spot's ``to_world`` differentiated in reverse mode. Mitsuba hands it over as an
    ``mi.AffineTransform4f``, not a Dr.Jit array: the model must still see that a gradient is
    tracked (``scene.tracks_gradients``), or the lights take the symbolic light loop, whose reverse
    pass Dr.Jit refuses (``LoopOp::backward(): ... requires a 'max_iterations' hint``). d loss / d
    (the translation's x and z, the matrix's last column) against Richardson-extrapolated central
    differences of the render, scenes/spot_floor.xml at 16x16 with one stratum-centre sample per
    pixel: within 1e-3 of the larger component (measured: 2e-4 of it). The pose is widened once
    for the rays' geometry and cone interval: about as many reductions over the rays in dr.backward as
    with the albedo alone."""
    from pathlib import Path
    scene = mi.load_file(str(Path(__file__).resolve().parent.parent / "scenes" / "spot_floor.xml"),
                         res_x=RES, res_y=RES, spp=1)
    cam = scene.sensors()[0]
    cam_params = mi.traverse(cam)
    sensor = mi.load_dict({"type": "perspective", "fov": float(np.ravel(cam_params["x_fov"])[0]),
                           "to_world": mi.ScalarTransform4f(np.array(cam_params["to_world"].matrix, dtype=float).reshape(4, 4)),
                           "medium": cam.get_medium(),
                           "film": {"type": "hdrfilm", "width": RES, "height": RES, "rfilter": {"type": "box"}},
                           "sampler": {"type": "stratified", "sample_count": 1, "jitter": False}})
    params = mi.traverse(scene)
    key = "spot.to_world"
    base = np.array(params[key].matrix, dtype=float).reshape(4, 4)
    W = mi.TensorXf(np.random.default_rng(11).uniform(0.0, 1.0, (RES, RES, 3)).astype(np.float32))

    def put(m):
        params[key] = mi.AffineTransform4f(mi.Matrix4f(m))
        params.update()

    def loss(img):
        return dr.sum(img * W, axis=None)
    try:
        put(base)
        dr.enable_grad(params[key])
        params.update()
        dr.backward(loss(mi.render(scene, params, sensor=sensor, spp=1, seed=0)))
        g = np.array(dr.grad(params[key]).matrix, dtype=float).reshape(4, 4)
        dr.disable_grad(params[key])
        fd = []
        for row in (0, 2):
            d = {}
            for h in (0.0025, 0.005):       # (steps of 0.01 and more cross the cone's kinks: 1e-2 off)
                m_up, m_dn = base.copy(), base.copy()
                m_up[row, 3] += h
                m_dn[row, 3] -= h
                put(m_up)
                up = float(np.asarray(loss(mi.render(scene, sensor=sensor, spp=1, seed=0))).ravel()[0])
                put(m_dn)
                dn = float(np.asarray(loss(mi.render(scene, sensor=sensor, spp=1, seed=0))).ravel()[0])
                d[h] = (up - dn) / (2 * h)
            fd.append((4 * d[0.0025] - d[0.005]) / 3)
    finally:
        put(base)
    ad = np.array([g[0, 3], g[2, 3]])
    fd = np.array(fd)
    print("spot translation d loss: AD", ad, "FD", fd)
    assert np.all(np.isfinite(ad)) and np.abs(fd).max() > 0
    assert np.abs(ad - fd).max() <= 1e-3 * np.abs(fd).max(), (ad, fd)
    # the pose widened once for the rays' geometry and cone interval (LightModel.wide_position,
    # wide_cone): about as many reductions over the rays as the albedo's (4 against 3; 10 before)
    jit_t, red_t, _ = _backward_kernels(scene, params, [key], RES * RES)
    albedo = [k for k in params.keys() if k.endswith("albedo.value.value")]
    jit_a, red_a, _ = _backward_kernels(scene, params, albedo, RES * RES)
    assert len(red_t) <= len(red_a) + 2, (len(red_t), len(red_a))


def test_shadowed_light_position_widened_once():
    """A light integrated on its own compacted lanes (the lighthouse's ship lamp: closed-form shadows
    of the scene's convex shapes) uses its position in the rays' geometry, its cone interval and
    its shadow intervals; each use of the width-1 value was a reduction kernel of its own in reverse
    mode. Widened once (``LightModel.wide_position``), differentiating the position launches about
    as many kernels in dr.backward as differentiating the albedo (21 against 20 at 16x16; 115
    before), and the gradient is the same."""
    from pathlib import Path
    from mitsuba_airlight.tools.render import load_scene
    scene = load_scene(Path(__file__).resolve().parent.parent / "scenes" / "lighthouse.xml", spp=1, res=(RES, RES))
    params = mi.traverse(scene)
    jit_p, red_p, (g,) = _backward_kernels(scene, params, ["ship.position"], RES * RES)
    jit_a, red_a, _ = _backward_kernels(scene, params, ["fog.albedo.value.value"], RES * RES)
    assert len(jit_p) <= len(jit_a) + 5, (len(jit_p), len(jit_a))
    assert len(red_p) <= len(red_a) + 12, (len(red_p), len(red_a))
    assert np.all(np.isfinite(g)) and np.any(g != 0)


def test_reverse_pass_medium_coefficients_not_reduced_per_use():
    scene = _halo()
    params = mi.traverse(scene)
    keys = [KEYS[k] for k in ("sigma_t", "albedo")]
    jit, reductions, grads = _backward_kernels(scene, params, keys, RES * RES)
    assert not reductions, f"{len(reductions)} reductions over the ray width in dr.backward"


def test_grey_sigma_t_differentiated_integrates_once(monkeypatch):
    """A grey σ_t differentiated per channel (its channels equal in value) takes the grey closed form
    once plus a first-order term per channel (``dual._linearized``): every parameter's gradient in
    reverse mode and the σ_t tangent in forward mode equal those of the per-channel path (the
    channels integrated one by one) to 2e-5, with fewer operations in the kernels of dr.backward
    (hg_halo at 16x16: 21k against 33k, the film's adjoint included). The per-channel path is what the model takes once the channels
    differ, so it is forced here by reporting them unequal."""
    from mitsuba_airlight.model import scene as scene_model
    scene = _halo()
    params = mi.traverse(scene)
    keys = [KEYS[k] for k in ("sigma_t", "albedo", "g", "intensity", "position")]
    assert len(set(np.ravel(params[KEYS["sigma_t"]]))) == 1

    def run():
        jit, _, grads = _backward_kernels(scene, params, keys, RES * RES)
        st = params[KEYS["sigma_t"]]
        dr.enable_grad(st)
        params.update()
        dr.set_grad(st, mi.Color3f(0.0, 1.0, 0.0))
        img = mi.render(scene, params, spp=1)
        dr.forward_to(img)
        tangent = np.asarray(dr.grad(img), dtype=float)
        dr.disable_grad(st)
        params.update()
        return sum(jit), [np.ravel(np.asarray(g, dtype=float)) for g in grads], tangent

    ops_once, grads_once, tan_once = run()
    monkeypatch.setattr(scene_model.MediumModel, "grey_valued", lambda self: False)
    ops_each, grads_each, tan_each = run()
    for k, a, b in zip(keys, grads_once, grads_each):
        assert np.all(np.isfinite(a)) and np.abs(a - b).max() <= 2e-5 * np.abs(b).max(), (k, a, b)
    assert np.abs(grads_once[0]).min() > 0          # every channel's σ_t gradient is there
    assert np.abs(tan_once - tan_each).max() <= 2e-5 * np.abs(tan_each).max()
    assert np.abs(tan_once[..., 1]).max() > 0 and np.abs(tan_once[..., 0]).max() == 0
    assert ops_once * 1.3 < ops_each, (ops_once, ops_each)


def test_shapeless_scene_derivative_passes_trace_no_bounded_stage(monkeypatch):
    """A scene without shapes passes t = inf as a literal (``common.FOLD_UNBOUNDED``): its derivative
    passes trace none of what only bounded segments need (the far end's E1 terms, the cancellation
    test and its rule: ``dual._never``), and its gradients over every parameter equal those of the
    same render with t traced as a value (which traces them all) to 1e-5."""
    from mitsuba_airlight.integrators import common
    scene = _halo()
    params = mi.traverse(scene)
    keys = [KEYS[k] for k in ("sigma_t", "albedo", "g", "intensity", "position")]
    calls = []
    for name in ("_fallback", "_cancellation", "_gauss_rule_v"):
        real = getattr(dual, name)
        monkeypatch.setattr(dual, name, lambda *a, _real=real, _name=name, **k: calls.append(_name) or _real(*a, **k))
    ops_folded, _, grads_folded = _backward_kernels(scene, params, keys, RES * RES)
    assert calls == [], calls
    monkeypatch.setattr(common, "FOLD_UNBOUNDED", False)
    ops_traced, _, grads_traced = _backward_kernels(scene, params, keys, RES * RES)
    assert "_fallback" in calls                     # (the unfolded trace takes them)
    for k, a, b in zip(keys, grads_folded, grads_traced):
        a, b = np.ravel(np.asarray(a, dtype=float)), np.ravel(np.asarray(b, dtype=float))
        assert np.all(np.isfinite(a)) and np.abs(a - b).max() <= 1e-5 * np.abs(b).max(), (k, a, b)
    assert sum(ops_folded) < sum(ops_traced), (ops_folded, ops_traced)
