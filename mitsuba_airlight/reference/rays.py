"""Random hard rays for checking the core against the reference: one generator per named class.

Every class is drawn reproducibly from ``seed`` (an int, or a ``numpy.random.Generator`` that is used
and advanced as it is: ``np.random.default_rng`` returns a Generator unchanged, so callers that draw
several batches from one stream get the same rays as when the draws were written inline). Values are
float32-representable where the core sees them in float32 (``f32``), so the reference can be evaluated
at exactly the inputs the float32 kernel gets. Tests (``tests/test_dual.py``, ``tests/test_properties.py``)
and scripts (``scripts/fuzz.py``, ``scripts/degree_table.py``) draw their rays here.

Classes:

* :func:`mixed_rays`: everything at once, the property tests' and the fuzzer's classes (camera near the
  origin or 1e5 away; the light placed as in :data:`LIGHT_PLACEMENTS`; segments of length 0 … inf; σ_t
  0 … 1e3, albedo 0 … 1; spot axes toward the ray or anywhere). The ranges are the module's constants,
  shared with the hypothesis strategies of ``tests/test_properties.py``;
* :func:`uniform_rays`: cameras in a box around one light, any direction, finite or infinite;
* :func:`near_light_rays`: a third of the rays aimed within 0.05 of the light, finite or infinite,
  thin to moderately thick media (the fit-degree table);
* :func:`hg_peak_rays`: rays passing 3e-5 .. 1e-2 of their distance beside the light (the HG peaks);
* :func:`vacuum_on_line_rays`: the light on the ray line or 1e-9 .. 1e-7 of its distance off it,
  behind the segment start (vacuum: ζ in the E1 float32 failure band);
* :func:`spot_cone_edge_rays`: rays through a spot cone's footprint, many grazing its edges;
* :func:`spot_rays`: a spot D away passing h = h_rel D from the ray, the axis along the ray, a cone
  edge through the ray near its closest point, or anywhere;
* :func:`far_spot_rays`: narrow spots 1e3 .. 1e5 away lighting the camera, the ray leaving at 1 .. 170°;
* :func:`apex_grazing_rays`: rays passing 1e-6 .. 1e-4 × distance from a spot's apex, the axis
  toward the ray near its closest point.

Also here: what the comparison of a drawn case with the reference excludes (:func:`excluded`) and the
documented accuracy bound per HG ``g`` (:func:`hg_bound`).

May import: NumPy (and the reference's own modules); nothing else of the package.
"""
from __future__ import annotations

import math

import numpy as np

from mitsuba_airlight.reference.quadrature import inscatter

FLT_MAX = float(np.finfo(np.float32).max)
FLT_MIN = float(np.finfo(np.float32).tiny)   # smallest normal float32, 1.18e-38


def f32(x):
    """x rounded to float32, as float64 (what the float32 kernel sees)."""
    return np.asarray(x, dtype=np.float32).astype(float)


def _unit_rows(rng, n):
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def unit(v):
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _rotate(v, k, ang):
    """v rotated by ang about the unit axis k (Rodrigues)."""
    return v * math.cos(ang) + np.cross(k, v) * math.sin(ang) + k * (k @ v) * (1 - math.cos(ang))


# ---------------------------------------------------------------------------------------------
# The mixed class: the property tests' and the fuzzer's rays
# ---------------------------------------------------------------------------------------------

#: where the light sits, drawn uniformly from this tuple (``free`` twice: the common case):
#: ``free``: ``t_h`` ahead or behind along the ray, ``10^H_FREE_EXP`` beside it; ``behind``: behind the
#: camera, ``10^H_BEHIND_EXP`` beside the ray; ``on_ray``: on the ray line; ``near_ray``: ``10^H_NEAR_EXP``
#: × its distance off the ray line; ``at_camera``: at the camera; ``far``: anywhere within
#: ``FAR_LIGHT`` of the camera in each coordinate
LIGHT_PLACEMENTS = ("free", "free", "behind", "on_ray", "near_ray", "at_camera", "far")
CAMERA_NEAR, CAMERA_FAR = 10.0, 1e5    # camera coordinates within +-CAMERA_NEAR, one in five +-CAMERA_FAR
T_H_RANGE, T_H_EXP = (-30.0, 60.0), (-3.0, 5.0)   # the light's ray parameter: uniform, or 10^uniform
H_FREE_EXP, H_BEHIND_EXP, H_NEAR_EXP = (-3.0, 2.0), (-3.0, 1.0), (-8.0, 0.0)
FAR_LIGHT = 1e5
T_A_RANGE, T_A_EXP = (0.0, 30.0), (-6.0, 5.0)   # segment start: 0, uniform or 10^uniform
LENGTH_EXP = (-6.0, 5.0)                          # segment length: 0, 10^uniform or inf
SIGMA_T_EXP = (-6.0, 3.0)                         # σ_t: 0 or 10^uniform; albedo: 1 or uniform in [0, 1]
INTENSITY_EXP = (-2.0, 3.0)
AXIS_TARGET = 40.0                                # spot axes toward o + [0, AXIS_TARGET] d, or anywhere


