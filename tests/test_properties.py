"""Property-based tests (hypothesis) of the analytic core in float32 and of the ``airlight`` integrator.

Every example is ONE Dr.Jit call on a batch of rays (kernel compilation dominates otherwise): per-ray
values (geometry, medium, intensity, spot axis) are arrays, and so is the HG ``g`` (an opaque array of
size 1, as the integrator passes it). Only the spot cone angles are Python floats (they choose the
kernel's structure): a few fixed combinations. Inputs are copied into 64-byte aligned buffers first:
Dr.Jit maps numpy memory without copying and bakes its alignment (``align 1`` or ``align 64``) into the
kernel, so unaligned numpy inputs make the kernel hash, and a recompilation, depend on malloc
(see :func:`core`).

Properties
----------
* every output is finite and >= 0, for every ray drawn (the degenerate ones included: light behind the
  camera, on the ray, at the camera; rays of length 0 … inf; coordinates up to 1e5);
* a ray of length 0 gives exactly 0;
* agreement with the float64 reference (:mod:`mitsuba_airlight.reference`, at the float32-rounded
  inputs, the HG ``g`` included) within the documented bounds: isotropic 1e-4, HG ``|g| <= 0.9``
  2e-4, ``|g| <= 0.99`` 1e-3 (no bound beyond: finiteness only), spot 1e-3 (or the HG bound, if
  larger). Exclusions (:func:`mitsuba_airlight.reference.rays.excluded`): the reference is not a
  normal float32 (below 1.18e-38, above 3.4e38 or infinite: the light lies on the closed segment and
  the integral diverges), or the light is within the core's documented floor of the segment (h < 2 ×
  ``H_EPS`` × distance with ``t_a <= t_h <= t_b``: the core then returns a large finite value by design);
* with σ_s held fixed, radiance never increases when σ_t grows (up to the documented relative accuracy);
* symmetric configurations give the same result: mirroring the whole configuration in a coordinate
  plane, permuting the coordinate axes (both exact in floating point), and mirroring the light across
  the ray.

Runtime: about a minute on 2 cores (examples are bounded, ``derandomize=True``, no example database).
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, given, note, settings
from hypothesis import strategies as st

from mitsuba_airlight.core import dual
from mitsuba_airlight.reference import rays as hard_rays
from mitsuba_airlight.reference.rays import FLT_MAX, FLT_MIN, case_reference, excluded, geometry, hg_bound

# no shrinking: a failing batch is reported through its worst ray (the assertion message); shrinking a
# batch of rays through the float64 reference takes many minutes. Minimal examples of the failures
# found so far are the named regression tests at the end of this file.
SETTINGS = dict(derandomize=True, database=None, deadline=None, print_blob=False,
                phases=[Phase.explicit, Phase.generate],
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                       HealthCheck.filter_too_much])

f32 = lambda x: np.asarray(x, dtype=np.float32).astype(float)  # noqa: E731


# ---------------------------------------------------------------------------------------------
# The core on numpy batches: dual.evaluate_numpy (aligned input buffers, opaque g: kernels are shared
# between calls), at the product's default degree unless given
# ---------------------------------------------------------------------------------------------
def core(o, d, t_a, t_b, p, sigma_t, sigma_s, intensity, g=0.0, spot=None, double=False, degree=None):
    return dual.evaluate_numpy(o, d, t_a, t_b, p, sigma_t, sigma_s, intensity, g=g, spot=spot,
                               double=double, degree=degree)


# ---------------------------------------------------------------------------------------------
# Strategies: a batch of rays = arrays (float32-representable values); the classes and their ranges
# are those of mitsuba_airlight.reference.rays (mixed_rays, which scripts/fuzz.py draws)
# ---------------------------------------------------------------------------------------------
def log_uniform(lo_exp, hi_exp):
    return st.floats(lo_exp, hi_exp).map(lambda e: 10.0 ** e)


def unit_vector():
    return st.tuples(*[st.floats(-1, 1)] * 3).filter(lambda v: np.linalg.norm(v) > 0.05).map(
        lambda v: tuple(f32(np.asarray(v) / np.linalg.norm(v))))


def _perp(d, a):
    """A unit vector perpendicular to ``d`` (in the plane of ``d`` and ``a``, if possible)."""
    d = np.asarray(d, float)
    a = np.asarray(a, float)
    e = a - (a @ d) * d
    if np.linalg.norm(e) < 1e-3:
        e = np.cross(d, [1.0, 0, 0] if abs(d[0]) < 0.9 else [0, 1.0, 0])
    return e / np.linalg.norm(e)


@st.composite
def ray_case(draw, spot=False):
    """One ray of the classes of :func:`mitsuba_airlight.reference.rays.mixed_rays` (its constants):
    camera ``o`` (near the origin or up to 1e5 away), direction, light (one of ``LIGHT_PLACEMENTS``: in
    front, behind the camera, on the ray line, 10^-8..1 of its distance from it, at the camera, up to 1e5
    away), segment [t_a, t_b] (length 0 … inf), medium (σ_t 0 … 1e3, albedo 0 … 1), intensity."""
    far_o = draw(st.integers(0, 4)) == 0
    R = hard_rays.CAMERA_FAR if far_o else hard_rays.CAMERA_NEAR
    o = np.array(draw(st.tuples(*[st.floats(-R, R)] * 3)))
    d = np.array(draw(unit_vector()))
    n = _perp(d, draw(unit_vector()))
    mode = draw(st.sampled_from(hard_rays.LIGHT_PLACEMENTS))
    t_h = draw(st.one_of(st.floats(*hard_rays.T_H_RANGE), log_uniform(*hard_rays.T_H_EXP)))
    if mode == "free":
        p = o + t_h * d + draw(log_uniform(*hard_rays.H_FREE_EXP)) * n
    elif mode == "behind":
        p = o - abs(t_h) * d + draw(log_uniform(*hard_rays.H_BEHIND_EXP)) * n
    elif mode == "on_ray":
        p = o + t_h * d
    elif mode == "near_ray":
        p = o + t_h * d + draw(log_uniform(*hard_rays.H_NEAR_EXP)) * max(abs(t_h), 1e-3) * n
    elif mode == "at_camera":
        p = o.copy()
    else:  # far
        p = o + np.array(draw(st.tuples(*[st.floats(-hard_rays.FAR_LIGHT, hard_rays.FAR_LIGHT)] * 3)))
    t_a = draw(st.one_of(st.just(0.0), st.just(0.0), st.floats(*hard_rays.T_A_RANGE),
                         log_uniform(*hard_rays.T_A_EXP)))
    length = draw(st.one_of(st.just(0.0), log_uniform(*hard_rays.LENGTH_EXP), st.just(math.inf),
                            st.just(math.inf)))
    t_a = float(f32(t_a))
    t_b = float(f32(t_a + length))
    sigma_t = draw(st.one_of(st.just(0.0), log_uniform(*hard_rays.SIGMA_T_EXP)))
    albedo = draw(st.one_of(st.just(1.0), st.floats(0, 1)))
    sigma_s = albedo * (sigma_t if sigma_t > 0 else 0.1)
    I = draw(log_uniform(*hard_rays.INTENSITY_EXP))
    case = dict(o=f32(o), d=np.asarray(d), p=f32(p), t_a=t_a, t_b=t_b, sigma_t=float(f32(sigma_t)),
                sigma_s=float(f32(sigma_s)), I=float(f32(I)), mode=mode)
    if spot:
        # the axis: toward a point of the ray (often lit), or anywhere
        if draw(st.booleans()):
            tgt = o + draw(st.floats(0, hard_rays.AXIS_TARGET)) * d - p
            if np.linalg.norm(tgt) < 1e-6:
                tgt = np.asarray(d)
            ax = tgt / np.linalg.norm(tgt)
        else:
            ax = np.asarray(draw(unit_vector()))
        case["axis"] = f32(ax / np.linalg.norm(ax))
    return case


def batch(spot=False, min_size=1, max_size=48):
    return st.lists(ray_case(spot=spot), min_size=min_size, max_size=max_size)


def columns(cases):
    c = {k: np.array([x[k] for x in cases]) for k in ("o", "d", "p", "t_a", "t_b", "sigma_t", "sigma_s", "I")}
    if "axis" in cases[0]:
        c["axis"] = np.array([x["axis"] for x in cases])
    return c


def run_core(cases, g=0.0, cone=None, **kw):
    c = columns(cases)
    spot = None if cone is None else (c["axis"], cone[0], cone[1])
    return core(c["o"], c["d"], c["t_a"], c["t_b"], c["p"], c["sigma_t"], c["sigma_s"], c["I"], g=g,
                spot=spot, **kw)


def check_batch(cases, got, g=0.0, cone=None, bound=None):
    """Finite, >= 0, zero-length rays exactly 0, and agreement with the reference within ``bound``.
    Returns the number of rays compared."""
    bad = [i for i, v in enumerate(got) if not (np.isfinite(v) and v >= 0)]
    assert not bad, f"non-finite or negative output {got[bad[0]]!r} for {cases[bad[0]]}"
    for c, v in zip(cases, got):
        if c["t_b"] == c["t_a"]:
            assert v == 0.0, f"zero-length ray gave {v!r}: {c}"
    if bound is None:
        return 0
    worst, compared = (0.0, None, None, None), 0
    for c, v in zip(cases, got):
        ref = case_reference(c, g, cone)
        if excluded(c, ref):
            continue
        compared += 1
        if ref == 0.0:
            assert v <= 1e-30, f"reference 0, core {v!r}: {c}"
            continue
        err = abs(v - ref) / ref
        if err > worst[0]:
            worst = (err, c, v, ref)
    note(f"compared {compared}/{len(cases)}; worst {worst[0]:.3g}")
    assert worst[0] <= bound, (f"relative error {worst[0]:.3g} > {bound:g} (g={g}, cone={cone}): core "
                               f"{worst[2]!r}, reference {worst[3]!r}, geometry (t_h, h, dist) = "
                               f"{geometry(worst[1])}, case {worst[1]}")
    return compared


# ---------------------------------------------------------------------------------------------
# Core: finiteness and agreement with the reference
# ---------------------------------------------------------------------------------------------
@settings(max_examples=25, **SETTINGS)
@given(batch())
def test_core_isotropic_float32(cases):
    check_batch(cases, run_core(cases), bound=1e-4)


@settings(max_examples=25, **SETTINGS)
@given(st.one_of(st.floats(-0.999, 0.999), st.sampled_from([0.9, -0.9, 0.99, -0.99, 0.999, -0.999])),
       batch())
def test_core_hg_float32(g, cases):
    if g == 0.0:
        g = 0.25
    bound = hg_bound(g)
    g = float(f32(g))   # the g the float32 kernel sees (the reference gets the same)
    check_batch(cases, run_core(cases, g=g), g=g, bound=bound)


CONES = [(20.0, 12.0), (9.0, 6.0), (45.0, 45.0), (80.0, 30.0)]


@settings(max_examples=20, **SETTINGS)
@given(st.sampled_from(CONES), st.sampled_from([0.0, 0.6, -0.5, 0.9]), batch(spot=True))
def test_core_spot_float32(cone, g, cases):
    b = max(1e-3, hg_bound(g))
    g = float(f32(g))
    check_batch(cases, run_core(cases, g=g, cone=cone), g=g, cone=cone, bound=b)


# ---------------------------------------------------------------------------------------------
# Core: monotone in sigma_t, symmetric configurations
# ---------------------------------------------------------------------------------------------
def _well_scaled(x):
    return np.isfinite(x) & (x > 1e8 * FLT_MIN) & (x < FLT_MAX)


@settings(max_examples=20, **SETTINGS)
@given(st.sampled_from([0.0, 0.5, -0.8]), batch(),
       st.lists(st.one_of(st.floats(1.0, 2.0), log_uniform(0, 3)), min_size=48, max_size=48))
def test_core_radiance_never_increases_with_sigma_t(g, cases, factors):
    """σ_s fixed, σ_t → k σ_t (k >= 1; σ_t = 0 → k - 1): every factor e^{-σ_t (t + r)} shrinks. Checked
    to the documented relative accuracy (float32 results may wobble by that much)."""
    grown = []
    for c, k in zip(cases, factors):
        st2 = float(f32(c["sigma_t"] * k if c["sigma_t"] > 0 else k - 1.0))
        grown.append(dict(c, sigma_t=max(st2, c["sigma_t"])))
    both = run_core(cases + grown, g=g)
    a, b = both[:len(cases)], both[len(cases):]
    tol = 2 * hg_bound(g)
    fin = np.isfinite(both) & (both >= 0)
    j = int(np.argmin(fin))
    assert fin.all(), f"non-finite or negative output {both[j]!r} for {(cases + grown)[j]}"
    ok = (b <= a * (1 + tol)) | ~_well_scaled(a)
    i = int(np.argmin(ok)) if not ok.all() else None
    assert ok.all(), (f"radiance grew with sigma_t: {a[i]!r} -> {b[i]!r} (sigma_t {cases[i]['sigma_t']} -> "
                      f"{grown[i]['sigma_t']}, g={g}): {cases[i]}")


def _mirror(c, perm, signs):
    out = dict(c)
    for k in ("o", "d", "p", "axis"):
        if k in c:
            out[k] = np.asarray(c[k])[list(perm)] * np.asarray(signs)
    return out


@settings(max_examples=15, **SETTINGS)
@given(st.sampled_from([(0.0, None), (0.7, None), (-0.6, None), (0.3, (20.0, 12.0))]),
       st.permutations([0, 1, 2]), st.tuples(*[st.sampled_from([1.0, -1.0])] * 3), batch(spot=True))
def test_core_symmetric_configurations_agree(setup, perm, signs, cases):
    """Permuting the coordinate axes and mirroring in coordinate planes (exact in floating point)
    maps a configuration onto one with the same radiance."""
    g, cone = setup
    sym = [_mirror(c, perm, signs) for c in cases]
    both = run_core(cases + sym, g=g, cone=cone)
    a, b = both[:len(cases)], both[len(cases):]
    fin = np.isfinite(both) & (both >= 0)
    j = int(np.argmin(fin))
    assert fin.all(), f"non-finite or negative output {both[j]!r} for {(cases + sym)[j]}"
    tol = 2 * max(hg_bound(g), 1e-3 if cone else 0.0)
    scale = np.maximum(a, b)
    ok = (np.abs(a - b) <= tol * scale) | ~(_well_scaled(a) & _well_scaled(b))
    i = int(np.argmin(ok)) if not ok.all() else None
    assert ok.all(), f"asymmetric: {a[i]!r} vs {b[i]!r} (perm {perm}, signs {signs}, g={g}): {cases[i]}"


# ---------------------------------------------------------------------------------------------
# The integrator: Mitsuba's own plugins (HG phase, point/spot emitters), per-ray through sample()
# ---------------------------------------------------------------------------------------------
_SCENES = {}


def _scene(kind):
    """One scene per kind (its parameters are changed through mi.traverse with opaque values, so the
    traced kernels are reused): 'point_iso', 'point_hg', 'spot_hg' (cone 20/12 deg)."""
    import mitsuba as mi
    from mitsuba_airlight.tools.render import ensure_variant
    ensure_variant("llvm_ad_rgb")
    if kind in _SCENES:
        return _SCENES[kind]
    med = {"type": "homogeneous", "id": "fog", "sigma_t": {"type": "rgb", "value": [0.5, 0.5, 0.5]},
           "albedo": {"type": "rgb", "value": [0.8, 0.8, 0.8]}}
    if kind != "point_iso":
        med["phase"] = {"type": "hg", "g": 0.3}
    if kind.startswith("spot"):
        light = {"type": "spot", "cutoff_angle": 20.0, "beam_width": 12.0,
                 "intensity": {"type": "rgb", "value": [1.0, 1.0, 1.0]},
                 "to_world": mi.ScalarTransform4f().look_at([0, 0, 0], [0, 0, 1], [0, 1, 0])}
    else:
        light = {"type": "point", "position": [0, 0, 3], "intensity": {"type": "rgb", "value": [1.0, 1.0, 1.0]}}
    scene = mi.load_dict({"type": "scene", "integrator": {"type": "airlight"},
                          "sensor": {"type": "perspective", "medium": med,
                                     "film": {"type": "hdrfilm", "width": 4, "height": 4},
                                     "sampler": {"type": "independent", "sample_count": 1}},
                          "light": light})
    _SCENES[kind] = scene
    return scene


def _opaque(mi_type, *vals):
    import drjit as dr
    v = mi_type(*[float(x) for x in vals])
    dr.make_opaque(v)
    return v


def run_integrator(kind, cases, light_pos, sigma_t_rgb, albedo, g, axis=None):
    """Radiance (N, 3) of the airlight integrator's ``sample()`` for rays (o, d) of ``cases``."""
    import drjit as dr
    import mitsuba as mi
    scene = _scene(kind)
    params = mi.traverse(scene)
    params["sensor.medium.sigma_t.value.value"] = _opaque(mi.Color3f, *sigma_t_rgb)
    params["sensor.medium.albedo.value.value"] = _opaque(mi.Color3f, *([albedo] * 3))
    if "sensor.medium.phase_function.g" in params:
        params["sensor.medium.phase_function.g"] = _opaque(mi.Float, g)
    if kind.startswith("spot"):
        z = np.asarray(axis, float)
        x = np.cross([0.0, 1.0, 0.0] if abs(z[1]) < 0.9 else [1.0, 0.0, 0.0], z)
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        M = np.eye(4)
        M[:3, 0], M[:3, 1], M[:3, 2], M[:3, 3] = x, y, z, light_pos
        T = mi.Transform4f(mi.Matrix4f(M.astype(np.float32)))
        dr.make_opaque(T)
        params["light.to_world"] = T
    else:
        params["light.position"] = _opaque(mi.Point3f, *light_pos)
    params.update()
    c = columns(cases)
    o = mi.Point3f(*[mi.Float(dual.aligned_buffer(c["o"][:, k], np.float32)) for k in range(3)])
    d = mi.Vector3f(*[mi.Float(dual.aligned_buffer(c["d"][:, k], np.float32)) for k in range(3)])
    ray = mi.Ray3f(o, d)
    sampler = mi.load_dict({"type": "independent"})
    sampler.seed(0, len(cases))
    L, _, _ = scene.integrator().sample(scene, sampler, ray, scene.sensors()[0].get_medium())
    dr.eval(L)
    return np.asarray(L, dtype=float).T.reshape(len(cases), 3)


