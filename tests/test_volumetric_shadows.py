"""Volumetric shadows through the ``airlight`` integrator (issue 14), against independent references.

References: the float64 quadrature :func:`mitsuba_airlight.reference.inscatter` integrated over the
exactly known lit part of a ray (walls, half-planes and floors are planes: a segment and a light on
the same side never cross them; a sphere's shadow along a ray is one interval, found here in float64
numpy by dense sampling of the exact segment-sphere test and bisection), or Mitsuba's ``volpath``
(max_depth 2) statistically, by test_integrator's :func:`assert_agrees` (4 sigma on >= 99 % of pixels,
image mean within 0.5 % or 4 standard errors). Every render is checked finite and non-negative.

Rays are evaluated through ``integrator.sample`` on explicit rays (pixel-centre-like rays given in
float64 here, cast to float32; the reference uses the float32-cast rays), each ray repeated ``spp``
times with its own jitter from an independent sampler.
"""
from __future__ import annotations

import math

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

import mitsuba_airlight
from mitsuba_airlight import reference
from mitsuba_airlight.model import shadows
from mitsuba_airlight.tools.render import render

from test_integrator import SCENES, agrees_in_variant, assert_agrees, camera, fog

mi.set_variant("llvm_ad_rgb")
mitsuba_airlight.register()

T = mi.ScalarTransform4f
ST, ALB = 0.3, 0.8                 # the fog of the ray-level tests (grey, isotropic)
SS = ST * ALB
#: float32 kernel against the float64 quadrature on unshadowed pieces (test_integrator's golden rays:
#: 1e-4 for isotropic point lights; twice that for the sum of up to three pieces)
F32_RTOL = 2e-4
#: the largest bisection tolerance in theta: the midpoint of a bracket of Delta theta / N / 2^refine,
#: Delta theta <= pi (a segment's angle range)
THETA_TOL = math.pi / shadows.DEFAULT_SAMPLES / 2 ** (shadows.DEFAULT_REFINE + 1)


