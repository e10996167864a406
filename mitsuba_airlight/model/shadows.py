r"""Volumetric shadows: the parts of a camera-ray segment that a point light reaches past the scene's
geometry, as a list of lit intervals (``airlight`` integrates them through ``AnalyticBase.lit_pieces``;
the baselines query visibility per node instead, ``AnalyticBase.unless_shadowed``).

Along :math:`x(t) = o + t d` on :math:`[t_a, t_b]` with a light at :math:`p`, the lit set is
:math:`\{t : \text{the segment } x(t) \to p \text{ crosses no occluder}\}`; the dual formulation
integrates it exactly piece by piece, so what has to be found is where visibility changes. Two ways:

* **Closed form** for convex occluders (closed convex meshes, convex planar meshes, spheres:
  :mod:`shadow_volumes`): each one's shadow meets the ray in one interval, found exactly (to float32)
  without a visibility query; the lit set is the segment less their union (:func:`_gaps`).
* **Sampled visibility** for every other occluder (all of them with ``exact=False``), below.

Sampled visibility, in the equiangular angle :math:`\theta = \arctan((t - t_h)/h)` (:math:`t_h`, :math:`h`: the
light's closest approach, :mod:`mitsuba_airlight.core.geometry`), where the integrand's weight
:math:`dt/r^2 = d\theta/h` is uniform:

1. **Visibility at** :math:`N + 2` **points**: both segment ends (moved inward by
   :data:`END_INSET` of the angle range, so that a segment ending on a surface does not shadow itself)
   and :math:`N` stratified points :math:`\theta_k = \theta_a + (k + \xi)\,\Delta\theta / N` with one
   jitter :math:`\xi \in [0, 1)` per ray from the sampler. One any-hit query per point
   (``scene.ray_test`` toward the light on a scene of the occluders alone, see :class:`Occluders`).
2. **Refinement**: in every gap between neighbouring points whose visibility differs, ``refine``
   bisection steps in :math:`\theta` place the transition to within
   :math:`\Delta\theta / N / 2^{\text{refine}}` (the midpoint of the last bracket). A feature found at
   one jittered point only and refined to less than one spacing :math:`s = \Delta\theta/N` is widened
   to :math:`s` (:func:`_widen_thin`): it is found with probability (its width)/:math:`s`.
3. **Intervals**: the lit runs between transitions, at most :math:`\lceil (N + 2)/2 \rceil` per ray,
   as ``(t_in, t_out, lit)`` slots (``lit`` false: an empty slot).

What is exact, and what is not: a shadow (or a gap of light) wider than the spacing :math:`s` always
contains a point and each of its ends lies in its own gap, so it is exact to the refinement tolerance.
The width in :math:`\theta` of a shadow is the angle its occluder subtends *at the light*, so
:math:`s` is to be compared with the angular size of the occluders seen from the lamp. A narrower one
is missed at some jitters and found at others; widened to :math:`s` when found, its measure in
:math:`\theta` is estimated without bias (the integral, to first order in the variation of the
integrand over one spacing), and its error falls as the jitter is averaged over spp. Two changes of
visibility within one gap cancel unseen, and consecutive thin features (a comb) are kept as refined
(biased toward the lit side by their detection probability).

Model only what the scene needs: :meth:`Occluders.of` finds the shapes that can cast a shadow (a
non-null BSDF; null-BSDF medium boundaries never shadow) and splits them between the two ways; a scene
without any does no visibility work at all (one interval: the segment), one with convex occluders only
traces no query, and per ray the sampled queries are masked off where the triangle spanned by the
light and the segment misses the sampled occluders' bounding box (:meth:`Occluders.may_shadow`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import drjit as dr
import mitsuba as mi
import numpy as np

from mitsuba_airlight.core.geometry import Geometry
from mitsuba_airlight.errors import SceneError
from mitsuba_airlight.model import shadow_volumes
from mitsuba_airlight.model.lanes import compacted
from mitsuba_airlight.model.params import Kept, host, host_matrix, traverse

#: the segment's end points are tested this fraction of the angle range inside the segment: a segment
#: ending on a surface would otherwise test visibility from the surface itself
END_INSET = 1e-4
#: the shadow query (from the light) stops this fraction of the distance short of the tested point: a
#: point of the segment near a surface (its inset end at a hit) is not shadowed by that surface itself
#: through float32 error (~1e-7 of the distance). Small against END_INSET's move: at 1e-4, fog within
#: 1e-4 of the distance in front of a wall was lit by a light behind it (a segment fully behind a wall
#: came out at 1.5e-4 of its unshadowed value instead of 0; tests/test_volumetric_shadows.py)
SHADOW_INSET = 1e-6
#: a lit gap between closed-form shadows (or a shadow and the segment's end) narrower than this fraction
#: of its distance along the ray is float32 rounding, not light: a camera ray ending on an occluder
#: meets its plane at a t that differs from the hit distance by ~1e-7 relative (a segment fully behind
#: a wall kept a 2e-9 sliver of light), and boxes that touch leave a gap of that size between them
GAP_TOL = 1e-5
#: a closed-form shadow reaching within this fraction of a bounded segment's end distance of that end
#: is taken to reach it, and one starting there is dropped: a segment ending on a surface lies on one
#: side of its plane, but float32 (and shadow_volumes.PLANE_INSET) move the plane's crossing near the
#: end by ~1e-7 |x| / sin(incidence): a ray meeting a rectangle's dark side at 2e-3 rad kept a lit
#: sliver 1.2e-5 of its length long
END_SNAP = 1e-4
#: default number of stratified visibility points per segment (N) and of bisection steps per change
DEFAULT_SAMPLES = 8
DEFAULT_REFINE = 10


@dataclass
class Occluders:
    """The shapes that can shadow the fog, in a scene of their own (any-hit queries never stop at a
    null-BSDF boundary; ``scene`` is None when there are none), split into the convex ones whose
    shadow intervals are found in closed form (``convex``, :mod:`shadow_volumes`) and the rest, found
    by sampled visibility on a scene of their own (``sampled``, with its bounding box; None when every
    occluder is convex)."""
    scene: object = None
    bbox_min: tuple = (0.0, 0.0, 0.0)
    bbox_max: tuple = (0.0, 0.0, 0.0)
    names: list = field(default_factory=list)
    convex: list = field(default_factory=list)
    sampled: object = None
    rest: list = field(default_factory=list)
    exact: bool = True

    @staticmethod
    def of(scene, exact: bool = True) -> "Occluders":
        """``exact``: convex shapes in closed form (at most ``shadow_volumes.MAX_EXACT``); false: every
        occluder by sampled visibility."""
        shapes = [s for s in scene.shapes()
                  if s.bsdf() is None or not mi.has_flag(s.bsdf().flags(), mi.BSDFFlags.Null)]
        if not shapes:
            return Occluders()
        convex, rest = [], []
        for s in shapes:
            pieces = shadow_volumes.convex_of(s) if exact else None
            # tubes: in closed form per light, for the lights beside them (Occluders.for_light)
            if pieces and pieces[0].kind != "tube" and len(convex) + len(pieces) <= shadow_volumes.MAX_EXACT:
                convex += pieces
            else:
                rest.append(s)
        box = mi.ScalarBoundingBox3f()
        for s in rest:
            box.expand(s.bbox())
        return Occluders(_scene_of(shapes), tuple(box.min), tuple(box.max), [s.id() for s in shapes],
                         convex, _scene_of(rest) if rest else None, rest, exact)

    @property
    def any(self) -> bool:
        return self.scene is not None

    def refreshed(self) -> "Occluders":
        """The same occluders with the convex ones' geometry read again (``params.update()`` may
        have moved them); itself when nothing moved."""
        shapes = list(dict.fromkeys(c.shape for c in self.convex))   # each Mitsuba shape once, in order
        now = []
        for s in shapes:
            pieces = shadow_volumes.convex_of(s)
            if pieces is None:
                raise SceneError(f"airlight: occluder '{s.id()}' is no longer convex after a parameter "
                                 f"update (its shadows were found in closed form); load the scene again")
            now += pieces
        if now == self.convex:
            return self
        return Occluders(self.scene, self.bbox_min, self.bbox_max, self.names, now, self.sampled, self.rest,
                         self.exact)

    def rest_now(self) -> list:
        """Per sampled occluder, as it is now: (:func:`covering_balls`, its 'tube'
        :class:`~shadow_volumes.ConvexShape` or None), read once for all lights."""
        return covering_balls(self.rest, tubes=self.exact)

    def for_light(self, p, axis=None, cutoff=None, rest_now=None) -> "Occluders":
        """The occluders as light from ``p`` (host floats) meets them.

        * Within its cone (unit ``axis``, half-angle ``cutoff`` in radians; None: a point light): an
          occluder whose surface lies outside the cone only meets rays from ``p`` that light
          nothing, so it shadows no lit fog (exact; the street's poles stand outside every lamp's
          cone).
        * Tubes (Mitsuba cylinders) beside the light are shadows in closed form; when every kept
          sampled occluder is such a tube, no visibility query is left (``sampled`` None).
        The kept sampled shapes stay in the full sampled scene (no new Mitsuba scene per light), with
        the bounding box narrowed to them. ``rest_now``: :meth:`rest_now`."""
        if not self.any:
            return self
        p = np.asarray(p, dtype=float)
        spot = axis is not None
        axis = np.asarray(axis, dtype=float) if spot else None
        # a shape's surface can meet the cone only where every cover of it does
        convex = [c for c in self.convex if not spot or (balls_meet_cone(*c.covering_balls(), p, axis, cutoff)
                                                         and balls_meet_cone(*c.bounding_ball(), p, axis, cutoff))]
        box = mi.ScalarBoundingBox3f()
        kept = []
        for s, (balls, tube) in zip(self.rest, self.rest_now() if rest_now is None else rest_now):
            if not spot or (balls_meet_cone(*balls, p, axis, cutoff)
                            and balls_meet_cone(*_bbox_ball(s), p, axis, cutoff)):
                box.expand(s.bbox())
                kept.append(tube)
        if kept and all(t is not None and t.sees_tube_whole(p) for t in kept) and \
                len(convex) + len(kept) <= shadow_volumes.MAX_EXACT:
            convex, kept, box = convex + kept, [], mi.ScalarBoundingBox3f()
        if not convex and not kept:
            return Occluders()
        if len(convex) == len(self.convex) and len(kept) == len(self.rest):
            return self
        return Occluders(self.scene, tuple(box.min), tuple(box.max), self.names, convex,
                         self.sampled if kept else None, self.rest, self.exact)

    def may_shadow(self, p, a, b):
        """Per ray: whether the sampled occluders' bounding box overlaps the bounding box of the
        triangle (light ``p``, segment ends ``a``, ``b``): false means none of them can lie between the
        light and any point of the segment (conservative: true does not mean shadowed)."""
        lo = dr.minimum(dr.minimum(p, a), b)
        hi = dr.maximum(dr.maximum(p, a), b)
        ok = mi.Bool(True)
        for i in range(3):
            ok &= (lo[i] <= self.bbox_max[i]) & (hi[i] >= self.bbox_min[i])
        return ok

    def visible(self, x, p, active=True, scene=None):
        """Per lane: the light at ``p`` is seen from ``x`` (no occluder of ``scene``, by default all
        of them, on the segment between). The query runs from the light toward ``x``: the light is
        near the occluders, while ``x`` may be 1e4 distances away (the far end of an infinite
        segment), where float32 ray-shape intersections lose their accuracy (a sphere seen from 2e4
        away reported false hits)."""
        to = x - p
        dist = dr.norm(to)
        ray = mi.Ray3f(p, to / dr.maximum(dist, 1e-30))
        ray.maxt = dist * (1.0 - SHADOW_INSET)
        return ~(scene or self.scene).ray_test(ray, mi.Bool(active) & (dist > 0))


#: margin (radians) of the cone test of :meth:`Occluders.for_light`: far above float32 rounding of the
#: host geometry (~1e-7), far below any cone a user would tell apart from the next
CONE_MARGIN = 1e-4


def covering_balls(shapes, tubes: bool = False) -> list:
    """Per shape, (balls, tube): balls (centres ``(n, 3)``, radii ``(n,)``, host floats) whose union
    holds its surface (a triangle each for a mesh, a chain along the axis for a cylinder, a sphere
    itself, a disk's bounding ball; any other shape's bounding box ball), and for a cylinder with
    ``tubes`` its 'tube' :class:`~shadow_volumes.ConvexShape` (None otherwise). The analytic shapes'
    transforms are read component by component, once per variable (:func:`params.host_matrix`: a
    Matrix4f read whole packs it in a kernel of its own, one per shape and light made the street's
    frame 1.2k launches)."""
    analytic = [s for s in shapes if not s.is_mesh() and s.class_name() in ("Cylinder", "Disk", "Sphere")]
    mats = {id(s): host_matrix(traverse(s)["to_world"].matrix) for s in analytic}
    out = []
    for s in shapes:
        m = mats.get(id(s))

        def make(s=s, m=m):
            tube = shadow_volumes.tube_of(s, m=m) if tubes and m is not None and s.class_name() == "Cylinder" else None
            return _balls_of(s, m), tube
        # read again at every frame: an analytic shape whose transform did not change keeps its covers
        # (the street's 32 poles and arms took 6 ms of numpy per frame)
        out.append(make() if m is None else _COVERS.get(s, (tubes, m.tobytes()), make))
    return out


#: :func:`covering_balls` of the analytic shapes seen, per shape while its transform is unchanged
_COVERS = Kept(1024)


def _balls_of(shape, m):
    name = shape.class_name()
    if shape.is_mesh():
        v = np.asarray(host(shape.vertex_positions_buffer()), dtype=float).reshape(-1, 3)
        tri = v[np.asarray(host(shape.faces_buffer()), dtype=np.int64).reshape(-1, 3)]
        c = tri.mean(axis=1)
        return c, np.max(np.linalg.norm(tri - c[:, None, :], axis=2), axis=1)
    if m is not None:
        o = m[:3, 3]
        radius = float(max(np.linalg.norm(m[:3, 0]), np.linalg.norm(m[:3, 1])))
        if name == "Cylinder":
            return shadow_volumes.axis_balls(o, m[:3, 2], radius)
        if name == "Sphere":
            radius = float(np.max(np.linalg.norm(m[:3, :3], axis=0)))
        return o[None, :], np.array([radius])
    return _bbox_ball(shape)


def _bbox_ball(shape):
    """The ball (centre ``(1, 3)``, radius ``(1,)``) around a shape's bounding box."""
    b = shape.bbox()
    lo, hi = np.array(b.min, dtype=float), np.array(b.max, dtype=float)
    return (0.5 * (lo + hi))[None, :], np.array([0.5 * float(np.linalg.norm(hi - lo))])