@st.composite
def integrator_example(draw, spot=False):
    P = np.asarray(f32(draw(st.tuples(*[st.floats(-1e4, 1e4)] * 3))))
    cases = draw(st.lists(ray_case(spot=spot), min_size=1, max_size=24))
    rays = []
    for c in cases:   # move every configuration so that its light sits at P
        rays.append(dict(c, o=f32(np.asarray(c["o"]) - c["p"] + P), p=P, t_a=0.0, t_b=math.inf))
    st0 = draw(st.one_of(st.just(0.0), log_uniform(-5, 2.5)))
    chroma = draw(st.sampled_from([(1.0, 1.0, 1.0), (0.5, 1.0, 2.0)]))
    sigma_t = tuple(float(f32(st0 * k)) for k in chroma)
    albedo = float(f32(draw(st.floats(0, 1))))
    g = draw(st.one_of(st.floats(-0.9, 0.9), st.sampled_from([0.0, 0.9, -0.9])))
    axis = None
    if spot:
        axis = np.asarray(draw(unit_vector()))
        for r in rays:
            r["axis"] = f32(axis)
    return P, rays, sigma_t, albedo, float(f32(g)), axis


def _check_integrator(kind, ex, cone=None):
    P, rays, sigma_t, albedo, g, axis = ex
    if kind == "point_iso":
        g = 0.0
    L = run_integrator(kind, rays, P, sigma_t, albedo, g, axis)
    bad = np.flatnonzero(~(np.isfinite(L) & (L >= 0)).all(axis=1))
    assert not bad.size, (f"integrator ({kind}, g={g}, sigma_t={sigma_t}, albedo={albedo}): output "
                          f"{L[bad[0]]} for ray {rays[bad[0]]}")
    bound = max(hg_bound(g), 1e-3 if cone else 0.0)
    worst = (0.0, None)
    for i, r in enumerate(rays):
        for ch in range(3):
            sst = float(f32(sigma_t[ch]))
            case = dict(r, sigma_t=sst, sigma_s=float(f32(np.float32(albedo) * np.float32(sst))), I=1.0)
            ref = case_reference(case, g, cone)
            if excluded(case, ref):
                continue
            if ref == 0.0:
                assert L[i, ch] <= 1e-30
                continue
            err = abs(L[i, ch] - ref) / ref
            if err > worst[0]:
                worst = (err, (i, ch, L[i, ch], ref, case))
    assert worst[0] <= bound, f"integrator ({kind}, g={g}) relative error {worst[0]:.3g} > {bound}: {worst[1]}"


