r"""Exact shadow intervals of convex occluders: where a point light's shadow volume of a convex shape
crosses a camera ray, in closed form (no visibility queries).

The shadow volume of a convex body :math:`C` from a point :math:`p` outside it,
:math:`S = \{x : \text{the segment } p \to x \text{ meets } C\}`, is convex (if :math:`p \to x_1` meets
:math:`C` at :math:`c_1` and :math:`p \to x_2` at :math:`c_2`, the segment :math:`c_1 c_2 \subset C` crosses
:math:`p \to y` for every :math:`y` between :math:`x_1` and :math:`x_2`), so it meets a line in one
interval. It is found per lane as follows:

* **Convex polygon** :math:`F` (a face; a planar mesh): :math:`S_F` is the cone from :math:`p` over
  :math:`F` — one half-space per edge, bounded by the plane through :math:`p` and the edge — cut by the
  half-space beyond :math:`F`'s plane. On :math:`x(t) = o + t d` every half-space is
  :math:`a + b t \ge 0`, so :math:`S_F \cap` line is a Cyrus–Beck clip of :math:`[t_a, t_b]`.
* **Closed convex mesh**: a segment from an outside :math:`p` enters :math:`C` through a face turned
  toward :math:`p`, so :math:`S` is the union of those faces' :math:`S_F`; being convex, it meets the line
  in the hull :math:`[\min t_{lo}, \max t_{hi}]` of their intervals (robust: two faces' intervals that
  abut up to rounding leave no gap). With :math:`p` inside :math:`C` every point outside :math:`C` is
  shadowed and none inside; a camera-ray segment never crosses :math:`C`'s surface (it ends there), so it
  is shadowed whole or not at all, decided at one interior point.
* **Sphere** (centre :math:`c`, radius :math:`r`, :math:`D = |c - p| > r`): :math:`S` outside the ball is
  the cone of half-angle :math:`\alpha = \arcsin(r/D)` about :math:`u = (c - p)/D` beyond the plane of the
  tangent circle, :math:`(x - p)\cdot u \ge D\cos^2\alpha`; on the line the cone is a quadratic
  inequality in :math:`t` (its forward nappe chosen by the sign of :math:`(x - p)\cdot u`), and the plane
  one more clip. Camera segments lie outside the ball (they end on it), where this is exact.
* **Tube** (Mitsuba's ``cylinder``: an open tube, no caps) from a light *beside* it (outside the
  infinite cylinder, axially between the ends): no segment from the light can enter through an open
  end, so the shadow is the capped solid's, convex, one interval. Visibility changes along the line
  only where the segment to the light starts or stops crossing the side: at the two planes through
  the light touching the cylinder, on the cones from the light through the two rims (a quadratic
  each), where the line itself crosses the cylinder or an end plane. Those candidates cut the
  segment into pieces, each classified at its middle by the exact segment test; the shadow is the
  hull of the dark pieces. A light beyond an end or inside the cylinder sees through the tube (up to
  two intervals): those lights keep sampled visibility for it (``shadows.Occluders.for_light``).

What is exact: everything above, to float32 rounding of the plane and quadric coefficients (measured in
``tests/test_shadow_volumes.py`` against float64 segment tests: interval ends within 1e-5 of the
distance; tube 2.0e-6 rad). Not covered here (left to the sampled visibility of :mod:`shadows`): meshes that are not
convex, open non-planar meshes, meshes of more than :data:`MAX_TRIANGLES` triangles or pieces of more
than :data:`MAX_FACES` faces (a finely tessellated convex mesh), disks, elliptic cylinders, and tubes
seen from a light that looks into them.

The geometry is read on the host when the scene model is built (:func:`convex_of`) and again at every
render (``shadows.Occluders.refreshed``), so shapes moved through ``params.update()`` stay right; their
vertices enter the kernel as literals (a moved occluder compiles a new kernel).
"""
from __future__ import annotations

from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np

from mitsuba_airlight.core.dual import _sort
from mitsuba_airlight.model.params import Kept, host, host_matrix, traverse

