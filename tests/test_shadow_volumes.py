"""Closed-form shadow intervals of convex occluders (mitsuba_airlight/model/shadow_volumes.py) and the
lit gaps between them (shadows._gaps), against float64 geometry computed here in numpy: for each ray,
whether the segment from the light to a point of the ray meets the shape (slab test in the box's own
frame; plane crossing inside the rectangle; distance to the sphere's centre), at dense points, and the
interval ends found by float64 bisection on that test.

Checked: interval ends within END_TOL of the distance for rotated, non-uniformly scaled boxes, a
rectangle lit from either side and a sphere; a light inside a closed box or a ball (segments outside
fully shadowed, inside never); which shapes are recognized (boxes merged by Mitsuba into one mesh and
touching each other come apart as separate convex pieces; a non-convex mesh, an ellipsoid and a disk
go to sampled visibility, a cylinder (an open tube) is exact for lights beside it and sampled for
lights that see into it, in the tube case against a float64 segment test of the open tube); the gaps between overlapping, nested, touching and empty shadows
against a numpy set difference; an occluder moved through params.update() moves its shadow.
"""
from __future__ import annotations

import numpy as np
import pytest

import mitsuba as mi

from mitsuba_airlight.tools.render import ensure_variant

ensure_variant("llvm_ad_rgb")

import mitsuba_airlight  # noqa: E402,F401  (registers the integrator)
from mitsuba_airlight.model import shadow_volumes as sv, shadows  # noqa: E402

T = mi.ScalarTransform4f
P = np.array([0.3, 4.0, -0.2])        # the light
#: interval ends against float64, in the angle at the light (the integrand's weight is uniform in it):
#: float32 plane and cone coefficients and one division (measured worst: box 2.8e-7, rectangle 2.3e-6,
#: sphere 6.5e-6 rad, the sphere's where a ray grazes the tangent cone)
END_TOL = 2e-5


def pt(v):
    return mi.Point3f(*[float(x) for x in v])


def box_matrix():
    return T().translate([0.5, 0.2, -0.3]).rotate([1, 1, 0], 30).scale([0.7, 0.4, 0.9])


def box_hit(m_inv):
    """float64: does the segment x -> p (x: (k, 3)) meet the box [-1, 1]^3 of inverse matrix ``m_inv``?"""
    def hit(x, p):
        a = (m_inv @ np.r_[p, 1.0])[:3]
        b = (np.c_[x, np.ones(len(x))] @ m_inv.T)[:, :3]
        v = b - a
        with np.errstate(divide="ignore", invalid="ignore"):
            t0, t1 = (-1 - a) / v, (1 - a) / v
        lo = np.where(v != 0, np.minimum(t0, t1), np.where(np.abs(a) <= 1, -np.inf, np.inf))
        hi = np.where(v != 0, np.maximum(t0, t1), np.where(np.abs(a) <= 1, np.inf, -np.inf))
        return np.maximum(lo.max(1), 0.0) <= np.minimum(hi.min(1), 1.0)
    return hit


def rect_hit(m):
    """float64: does the segment x -> p cross the rectangle ``m`` ([-1, 1]^2 at z = 0)?"""
    m_inv = np.linalg.inv(m)

    def hit(x, p):
        a = (m_inv @ np.r_[p, 1.0])[:3]
        b = (np.c_[x, np.ones(len(x))] @ m_inv.T)[:, :3]
        with np.errstate(divide="ignore", invalid="ignore"):
            q = a + (b - a) * (a[2] / (a[2] - b[:, 2]))[:, None]
        return (a[2] * b[:, 2] < 0) & (np.abs(q[:, 0]) <= 1) & (np.abs(q[:, 1]) <= 1)
    return hit


def sphere_hit(c, r):
    def hit(x, p):
        v = p - x
        tt = np.clip(((c - x) * v).sum(1) / (v * v).sum(1), 0.0, 1.0)
        return np.linalg.norm(x + tt[:, None] * v - c, axis=1) <= r
    return hit


def theta(o, d, t):
    """The angle at the light of the point at t (the integrand's weight is uniform in it)."""
    t_h = np.dot(P - o, d)
    h = np.linalg.norm(P - o - t_h * d)
    return np.arctan2(t - t_h, h) if np.isfinite(t) else 0.5 * np.pi