@settings(max_examples=12, **SETTINGS)
@given(integrator_example())
def test_integrator_point_isotropic(ex):
    _check_integrator("point_iso", ex)


@settings(max_examples=12, **SETTINGS)
@given(integrator_example())
def test_integrator_point_hg(ex):
    _check_integrator("point_hg", ex)


@settings(max_examples=10, **SETTINGS)
@given(integrator_example(spot=True))
def test_integrator_spot_hg(ex):
    _check_integrator("spot_hg", ex, cone=(20.0, 12.0))


# ---------------------------------------------------------------------------------------------
# Minimal failing examples found by the properties above (regressions for the core). All are fixed
# (FIXED). A new one that cannot be fixed at once goes into its own strict-xfail test next to
# test_fixed_failing_example, until dual.py is fixed.
# ---------------------------------------------------------------------------------------------
def _one(o, d, p, t_a, t_b, sigma_t, sigma_s, I=1.0):
    c = dict(o=f32(o), d=f32(d), p=f32(p), t_a=float(f32(t_a)), t_b=float(f32(t_b)),
             sigma_t=float(f32(sigma_t)), sigma_s=float(f32(sigma_s)), I=float(f32(I)))
    return c


#: failures the properties found that are fixed now: plain regression tests
FIXED = {
    # zero-length segment starting at the light: _gauss_rule_v adds weight 0 x f/r^2 with r = 0 -> NaN
    "zero_length_at_light": (_one([0, 0, 0], [0, 0, 1], [0, 0, 0], 0.0, 0.0, 1.0, 1.0), 0.0, "finite"),
    "zero_length_at_light_hg": (_one([0, 0, 0], [0, 0, 1], [0, 0, 2], 2.0, 2.0, 1.0, 1.0), 0.5, "finite"),
    # far from the origin, light at the camera, segment starting 1e-3 past it: _gauss_rule_v evaluates
    # x = o + t d in absolute float32 coordinates (rounds to o), r = 0 -> inf
    "far_from_origin_light_at_camera": (_one([1e5, 0, 0], [1, 0, 0], [1e5, 0, 0], 1e-3, 1.0, 0.5, 0.5),
                                        0.0, "finite"),
    # vacuum, light 35 away from a segment of length 1 it almost faces: the endpoint terms (both
    # ~ -pi/2) cancel; float32 loses ~4 digits (fixed: ALIGNED is now a subtended angle, 1e-2)
    "small_subtended_angle": (_one([0, 0, 0], [0, 0, 1], [0.01, 0, 2.72], 0.0, 0.24, 0.0, 0.1), 0.0, 1e-4),
    # light 6.7e-6 off the ray, 1.3e-7 before the segment end: t_h is rounded to float32 (ulp 6e-8)
    # before t - t_h is formed in float32
    "light_at_segment_end_t_h_rounding": (
        _one([-5.94885397, -2.07831812, 1.23516247e-17], [0.95493096, 0.0, 0.296828],
             [-4.99392509, -2.07831717, 0.29683426], 0.0, 1.0, 3.7350711822509766, 3.150428056716919), 0.0, 1e-4),
    # light at the camera (on the segment: documented as large and finite), vacuum, HG: negative
    "light_at_camera_hg_vacuum_negative": (_one([0, 0, 0], [0, 0, 1], [0, 0, 0], 0.0, 0.0122, 0.0, 0.1), 0.3,
                                           "finite"),
    # HG, light behind the camera (far half starting at v_f > 3): the far Bessel piece was empty
    # (v_top = max(v_f, V_CAP)), errors up to 0.5 in float64 too; fixed in 741e377 (v_top <= 3 v_f)
    "far_half_beyond_v_cap_backward": (_one([0, 0, 0], [0, 0, 1], [1, 0, -23.75], 0.0, math.inf, 3.16, 3.16),
                                       -0.95, 1e-2),
    "far_half_beyond_v_cap_backward_2": (_one([0, 0, 0], [0, 0, 1], [1, 0, -15.9], 6.17, math.inf, 1.39, 1.39),
                                         -0.95, 1e-2),
    "far_half_beyond_v_cap_thick": (_one([0, 0, 0], [0, 0, 1], [0.48, 0, -1], 0.0, math.inf, 75.0, 75.0),
                                    0.3, 1e-3),
    # light on the ray line 1 behind the camera, t in [0, inf): the 'aligned' Gauss rule in
    # s = 1/(t - t_h) did not resolve e^{-2 sigma_t / s} (thick: 0.35) or its essential singularity at
    # s = 0 (thin: 1e-3). Fixed: unbounded segments keep the closed form (a single endpoint term, no
    # cancellation); the rule (now in v) only serves segments of optical depth < dual.ALIGNED_DEPTH
    "aligned_thick": (_one([0, 0, 0], [0, 0, 1], [0, 0, -1], 0.0, math.inf, 30.0, 30.0), 0.0, 1e-4),
    "aligned_thin_unbounded": (_one([0, 0, 0], [0, 0, 1], [0, 0, -1], 0.0, math.inf, 0.1, 0.1), 0.0, 1e-4),
    # light at the camera (h floored at 1e-12), thick medium, segment from 6.9 to inf: the closed form's
    # T x Im S ~ 1e-31 x 1e-15 underflowed float32 before the division by h (0 instead of 1.1e-34;
    # the old Gauss rule: 0.48). Fixed: 1/h applied before T
    "light_at_camera_thick_far_segment": (_one([0, 0, 0], [0, 0, 1], [0, 0, 0], 6.85584831237793, math.inf,
                                               5.187230587005615, 5.187230587005615), 0.0, 1e-4),
    # light 4.8e4 beside the segment [1e-3, 230] (subtends 4.7e-3), vacuum: the old rule in
    # s = 1/(t - t_h) spanned s in [4e-3, 1e3] against a weight 1/(1 + h^2 s^2): 0.9996 off
    "far_light_beside_segment": (_one([0, 0, 0], [0, 0, 1], [48459.540742, 0, 0], 0.0009908087085932493,
                                      229.91688537597656, 0.0, 0.1), 0.3, 1e-3),
    # a short segment starting 1e-6 past the closest point of a light 1 away (subtends 4.2e-3, vacuum):
    # the same s-range problem (s up to 1e6); fine in v (v from 1 to 1.0085)
    "short_segment_from_closest_point": (_one([0, 0, 0], [0, 0, 1], [1, 0, -1e-6], 0.0, 0.0085, 0.0, 0.1),
                                         0.0, 1e-4),
    # HG, vacuum, light 1.9e-5 off a segment [0, 1.05e4] it lies beside: 1.16 off in float32 (float64
    # fine). zeta = H (v + i) at t_b has H = 1e-30 (the vacuum clamp) and v = 1.1e9: special.e1_scaled
    # gave inf for max(|Re|, |Im|) in [2^-70, 2^-63] in float32 (|zeta|^2 flushed). Fixed in
    # special._log_arg (rescaled below 2^-40)
    "hg_vacuum_zeta_in_e1_band": (_one([0, 0, 0], [0, 0, 1], [1.9e-5, 0, 1.755448], 0.0, 10453.009765625,
                                       0.0, 0.1), -0.10055254183289397, 1e-3),
    # spot 20/12 deg, an ordinary geometry (h = 5.9, t_a = 1.34, sigma_t = 1.33): negative radiance
    # -4.28e-19 (reference +6.18e-19): the residual across the cone edges (fixed in 1ae3b2a/741e377)
    "spot_negative": (dict(_one([-7.269754887, 8.833699226, 0.64374727], [-0.705265284, -0.346857876, -0.618296445],
                                [-12.413715363, 4.2683568, -11.735515594], 1.339092612, math.inf, 1.3261801,
                                0.265468568, 857.70690918),
                           axis=f32([-0.898335099, -0.316824526, -0.304329246])), 0.0, 1e-3, (20.0, 12.0)),
    # spot 20/12 shining back along the ray at the camera, light 3852 ahead, 0.07 off it, thin medium:
    # 6.7e-2 when found, 0.11 at 6001389, float64 too. The cone quadratic assumed |d| = 1 while d is
    # the float32 input (|d|^2 - 1 = 7e-8): that error in the t^2 coefficient times t^2 ~ 1.5e7 is ~1,
    # against h^2 = 5e-3, and both crossings vanished (2.6e-8 in float64 with d normalized first).
    # Fixed: crossings solved in u = (t - t_h)/h with the core's Geometry (d normalized in double)
    "spot_far_light_along_ray": (
        dict(_one([0.0, -0.9957866072654724, -0.6334018111228943], [0.0, -0.8437691926956177, -0.536706268787384],
                  [0.0, -3251.220703125, -2067.95849609375], 0.0, math.inf, 1.443594810552895e-4,
                  1.443594810552895e-4), axis=f32([0.0, 0.8437790870666504, 0.5366906523704529])), 0.0, 1e-4,
        (20.0, 12.0)),
    # the same, the ray along -y (|d| = 1 exactly): 7.7e-2 in float32, 2e-9 in float64 (cone crossings
    # from absolute coordinates: q = o - p, |q|^2 ~ 1.5e7 cancels in the quadratic)
    "spot_far_light_looking_back_float32": (
        dict(_one([0.0, -0.9957866072654724, -0.6334018111228943], [0.0, -1.0, 0.0],
                  [0.0, -3852.9814453125, -0.7042056322097778], 0.0, math.inf, 1.443594810552895e-4,
                  1.443594810552895e-4), axis=f32([0.0, 1.0, 1.8511836969992146e-05])), 0.0, 1e-4, (20.0, 12.0)),
    # spot 20/12 shining along the ray, light 1.0 ahead and 1.8e-5 off the ray: 2.8e-3 when found, 1.0
    # at 6001389 (the lit interval lost), float64 too: the same unnormalized-d error, against h^2 = 3e-10
    "spot_near_ray_looking_back": (
        dict(_one([0.0, -0.9957866072654724, -0.6334018111228943], [0.0, -0.8437691926956177, -0.536706268787384],
                  [0.0, -1.839565634727478, -1.1700925827026367], 0.0, math.inf, 1.443594810552895e-4,
                  1.443594810552895e-4), axis=f32([0.0, -0.8437687754631042, -0.5367068648338318])), 0.0, 2e-4,
        (20.0, 12.0)),
}