#: coplanarity and convexity tolerance, as a fraction of the shape's bounding-box diagonal: Mitsuba's
#: meshes store float32 vertices (relative rounding 6e-8), and a face bent by more than 1e-5 of the
#: shape's size is treated as a real bend (the shape is then not convex, and goes to sampled visibility)
PLANE_TOL = 1e-5
#: a point counts as beyond a face's plane only this fraction of the light's distance to the plane past
#: it (the shadow query's SHADOW_INSET in :mod:`shadows`, here in closed form): a camera ray ending on a
#: lit face lies on the plane up to float32 rounding (~1e-7), and at grazing incidence rounding put
#: the last ~1e-3 of a ray meeting a lit floor at 1e-5 rad beyond it (6e-4 of its light lost)
PLANE_INSET = 1e-6
#: meshes with more triangles, or convex pieces with more faces, go to sampled visibility: each face is
#: about five clip planes in the per-ray kernel (the window frame's 7 boxes are 42 faces), and the
#: host-side plane grouping is quadratic in the triangles (read again before every render)
MAX_TRIANGLES = 512
MAX_FACES = 32
#: at most this many convex occluders are handled in closed form; the lit gaps between them are found
#: with K^2 comparisons per ray (:func:`shadows._gaps`), and beyond 16 the sampled visibility is cheaper
MAX_EXACT = 16
#: a tube's light must lie this fraction of the radius outside the cylinder for the closed form (at the
#: surface the silhouette rectangle degenerates to a line)
TUBE_MARGIN = 1e-4
#: balls per tube axis in :func:`axis_balls` (per-light culling): a 6.7 m pole of radius 0.1 is
#: covered by balls of radius 0.103 (the street's poles, 1.1 m from their lamps, are then seen 31 deg
#: off the lamp axis instead of the 22 deg that one bounding ball gives, against the 25 deg cutoff)
AXIS_BALLS = 128


@dataclass(frozen=True)
class Face:
    """A convex polygon: vertices in order around it, a unit normal (outward for a closed shape) and
    the plane offset ``normal . vertex``."""
    verts: tuple
    normal: tuple
    offset: float

    @property
    def centroid(self):
        return tuple(float(x) for x in np.mean(np.array(self.verts), axis=0))