def balls_meet_cone(c, r, p, axis, cutoff) -> bool:
    """Whether any ball (centres ``c``, radii ``r``) meets the cone from ``p`` about ``axis`` of
    half-angle ``cutoff`` (widened by :data:`CONE_MARGIN`): the directions from ``p`` into a ball
    are a cap of angular radius asin(r / |c - p|) about ``c - p``."""
    v = np.asarray(c, dtype=float).reshape(-1, 3) - p
    dist = np.linalg.norm(v, axis=1)
    r = np.asarray(r, dtype=float)
    if np.any(dist <= r):
        return True
    angle = np.arccos(np.clip(v @ axis / dist, -1.0, 1.0))
    return bool(np.any(angle - np.arcsin(r / dist) <= cutoff + CONE_MARGIN))


def _scene_of(shapes):
    return mi.load_dict({"type": "scene", **{f"occluder_{i}": s for i, s in enumerate(shapes)}})


@dataclass
class LitIntervals:
    """Up to ``len(t_in)`` lit intervals per ray: slot ``k`` is ``[t_in[k], t_out[k]]`` where
    ``lit[k]``; ``transitions`` counts the visibility changes found (for tests and statistics)."""
    t_in: list
    t_out: list
    lit: list
    transitions: object = None


def _theta_range(geo, t_a, t_b):
    th_a = dr.atan2(t_a - geo.t_h, geo.h)
    th_b = dr.select(dr.isfinite(t_b), dr.atan2(dr.select(dr.isfinite(t_b), t_b, 0.0) - geo.t_h, geo.h),
                     0.5 * math.pi)
    return th_a, th_b