def reference_interval(o, d, t_b, hit, m=2001):
    """float64: (lo, hi) of the ray's shadow (one interval: the shadow of a convex body is convex),
    or None; ends bisected to 1e-13 on the segment test. Points uniform in t on a bounded segment
    (plus 60 within 1e-2 .. 1e-6 of its end),
    uniform in atan(t) on an unbounded one (out to ~2500 distances; the end at infinity tested at 1e6)."""
    u = (np.arange(m) + 0.5) / m
    ts = u * t_b if np.isfinite(t_b) else np.tan(0.5 * np.pi * u) * (1.0 + np.linalg.norm(o - P))
    if np.isfinite(t_b):     # and densely before a bounded end: a ray grazing the surface it ends on
        ts = np.unique(np.r_[ts, t_b * (1.0 - np.logspace(-2, -6, 60))])   # has a shadow sliver there
    inside = hit(o + ts[:, None] * d, P)
    if not inside.any():
        return None
    k0, k1 = np.flatnonzero(inside)[[0, -1]]

    def one(t):
        return bool(hit((o + t * d)[None], P)[0])

    def edge(a, b):       # one(a) != one(b)
        ha = one(a)
        for _ in range(80):
            c = 0.5 * (a + b)
            if one(c) == ha:
                a = c
            else:
                b = c
        return 0.5 * (a + b)
    lo = 0.0 if k0 == 0 and one(0.0) else edge(ts[k0 - 1] if k0 else 0.0, ts[k0])
    end = t_b if np.isfinite(t_b) else 1e6
    if k1 < m - 1:
        hi = edge(ts[k1], ts[k1 + 1])
    elif one(end):
        hi = t_b
    else:
        hi = edge(ts[k1], end)
    return lo, hi


def rays_toward(centre, n, seed, spread=1.5):
    """n rays from a sphere of radius 6 about ``centre`` toward points of the shape's shadow region."""
    rng = np.random.default_rng(seed)
    o = centre + 6.0 * (lambda v: v / np.linalg.norm(v, axis=1)[:, None])(rng.normal(size=(n, 3)))
    tgt = centre + rng.normal(size=(n, 3)) * spread
    tgt = tgt + (tgt - P) * rng.uniform(0, 1.5, n)[:, None]
    d = tgt - o
    d /= np.linalg.norm(d, axis=1)[:, None]
    return np.asarray(o, np.float32).astype(float), np.asarray(d, np.float32).astype(float)


def ours(shape, o, d, t_b, p=P):
    lo, hi = shape.interval(shape.setup(pt(p)), mi.Point3f(*o.T), mi.Vector3f(*d.T), mi.Float(np.zeros(len(o))),
                            mi.Float(t_b))
    return np.asarray(lo, float), np.asarray(hi, float)


def one_shape(shape_dict):
    scene = mi.load_dict({"type": "scene", "s": shape_dict})
    return scene, scene.shapes()[0]


def check_against_float64(shape_dict, hit, centre, seed):
    scene, shape = one_shape(shape_dict)
    pieces = sv.convex_of(shape)
    assert pieces is not None and len(pieces) == 1
    o, d = rays_toward(centre, 300, seed)
    si = scene.ray_intersect(mi.Ray3f(mi.Point3f(*o.T), mi.Vector3f(*d.T)))
    t_b = np.where(np.asarray(si.is_valid()), np.asarray(si.t, float), np.inf)
    lo, hi = ours(pieces[0], o, d, t_b)
    worst, n_shadowed = 0.0, 0
    for i in range(len(o)):
        ref = reference_interval(o[i], d[i], t_b[i], hit)
        # ends in the last END_SNAP of a bounded segment count as its end (as in shadows._gaps)
        th = lambda t: theta(o[i], d[i], t_b[i] if t >= t_b[i] * (1 - shadows.END_SNAP) else t)  # noqa: E731
        mine = (th(lo[i]), th(hi[i])) if hi[i] > lo[i] else (0.0, 0.0)
        if ref is None or th(ref[1]) - th(ref[0]) < END_TOL:
            assert mine[1] - mine[0] <= END_TOL, (i, lo[i], hi[i], ref)
            continue
        n_shadowed += 1
        worst = max(worst, abs(mine[0] - th(ref[0])), abs(mine[1] - th(ref[1])))
    print(pieces[0].kind, "rays shadowed", n_shadowed, "of", len(o), "worst end error", worst)
    assert n_shadowed >= 60
    assert worst <= END_TOL


def test_box_shadow_matches_float64():
    m = box_matrix()
    check_against_float64({"type": "cube", "to_world": m, "bsdf": {"type": "diffuse"}},
                          box_hit(np.linalg.inv(np.array(m.matrix, float).reshape(4, 4))), np.array([0.5, 0.2, -0.3]), 1)


