r"""Light paths that leave the medium they light: the transmittance of the straight path from a point light
to a scattering point through media bounded by convex null-BSDF shapes, in closed form.

The model of the scene's media: an **ambient** medium (vacuum, or the medium outside every boundary, e.g.
the camera's) and **regions**, closed convex null-BSDF shapes (boxes and other convex meshes, spheres)
with an interior medium and the ambient outside, not overlapping. Along the path p -> x the light
spends :math:`\ell_k(x)` in region k (a Cyrus–Beck clip of the path against the region's face planes, or
a sphere's chord) and :math:`r - \sum_k \ell_k` in the ambient, so its optical depth is
:math:`\tau = \sigma_0 (r - \sum_k \ell_k) + \sum_k \sigma_k \ell_k`. Relative to the medium B of the
scattering point the transmittance is :math:`e^{-\sigma_B r} G` with

.. math:: \log G = \sigma_B r - \tau = (\sigma_B - \sigma_0)\, r + \sum_k (\sigma_0 - \sigma_k)\, \ell_k,

formed this way so that for B the ambient there is no :math:`r` term (the core evaluates G at the far
end of an unbounded segment, 1e30 away) and for B a region :math:`r` is bounded. G enters the
residual fit with the phase function and the intensity (``core.light.LightSpec.transmit``); it is
exact arithmetic (no ray casts), so the kernel stays small and every medium's sigma_t is
differentiated through it.

Kinks of G along a camera ray: where the path starts or stops crossing a region — the ends of the
region's shadow interval from the light (:mod:`shadow_volumes`) — are breakpoints of the residual fit
(:meth:`LightPaths.crossings`). Where the face the path enters a region by changes, G has a further,
weaker kink that is not split (a change of slope of :math:`\ell_k`); its error is measured in
``tests/test_light_paths.py``.

Scenes whose boundaries do not fit this model (a boundary that is not convex, nested or overlapping
regions, regions with different outside media) get the reason in :attr:`LightPaths.reason`; the scene
model refuses them by name where a light path would need it.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import drjit as dr
import mitsuba as mi
import numpy as np

from mitsuba_airlight.model import shadow_volumes

#: exponent cap of G: e^80 times the core's e^{-sigma_t r} stays a finite float32 product
MAX_LOG_G = 80.0


@dataclass
class Region:
    """One convex piece of a medium boundary: its geometry and its interior medium."""
    piece: shadow_volumes.ConvexShape
    medium: object
    name: str


@dataclass
class LightPaths:
    """The ambient medium (None: vacuum), the regions, and why the scene does not fit (``reason``, '' when
    it does)."""
    ambient: object = None
    regions: list = field(default_factory=list)
    reason: str = ""

    @staticmethod
    def of(scene, name_of) -> "LightPaths":
        """The media model of ``scene`` (``name_of``: how a shape is named in messages)."""
        shapes = media_boundaries(scene)
        outside = {_key(sh.exterior_medium()) for sh in shapes}
        if len(outside) > 1:
            return LightPaths(reason="medium boundaries with different media outside them (nested or "
                                     "adjacent media)")
        ambient = shapes[0].exterior_medium() if shapes else None
        regions, boxes = [], []
        for sh in shapes:
            pieces = shadow_volumes.convex_of(sh)
            if sh.interior_medium() is None or not pieces or any(c.kind == "planar" for c in pieces):
                return LightPaths(ambient, reason=f"medium boundary {name_of(sh)} is not a closed convex shape "
                                                  f"(a box, a convex mesh or a sphere) with an interior medium")
            for c in pieces:
                regions.append(Region(c, sh.interior_medium(), name_of(sh)))
            boxes += [_bounds(c) for c in pieces]
        for i in range(len(boxes)):
            for j in range(i):
                if np.all(boxes[i][0] < boxes[j][1]) and np.all(boxes[j][0] < boxes[i][1]) \
                        and _overlap(regions[i].piece, regions[j].piece):
                    return LightPaths(ambient, reason=f"medium boundaries {regions[j].name} and {regions[i].name} "
                                                      f"overlap")
        return LightPaths(ambient, regions)

    def transmit(self, p, medium_B, wavelengths, coefficients):
        """``x -> G(x)`` (a Spectrum) for a light at ``p`` and scattering points in ``medium_B``;
        ``coefficients(medium, x, wavelengths) -> sigma_t`` (Spectrum) of one medium."""
        def G(x):
            s_b = coefficients(medium_B, x, wavelengths)
            s_0 = coefficients(self.ambient, x, wavelengths) if self.ambient is not None else 0.0
            r, w = _length_dir(x - p)
            log_g = (s_b - s_0) * r
            for reg in self.regions:
                ell = _chord(reg.piece, p, w, r)
                log_g = log_g + (s_0 - coefficients(reg.medium, x, wavelengths)) * ell
            return dr.exp(dr.minimum(log_g, MAX_LOG_G))
        return G

    def crossings(self, p):
        """``geo -> [t, ...]``: where along each ray the path from ``p`` starts or stops crossing a
        region (NaN where it does not), the breakpoints of G."""
        setups = [reg.piece.setup(p) for reg in self.regions]

        def kinks(geo):
            out = []
            o, d = mi.Point3f(geo.o), mi.Vector3f(geo.d)
            for reg, s in zip(self.regions, setups):
                lo, hi = reg.piece.interval(s, o, d, mi.Float(0.0), mi.Float(dr.inf))
                ok = (hi > lo) & dr.isfinite(lo) & dr.isfinite(hi)
                out += [dr.select(ok & (lo > 0), lo, dr.nan), dr.select(ok, hi, dr.nan)]
            return out
        return kinks


def _length_dir(v):
    """(|v|, v/|v|) without overflow: the core's far end lies 1e30 away, where |v|^2 is inf in float32."""
    m = dr.maximum(dr.maximum(dr.abs(v.x), dr.abs(v.y)), dr.abs(v.z))
    u = v / dr.maximum(m, 1e-30)
    n = dr.norm(u)
    return m * n, u / dr.maximum(n, 1e-30)