def _t_of(geo, th):
    return geo.t_h + geo.h * dr.tan(th)


def _points(th_a, th_b, samples, xi):
    """The angles tested: the inset ends and ``samples`` stratified, jittered points between."""
    span = th_b - th_a
    pts = [th_a + END_INSET * span]
    pts += [th_a + (k + xi) / samples * span for k in range(samples)]
    pts.append(th_b - END_INSET * span)
    return pts


def _bisect(occ, x_of, p, lo, hi, vis_lo, steps, active):
    """The angle of the visibility change in [lo, hi] (visible at lo iff ``vis_lo``), to
    (hi - lo) / 2^steps: the midpoint of the final bracket."""
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        same = occ.visible(x_of(mid), p, active) == vis_lo
        lo = dr.select(same, mid, lo)
        hi = dr.select(same, hi, mid)
    return 0.5 * (lo + hi)


def _widen_thin(th_x, change, pts, spacing):
    """A feature (shadow, or a gap of light) found at one jittered point only, and refined to less than
    one spacing, is widened to one spacing about its refined middle: it is found with probability
    (its width / the spacing), so counting it as one spacing estimates its measure in theta without
    bias (counted as refined, thin shadows came out too light on average by that probability:
    2/3 of a 0.24 rad shadow at 0.74 rad spacing). Kept inside its neighbouring points, so their
    visibility stands; consecutive such points (a comb of thin features) are left as refined."""
    iso = [change[k - 1] & change[k] for k in range(1, len(pts) - 1)]
    for j, k in enumerate(range(1, len(pts) - 1)):
        alone = iso[j]                  # (no &=: it would change iso[j] itself, read again below)
        if j > 0:
            alone = alone & ~iso[j - 1]
        if j + 1 < len(iso):
            alone = alone & ~iso[j + 1]
        lo, hi = th_x[k - 1], th_x[k]
        thin = alone & (hi - lo < spacing)
        mid = 0.5 * (lo + hi)
        th_x[k - 1] = dr.select(thin, dr.maximum(mid - 0.5 * spacing, pts[k - 1]), lo)
        th_x[k] = dr.select(thin, dr.minimum(mid + 0.5 * spacing, pts[k + 1]), hi)


