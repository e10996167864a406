"""Lit intervals by sampled visibility (mitsuba_airlight/model/shadows.py, ``exact=False``), against
float64 geometry computed here in numpy: a sphere's shadow along a line is one interval (the shadow
volume of a convex body from a point light is convex), found by dense sampling of the exact
segment-sphere test. Checked: the lit set's measure in the equiangular angle theta agrees to the
refinement tolerance where the shadow is wider than the point spacing; a segment behind a wall is
unlit; a shadow thinner than the spacing is caught in expectation over the jitter; scenes without
occluders and null-BSDF boundaries do no visibility work and never shadow.
"""
from __future__ import annotations

import math

import numpy as np

import mitsuba as mi

from mitsuba_airlight.tools.render import ensure_variant

ensure_variant("llvm_ad_rgb")

from mitsuba_airlight.model import shadows  # noqa: E402

C, R = np.array([0.0, 0.0, 0.0]), 1.0     # the occluding sphere
P = np.array([0.3, 4.0, -0.2])            # the light


def scene_with(*shapes):
    return mi.load_dict({"type": "scene", **{f"s{i}": s for i, s in enumerate(shapes)}})


def sphere():
    return {"type": "sphere", "center": C.tolist(), "radius": R, "bsdf": {"type": "diffuse"}}


def shadow_rays(n, seed):
    """Rays from a ring around the scene aimed at points of the sphere's shadow cone (beyond the
    sphere as seen from the light), so most cross the shadow; t_b: the first hit or inf."""
    rng = np.random.default_rng(seed)
    axis = (C - P) / np.linalg.norm(C - P)
    s = rng.uniform(1.5, 6.0, n)
    perp = rng.normal(size=(n, 3))
    perp -= np.outer(perp @ axis, axis)
    perp /= np.linalg.norm(perp, axis=1)[:, None]
    target = C + np.outer(s, axis) + perp * rng.uniform(0.0, 1.2, n)[:, None]
    o = rng.normal(size=(n, 3))
    o = C + 9.0 * o / np.linalg.norm(o, axis=1)[:, None]
    d = target - o
    d /= np.linalg.norm(d, axis=1)[:, None]
    return o, d


def seg_hits_sphere(x, p, c=C, r=R):
    """float64: does the segment x -> p (x: (m, 3)) meet the sphere (c, r)?"""
    v = p - x
    tt = np.clip(((c - x) * v).sum(1) / (v * v).sum(1), 0.0, 1.0)
    closest = x + tt[:, None] * v
    return np.linalg.norm(closest - c, axis=1) <= r


def lit_theta_measure_ref(o, d, t_a, t_b, p, m=20001, c=C, r=R):
    """float64: the measure in theta of the lit part of [t_a, t_b] (dense midpoint sampling)."""
    t_h = np.dot(p - o, d)
    h = np.linalg.norm(p - o - t_h * d)
    th_a = math.atan2(t_a - t_h, h)
    th_b = math.pi / 2 if not np.isfinite(t_b) else math.atan2(t_b - t_h, h)
    th = th_a + (np.arange(m) + 0.5) / m * (th_b - th_a)
    x = o + np.outer(t_h + h * np.tan(th), d)
    vis = ~seg_hits_sphere(x, p, c, r)
    return vis.mean() * (th_b - th_a), th_b - th_a, h, t_h


def ours(occ, o, d, t_b, p, xi, samples=shadows.DEFAULT_SAMPLES, refine=shadows.DEFAULT_REFINE):
    n = len(o)
    iv = shadows.lit_intervals(occ, mi.Vector3f(*o.T), mi.Vector3f(*d.T), mi.Float(np.zeros(n)),
                               mi.Float(t_b), mi.Point3f(*[float(x) for x in p]), mi.Float(xi), samples, refine)
    to = lambda xs: np.array([np.asarray(x, dtype=float) for x in xs])  # noqa: E731
    return to(iv.t_in), to(iv.t_out), to(iv.lit).astype(bool), np.asarray(iv.transitions)


def first_hit(scene, o, d):
    si = scene.ray_intersect(mi.Ray3f(mi.Point3f(*o.T), mi.Vector3f(*d.T)))
    return np.where(np.asarray(si.is_valid()), np.asarray(si.t, dtype=float), np.inf)


def theta_measure(t_in, t_out, lit, t_h, h):
    th = lambda t: np.arctan2(t - t_h, h)  # noqa: E731
    return np.where(lit, th(np.where(np.isfinite(t_out), t_out, 1e30)) - th(t_in), 0.0).sum(0)


def test_sphere_shadow_matches_float64_geometry():
    scene = scene_with(sphere())
    occ = shadows.Occluders.of(scene, exact=False)
    o, d = shadow_rays(600, 3)
    t_b = first_hit(scene, o, d)
    xi = np.random.default_rng(4).uniform(size=len(o))
    t_in, t_out, lit, changes = ours(occ, o, d, t_b, P, xi)
    wide = thin_found = thin_missed = 0
    for i in range(len(o)):
        ref, span, h, t_h = lit_theta_measure_ref(o[i], d[i], 0.0, t_b[i], P)
        got = theta_measure(t_in[:, i], t_out[:, i], lit[:, i], t_h, h)
        spacing = span / shadows.DEFAULT_SAMPLES
        # per transition: the bisection's bracket, plus the dense reference's resolution
        tol = 2 * spacing / 2 ** shadows.DEFAULT_REFINE + 4 * span / 20001
        assert changes[i] <= 2
        if span - ref > spacing:
            # wider than the spacing: a point always falls inside, each gap holds at most one
            # change of visibility, so both ends are refined
            wide += 1
            assert abs(got - ref) <= tol, (i, got, ref, tol, changes[i])
        else:
            # narrower: found (then refined as above) or missed whole, by the jitter
            found = abs(got - ref) <= tol
            missed = abs(got - span) <= tol
            assert found or missed, (i, got, ref, span)
            thin_found += found and ref < span - tol
            thin_missed += missed and not found
    assert wide > 300, (wide, thin_found, thin_missed)   # thin shadows: see the jitter test below