@dataclass(frozen=True)
class ConvexShape:
    """A convex occluder: ``kind`` 'closed' (a closed convex mesh), 'planar' (a convex planar mesh,
    shadowing from both sides), 'sphere' (``sphere``: centre and radius) or 'tube' (Mitsuba's
    ``cylinder``, an open tube: ``tube`` = base point, unit axis, length, radius; closed form only for
    lights :meth:`sees_tube_whole`, see the module docstring)."""
    name: str
    kind: str
    faces: tuple = ()
    sphere: tuple = None
    shape: object = None
    tube: tuple = None

    def sees_tube_whole(self, p) -> bool:
        """A tube's light (host floats) beside it: outside the infinite cylinder and axially within
        its length, where no segment from the light can enter the tube through an open end."""
        b0, a, length, r = (np.asarray(x, dtype=float) for x in self.tube)
        w = np.asarray(p, dtype=float) - b0
        z = float(w @ a)
        return 0.0 <= z <= float(length) and float(np.linalg.norm(w - z * a)) > float(r) * (1.0 + TUBE_MARGIN)

    def covering_balls(self):
        """Balls (centres ``(n, 3)``, radii ``(n,)``, host floats) whose union holds the shape's surface
        (a ball per face; the sphere itself): a segment from the light to a lit point that meets the
        shape meets its surface, so a light's cone that misses every ball misses its shadow."""
        if self.kind == "sphere":
            return np.array([self.sphere[0]], dtype=float), np.array([float(self.sphere[1])])
        if self.kind == "tube":
            b0, a, length, r = self.tube
            return axis_balls(np.asarray(b0, dtype=float), np.asarray(a, dtype=float) * length, r)
        balls = [(np.array(f.centroid), max(float(np.linalg.norm(np.array(v) - f.centroid)) for v in f.verts))
                 for f in self.faces]
        return np.array([b[0] for b in balls]), np.array([b[1] for b in balls])

    def bounding_ball(self):
        """One ball (centre ``(1, 3)``, radius ``(1,)``) around all of the shape: another cover, tighter
        than :meth:`covering_balls` on the side of a box's face balls that bulge out of it."""
        if self.kind == "sphere":
            return self.covering_balls()
        if self.kind == "tube":
            b0, a, length, r = (np.asarray(x, dtype=float) for x in self.tube)
            return (b0 + 0.5 * length * a)[None, :], np.array([float(np.hypot(0.5 * length, r))])
        pts = np.array([v for f in self.faces for v in f.verts], dtype=float)
        c = 0.5 * (pts.min(0) + pts.max(0))
        return c[None, :], np.array([float(np.max(np.linalg.norm(pts - c, axis=1)))])

    def setup(self, p):
        """What depends on the light at ``p`` alone (width 1 for one light: evaluated once per light,
        before the per-ray kernel): per face its use (turned toward the light, for a closed shape;
        not seen edge-on) and its half-spaces ``h . x + e >= 0``; whether ``p`` is inside."""
        if self.kind == "sphere":
            return _sphere_setup(self.sphere, p)
        if self.kind == "tube":
            return _tube_setup(self.tube, p)
        faces, inside = [], mi.Bool(True)
        for f in self.faces:
            side = dr.dot(mi.Vector3f(*f.normal), p) - f.offset     # > 0: p in front of the plane
            use = (side > 0) if self.kind == "closed" else (side != 0)
            faces.append((use, _face_halfspaces(f, side, p)))
            inside &= side < 0
        return faces, inside

    def interval(self, setup, o, d, t_a, t_b):
        """Per lane: the part ``[lo, hi]`` of ``[t_a, t_b]`` of the line ``o + t d`` in this shape's
        shadow (empty where ``hi <= lo``); ``setup``: :meth:`setup` for the light."""
        if self.kind == "sphere":
            return _sphere_shadow(self.sphere, setup, o, d, t_a, t_b)
        if self.kind == "tube":
            return _tube_shadow(self.tube, setup, o, d, t_a, t_b)
        faces, inside = setup
        t_a, t_b = mi.Float(t_a), mi.Float(t_b)
        lo, hi = dr.full(mi.Float, dr.inf, dr.width(o)), dr.full(mi.Float, -dr.inf, dr.width(o))
        for use, halfspaces in faces:
            flo, fhi = t_a, t_b
            for h, e in halfspaces:
                flo, fhi = _clip(flo, fhi, dr.dot(h, o) + e, dr.dot(h, d))
            use = use & (fhi > flo)
            lo = dr.select(use, dr.minimum(lo, flo), lo)
            hi = dr.select(use, dr.maximum(hi, fhi), hi)
        if self.kind == "closed":
            x = _interior_point(o, d, t_a, t_b)
            outside = mi.Bool(False)
            for f in self.faces:
                outside |= dr.dot(mi.Vector3f(*f.normal), x) - f.offset > 0
            lo, hi = _light_inside(inside, outside, t_a, t_b, lo, hi)
        return lo, hi


def _clip(lo, hi, a, b):
    """``[lo, hi]`` cut to ``{t : a + b t >= 0}``."""
    t = -a / dr.select(b == 0, 1.0, b)
    lo = dr.select(b > 0, dr.maximum(lo, t), lo)
    hi = dr.select(b < 0, dr.minimum(hi, t), hi)
    return lo, dr.select((b == 0) & (a < 0), -dr.inf, hi)


def _face_halfspaces(f: Face, side, p):
    """The shadow volume of the convex polygon ``f`` (light on the side ``side`` of its plane) as
    half-spaces ``(h, e)``: beyond the plane, and inside every edge plane through ``p``."""
    sgn = dr.select(side > 0, 1.0, -1.0)
    n = mi.Vector3f(*f.normal)
    # beyond the plane: sgn (n . x - offset) <= -PLANE_INSET |side|
    out = [(-sgn * n, sgn * f.offset - PLANE_INSET * dr.abs(side))]
    c = mi.Point3f(*f.centroid)
    m_verts = len(f.verts)
    for i in range(m_verts):
        qi, qj = mi.Point3f(*f.verts[i]), mi.Point3f(*f.verts[(i + 1) % m_verts])
        m = dr.cross(qi - p, qj - p)
        m = m * dr.select(dr.dot(m, c - p) >= 0, 1.0, -1.0)   # the polygon's side of the edge plane
        out.append((m, -dr.dot(m, p)))
    return out


def _interior_point(o, d, t_a, t_b):
    """A point inside the segment (1/2 unit, or half its length, past its start)."""
    t_a = mi.Float(t_a)
    return o + d * (t_a + 0.5 * dr.minimum(mi.Float(t_b) - t_a, 1.0))