def _refined(occ, o, d, p, pts, vis, change, steps):
    """The angle of each gap's change of visibility (bisected, :func:`_bisect`; the gap's start where
    it has none), each gap's bisection run on the compacted rays whose visibility changes there: the
    cost is ``steps`` queries per change found, not per gap and ray (bisecting every gap of every ray
    made shadowed frames 4x the unshadowed ones)."""
    dr.eval(*vis, *pts, *change)
    out = []
    for k in range(len(pts) - 1):
        idx, keep, _ = compacted(change[k])
        g = lambda x: dr.gather(type(x), x, idx)  # noqa: E731
        o_, d_ = g(o), g(d)
        p_ = g(p) if dr.width(p) > 1 else p
        geo = Geometry.of(o_, d_, p_)
        th = _bisect(occ, lambda th: o_ + d_ * _t_of(geo, th), p_, g(pts[k]), g(pts[k + 1]), g(vis[k]),
                     steps, keep)
        full = dr.zeros(type(th), dr.width(pts[k]))
        dr.scatter(full, th, idx, keep)
        out.append(dr.select(change[k], full, pts[k]))
    return out


def _store(t_in, t_out, lit, closes, slot, start, end):
    """Write the run [start, end] into slot ``slot`` of the lanes where ``closes``."""
    for k in range(len(t_in)):
        here = closes & (slot == k)
        t_in[k] = dr.select(here, start, t_in[k])
        t_out[k] = dr.select(here, end, t_out[k])
        lit[k] |= here