def mixed_rays(n, seed, spot=False):
    """n rays of every class at once (the constants above; camera far from the origin in 20 %, each
    light placement 1/7, segment start 0 / uniform / log-uniform, length 0 (10 %) / log-uniform / inf,
    vacuum in 15 %, albedo 1 in 30 %), as a dict of float32-representable columns ``o, d, p, t_a, t_b,
    sigma_t, sigma_s, I`` (and ``axis`` with ``spot``: toward a point of the ray in half the rays)."""
    rng = np.random.default_rng(seed)
    far_o = rng.uniform(size=n) < 0.2
    o = rng.uniform(-1, 1, (n, 3)) * np.where(far_o, CAMERA_FAR, CAMERA_NEAR)[:, None]
    d = f32(_unit_rows(rng, n))
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    a = _unit_rows(rng, n)
    nn = a - np.sum(a * d, axis=1, keepdims=True) * d
    nn /= np.linalg.norm(nn, axis=1, keepdims=True)
    t_h = np.where(rng.uniform(size=n) < 0.5, rng.uniform(*T_H_RANGE, n), 10 ** rng.uniform(*T_H_EXP, n))
    mode = rng.integers(0, len(LIGHT_PLACEMENTS), n)
    hfree = 10 ** rng.uniform(*H_FREE_EXP, n)
    hnear = 10 ** rng.uniform(*H_NEAR_EXP, n) * np.maximum(np.abs(t_h), 1e-3)
    p = o + t_h[:, None] * d + hfree[:, None] * nn
    is_ = lambda name: (mode == LIGHT_PLACEMENTS.index(name))[:, None]  # noqa: E731
    h_behind = 10 ** rng.uniform(*H_BEHIND_EXP, n)   # drawn after hfree, hnear (the stream's order)
    p = np.where(is_("behind"), o - np.abs(t_h)[:, None] * d + h_behind[:, None] * nn, p)
    p = np.where(is_("on_ray"), o + t_h[:, None] * d, p)
    p = np.where(is_("near_ray"), o + t_h[:, None] * d + hnear[:, None] * nn, p)
    p = np.where(is_("at_camera"), o, p)
    p = np.where(is_("far"), o + rng.uniform(-FAR_LIGHT, FAR_LIGHT, (n, 3)), p)
    u = rng.uniform(size=n)
    t_a = np.where(u < 0.5, 0.0, np.where(u < 0.75, rng.uniform(*T_A_RANGE, n), 10 ** rng.uniform(*T_A_EXP, n)))
    u = rng.uniform(size=n)
    length = np.where(u < 0.1, 0.0, np.where(u < 0.55, 10 ** rng.uniform(*LENGTH_EXP, n), np.inf))
    t_a = f32(t_a)
    t_b = f32(t_a + length)
    sigma_t = np.where(rng.uniform(size=n) < 0.15, 0.0, 10 ** rng.uniform(*SIGMA_T_EXP, n))
    albedo = np.where(rng.uniform(size=n) < 0.3, 1.0, rng.uniform(0, 1, n))
    sigma_s = albedo * np.where(sigma_t > 0, sigma_t, 0.1)
    cols = dict(o=f32(o), d=d, p=f32(p), t_a=t_a, t_b=t_b, sigma_t=f32(sigma_t), sigma_s=f32(sigma_s),
                I=f32(10 ** rng.uniform(*INTENSITY_EXP, n)))
    if spot:
        toward = rng.uniform(size=n) < 0.5
        tgt = o + rng.uniform(0, AXIS_TARGET, n)[:, None] * d - p
        nt = np.linalg.norm(tgt, axis=1, keepdims=True)
        ax = np.where(toward[:, None] & (nt > 1e-6), tgt / np.maximum(nt, 1e-300), _unit_rows(rng, n))
        cols["axis"] = f32(ax / np.linalg.norm(ax, axis=1, keepdims=True))
    return cols