def _light_inside(inside, outside, t_a, t_b, lo, hi):
    """A light inside a closed convex shape shadows all of a segment outside it and none inside: the
    segment cannot cross the surface (it ends there), so one interior point decides (``outside``)."""
    return (dr.select(inside, dr.select(outside, mi.Float(t_a), dr.inf), lo),
            dr.select(inside, dr.select(outside, mi.Float(t_b), -dr.inf), hi))


def _sphere_setup(sphere, p):
    """The tangent cone of the ball from ``p``: its axis ``u``, cos^2 of its half-angle, the plane of
    the tangent circle (``u . x >= e``) and whether ``p`` is inside the ball."""
    c, r = mi.Point3f(*sphere[0]), sphere[1]
    D = dr.norm(c - p)
    u = (c - p) / D
    cos2 = dr.maximum(1.0 - dr.square(r / D), 0.0)
    return p, u, cos2, dr.dot(u, p) + D * cos2, D <= r


def _sphere_shadow(sphere, setup, o, d, t_a, t_b):
    """The interval of the line in the shadow of a ball (see the module docstring): the forward nappe
    of the tangent cone, beyond the tangent circle's plane."""
    p, u, cos2, e, inside = setup
    w0 = o - p
    wu, du = dr.dot(w0, u), dr.dot(d, u)
    # cone: (w . u)^2 - cos2 |w|^2 >= 0 with w = w0 + t d: A t^2 + 2 B t + C >= 0
    A = dr.square(du) - cos2 * dr.dot(d, d)
    B = wu * du - cos2 * dr.dot(w0, d)
    Cq = dr.square(wu) - cos2 * dr.dot(w0, w0)
    disc = dr.square(B) - A * Cq
    real = disc > 0
    sq = dr.select(real, dr.sqrt(dr.select(real, disc, 1.0)), 0.0)   # (no infinite derivative at 0)
    # roots without cancellation: q = -(B + sign(B) sq), t = q / A and C / q
    q = -(B + dr.copysign(sq, B))
    r1 = q / dr.select(A == 0, 1.0, A)
    r2 = Cq / dr.select(q == 0, 1.0, q)
    t1, t2 = dr.minimum(r1, r2), dr.maximum(r1, r2)
    lo, hi = mi.Float(t_a), mi.Float(t_b)
    # A < 0: the cone holds between the roots (one nappe, the forward one if its middle has w.u > 0);
    # A > 0: outside them, the forward nappe on the side where d.u points
    between = A < 0
    mid_fwd = wu + 0.5 * (t1 + t2) * du > 0
    lo = dr.select(between, dr.maximum(lo, t1), dr.select(du > 0, dr.maximum(lo, t2), lo))
    hi = dr.select(between, dr.minimum(hi, t2), dr.select(du > 0, hi, dr.minimum(hi, t1)))
    none = (disc < 0) | (between & ~mid_fwd)
    # beyond the tangent circle's plane
    lo, hi = _clip(lo, hi, dr.dot(u, o) - e, du)
    hi = dr.select(none, -dr.inf, hi)
    c, r = mi.Point3f(*sphere[0]), sphere[1]
    return _light_inside(inside, dr.norm(_interior_point(o, d, t_a, t_b) - c) > r, t_a, t_b, lo, hi)


def _tube_arrays(tube):
    """A tube's (base point, unit axis, length, radius) as kernel values."""
    return mi.Point3f(*tube[0]), mi.Vector3f(*tube[1]), tube[2], tube[3]


def _tube_setup(tube, p):
    """What the tube's shadow needs of the light at ``p``: ``p`` relative to the tube (axial ``z_p``,
    radial vector ``P_perp``) and the normals of the two planes through ``p`` along the axis that touch
    the cylinder (their crossings are where a ray from ``p`` starts or stops passing the axis within
    r)."""
    b0, a, _, r = _tube_arrays(tube)
    w = p - b0
    z_p = dr.dot(w, a)
    P_perp = w - z_p * a
    rho = dr.norm(P_perp)
    e1 = P_perp / rho
    e2 = dr.cross(a, e1)
    sin = r / rho
    cos = dr.sqrt(dr.maximum(1.0 - sin * sin, 0.0))
    normals = [dr.cross(a, r * (sin * e1 + sgn * cos * e2) - P_perp) for sgn in (1.0, -1.0)]
    return p, z_p, P_perp, normals