def lit_intervals(occ: Occluders, o, d, t_a, t_b, p, xi, samples: int = DEFAULT_SAMPLES,
                  refine: int = DEFAULT_REFINE, active=True) -> LitIntervals:
    """The lit intervals of the segment [t_a, t_b] of the rays (o, d) for a light at ``p`` (see the
    module docstring): those of the sampled occluders (:func:`_sampled`) less the closed-form shadows
    of the convex ones (:func:`_gaps`). ``xi``: one jitter in [0, 1) per ray. Without occluders: the
    segment itself. The closed-form ends are differentiable in ``p``, ``t_a``, ``t_b``; the sampled
    ones are detached."""
    active = mi.Bool(active)
    # the ends keep their precision (a spot's cone interval comes in double, see core.light) in the
    # intervals returned; visibility itself is found in the rays' Float type
    T = type(t_a) if dr.is_array_v(t_a) else mi.Float
    t_a, t_b = T(t_a), T(t_b)
    if occ.sampled is not None:
        with dr.suspend_grad():     # a step function of the pose: detached
            iv = _sampled(Occluders(occ.sampled, occ.bbox_min, occ.bbox_max), o, d, t_a, t_b, dr.detach(p),
                          xi, samples, refine, active)
    else:
        iv = LitIntervals([t_a], [t_b], [active & (t_b > t_a)], mi.UInt32(0))
    if not occ.convex:
        return iv
    shadows = _closed_form(occ.convex, o, d, p, t_a, t_b)
    g_in, g_out, g_ok = _gaps([T(lo) for lo, _ in shadows], [T(hi) for _, hi in shadows], t_a, t_b)
    t_in, t_out, lit = [], [], []
    for a, b, ok in zip(iv.t_in, iv.t_out, iv.lit):
        for ga, gb, gok in zip(g_in, g_out, g_ok):
            lo, hi = dr.maximum(a, ga), dr.minimum(b, gb)
            t_in.append(lo)
            t_out.append(hi)
            lit.append(ok & gok & (hi > lo))
    cuts = sum((dr.select((lo > t_a) & (lo < hi), 1, 0) + dr.select((hi < t_b) & (lo < hi), 1, 0)
                for lo, hi in shadows), mi.UInt32(0))
    return LitIntervals(t_in, t_out, lit, iv.transitions + cuts)