# ---------------------------------------------------------------------------------------------
# Point lights
# ---------------------------------------------------------------------------------------------

def uniform_rays(n, seed):
    """Cameras uniform in [-2, 2]^3, directions uniform, the light at (0.3, -0.2, 0.5); half the
    segments infinite, the rest of length 0.5 .. 10. Returns float32 ``o, d``, the light ``p``, ``t_b``."""
    rng = np.random.default_rng(seed)
    o = rng.uniform(-2, 2, (n, 3))
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    p = np.array([0.3, -0.2, 0.5])
    tb = np.where(rng.uniform(size=n) < 0.5, np.inf, rng.uniform(0.5, 10, n))
    return f32(o), f32(d), p, tb


def near_light_rays(n, seed):
    """Cameras uniform in [-3, 3]^3 around the light at (0.2, -0.1, 0.4), a third of the rays aimed
    within 0.05 of it (normal spread), the rest within ~2; half the segments infinite, the rest of length
    1 .. 12; σ_t log-uniform in [0.02, 3]. Returns float32 ``o, d, p, t_b, sigma_t``."""
    rng = np.random.default_rng(seed)
    o = rng.uniform(-3, 3, (n, 3))
    p = f32([0.2, -0.1, 0.4])
    tgt = p + rng.normal(size=(n, 3)) * np.where(rng.uniform(size=(n, 1)) < 1 / 3, 0.05, 2.0)
    d = tgt - o
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    tb = np.where(rng.uniform(size=n) < 0.5, np.inf, rng.uniform(1, 12, n))
    st = np.exp(rng.uniform(np.log(0.02), np.log(3.0), n))
    return f32(o), f32(d), p, tb, f32(st)


def hg_peak_rays(n, seed):
    """Rays passing 3e-5 .. 1e-2 of their distance (0.3 .. 30) beside the light, so that a long part
    of them looks at the light along the ray (the forward HG peak, mu -> 1, before the light) or
    away from it (the backward peak, mu -> -1, past it); finite (ending past the light) or not,
    vacuum to sigma_t = 3. Returns float32 ``o, d, p`` (one light per ray), ``t_b``, ``sigma_t``,
    ``sigma_s``."""
    rng = np.random.default_rng(seed)
    o = f32(rng.uniform(-2, 2, (n, 3)))
    d = rng.normal(size=(n, 3))
    d = f32(d / np.linalg.norm(d, axis=1, keepdims=True))
    dist = np.exp(rng.uniform(np.log(0.3), np.log(30), n))
    off = np.exp(rng.uniform(np.log(3e-5), np.log(1e-2), n)) * dist
    e = rng.normal(size=(n, 3))
    e -= (e * d).sum(1, keepdims=True) * d
    p = f32(o + dist[:, None] * d + off[:, None] * e / np.linalg.norm(e, axis=1, keepdims=True))
    tb = np.where(rng.uniform(size=n) < 0.5, np.inf, dist * rng.uniform(1.01, 4, n))
    st = f32(np.where(rng.uniform(size=n) < 0.2, 0.0, np.exp(rng.uniform(np.log(3e-3), np.log(3.0), n))))
    return o, d, p, tb, st, f32(np.maximum(st, 0.05) * 0.8)


def vacuum_on_line_rays(n, seed):
    """The camera at 0 looking along +z, the light at t_h in [-5, 20] on the ray line (30 %) or 1e-9 ..
    1e-7 × max(|t_h|, 1) off it; the segment starts 0.1 .. 100 past max(t_h, 0) and is infinite or
    1.02 .. 10 times its start. Returns ``p`` (n, 3), ``t_a``, ``t_b`` (float64; round them)."""
    rng = np.random.default_rng(seed)
    t_h = rng.uniform(-5.0, 20.0, n)
    h = np.where(rng.uniform(size=n) < 0.3, 0.0, 10 ** rng.uniform(-9, -7, n) * np.maximum(np.abs(t_h), 1.0))
    t_a = np.maximum(t_h, 0.0) + 10 ** rng.uniform(-1, 2, n)
    t_b = np.where(rng.uniform(size=n) < 0.5, math.inf, t_a * 10 ** rng.uniform(0.01, 1, n))
    p = np.column_stack([h, np.zeros(n), t_h])
    return p, t_a, t_b