def _roots(A, B, C):
    """Both roots of A t^2 + 2 B t + C = 0 without cancellation (NaN where there is none)."""
    disc = dr.square(B) - A * C
    sq = dr.sqrt(dr.select(disc >= 0, disc, dr.nan))
    q = -(B + dr.copysign(sq, B))
    return q / A, C / q


def _crosses_side(tube, setup, x):
    """Per lane: the segment from the light to ``x`` crosses the tube's side (the cylinder's surface
    between its ends): where the segment's squared distance to the axis, a quadratic in its
    parameter s, equals r^2 at an s in [0, 1] whose point lies between the end planes."""
    _, a, length, r = _tube_arrays(tube)
    p, z_p, P_perp, _ = setup
    v = x - p
    dz = dr.dot(v, a)
    v_perp = v - dz * a
    hit = mi.Bool(False)
    for s_ in _roots(dr.dot(v_perp, v_perp), dr.dot(P_perp, v_perp), dr.dot(P_perp, P_perp) - r * r):
        z = z_p + s_ * dz
        hit |= (s_ >= 0) & (s_ <= 1) & (z >= 0) & (z <= length)
    return hit


def _tube_shadow(tube, setup, o, d, t_a, t_b):
    """The line's interval in the shadow of a tube (a light beside it: the shadow is the capped solid's,
    convex, one interval). Visibility changes along the line only where the segment from the light
    starts or stops crossing the side: where it touches the cylinder (the two tangent planes), passes
    a rim (the cones from the light through the end circles: a quadratic each), or where the line's
    point itself crosses the cylinder or an end plane. Those candidates (spurious ones are harmless)
    cut [t_a, t_b] into pieces; each piece is classified at its middle (:func:`_crosses_side`) and the
    shadow is the hull of the shadowed ones."""
    b0, a, length, r = _tube_arrays(tube)
    p, z_p, P_perp, normals = setup
    t_a, t_b = mi.Float(t_a), mi.Float(t_b)
    w0 = o - b0
    wa, da = dr.dot(w0, a), dr.dot(d, a)
    w_perp, d_perp = w0 - wa * a, d - da * a
    cand = [-dr.dot(n, o - p) / dr.dot(n, d) for n in normals]                        # tangent planes
    cand += list(_roots(dr.dot(d_perp, d_perp), dr.dot(w_perp, d_perp), dr.dot(w_perp, w_perp) - r * r))
    cand += [-wa / da, (length - wa) / da]                                            # end planes
    for z0 in (0.0, length):                                                          # rim cones
        # |P_perp (z - z_p) + (x_perp - P_perp)(z0 - z_p)|^2 = r^2 (z - z_p)^2, linear inside in t
        V0 = P_perp * (wa - z_p) + (w_perp - P_perp) * (z0 - z_p)
        V1 = P_perp * da + d_perp * (z0 - z_p)
        dl0, dl1 = wa - z_p, da
        cand += list(_roots(dr.dot(V1, V1) - r * r * dl1 * dl1, dr.dot(V0, V1) - r * r * dl0 * dl1,
                            dr.dot(V0, V0) - r * r * dl0 * dl0))
    cand = _sort([dr.select(dr.isfinite(c) & (c > t_a), dr.minimum(c, t_b), t_a) for c in cand])
    # an unbounded segment's last piece reaches past every candidate: classified at a finite point
    far = dr.select(dr.isfinite(t_b), t_b, 2.0 * cand[-1] + dr.abs(t_a) + 1.0)
    edges = [t_a] + cand + [far]
    lo, hi = dr.full(mi.Float, dr.inf, dr.width(o)), dr.full(mi.Float, -dr.inf, dr.width(o))
    for e0, e1 in zip(edges[:-1], edges[1:]):
        dark = (e1 > e0) & _crosses_side(tube, setup, o + d * (0.5 * (e0 + e1)))
        lo = dr.select(dark, dr.minimum(lo, e0), lo)
        hi = dr.select(dark, dr.maximum(hi, e1), hi)
    return lo, dr.select(dr.isfinite(t_b) | (hi < far), hi, t_b)


def axis_balls(b0, axis, r, n: int = None):
    """Balls (centres ``(n, 3)``, radii ``(n,)``) covering a tube from ``b0`` along ``axis`` (a vector:
    its length is the tube's) of radius ``r``: a chain of ``n`` (:data:`AXIS_BALLS`)."""
    n = AXIS_BALLS if n is None else n
    u = (np.arange(n) + 0.5) / n
    half = 0.5 * float(np.linalg.norm(axis)) / n
    return b0 + u[:, None] * axis, np.full(n, float(np.hypot(half, r)))