@pytest.mark.parametrize("flip", [False, True])
def test_rectangle_shadow_from_either_side(flip):
    """A single-sided rectangle still shadows from both sides (as the any-hit query does)."""
    m = T().translate([-0.4, 1.5, 0.4]).rotate([0, 1, 1], 50 + (180 if flip else 0)).scale(0.8)
    check_against_float64({"type": "rectangle", "to_world": m}, rect_hit(np.array(m.matrix, float).reshape(4, 4)),
                          np.array([-0.4, 1.5, 0.4]), 2)


def test_sphere_shadow_matches_float64():
    c, r = np.array([0.6, 0.5, 0.4]), 0.8
    check_against_float64({"type": "sphere", "center": c.tolist(), "radius": r}, sphere_hit(c, r), c, 3)


TUBE = dict(p0=np.array([1.5, -1.0, 0.2]), p1=np.array([0.9, 6.0, -0.6]), r=0.45)


def tube_hit(p0, p1, r):
    """float64: does the segment x -> p meet the open tube (the side of the cylinder p0 -> p1 of radius
    r, no caps)? Where the segment crosses the infinite cylinder's surface, inside the length."""
    axis = p1 - p0
    length = np.linalg.norm(axis)
    a = axis / length

    def hit(x, p):
        v = p - x
        w = x - p0
        wp, vp = w - np.outer(w @ a, a), v - np.outer(v @ a, a)
        A, B, C = (vp * vp).sum(1), (wp * vp).sum(1), (wp * wp).sum(1) - r * r
        disc = B * B - A * C
        sq = np.sqrt(np.maximum(disc, 0.0))
        out = np.zeros(len(x), bool)
        with np.errstate(divide="ignore", invalid="ignore"):
            for s_ in ((-B - sq) / A, (-B + sq) / A):
                z = w @ a + s_ * (v @ a)
                out |= (disc >= 0) & (A > 0) & (s_ >= 0) & (s_ <= 1) & (z >= 0) & (z <= length)
        return out
    return hit


def tube_dict():
    return {"type": "cylinder", "p0": TUBE["p0"].tolist(), "p1": TUBE["p1"].tolist(), "radius": TUBE["r"],
            "bsdf": {"type": "diffuse"}}


def test_tube_shadow_matches_float64_for_a_light_beside_it():
    _, shape = one_shape(tube_dict())
    assert sv.convex_of(shape)[0].sees_tube_whole(P)
    check_against_float64(tube_dict(), tube_hit(TUBE["p0"], TUBE["p1"], TUBE["r"]),
                          0.5 * (TUBE["p0"] + TUBE["p1"]), 4)


def test_tube_goes_to_sampled_visibility_for_a_light_that_sees_into_it():
    """A light beyond an open end, or inside the infinite cylinder: light passes through the tube, which
    the solid's shadow would not let through; those lights keep sampled visibility for it."""
    scene = mi.load_dict({"type": "scene", "t": tube_dict()})
    occ = shadows.Occluders.of(scene)
    assert occ.convex == [] and occ.sampled is not None       # per light: Occluders.for_light
    beside = occ.for_light(P)
    assert [c.kind for c in beside.convex] == ["tube"] and beside.sampled is None
    a = (TUBE["p1"] - TUBE["p0"]) / np.linalg.norm(TUBE["p1"] - TUBE["p0"])
    for p in (TUBE["p1"] + 2.0 * a + np.array([0.3, 0.0, 0.0]),         # beyond the top end
              TUBE["p0"] + 0.5 * (TUBE["p1"] - TUBE["p0"]) + 0.1 * np.cross(a, [1.0, 0, 0])):   # inside
        there = occ.for_light(p)
        assert there.convex == [] and there.sampled is not None, p