def _check_minimal(case, g, bound, cone=None):
    got = run_core([case], g=g, cone=cone)[0]
    assert np.isfinite(got) and got >= 0, got
    if bound != "finite":
        ref = case_reference(case, g, cone)
        if 0.0 < ref < FLT_MIN:  # subnormal: kernels may flush it (FTZ after mi.render)
            assert got <= FLT_MIN, (got, ref)
            return
        assert abs(got - ref) <= bound * ref, (got, ref, abs(got - ref) / ref)


@pytest.mark.parametrize("name", sorted(FIXED))
def test_fixed_failing_example(name):
    _check_minimal(*FIXED[name])


def test_integrator_spot_light_at_camera_is_finite():
    """Found by test_integrator_spot_hg at 741e377: NaN for a spot light at the camera with the ray
    outside the cone (t_h ~ 1e-8 after to_world.translation(), so the core's 'aligned' Gauss rule ran
    and evaluated x = o + t d in absolute float32 coordinates: r = 0, direction 0/0, and Mitsuba's
    spot falloff of a NaN direction is NaN)."""
    P = f32([0.0, 0.0, 0.0])
    ray = dict(o=P, d=f32([0.0, -0.88112646, -0.47288075]), p=P, t_a=0.0, t_b=math.inf, sigma_t=0.0,
               sigma_s=0.0, I=1.0)
    L = run_integrator("spot_hg", [ray], P, (0.857,) * 3, 0.84, 0.0, np.asarray([0.93123525, 0.0, 0.36441851]))
    assert np.all(np.isfinite(L)) and np.all(L >= 0), L