# ---------------------------------------------------------------------------------------------
# Spot lights
# ---------------------------------------------------------------------------------------------

def spot_cone_edge_rays(n, seed):
    """A spot at (0, 2, 0) shining down -y; rays from the plane z = 4 (x in [-3, 3], y in [-1, 1])
    through points of the plane z = 0 (x in [-1.5, 1.5], y in [-1, 1.5]) around the cone's footprint,
    many of them grazing its edges; infinite. Returns float32 ``o, d``, the light ``p``, its ``axis``."""
    rng = np.random.default_rng(seed)
    p = np.array([0.0, 2.0, 0.0])
    axis = np.array([0.0, -1.0, 0.0])
    o = f32(np.column_stack([rng.uniform(-3, 3, n), rng.uniform(-1, 1, n), np.full(n, 4.0)]))
    tgt = np.column_stack([rng.uniform(-1.5, 1.5, n), rng.uniform(-1, 1.5, n), np.zeros(n)])
    d = tgt - o
    d = f32(d / np.linalg.norm(d, axis=1, keepdims=True))
    return o, d, p, axis


def spot_rays(D, h_rels, n_per, seed, o_scale=1.0):
    """Rays from near o_scale * (random) with the light D away, passing h = h_rel D from it, the spot
    axis (a) tilted off -d or +d (the beam along the ray, toward or away from the camera), (b) with a
    cone edge (cutoff 20° or beam 12°, ±30 %) through a point of the ray near its closest point, (c)
    anywhere; n_per rays per h_rel, the three kinds in turn. float32-representable inputs; rows
    ``(o, d, p, axis, h_rel)``."""
    rng = np.random.default_rng(seed)
    rows = []
    for h_rel in h_rels:
        for i in range(n_per):
            d = f32(unit(rng.normal(size=3)))
            o = f32(o_scale * rng.uniform(-1, 1, 3))
            n = unit(np.cross(d, rng.normal(size=3)))
            h = h_rel * D
            p = f32(o + D * math.sqrt(1 - h_rel * h_rel) * d + h * n)
            kind = i % 3
            if kind == 0:
                ax = (d if i % 2 else -d) + rng.normal(size=3) * 10 ** rng.uniform(-6, -1)
            elif kind == 1:
                t_h = float(d @ (p - o))
                to = unit(o + (t_h + 3 * h * rng.normal()) * d - p)
                edge = math.radians(rng.choice([20.0, 12.0])) * (1 + 0.3 * rng.uniform(-1, 1))
                ax = _rotate(to, unit(np.cross(to, rng.normal(size=3))), edge)
            else:
                ax = rng.normal(size=3)
            rows.append((o, d, p, f32(unit(ax)), h_rel))
    return rows


def far_spot_rays(n, seed, light_dir, D):
    """Cameras in [-1, 1]^3, a spot at ``D * light_dir`` whose axis points at the camera, tilted 0 .. 8°;
    rays leaving the camera at 1 .. 170° from the direction light -> camera. Returns float32 ``o, p``
    (n, 3), ``axis``, ``d``."""
    rng = np.random.default_rng(seed)
    o = f32(rng.uniform(-1, 1, (n, 3)))
    P = f32(np.tile(light_dir / np.linalg.norm(light_dir) * D, (n, 1)))
    lc = (o - P) / np.linalg.norm(o - P, axis=1, keepdims=True)     # light -> camera
    r = rng.normal(size=(n, 3))
    r -= np.sum(r * lc, axis=1, keepdims=True) * lc
    r /= np.linalg.norm(r, axis=1, keepdims=True)
    tj = np.radians(rng.uniform(0, 8, n))[:, None]
    ax = f32(lc * np.cos(tj) + r * np.sin(tj))
    r2 = rng.normal(size=(n, 3))
    r2 -= np.sum(r2 * lc, axis=1, keepdims=True) * lc
    r2 /= np.linalg.norm(r2, axis=1, keepdims=True)
    th = np.radians(rng.uniform(1, 170, n))[:, None]
    d = lc * np.cos(th) + r2 * np.sin(th)
    d = f32(d / np.linalg.norm(d, axis=1, keepdims=True))
    return o, P, ax, d