@pytest.mark.parametrize("kind", ["box", "sphere"])
def test_light_inside_a_closed_shape_shadows_everything_outside_and_nothing_inside(kind):
    """A light inside a closed box / ball: segments outside the shape are shadowed whole, segments
    inside not at all (camera segments end on the surface, so they are one or the other)."""
    shape = ({"type": "cube", "to_world": T().scale(2.0)} if kind == "box"
             else {"type": "sphere", "center": [0, 0, 0], "radius": 2.0})
    scene, s = one_shape(shape)
    piece = sv.convex_of(s)[0]
    rng = np.random.default_rng(5)
    n = 64
    p = np.array([0.3, -0.5, 0.2])
    # outside: rays from 6 away, toward the shape (ending on it) or past it (to infinity)
    o = 6.0 * rng.normal(size=(n, 3))
    o /= np.linalg.norm(o, axis=1)[:, None] / 6.0
    d = rng.normal(size=(n, 3)) * 0.8 - o / 6.0
    d /= np.linalg.norm(d, axis=1)[:, None]
    o, d = np.asarray(o, np.float32).astype(float), np.asarray(d, np.float32).astype(float)
    si = scene.ray_intersect(mi.Ray3f(mi.Point3f(*o.T), mi.Vector3f(*d.T)))
    t_b = np.where(np.asarray(si.is_valid()), np.asarray(si.t, float), np.inf)
    lo, hi = ours(piece, o, d, t_b, p)
    assert np.all(lo == 0.0) and np.all(hi == np.asarray(t_b, np.float32))
    # inside: rays from points inside to the surface
    oi = rng.uniform(-1.0, 1.0, size=(n, 3))
    di = rng.normal(size=(n, 3))
    di /= np.linalg.norm(di, axis=1)[:, None]
    si = scene.ray_intersect(mi.Ray3f(mi.Point3f(*oi.T), mi.Vector3f(*di.T)))
    lo, hi = ours(piece, oi, di, np.asarray(si.t, float), p)
    assert np.all(hi <= lo)


def test_which_shapes_are_convex():
    """Boxes that share a BSDF are merged by Mitsuba into one mesh; those that touch (an edge in common,
    as the bars of a window frame) still come apart as separate closed pieces, and so do overlapping
    ones (the shadow of a union is the union of the shadows). A rectangle is planar; an ellipsoid, a
    disk and an elliptic cylinder are not handled in closed form, so Occluders leaves them to sampled visibility
    (as it does a merged mesh in which some piece is not convex: boxes sharing a whole face)."""
    bsdf = {"type": "diffuse", "id": "wood"}
    merged = mi.load_dict({"type": "scene", "wood": bsdf,
                           "a": {"type": "cube", "to_world": T().translate([0, 0, 0]), "bsdf": {"type": "ref", "id": "wood"}},
                           "b": {"type": "cube", "to_world": T().translate([2, 2, 0]), "bsdf": {"type": "ref", "id": "wood"}},
                           "c": {"type": "cube", "to_world": T().translate([4, 0, 0]), "bsdf": {"type": "ref", "id": "wood"}}})
    meshes = merged.shapes()
    assert len(meshes) == 1 and meshes[0].face_count() == 36        # merged by Mitsuba
    pieces = sv.convex_of(meshes[0])
    assert pieces is not None and [p.kind for p in pieces] == ["closed"] * 3
    assert all(len(p.faces) == 6 for p in pieces)
    _, rect = one_shape({"type": "rectangle"})
    assert [p.kind for p in sv.convex_of(rect)] == ["planar"]
    for other in ({"type": "sphere", "to_world": T().scale([1.0, 2.0, 1.0])}, {"type": "disk"},
                  {"type": "cylinder", "to_world": T().scale([1.0, 2.0, 3.0])}):
        _, s = one_shape(other)
        assert sv.convex_of(s) is None, other
    _, cyl = one_shape({"type": "cylinder"})
    assert [p.kind for p in sv.convex_of(cyl)] == ["tube"]
    overlap = mi.load_dict({"type": "scene", "wood": bsdf,
                            "a": {"type": "cube", "bsdf": {"type": "ref", "id": "wood"}},
                            "b": {"type": "cube", "to_world": T().translate([1.0, 1.0, 0]).scale([1.0, 0.5, 1.0]),
                                  "bsdf": {"type": "ref", "id": "wood"}}})
    # two overlapping boxes merged: each is convex on its own, but they share no edge and overlap in
    # space; their union's shadow is still the union of their shadows, so they are exact too
    assert [p.kind for p in sv.convex_of(overlap.shapes()[0])] == ["closed", "closed"]
    shared_face = mi.load_dict({"type": "scene", "wood": bsdf,
                                "a": {"type": "cube", "bsdf": {"type": "ref", "id": "wood"}},
                                "b": {"type": "cube", "to_world": T().translate([2, 0, 0]), "bsdf": {"type": "ref", "id": "wood"}}})
    assert sv.convex_of(shared_face.shapes()[0]) is None
    occ = shadows.Occluders.of(mi.load_dict({"type": "scene", "r": {"type": "rectangle"}, "d": {"type": "disk",
                                             "to_world": T().translate([0, 0, 2])}}))
    assert [c.kind for c in occ.convex] == ["planar"] and occ.sampled is not None