# -- host side: which shapes are convex, and their faces -------------------------------------------

def convex_of(shape) -> list[ConvexShape] | None:
    """The shape as one or more :class:`ConvexShape` (Mitsuba merges meshes that share a BSDF into one:
    each connected piece is tested on its own), or None when some piece is not one this module
    handles."""
    name = shape.id() or shape.class_name()
    if shape.class_name() == "Sphere":
        sphere = _sphere_of(shape, name)
        return [sphere] if sphere is not None else None
    if shape.class_name() == "Cylinder":
        tube = tube_of(shape, name)
        return [tube] if tube is not None else None
    if not shape.is_mesh():
        return None
    v = np.asarray(host(shape.vertex_positions_buffer()), dtype=np.float64).reshape(-1, 3)
    tri = np.asarray(host(shape.faces_buffer()), dtype=np.int64).reshape(-1, 3)
    if len(tri) == 0 or len(tri) > MAX_TRIANGLES:
        return None
    # the occluders are read again at every frame (params.update() may move them): a mesh whose
    # vertices did not change keeps its pieces (8 boxes took 23 ms of numpy per frame)
    pieces = _MESH_PIECES.get(shape, (v.tobytes(), tri.tobytes()), lambda: _mesh_pieces(shape, name, v, tri))
    return None if pieces is None else list(pieces)


#: :func:`convex_of` of the meshes seen, per mesh while its vertices and faces are unchanged
_MESH_PIECES = Kept()


def _mesh_pieces(shape, name, v, tri):
    """:func:`convex_of` of a mesh from its vertices and faces."""
    size = float(np.linalg.norm(v.max(0) - v.min(0)))
    if size == 0:
        return None
    ids = _merged_ids(v, size)
    out = []
    for part in _components(ids[tri]):
        piece = _convex_piece(v, tri[part], ids[tri[part]], name if len(out) == 0 else f"{name}[{len(out)}]",
                              shape)
        if piece is None:
            return None
        out.append(piece)
    return out


def _merged_ids(v, size):
    """Vertex ids merged by position (a mesh stores a vertex once per face for its normals)."""
    key = np.round(v / (PLANE_TOL * size)).astype(np.int64)
    _, ids = np.unique(key, axis=0, return_inverse=True)
    return ids.ravel()