# ---------------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------------
def black(shape):
    """An occluder that reflects nothing (no surface term: only the fog is compared)."""
    return {**shape, "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.0, 0.0, 0.0]}}}


def wall(z, scale=100.0, offset=(0.0, 0.0)):
    """A black rectangle in the plane z (normal +z), [-scale, scale]^2 about ``offset`` in x, y."""
    return black({"type": "rectangle", "to_world": T().translate([offset[0], offset[1], z]).scale(scale)})


#: the two ways of finding lit intervals: convex occluders in closed form (the default) and sampled
#: visibility (any shape)
METHODS = {"exact": {"type": "airlight"}, "sampled": {"type": "airlight", "shadow_exact": False}}


def ray_scene(lights, shapes, integrator=None, res=8, method="exact"):
    d = {"type": "scene", "fog": fog(ST, albedo=ALB), "sensor": camera(res=res),
         "integrator": integrator or METHODS[method]}
    d.update({f"light_{i}": l for i, l in enumerate(lights)})
    d.update({f"shape_{i}": s for i, s in enumerate(shapes)})
    return mi.load_dict(d)


def point(p, I):
    return {"type": "point", "position": list(p), "intensity": float(I)}


def f32(o, d):
    """The rays as the float32 kernel sees them, back in float64 (d renormalized)."""
    o = np.asarray(o, np.float32).astype(np.float64)
    d = np.asarray(d, np.float32).astype(np.float64)
    return o, d / np.linalg.norm(d, axis=-1, keepdims=True)


def trace(scene, o, d, spp=1, seed=0):
    """L (n, spp, 3) of ``integrator.sample`` on rays (o, d), each repeated spp times (own jitter)."""
    n = len(o)
    O, D = np.repeat(np.asarray(o, np.float32), spp, 0), np.repeat(np.asarray(d, np.float32), spp, 0)
    ray = mi.Ray3f(mi.Point3f(*O.T), mi.Vector3f(*D.T))
    sampler = mi.load_dict({"type": "independent"})
    sampler.seed(seed, n * spp)
    L, _, _ = scene.integrator().sample(scene, sampler, ray, scene.sensors()[0].get_medium(), True)
    out = np.stack([np.asarray(L[i], dtype=np.float64) for i in range(3)], -1).reshape(n, spp, 3)
    assert np.all(np.isfinite(out)) and np.all(out >= 0)
    return out


def directions(o, targets):
    d = np.asarray(targets, float) - np.asarray(o, float)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def ref_pieces(o, d, pieces, p, I, spot=None):
    """float64 single scattering of one light over the lit pieces [(t0, t1), ...] of a ray."""
    return sum(reference.inscatter(o, d, a, b, p, I, ST, SS, spot=spot, rtol=1e-12)
               for a, b in pieces if b > a)


def seg_hits_sphere(x, p, c, r):
    """float64: does the segment x -> p (x: (m, 3)) meet the sphere (c, r)?"""
    v = p - x
    tt = np.clip(((c - x) * v).sum(1) / (v * v).sum(1), 0.0, 1.0)
    return np.linalg.norm(x + tt[:, None] * v - c, axis=1) <= r


def theta_of(o, d, p):
    t_h = float(np.dot(p - o, d))
    h = float(np.linalg.norm(p - o - t_h * d))
    return (lambda t: math.atan2(t - t_h, h) if math.isfinite(t) else math.pi / 2,
            lambda th: t_h + h * math.tan(th) if th < math.pi / 2 else math.inf)


def sphere_shadow(o, d, t_b, p, c, r, m=40001):
    """float64: the shadowed interval (t1, t2) of [0, t_b] of the ray behind the sphere (c, r) from
    the light p, or None (:func:`convex_shadow`)."""
    return convex_shadow(o, d, t_b, p, lambda x, p: seg_hits_sphere(x, p, c, r), m)


def convex_shadow(o, d, t_b, p, seg_hits, m=40001):
    """float64: the shadowed interval (t1, t2) of [0, t_b] of the ray from the light p, ``seg_hits(x,
    p)`` the exact segment test of a convex occluder, or None (the shadow volume of a convex body is
    convex: one interval along a line); ends to 1e-13 in theta by bisection of the exact test."""
    th, t_of = theta_of(o, d, p)
    a, b = th(0.0), th(t_b)
    ths = a + (np.arange(m) + 0.5) / m * (b - a)
    ts = np.array([t_of(x) for x in ths])
    sh = seg_hits(o + np.outer(ts, d), p)
    if not sh.any():
        return None
    idx = np.flatnonzero(sh)
    assert np.all(np.diff(idx) == 1)

    def hit(x):
        return bool(seg_hits((o + t_of(x) * d)[None], p)[0])

    def edge(lit, dark):
        for _ in range(80):
            mid = 0.5 * (lit + dark)
            lit, dark = (lit, mid) if hit(mid) else (mid, dark)
        return 0.5 * (lit + dark)

    lo = a if idx[0] == 0 else edge(ths[idx[0] - 1], ths[idx[0]])
    hi = b if idx[-1] == m - 1 else edge(ths[idx[-1] + 1], ths[idx[-1]])
    return lo, hi, th, t_of


def lit_minus(t_b, shadow, widen=0.0):
    """The pieces of [0, t_b] outside the shadow (theta interval widened by ``widen`` each side)."""
    if shadow is None:
        return [(0.0, t_b)]
    lo, hi, th, t_of = shadow
    a, b = th(0.0), th(t_b)
    lo, hi = max(a, lo - widen), min(b, hi + widen)
    if hi <= lo:
        return [(0.0, t_b)]
    return [(0.0, t_of(lo) if lo > a else 0.0), (t_of(hi) if hi < b else t_b, t_b)]


def sphere_hit(o, d, c, r):
    """float64 distance to the sphere (c, r) along the ray (inf if missed)."""
    oc = o - c
    b = float(oc @ d)
    disc = b * b - float(oc @ oc - r * r)
    if disc < 0:
        return math.inf
    t = -b - math.sqrt(disc)
    return t if t > 0 else math.inf


def plane_hit(o, d, axis, value, half=None, centre=(0.0, 0.0)):
    """float64 distance to the plane x[axis] = value (inf if parallel, behind, or outside the
    square of half-size ``half`` about ``centre`` in the other two coordinates)."""
    if d[axis] == 0:
        return math.inf
    t = (value - o[axis]) / d[axis]
    if t <= 0:
        return math.inf
    if half is not None:
        x = o + t * d
        others = [i for i in range(3) if i != axis]
        if any(abs(x[i] - c) > half for i, c in zip(others, centre)):
            return math.inf
    return t


# ---------------------------------------------------------------------------------------------
# 1. a light behind a wall: exactly dark; a second light in front: its exact value
# ---------------------------------------------------------------------------------------------
CAM = np.array([0.0, 0.3, 5.0])
PA, IA = np.array([0.3, 0.2, -2.0]), 3.0      # behind the wall z = -1
PB, IB = np.array([0.4, 0.2, 1.0]), 2.0       # in front of it


def _wall_rays(n=48, seed=1):
    rng = np.random.default_rng(seed)
    targets = np.c_[rng.uniform(-1.5, 1.5, n), rng.uniform(-1.5, 1.5, n), np.full(n, -1.0)]
    return f32(np.tile(CAM, (n, 1)), directions(CAM, targets))


@pytest.mark.parametrize("method", list(METHODS))
def test_light_behind_wall_is_exactly_dark_and_a_light_in_front_exact(method):
    """A point light behind an infinite (100 x 100) black wall: every camera-ray segment (camera to
    wall) is fully shadowed, the whole light contributes exactly 0 (ray level, 4 jitters per ray,
    and the rendered image). With a second, unshadowed light in front of the wall, each ray equals
    that light's float64 quadrature over [0, t_wall] to F32_RTOL (measured worst: 2.2e-7).
    Found here: with shadows.SHADOW_INSET = 1e-4 (the shadow query stopping 1e-4 of its length short
    of the tested point) fog within that distance in front of the wall was lit through it, and the
    light behind the wall gave 1.1e-4 to 1.6e-4 of its unshadowed value on 16 of 48 rays; 1e-6 now."""
    o, d = _wall_rays()
    alone = ray_scene([point(PA, IA)], [wall(-1.0)], method=method)
    assert np.all(trace(alone, o, d, spp=4) == 0.0)
    img = np.asarray(mi.render(alone, spp=4))
    assert np.all(img == 0.0)
    both = ray_scene([point(PA, IA), point(PB, IB)], [wall(-1.0)], method=method)
    got = trace(both, o, d, spp=4)
    ref = np.array([ref_pieces(o[i], d[i], [(0.0, plane_hit(o[i], d[i], 2, -1.0))], PB, IB)
                    for i in range(len(o))])
    rel = np.abs(got - ref[:, None, None]) / ref[:, None, None]
    print("wall: worst rel. error of the unshadowed light", rel.max())
    assert rel.max() <= F32_RTOL


# ---------------------------------------------------------------------------------------------
# 2. a thin occluder: the jitter's error falls with spp
# ---------------------------------------------------------------------------------------------
THIN_C, THIN_R = np.array([0.0, 0.0, 0.0]), 0.04
THIN_P, THIN_I = np.array([0.0, 0.5, 0.0]), 3.0
THIN_O = np.array([1.5, -0.8, 3.0])


def _thin_rays(n=32, seed=2):
    """n rays from THIN_O through points of the shadow cone (those that cross the shadow, in float64)."""
    rng = np.random.default_rng(seed)
    targets = np.c_[rng.uniform(-0.08, 0.08, 2 * n), rng.uniform(-1.4, -0.4, 2 * n), rng.uniform(-0.08, 0.08, 2 * n)]
    o, d = f32(np.tile(THIN_O, (2 * n, 1)), directions(THIN_O, targets))
    keep = [i for i in range(2 * n) if sphere_shadow(o[i], d[i], math.inf, THIN_P, THIN_C, THIN_R) is not None][:n]
    assert len(keep) == n
    return o[keep], d[keep]


def test_thin_occluder_error_falls_with_spp():
    """Sampled visibility (``shadow_exact`` false). A sphere of radius 0.04 at 0.5 from the light (it subtends 0.16 rad at the lamp) shadows 32 rays
    to infinity whose angle ranges are ~2.4 rad: the visibility spacing (0.3 rad at N = 8) is about
    twice the shadow's width in theta, so the shadow is found at some jitters only (widened to one
    spacing when found). Exact: float64 quadrature over [0, inf) minus the float64 shadow interval.

    The mean over rays and samples is compared with the exact mean at 4, 16, 64 spp, 16 seeds each
    (RMS over the seeds); the bound at 64 spp is 2 standard errors of that mean from the jitter variance (per-ray sample
    variance / spp, summed over rays) plus the systematic part that widening is unbiased for only to
    first order (the integrand's variation over one spacing), which is not reduced by spp. Measured:
    the shadow removes 6.2 % of the light, widths 0.22 to 0.49 spacings; RMS relative error of the
    mean 8.0e-3 / 3.2e-3 / 1.7e-3 at 4 / 16 / 64 spp against standard errors 7.4e-3 / 3.7e-3 / 1.9e-3:
    it falls as 1/sqrt(spp), no bias seen at this level."""
    o, d = _thin_rays()
    scene = ray_scene([point(THIN_P, THIN_I)], [black({"type": "sphere", "center": THIN_C.tolist(),
                                                       "radius": THIN_R})], method="sampled")
    exact = []
    widths = []
    for i in range(len(o)):
        sh = sphere_shadow(o[i], d[i], math.inf, THIN_P, THIN_C, THIN_R)
        assert sh is not None
        widths.append(sh[1] - sh[0])
        exact.append(ref_pieces(o[i], d[i], lit_minus(math.inf, sh), THIN_P, THIN_I))
    exact = np.array(exact)
    full = np.array([ref_pieces(o[i], d[i], [(0.0, math.inf)], THIN_P, THIN_I) for i in range(len(o))])
    spacing = [(theta_of(o[i], d[i], THIN_P)[0](math.inf) - theta_of(o[i], d[i], THIN_P)[0](0.0))
               / shadows.DEFAULT_SAMPLES for i in range(len(o))]
    assert max(w / s for w, s in zip(widths, spacing)) < 1.0     # thinner than the spacing: the case
    rms, se = {}, {}
    seeds = 16
    for spp in (4, 16, 64):
        # seeds x spp independent jitters per ray in one launch, split into 16 renders of spp each
        L = trace(scene, o, d, spp=seeds * spp, seed=spp)[..., 0].reshape(len(o), seeds, spp)
        errs = (L.mean(axis=(0, 2)) - exact.mean()) / exact.mean()
        ses = np.sqrt(np.sum(L.var(axis=2, ddof=1) / spp, axis=0)) / len(o) / exact.mean()
        rms[spp], se[spp] = float(np.sqrt(np.mean(np.square(errs)))), float(np.sqrt(np.mean(np.square(ses))))
    print("thin occluder: shadow depth", float(1 - exact.mean() / full.mean()),
          "widths/spacing", float(min(w / s for w, s in zip(widths, spacing))),
          float(max(w / s for w, s in zip(widths, spacing))),
          "rms rel. error", rms, "standard error", se)
    assert rms[64] < rms[16] < rms[4]
    # 16 seeds: rms / se is chi with 16 degrees of freedom over 4; P(rms > 2 se) ~ 1e-7 without bias
    assert rms[64] <= 2 * se[64]


def test_thin_occluder_in_closed_form_is_exact_at_one_spp():
    """The same thin sphere and rays with its shadow in closed form (the default): no jitter, so every
    ray at 1 spp equals the float64 value (quadrature over [0, inf) minus the float64 shadow interval)
    to F32_RTOL of the unshadowed value; and the shadow is really there (each ray darker by > 1 %)."""
    o, d = _thin_rays()
    scene = ray_scene([point(THIN_P, THIN_I)], [black({"type": "sphere", "center": THIN_C.tolist(),
                                                       "radius": THIN_R})])
    got = trace(scene, o, d, spp=1)[:, 0, 0]
    worst = 0.0
    for i in range(len(o)):
        sh = sphere_shadow(o[i], d[i], math.inf, THIN_P, THIN_C, THIN_R)
        exact = ref_pieces(o[i], d[i], lit_minus(math.inf, sh), THIN_P, THIN_I)
        full = ref_pieces(o[i], d[i], [(0.0, math.inf)], THIN_P, THIN_I)
        assert exact < 0.99 * full
        worst = max(worst, abs(got[i] - exact) / full)
    print("thin occluder in closed form: worst |err| / unshadowed", worst)
    assert worst <= F32_RTOL


POLE = dict(p0=np.array([0.4, -2.0, 0.0]), p1=np.array([0.4, 2.0, 0.0]), r=0.08)
POLE_P = np.array([0.0, 0.5, 0.0])
POLE_O = np.array([3.0, 0.2, 2.0])


def test_pole_beside_a_light_in_closed_form_is_exact_at_one_spp():
    """A thin pole (Mitsuba's cylinder, an open tube) beside a point light, in closed form: rays passing
    behind it equal the float64 value (quadrature minus the float64 shadow interval of the open tube)
    to F32_RTOL of the unshadowed value at 1 spp; the shadow is really there."""
    from test_shadow_volumes import tube_hit
    seg_hits = tube_hit(POLE["p0"], POLE["p1"], POLE["r"])
    rng = np.random.default_rng(7)
    targets = np.c_[rng.uniform(0.7, 2.5, 64), rng.uniform(-1.0, 1.5, 64), rng.uniform(-0.15, 0.15, 64)]
    o, d = f32(np.tile(POLE_O, (64, 1)), directions(POLE_O, targets))
    pole = black({"type": "cylinder", "p0": POLE["p0"].tolist(), "p1": POLE["p1"].tolist(), "radius": POLE["r"]})
    scene = ray_scene([point(POLE_P, 30.0)], [pole])
    si = scene.ray_intersect(mi.Ray3f(mi.Point3f(*o.T.astype(np.float32)), mi.Vector3f(*d.T.astype(np.float32))))
    t_b = np.where(np.asarray(si.is_valid()), np.asarray(si.t, float), np.inf)
    got = trace(scene, o, d, spp=1)[:, 0, 0]
    integ = scene.integrator()
    occ = integ.occluders_of(integ.model(scene).lights[0])
    assert [c.kind for c in occ.convex] == ["tube"] and occ.sampled is None     # no visibility query
    worst, n = 0.0, 0
    for i in range(len(o)):
        sh = convex_shadow(o[i], d[i], t_b[i], POLE_P, seg_hits)
        if sh is None or not math.isinf(t_b[i]):
            continue
        n += 1
        exact = ref_pieces(o[i], d[i], lit_minus(t_b[i], sh), POLE_P, 30.0)
        full = ref_pieces(o[i], d[i], [(0.0, t_b[i])], POLE_P, 30.0)
        assert exact < 0.995 * full
        worst = max(worst, abs(got[i] - exact) / full)
    print("pole in closed form: rays", n, "worst |err| / unshadowed", worst)
    assert n >= 20
    assert worst <= F32_RTOL


# ---------------------------------------------------------------------------------------------
# 3. grazing visibility
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("method", list(METHODS))
def test_light_just_above_floor(method):
    """A light 1e-4 above a black floor (y = -1, 12 x 12): the floor never shadows fog above it (a
    plane, light and segment on the same side), so each camera ray (ending on the floor, or passing
    over it to infinity) equals the unshadowed float64 value to F32_RTOL; the shadow queries graze the
    floor from 1e-4 above it."""
    p = np.array([0.3, -1.0 + 1e-4, 0.0])
    rng = np.random.default_rng(3)
    n = 48
    targets = np.c_[rng.uniform(-2, 2, n), rng.uniform(-1.3, -0.5, n), rng.uniform(-3, 1, n)]
    o, d = f32(np.tile(CAM, (n, 1)), directions(CAM, targets))
    scene = ray_scene([point(p, 3.0)], [black({"type": "rectangle", "to_world":
                                               T().translate([0, -1, 0]).rotate([1, 0, 0], -90).scale(6)})],
                      method=method)
    got = trace(scene, o, d, spp=4)
    ref = np.array([ref_pieces(o[i], d[i], [(0.0, plane_hit(o[i], d[i], 1, -1.0, half=6.0))], p, 3.0)
                    for i in range(n)])
    rel = np.abs(got - ref[:, None, None]) / ref[:, None, None]
    print("light above floor: worst rel. error", rel.max())
    assert rel.max() <= F32_RTOL


@pytest.mark.parametrize("method", list(METHODS))
@pytest.mark.parametrize("cam_h", [1e-2, 1e-3, 1e-4])
def test_grazing_rays_ending_on_a_lit_floor_are_not_self_shadowed(cam_h, method):
    """Camera ``cam_h`` above a black floor lit from 1 above it, rays meeting the floor 1 to 10 away
    (incidence down to 1e-5 rad): the segments end on the floor, which cannot shadow them (light and
    segment on one side of a plane), so the shadowed render must equal the unshadowed one (same
    float32 segments) to 1e-6: the end point is not shadowed by the surface it lies on (END_INSET,
    SHADOW_INSET). (Against float64 the float32 hit distance itself is off by up to 2.5e-3 at 1e-5 rad
    incidence, shadows on or off: not a shadow matter, so compared with shadows off.)"""
    p = np.array([0.3, 0.0, 0.0])
    rng = np.random.default_rng(6)
    n = 64
    cam = np.array([0.0, -1.0 + cam_h, 5.0])
    dist, ang = rng.uniform(1.0, 10.0, n), rng.uniform(-0.6, 0.6, n)
    targets = np.c_[dist * np.sin(ang), np.full(n, -1.0), cam[2] - dist * np.cos(ang)]
    o, d = f32(np.tile(cam, (n, 1)), directions(cam, targets))
    floor_ = black({"type": "rectangle", "to_world": T().translate([0, -1, 0]).rotate([1, 0, 0], -90).scale(12)})
    on = trace(ray_scene([point(p, 3.0)], [floor_], method=method), o, d, spp=4)
    off = trace(ray_scene([point(p, 3.0)], [floor_], {"type": "airlight", "shadows": False}), o, d, spp=4)
    assert np.all(off > 0)
    print("grazing, camera", cam_h, "above: worst rel. difference shadows on/off", (np.abs(on - off) / off).max())
    assert np.all(np.abs(on - off) <= 1e-6 * off)


@pytest.mark.parametrize("method", list(METHODS))
@pytest.mark.parametrize("delta", [1e-3, -1e-3, 1e-5, -1e-5])
def test_ray_along_half_plane_shadow_boundary(delta, method):
    """A half-plane wall (z = 0, x >= 0; a 4 x 4 square that every query from these rays meets inside) with the light at (-1, y, -1) behind it: in front of it
    (z > 0) the shadow is exactly x > z. Rays in the plane x - z = delta (parallel to the boundary
    plane, at delta / sqrt 2 from it) run to infinity along the shadow boundary: on the shadow side
    (delta > 0) the exact value is 0, on the lit side the full unshadowed value. Visibility along
    these rays changes nowhere; the float32 queries pass within ~delta of the wall's edge. Required:
    finite, non-negative, and within 1e-3 of the full value (a false shadow over more than the
    refinement tolerance would show; the far end, t ~ 1e4, where float32 geometry is lost, weighs
    e^{-3000})."""
    p = np.array([-1.0, 0.2, -1.0])
    n = 16
    rng = np.random.default_rng(4)
    s = rng.uniform(0.2, 1.0, n)
    o = np.c_[s + delta, rng.uniform(-0.5, 0.5, n), s]
    d = np.c_[np.ones(n), rng.uniform(-0.3, 0.3, n), np.ones(n)]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o, d = f32(o, d)
    # the float32 rays keep their side of the boundary plane
    assert np.all(np.sign(o[:, 0] - o[:, 2]) == np.sign(delta))
    assert np.all(d[:, 0] == d[:, 2])
    # a 4 x 4 wall, x in [0, 4] (float32 resolves its edge to ~2.4e-7): every segment from a point of
    # these rays to the light crosses z = 0 within it, so it acts as the half-plane x >= 0
    scene = ray_scene([point(p, 3.0)], [wall(0.0, scale=2.0, offset=(2.0, 0.0))], method=method)
    got = trace(scene, o, d, spp=4)[..., 0]
    full = np.array([ref_pieces(o[i], d[i], [(0.0, math.inf)], p, 3.0) for i in range(n)])
    if delta > 0:
        print("shadow side: worst fraction of the full value", (got / full[:, None]).max())
        assert np.all(got <= 1e-3 * full[:, None])
    else:
        print("lit side: worst rel. error", (np.abs(got - full[:, None]) / full[:, None]).max())
        assert np.all(np.abs(got - full[:, None]) <= 1e-3 * full[:, None])


# ---------------------------------------------------------------------------------------------
# 4. a spot light partly blocked
# ---------------------------------------------------------------------------------------------
SPOT_P = np.array([0.0, 1.5, 0.0])
SPOT_TARGET = np.array([0.3, -1.0, 0.0])
SPOT_C, SPOT_R = np.array([0.15, 0.7, 0.0]), 0.25


@pytest.mark.parametrize("method", list(METHODS))
def test_spot_cone_partly_blocked(method):
    """A spot (cutoff 30 deg, beam 20 deg) whose cone a sphere covers in part (radius 0.25, 0.8 below
    the spot, off its axis: it subtends ~36 deg of the 60 deg cone), camera rays ending on a black
    floor. Exact: the float64 quadrature with the spot's falloff over [0, t_floor] minus the sphere's
    float64 shadow interval. The shadow is wider than the spacing, so only the refinement tolerance
    (THETA_TOL in theta at each end) and float32 remain: each ray must lie between the references
    with the shadow widened and narrowed by THETA_TOL, to F32_RTOL (relative to the unshadowed value);
    with the sphere's shadow in closed form (method 'exact') within F32_RTOL of the exact value."""
    axis = (SPOT_TARGET - SPOT_P) / np.linalg.norm(SPOT_TARGET - SPOT_P)
    spot = {"axis": axis, "cutoff": 30.0, "beam": 20.0}
    light = {"type": "spot", "to_world": T().look_at(SPOT_P.tolist(), SPOT_TARGET.tolist(), [0, 0, 1]),
             "intensity": 8.0, "cutoff_angle": 30.0, "beam_width": 20.0}
    floor_ = black({"type": "rectangle", "to_world": T().translate([0, -1, 0]).rotate([1, 0, 0], -90).scale(6)})
    sph = black({"type": "sphere", "center": SPOT_C.tolist(), "radius": SPOT_R})
    gx, gy = np.meshgrid(np.linspace(-0.9, 1.2, 8), np.linspace(-1.0, 0.8, 8))
    targets = np.c_[gx.ravel(), gy.ravel(), np.zeros(gx.size)]
    o, d = f32(np.tile(CAM, (len(targets), 1)), directions(CAM, targets))
    scene = ray_scene([light], [floor_, sph], method=method)
    got = trace(scene, o, d, spp=4)[..., 0]
    tol_theta = THETA_TOL if method == "sampled" else 0.0    # the exact sphere shadow: float32 only
    n_shadowed, worst = 0, 0.0
    for i in range(len(o)):
        t_b = min(plane_hit(o[i], d[i], 1, -1.0, half=6.0), sphere_hit(o[i], d[i], SPOT_C, SPOT_R))
        sh = sphere_shadow(o[i], d[i], t_b, SPOT_P, SPOT_C, SPOT_R)
        full = ref_pieces(o[i], d[i], [(0.0, t_b)], SPOT_P, 8.0, spot)
        lo = ref_pieces(o[i], d[i], lit_minus(t_b, sh, tol_theta), SPOT_P, 8.0, spot)
        hi = ref_pieces(o[i], d[i], lit_minus(t_b, sh, -tol_theta), SPOT_P, 8.0, spot)
        exact = ref_pieces(o[i], d[i], lit_minus(t_b, sh), SPOT_P, 8.0, spot)
        if sh is not None and full > 0 and exact < 0.98 * full:
            n_shadowed += 1
        tol = F32_RTOL * full + 1e-30
        assert np.all(got[i] >= lo - tol) and np.all(got[i] <= hi + tol), (i, got[i], lo, exact, hi, full)
        if full > 0:
            worst = max(worst, float(np.abs(got[i] - exact).max() / full))
    print("spot: rays shadowed by >2 %:", n_shadowed, "of", len(o), "worst |err| / unshadowed", worst)
    assert n_shadowed >= 8


# ---------------------------------------------------------------------------------------------
# 5. a closed room
# ---------------------------------------------------------------------------------------------
def room_scene(lights, integrator):
    wall_bsdf = {"type": "twosided", "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.5, 0.5, 0.5]}}}
    d = {"type": "scene", "fog": fog(0.3), "integrator": integrator,
         "sensor": camera(res=24, origin=(0, 0, 1.5), target=(0, 0, 0), fov=70),
         "room": {"type": "cube", "to_world": T().scale(2.0), "bsdf": wall_bsdf}}
    d.update(lights)
    return mi.load_dict(d)


INSIDE = {"inside": {"type": "point", "position": [0.5, 0.3, -0.5], "intensity": 3.0}}
OUTSIDE = {"outside": {"type": "point", "position": [3.5, 0.0, 0.0], "intensity": 100.0}}


def test_closed_room_light_inside_agrees_with_volpath_and_outside_is_dark():
    """A closed opaque box (twosided diffuse walls) around the camera, fog everywhere (the camera's
    medium). Light inside: agrees with volpath (assert_agrees). Light outside only: exactly black
    (fog and walls). Both lights: the inside light's image (the outside light changes nothing; the
    fog outside, which lies in no view, is irrelevant), to 1e-6 relative."""
    a = render(room_scene(INSIDE, {"type": "airlight"}), spp=64, passes=8, progress=False)
    v = render(room_scene(INSIDE, {"type": "volpath", "max_depth": 2}), spp=16 * 256, passes=16, progress=False)
    assert_agrees("room, light inside", a, v)
    out = np.asarray(mi.render(room_scene(OUTSIDE, {"type": "airlight"}), spp=4))
    assert np.all(out == 0.0)
    both = np.asarray(mi.render(room_scene({**INSIDE, **OUTSIDE}, {"type": "airlight"}), spp=4, seed=3))
    ins = np.asarray(mi.render(room_scene(INSIDE, {"type": "airlight"}), spp=4, seed=3))
    assert np.all(np.isfinite(both)) and np.all(both >= 0)
    assert np.allclose(both, ins, rtol=1e-6, atol=0)


# ---------------------------------------------------------------------------------------------
# 6. the validation scenes with an occluder
# ---------------------------------------------------------------------------------------------
def ball(c, r):
    return {"type": "sphere", "center": list(c), "radius": r,
            "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.5, 0.5, 0.5]}}}


OCCLUDERS = {   # spheres next to the light(s), casting shadows into the fog seen
    "camera_in_fog": [ball([0.05, 0.05, -0.1], 0.2)],
    "hg_0.7": [ball([0.3, 0.1, -0.25], 0.1)],          # between the light and the camera (HG peak)
    "spot_floor": [ball([0.15, 0.75, 0.0], 0.2)],      # in the cone
    "chromatic": [ball([-0.6, 0.2, 0.25], 0.15), ball([0.8, 0.0, 0.8], 0.12)],
    "fog_box_null_boundary": [ball([0.2, 0.1, 0.4], 0.12)],   # inside the fog box
}


def occluded(name, integrator):
    return mi.load_dict({"type": "scene", **SCENES[name](), "integrator": integrator,
                         **{f"occluder_{i}": b for i, b in enumerate(OCCLUDERS[name])}})


@pytest.mark.parametrize("name", list(SCENES))
def test_validation_scenes_with_occluder_agree_with_volpath(name):
    """test_integrator's five validation scenes with spheres added near the light(s) (rgb): airlight
    (64 spp in 8 passes) against volpath (4096 spp in 16 passes), by assert_agrees; the occluder
    must actually darken the fog (the image mean drops by > 2 % against shadows off)."""
    a = render(occluded(name, {"type": "airlight"}), spp=64, passes=8, progress=False)
    v = render(occluded(name, {"type": "volpath", "max_depth": 2}), spp=16 * 256, passes=16, progress=False)
    off = render(occluded(name, {"type": "airlight", "shadows": False}), spp=64, passes=8, progress=False)
    print(name, "mean", a.image.mean(), "volpath", v.image.mean(), "shadows off", off.image.mean())
    assert_agrees(name, a, v)
    assert a.image.mean() < 0.98 * off.image.mean()


@pytest.mark.parametrize("variant", ["llvm_ad_mono", "llvm_ad_spectral"])
def test_occluded_scene_other_variants(variant):
    """camera_in_fog with its occluder (scalar coefficients, HG g = 0.5) in mono and spectral."""
    agrees_in_variant(variant, {"occluder": {"type": "sphere", "center": [0.05, 0.05, -0.1], "radius": 0.2,
                                             "bsdf": {"type": "diffuse"}}})


# ---------------------------------------------------------------------------------------------
# 7. gradients with shadows
# ---------------------------------------------------------------------------------------------
RES = 16
GKEYS = {"sigma_t": "fog.sigma_t.value.value", "albedo": "fog.albedo.value.value",
         "intensity": "lamp.intensity.value"}
GSTEPS = {"sigma_t": 0.005, "albedo": 0.005, "intensity": 0.005}


def _opaque(T_, v):
    v = [float(a) for a in np.atleast_1d(v)]
    x = T_(*v) if len(v) > 1 else T_(v[0])
    dr.make_opaque(x)
    return x


def _put(params, key, value, grad=False):
    params[key] = _opaque(type(params[key]), value)
    if grad:
        dr.enable_grad(params[key])
    params.update()


def _shadowed_scene(integrator=None):
    """Camera in fog, a point light, a sphere shadowing part of the fog and of a floor; stratum
    centres without jitter (1 spp): every render sees the same rays and the same visibility jitter
    (xi = 1/2), so finite differences compare like with like."""
    cam = camera(res=RES)
    cam["sampler"] = {"type": "stratified", "sample_count": 1, "jitter": False}
    return mi.load_dict({"type": "scene", "fog": fog(0.3), "sensor": cam, "integrator": integrator or {"type": "airlight"},
                         "lamp": {"type": "point", "position": [0.4, 0.2, 0.0], "intensity": 3.0},
                         "occluder": ball([0.2, 0.0, -0.3], 0.2),
                         "floor": {"type": "rectangle", "to_world": T().translate([0, -1, 0]).rotate([1, 0, 0], -90).scale(6),
                                   "bsdf": {"type": "diffuse"}}})


@pytest.mark.parametrize("which", list(GKEYS))
def test_gradients_with_shadows_match_finite_differences(which):
    """d image / d sigma_t, d albedo, d intensity (all channels together) on a shadowed scene: forward
    mode against Richardson-extrapolated central differences of the float32 render (steps 0.5 % of the
    value times 1, 2, 4, 8, 16; per pixel the pair that agrees best), with test_gradients' bounds: 1e-3
    on >= 99 % of the pixels where the FD resolves (the parameter moves the pixel by >= 1 % over the
    largest span), 3e-3 on every pixel that is not tiny. The lit intervals do not depend on these
    parameters (visibility is geometry), so the derivative of the shadowed render is exact."""
    scene = _shadowed_scene()
    params = mi.traverse(scene)
    key = GKEYS[which]
    base = np.atleast_1d(np.asarray(params[key], dtype=float)).ravel()
    step = GSTEPS[which] * abs(base[0])

    def render_at(value):
        _put(params, key, value)
        img = np.asarray(mi.render(scene, spp=1), dtype=np.float64)
        assert np.all(np.isfinite(img)) and np.all(img >= 0)
        return img

    primal = render_at(base)
    try:
        _put(params, key, base, grad=True)
        dr.set_grad(params[key], _opaque(type(params[key]), np.ones(len(base))))
        img = mi.render(scene, params, spp=1)
        dr.forward_to(img)
        gi = np.asarray(dr.grad(img), dtype=np.float64)   # along (1, ..., 1): all channels together
    finally:
        dr.disable_grad(params[key])
        _put(params, key, base)
    assert np.all(np.isfinite(gi))
    cache = {}

    def f(m):
        if m not in cache:
            cache[m] = render_at(base + m * step)
        return cache[m]

    try:
        D = [(f(2 ** j) - f(-2 ** j)) / (2 * step * 2 ** j) for j in range(5)]
    finally:
        _put(params, key, base)
    R = np.array([(4 * D[j] - D[j + 1]) / 3 for j in range(4)])
    E = np.abs(R[1:] - R[:-1])
    j = np.argmin(E, axis=0)[None]
    FD = np.take_along_axis(R[:-1], j, 0)[0]
    big = np.abs(FD) > 1e-2 * np.abs(FD).max()
    span = step * 2 ** 4
    resolved = big & (np.abs(FD) * span >= 1e-2 * np.abs(primal))
    err_all = np.abs(gi - FD)[big] / np.abs(FD)[big]
    err = np.abs(gi - FD)[resolved] / np.abs(FD)[resolved]
    within = float(np.mean(err < 1e-3))
    print(which, f"max {err_all.max():.1e}, {100 * within:.1f} % of {resolved.sum()} resolved px "
          f"({big.sum()} not tiny) < 1e-3")
    assert resolved.sum() >= 0.2 * big.sum()
    assert within >= 0.99 and err_all.max() < 3e-3


@pytest.mark.parametrize("method", list(METHODS))
def test_light_position_gradient_with_shadows(method):
    """d image / d light position (each axis, forward mode; reverse mode contracted with random
    weights W) on a shadowed scene (a sphere and a floor: both convex).

    * exact (closed-form shadows): the lit intervals are differentiable in the light's position, so
      the derivative includes the motion of the shadow edges and agrees with Richardson-extrapolated
      central differences (steps 1e-3, 2e-3): the W-weighted sum to 1e-3 relative and every pixel to
      2e-3 of the largest (measured: 4e-5 and 2.3e-4);
    * sampled visibility: the intervals are detached, the edge motion is missing (stated in the
      docstrings): the derivative is finite but off by more than 1 % of the largest pixel derivative
      on some axis (measured: 0.6 %, 3.7 %, 3.1 %), which shows what the exact method adds."""
    scene = _shadowed_scene(METHODS[method])
    params = mi.traverse(scene)
    key = "lamp.position"
    base = np.asarray(params[key], dtype=float).ravel()
    W = np.random.default_rng(5).uniform(0, 1, (RES, RES, 3)).astype(np.float32)
    fwd, fd = [], []
    try:
        _put(params, key, base, grad=True)
        img = mi.render(scene, params, spp=1)
        assert np.all(np.isfinite(np.asarray(img)))
        dr.backward(dr.sum(img * mi.TensorXf(W), axis=None))
        rev = np.asarray(dr.grad(params[key]), dtype=np.float64).ravel()
        for c in range(3):
            _put(params, key, base, grad=True)
            dr.set_grad(params[key], _opaque(type(params[key]), np.eye(3)[c]))
            img = mi.render(scene, params, spp=1)
            dr.forward_to(img)
            fwd.append(np.asarray(dr.grad(img), dtype=np.float64))
            dr.disable_grad(params[key])
            diff = {}
            for h in (1e-3, 2e-3):
                _put(params, key, base + h * np.eye(3)[c])
                up = np.asarray(mi.render(scene, spp=1), dtype=np.float64)
                _put(params, key, base - h * np.eye(3)[c])
                diff[h] = (up - np.asarray(mi.render(scene, spp=1), dtype=np.float64)) / (2 * h)
            fd.append((4 * diff[1e-3] - diff[2e-3]) / 3)
    finally:
        dr.disable_grad(params[key])
        _put(params, key, base)
    assert np.all(np.isfinite(rev)), rev
    dots = np.array([float(np.sum(g * W)) for g in fwd])
    assert np.allclose(rev, dots, rtol=1e-4, atol=1e-4 * np.abs(dots).max()), (rev, dots)
    pixel = [float(np.abs(g - f).max() / np.abs(f).max()) for g, f in zip(fwd, fd)]
    weighted = [abs(float(np.sum(W * (g - f)))) / float(np.sum(W * np.abs(f))) for g, f in zip(fwd, fd)]
    print(method, "light position: worst pixel error / largest", pixel, "weighted sum rel. error", weighted)
    for g in fwd:
        assert np.all(np.isfinite(g)) and np.abs(g).max() > 0
    if method == "exact":
        assert max(weighted) <= 1e-3 and max(pixel) <= 2e-3
    else:
        assert max(pixel) > 1e-2