def test_finely_tessellated_meshes_are_left_to_sampled_visibility():
    """A planar, convex mesh of more than MAX_TRIANGLES triangles (a 17 x 17 grid: 578) is not taken in
    closed form (its faces would each be clip planes in the per-ray kernel)."""
    k = 18
    g = np.stack(np.meshgrid(np.arange(k), np.arange(k), indexing="ij"), -1).reshape(-1, 2).astype(np.float32)
    v = np.c_[g, np.zeros(len(g), np.float32)]
    quads = [(i * k + j, (i + 1) * k + j, (i + 1) * k + j + 1, i * k + j + 1) for i in range(k - 1) for j in range(k - 1)]
    f = np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))], np.uint32)
    mesh = mi.Mesh("grid", len(v), len(f))
    params = mi.traverse(mesh)
    params["vertex_positions"] = v.ravel()
    params["faces"] = f.ravel()
    params.update()
    assert len(f) > sv.MAX_TRIANGLES and sv.convex_of(mesh) is None


def test_open_bent_mesh_is_not_convex():
    """Two rectangles meeting along an edge at 90 degrees (an open, bent mesh: a book standing open)."""
    mesh = mi.Mesh("tent", 6, 4)
    params = mi.traverse(mesh)
    params["vertex_positions"] = np.array([0, 0, 0, 1, 0, 0, 1, 1, 0, 0, 1, 0, 0, 0, 1, 0, 1, 1], np.float32)
    params["faces"] = np.array([0, 1, 2, 0, 2, 3, 0, 3, 5, 0, 5, 4], np.uint32)
    params.update()
    assert sv.convex_of(mesh) is None


def test_gaps_between_any_shadows_match_a_set_difference():
    """Random shadow sets per lane (5 intervals: overlapping, nested, equal ends, touching, empty, out
    of the segment) against numpy: the lit slots are disjoint and cover exactly [t_a, t_b] minus the
    union of the shadows (to GAP_TOL: lit gaps narrower than that are dropped)."""
    rng = np.random.default_rng(7)
    n, K = 4000, 5
    lo = rng.uniform(-1, 11, (K, n)).round(1)          # rounded: many equal ends and touching
    hi = lo + rng.choice([0.0, 0.5, 1.0, 3.0, -1.0], (K, n))
    t_a, t_b = np.zeros(n), np.full(n, 10.0)
    t_b[::7] = np.inf
    g_in, g_out, g_ok = shadows._gaps([mi.Float(x) for x in lo], [mi.Float(x) for x in hi], mi.Float(t_a), mi.Float(t_b))
    g_in = np.array([np.asarray(x, float) for x in g_in])
    g_out = np.array([np.asarray(x, float) for x in g_out])
    g_ok = np.array([np.asarray(x, bool) for x in g_ok])
    grid = np.linspace(0.005, 19.995, 2000)
    for i in range(0, n, 37):
        inseg = grid < t_b[i]
        shadowed = np.zeros_like(grid, bool)
        for k in range(K):
            shadowed |= (grid > lo[k, i]) & (grid < hi[k, i])
        lit = np.zeros_like(grid, int)
        for k in range(K + 1):
            if g_ok[k, i]:
                lit += (grid > g_in[k, i]) & (grid < g_out[k, i])
        assert lit.max() <= 1, i                                   # disjoint
        assert np.array_equal(lit.astype(bool), inseg & ~shadowed), i


def test_moved_occluder_moves_its_shadow():
    """A wall moved through params.update() between two renders: the second render's lit intervals
    follow it (the convex occluders' geometry is read again before each render)."""
    scene = mi.load_dict({"type": "scene", "integrator": {"type": "airlight"},
                          "fog": {"type": "homogeneous", "sigma_t": 0.5, "albedo": 0.8},
                          "sensor": {"type": "perspective", "medium": {"type": "ref", "id": "fog"},
                                     "to_world": T().look_at([0, 0, 5], [0, 0, 0], [0, 1, 0]),
                                     "film": {"type": "hdrfilm", "width": 8, "height": 8}},
                          "lamp": {"type": "point", "position": [0, 0, -2], "intensity": 5.0},
                          "wall": {"type": "rectangle", "to_world": T().translate([0, 0, -1]).scale(20),
                                   "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0, 0, 0]}}}})
    dark = np.asarray(mi.render(scene, spp=1))
    assert np.all(dark == 0.0)                         # the lamp is behind the wall
    params = mi.traverse(scene)
    key = [k for k in params.keys() if k.endswith("to_world") and "sensor" not in k and "lamp" not in k]
    assert len(key) == 1, list(params.keys())
    params[key[0]] = T().translate([0, 0, -3]).scale(20)     # the wall now behind the lamp
    params.update()
    lit = np.asarray(mi.render(scene, spp=1))
    assert np.all(lit > 0.0)