def test_segment_behind_a_wall_is_unlit():
    """A point light behind a wall larger than the view: every segment on the other side is dark."""
    wall = {"type": "rectangle", "bsdf": {"type": "diffuse"},
            "to_world": mi.ScalarTransform4f().translate([0, 0, 2]).scale(50)}
    occ = shadows.Occluders.of(scene_with(wall), exact=False)
    rng = np.random.default_rng(1)
    n = 64
    o = np.column_stack([rng.uniform(-3, 3, n), rng.uniform(-3, 3, n), np.full(n, -1.0)])
    d = rng.normal(size=(n, 3)) * [0.3, 0.3, 0.0] + [0, 0, -1]
    d /= np.linalg.norm(d, axis=1)[:, None]
    _, _, lit, _ = ours(occ, o, d, np.full(n, np.inf), np.array([0.0, 0.0, 5.0]), rng.uniform(size=n),
                        samples=4, refine=4)
    assert not lit.any()


def test_thin_shadow_is_caught_in_expectation_over_the_jitter():
    """A small sphere whose shadow spans about a third of the point spacing: at one jitter it is
    missed or found; averaged over jitters the lit measure converges to the exact one."""
    r = 0.12
    small = {"type": "sphere", "center": [0.0, 0.0, 0.0], "radius": r, "bsdf": {"type": "diffuse"}}
    occ = shadows.Occluders.of(scene_with(small), exact=False)
    p = np.array([0.0, 1.0, 0.0])
    o, d = np.array([[-20.0, -1.0, 0.0]]), np.array([[1.0, 0.0, 0.0]])
    ref, span, h, t_h = lit_theta_measure_ref(o[0], d[0], 0.0, 40.0, p, c=np.zeros(3), r=r)
    samples = 4
    assert 0.2 < (span - ref) / (span / samples) < 0.5          # thinner than the spacing
    xi = (np.arange(1024) + 0.5) / 1024                        # the jitter, stratified
    n = len(xi)
    t_in, t_out, lit, _ = ours(occ, np.repeat(o, n, 0), np.repeat(d, n, 0), np.full(n, 40.0), p, xi,
                               samples=samples)
    got = theta_measure(t_in, t_out, lit, t_h, h)
    missed = np.isclose(got, span, rtol=1e-5)
    assert 0.05 < missed.mean() < 0.95                          # the thin shadow is not always found
    assert abs(got.mean() - ref) < 2e-3 * (span - ref) + 1e-4 * span, (got.mean(), ref, span)


def test_without_occluders_no_visibility_work():
    """Only null-BSDF boundaries (a fog box): nothing can shadow, the segment comes back whole."""
    box = {"type": "cube", "bsdf": {"type": "null"}}
    occ = shadows.Occluders.of(scene_with(box), exact=False)
    assert not occ.any
    o, d = shadow_rays(16, 5)
    t_in, t_out, lit, changes = ours(occ, o, d, np.full(16, 7.0), P, np.full(16, 0.5))
    assert lit.shape[0] == 1 and lit.all() and np.all(t_in == 0) and np.all(t_out == 7.0)
    assert np.all(changes == 0)


def test_null_boundaries_never_shadow():
    """A fog box around the sphere: only the sphere shadows (the same intervals as without the box)."""
    box = {"type": "cube", "bsdf": {"type": "null"}, "to_world": mi.ScalarTransform4f().scale(3)}
    occ = shadows.Occluders.of(scene_with(box, sphere()), exact=False)
    assert occ.any and len(occ.names) == 1
    ref_occ = shadows.Occluders.of(scene_with(sphere()), exact=False)
    o, d = shadow_rays(64, 6)
    t_b = np.full(64, np.inf)
    xi = np.full(64, 0.37)
    a = ours(occ, o, d, t_b, P, xi, samples=4, refine=4)     # small kernels: equality is checked
    b = ours(ref_occ, o, d, t_b, P, xi, samples=4, refine=4)
    for x, y in zip(a[:3], b[:3]):
        np.testing.assert_array_equal(x, y)


def test_rays_far_from_the_occluders_skip_the_visibility_queries():
    occ = shadows.Occluders.of(scene_with(sphere()), exact=False)
    p = mi.Point3f(100.0, 0.0, 0.0)
    far = occ.may_shadow(p, mi.Point3f(100.0, 5.0, 0.0), mi.Point3f(100.0, 10.0, 0.0))
    near = occ.may_shadow(p, mi.Point3f(-5.0, 0.0, 0.0), mi.Point3f(-5.0, 1.0, 0.0))
    assert not bool(far[0]) and bool(near[0])