def _closed_form(convex, o, d, p, t_a, t_b):
    """The shadow interval of each convex occluder; what depends on the light alone is evaluated
    first, once, where the light is one position for the batch (width 1): the per-ray kernel then
    only clips (shafts_window: 9.3k -> 6.5k operations per ray)."""
    setups = [c.setup(p) for c in convex]
    if dr.width(p) == 1:
        dr.eval(setups)
    return [c.interval(s, o, d, t_a, t_b) for c, s in zip(convex, setups)]


def _gaps(lo, hi, t_a, t_b):
    """The lit gaps of [t_a, t_b] between shadow intervals ``[lo[k], hi[k]]`` (any order, overlapping
    or empty; ends within END_SNAP of t_b moved to it), as K + 1 disjoint slots without sorting: a gap starts at t_a or at a shadow's end that
    no other shadow covers (of shadows ending at the same point, the first one's end) and ends at
    the nearest shadow start after it, or t_b. K^2 comparisons per ray."""
    K = len(lo)
    snap = dr.select(dr.isfinite(t_b), t_b - dr.minimum(END_SNAP * dr.abs(t_b), 0.5 * (t_b - t_a)), dr.inf)
    lo = [dr.select(x >= snap, t_b, dr.maximum(x, t_a)) for x in lo]
    hi = [dr.select(x >= snap, t_b, dr.minimum(x, t_b)) for x in hi]
    valid = [h > l for l, h in zip(lo, hi)]
    starts = [t_a] + hi
    g_in, g_out, g_ok = [], [], []
    for k, s in enumerate(starts):
        covered = mi.Bool(False)
        end = type(t_b)(t_b)
        for j in range(K):
            if j == k - 1:
                continue
            covered |= valid[j] & (lo[j] <= s) & ((s < hi[j]) | ((s == hi[j]) & (j < k - 1)))
            end = dr.select(valid[j] & (lo[j] >= s), dr.minimum(end, lo[j]), end)
        scale = dr.abs(dr.select(dr.isfinite(end), end, s))
        ok = ~covered & (end - s > GAP_TOL * scale) & (valid[k - 1] if k > 0 else True)
        g_in.append(s)
        g_out.append(end)
        g_ok.append(ok)
    return g_in, g_out, g_ok