def media_boundaries(scene) -> list:
    """The shapes a light path passes from one medium into another: null-BSDF medium transitions with
    different media on their two sides (an opaque shape in fog, its ``exterior`` the fog, stops light
    instead: a shadow; a null boundary with the same medium on both sides changes nothing)."""
    return [sh for sh in scene.shapes()
            if sh.is_medium_transition() and sh.bsdf() is not None
            and mi.has_flag(sh.bsdf().flags(), mi.BSDFFlags.Null)
            and _key(sh.interior_medium()) != _key(sh.exterior_medium())]


def _chord(piece, p, w, r):
    """Length of the path p -> p + r w (``w`` unit) inside the convex ``piece``."""
    lo, hi = mi.Float(0.0), mi.Float(r)
    if piece.kind == "sphere":
        c, R = mi.Point3f(*piece.sphere[0]), piece.sphere[1]
        pc = p - c
        b = dr.dot(pc, w)
        disc = dr.square(b) - (dr.dot(pc, pc) - R * R)
        real = disc > 0
        sq = dr.select(real, dr.sqrt(dr.select(real, disc, 1.0)), 0.0)
        lo, hi = dr.maximum(lo, -b - sq), dr.minimum(hi, -b + sq)
        return dr.select(real, dr.maximum(hi - lo, 0.0), 0.0)
    for f in piece.faces:
        n = mi.Vector3f(*f.normal)
        a = dr.dot(n, p) - f.offset         # inside: a + s (n . w) <= 0
        b = dr.dot(n, w)
        s = -a / dr.select(b == 0, 1.0, b)
        hi = dr.select(b > 0, dr.minimum(hi, s), hi)
        lo = dr.select(b < 0, dr.maximum(lo, s), lo)
        hi = dr.select((b == 0) & (a > 0), lo, hi)
    return dr.maximum(hi - lo, 0.0)


def _key(medium):
    return None if medium is None else medium.ptr if hasattr(medium, "ptr") else id(medium)


def _bounds(piece):
    if piece.kind == "sphere":
        c, R = np.array(piece.sphere[0]), piece.sphere[1]
        return c - R, c + R
    v = np.array([q for f in piece.faces for q in f.verts])
    return v.min(0), v.max(0)


def _overlap(a, b) -> bool:
    """Whether two convex pieces share interior points (a separating face plane of either, or of the
    spheres' centres' line, says no; conservative for a sphere against a polyhedron)."""
    def verts(c):
        if c.kind == "sphere":
            return None
        return np.array([q for f in c.faces for q in f.verts])
    tol = 1e-6 * max(np.ptp(np.vstack(_bounds(a))), np.ptp(np.vstack(_bounds(b))))
    for x, y in ((a, b), (b, a)):
        if x.kind == "sphere":
            continue
        vy = verts(y)
        for f in x.faces:
            n = np.array(f.normal)
            if vy is None:
                c, R = np.array(y.sphere[0]), y.sphere[1]
                if n @ c - f.offset >= R - tol:
                    return False
            elif np.min(vy @ n - f.offset) >= -tol:
                return False
    if a.kind == "sphere" and b.kind == "sphere":
        return np.linalg.norm(np.array(a.sphere[0]) - np.array(b.sphere[0])) < a.sphere[1] + b.sphere[1] - tol
    return True