def apex_grazing_rays(n, seed, D):
    """Rays passing h = 1e-6 .. 1e-4 × D from a spot at D (|p| up to D), the camera D before the closest
    point; the axis toward a point of the ray within 3 h of the closest point, tilted by ~5°; half the
    segments (even rows) infinite, the rest ending within 2 h of the closest point; σ_t uniform in
    [0, 2/D]. Returns float32 ``o, d, p, axis, t_b, sigma_t``."""
    rng = np.random.default_rng(seed)
    k = 10.0 ** rng.uniform(-6, -4, n)              # h / distance
    h = k * D
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    nn = rng.normal(size=(n, 3))
    nn -= np.sum(nn * d, axis=1, keepdims=True) * d
    nn /= np.linalg.norm(nn, axis=1, keepdims=True)
    P = rng.uniform(-1, 1, (n, 3)) * D
    X = P - h[:, None] * nn                         # the closest point on the ray
    o = X - D * d
    u0 = rng.uniform(-3, 3, n)
    ax = (X + (h * u0)[:, None] * d) - P
    ax /= np.linalg.norm(ax, axis=1, keepdims=True)
    ax += rng.normal(size=(n, 3)) * math.radians(5.0)
    ax /= np.linalg.norm(ax, axis=1, keepdims=True)
    o, d, P, ax = f32(o), f32(d), f32(P), f32(ax)
    t_b = np.where(np.arange(n) % 2 == 0, np.inf, f32(D + h * rng.uniform(-2, 2, n)))
    st = f32(rng.uniform(0, 2.0 / D, n))
    return o, d, P, ax, t_b, st


# ---------------------------------------------------------------------------------------------
# Comparing a drawn case (a dict of o, d, p, t_a, t_b, sigma_t, sigma_s, I, axis) with the reference
# ---------------------------------------------------------------------------------------------

def case_reference(case, g=0.0, cone=None):
    """The reference for one case (HG ``g``, ``cone`` = (cutoff, beam) in degrees or None)."""
    spot = None if cone is None else (case["axis"], cone[0], cone[1])
    return inscatter(case["o"], case["d"], case["t_a"], case["t_b"], case["p"], case["I"],
                     case["sigma_t"], case["sigma_s"], phase=g, spot=spot)


def geometry(case):
    """(t_h, h, distance |p - o|) in float64 of the float32 inputs (as the core computes them)."""
    dd = np.asarray(f32(case["d"]), float)
    dd = dd / np.linalg.norm(dd)
    delta = case["p"] - case["o"]
    t_h = float(delta @ dd)
    h = float(np.linalg.norm(delta - t_h * dd))
    return t_h, h, float(np.linalg.norm(delta))


def light_to_segment(case):
    """Distance from the light to the closed segment (float64 of the float32 inputs)."""
    t_h, h, _ = geometry(case)
    t = min(max(t_h, case["t_a"]), case["t_b"])
    return math.hypot(h, t - t_h) if math.isfinite(t) else h


def excluded(case, ref):
    """Why the float32 result cannot be compared with the reference (None: it can): the reference is
    not a normal float32, or the light lies within the core's documented floor of the segment.
    Everything else is compared: segments that subtend a small angle at the light (the core's Gauss
    rule in v, dual._gauss_rule_v) and spot rays grazing the apex (the lit interval reaches the core in
    double precision, angular.cone_interval(double=True)) included."""
    if not math.isfinite(ref) or ref > FLT_MAX:
        return "reference infinite / above float32 range"
    if 0.0 < ref < FLT_MIN:
        # (not excluded, rarely drawn: an HG/spot result within ~1/(2 sigma_s f) of FLT_MIN can also
        # flush, the closed form's T(t) x term underflowing before sigma_s and f multiply it)
        return "reference below the float32 normal range"
    if light_to_segment(case) <= 1e-6 * (geometry(case)[2] + 1e-3):
        return "light within 1e-6 x distance of the segment (h floored by the core)"
    return None


def hg_bound(g):
    """The documented float32 bound for HG ``g`` (README): isotropic 1e-4, |g| <= 0.9 2e-4, |g| <= 0.99
    1e-3, None beyond (finiteness only). Spot lights: at least 1e-3."""
    g = abs(g)
    if g == 0:
        return 1e-4
    if g <= 0.9:
        return 2e-4
    if g <= 0.99:
        return 1e-3
    return None