def _sampled(occ: Occluders, o, d, t_a, t_b, p, xi, samples, refine, active) -> LitIntervals:
    """The lit intervals found by sampled visibility on the occluders of ``occ.scene`` (steps 1-3 of
    the module docstring)."""
    T = type(t_a)
    seg_a, seg_b = t_a, t_b
    t_a, t_b = mi.Float(t_a), mi.Float(t_b)
    geo = Geometry.of(o, d, p)
    th_a, th_b = _theta_range(geo, t_a, t_b)
    need = active & occ.may_shadow(p, o + d * dr.select(dr.isfinite(t_a), t_a, 0.0),
                                   o + d * _t_of(geo, th_b - END_INSET * (th_b - th_a)))

    def x_of(th):
        return o + d * _t_of(geo, th)

    pts = _points(th_a, th_b, samples, xi)
    vis = [occ.visible(x_of(th), p, need) | ~need for th in pts]
    change = [need & (vis[g] != vis[g + 1]) for g in range(len(pts) - 1)]
    th_x = _refined(occ, o, d, p, pts, vis, change, refine)
    _widen_thin(th_x, change, pts, (th_b - th_a) / samples)
    slots = (len(pts) + 1) // 2
    t_in = [T(0.0) for _ in range(slots)]
    t_out = [T(0.0) for _ in range(slots)]
    lit = [mi.Bool(False) for _ in range(slots)]
    slot = mi.UInt32(0)
    start = seg_a                          # where the current lit run began (if one is open)
    changes = mi.UInt32(0)
    for g in range(len(pts) - 1):
        t_x = T(_t_of(geo, th_x[g]))
        closes = change[g] & vis[g]        # a lit run ends at t_x
        _store(t_in, t_out, lit, closes, slot, start, t_x)
        start = dr.select(change[g] & ~vis[g], t_x, start)
        slot += dr.select(closes, 1, 0)
        changes += dr.select(change[g], 1, 0)
    _store(t_in, t_out, lit, active & vis[-1], slot, start, seg_b)  # the run reaching t_b
    lit = [x & (hi > lo) for x, lo, hi in zip(lit, t_in, t_out)]
    return LitIntervals(t_in, t_out, lit, changes)