def _components(t):
    """Triangle index lists of the pieces of a mesh (``t``: merged vertex ids), joined across edges that
    exactly two triangles share: pieces that only touch (two boxes sharing an edge or a corner, as a
    merged window frame's bars do) stay apart."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    n_tri = len(t)
    edges = np.sort(np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]), axis=1)
    owner = np.tile(np.arange(n_tri), 3)
    _, inv, counts = np.unique(edges, axis=0, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    pair = counts[inv] == 2
    order = np.argsort(inv[pair], kind="stable")
    tris = owner[pair][order].reshape(-1, 2)
    graph = coo_matrix((np.ones(len(tris)), (tris[:, 0], tris[:, 1])), shape=(n_tri, n_tri))
    _, label = connected_components(graph, directed=False)
    return [np.flatnonzero(label == k) for k in np.unique(label)]


def _convex_piece(v, tri, merged, name, shape) -> ConvexShape | None:
    """One connected piece: a convex planar polygon, a closed convex polyhedron, or None."""
    size = float(np.linalg.norm(v[tri].reshape(-1, 3).max(0) - v[tri].reshape(-1, 3).min(0)))
    groups = _planes(v, tri, PLANE_TOL * size)
    if groups is None or len(groups) > MAX_FACES:
        return None
    if len(groups) == 1:
        face = _polygon(v, tri, groups[0], PLANE_TOL * size)
        return ConvexShape(name, "planar", (face,), shape=shape) if face is not None else None
    if not _closed(merged):
        return None
    pts = v[np.unique(tri)]
    centre = pts.mean(0)
    faces = []
    for g in groups:
        face = _polygon(v, tri, g, PLANE_TOL * size, outward_from=centre)
        # convex: every vertex behind every face plane
        if face is None or np.max(pts @ np.array(face.normal) - face.offset) > PLANE_TOL * size:
            return None
        faces.append(face)
    return ConvexShape(name, "closed", tuple(faces), shape=shape)


def _sphere_of(shape, name):
    m = host_matrix(traverse(shape)["to_world"].matrix)
    axes = np.linalg.norm(m[:3, :3], axis=0)
    if np.ptp(axes) > 1e-6 * axes.max():      # an ellipsoid: not handled here
        return None
    return ConvexShape(name, "sphere", sphere=(tuple(float(x) for x in m[:3, 3]), float(axes[0])), shape=shape)


def tube_of(shape, name=None, m=None):
    """A Mitsuba ``cylinder`` (an open tube: local radius 1, z in [0, 1]) as a 'tube'
    :class:`ConvexShape`, or None when its transform is not a rotation with a uniform radius scale;
    ``m``: its to_world matrix when already read."""
    if m is None:
        m = host_matrix(traverse(shape)["to_world"].matrix)
    ex, ey, ez = m[:3, 0], m[:3, 1], m[:3, 2]
    r, length = float(np.linalg.norm(ex)), float(np.linalg.norm(ez))
    if r <= 0 or length <= 0 or abs(float(np.linalg.norm(ey)) - r) > 1e-6 * r or \
            max(abs(ex @ ey), abs(ex @ ez) / length, abs(ey @ ez) / length) > 1e-6 * r:
        return None
    a = ez / length
    return ConvexShape(name or shape.id() or "cylinder", "tube", shape=shape,
                       tube=(tuple(float(x) for x in m[:3, 3]), tuple(float(x) for x in a), length, r))


def _planes(v, tri, tol):
    """Triangles grouped by plane (lists of triangle indices), or None for a degenerate triangle."""
    a, b, c = v[tri[:, 0]], v[tri[:, 1]], v[tri[:, 2]]
    n = np.cross(b - a, c - a)
    ln = np.linalg.norm(n, axis=1)
    if np.any(ln <= 0):
        return None
    n /= ln[:, None]
    groups = []
    for i in range(len(tri)):
        for g in groups:
            j = g[0]
            if abs(abs(n[i] @ n[j]) - 1.0) < 1e-6 and abs(n[j] @ (a[i] - a[j])) < tol:
                g.append(i)
                break
        else:
            groups.append([i])
    return groups


def _polygon(v, tri, group, tol, outward_from=None) -> Face | None:
    """The convex polygon covered by coplanar triangles ``group`` (None if they do not cover a convex
    polygon: their area differs from their hull's), its normal outward from ``outward_from``."""
    ids = np.unique(tri[group].ravel())
    pts = v[ids]
    a, b, c = v[tri[group[0], 0]], v[tri[group[0], 1]], v[tri[group[0], 2]]
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n)
    if outward_from is not None and n @ (outward_from - a) > 0:
        n = -n
    e1 = b - a
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    uv = np.stack([(pts - a) @ e1, (pts - a) @ e2], axis=1)
    hull = _hull(uv, tol)
    area = 0.5 * np.linalg.norm(np.cross(v[tri[group, 1]] - v[tri[group, 0]],
                                         v[tri[group, 2]] - v[tri[group, 0]]), axis=1).sum()
    hu = uv[hull]
    hull_area = 0.5 * abs(np.sum(hu[:, 0] * np.roll(hu[:, 1], -1) - np.roll(hu[:, 0], -1) * hu[:, 1]))
    if abs(area - hull_area) > 1e-5 * max(hull_area, 1e-30) + tol * tol:
        return None
    verts = tuple(tuple(float(x) for x in pts[k]) for k in hull)
    return Face(verts, tuple(float(x) for x in n), float(n @ a))


def _hull(uv, tol):
    """Indices of the 2-D convex hull of ``uv`` in counter-clockwise order (collinear points
    dropped): Andrew's monotone chain."""
    order = np.lexsort((uv[:, 1], uv[:, 0]))

    def half(idx):
        out = []
        for k in idx:
            while len(out) >= 2:
                o, a = uv[out[-2]], uv[out[-1]]
                if (a[0] - o[0]) * (uv[k][1] - o[1]) - (a[1] - o[1]) * (uv[k][0] - o[0]) > tol * tol:
                    break
                out.pop()
            out.append(k)
        return out[:-1]
    return half(order) + half(order[::-1])


def _closed(t):
    """Every edge (``t``: triangles by merged vertex ids) shared by exactly two triangles."""
    edges = np.sort(np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    return bool(np.all(counts == 2))
