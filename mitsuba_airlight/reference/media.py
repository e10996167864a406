r"""Float64 reference for single scattering through several homogeneous media: fog boxes in an ambient medium.

What the integrators compute along a camera ray without surfaces, with the light's path and the camera's
path each crossing whatever media lie on them:

.. math:: L = \int_0^{t_{max}} \sigma_s(x)\, \rho(\mu)\, I\, T(o \to x)\, T(x \to p) / |x - p|^2\, dt,

with :math:`T(a \to b) = e^{-\tau}`, :math:`\tau = \sigma_0 (|b - a| - \sum_k \ell_k) + \sum_k \sigma_k \ell_k`
(``ℓ_k``: the chord of the segment in box k, a slab clip in the box's own frame; the boxes are
transformed cubes [-1, 1]^3 that do not overlap) and :math:`\sigma_s(x)` that of the box containing x,
or the ambient's. Independent of the package's kernels: numpy geometry and ``scipy.integrate.quad``
(adaptive Gauss–Kronrod, ``rtol`` 1e-10 per piece), split where the camera ray enters and leaves each
box; the kinks of :math:`T(x \to p)` inside a piece are left to quad's adaptivity (its own error
estimate is returned in ``info``; below 1e-9 relative on the test scenes).
"""
from __future__ import annotations

import math

import numpy as np
from scipy import integrate

from mitsuba_airlight.reference.quadrature import phase_hg, phase_isotropic


class Box:
    """A cube [-1, 1]^3 under ``to_world`` (4x4) filled with (sigma_t, sigma_s) and HG ``g`` (0:
    isotropic)."""

    def __init__(self, to_world, sigma_t, sigma_s, g=0.0):
        self.m = np.asarray(to_world, dtype=float).reshape(4, 4)
        self.inv = np.linalg.inv(self.m)
        self.sigma_t, self.sigma_s, self.g = float(sigma_t), float(sigma_s), float(g)

    def local(self, x):
        return self.inv[:3, :3] @ np.asarray(x, float) + self.inv[:3, 3]

    def contains(self, x) -> bool:
        return bool(np.all(np.abs(self.local(x)) <= 1.0))

    def clip(self, a, b):
        """The parameters [l0, l1] of a + l (b - a), l in [0, 1], inside the box (None: none)."""
        la, lb = self.local(a), self.local(b)
        v = lb - la
        lo, hi = 0.0, 1.0
        for k in range(3):
            if abs(v[k]) < 1e-300:
                if abs(la[k]) > 1.0:
                    return None
                continue
            t0, t1 = sorted(((-1.0 - la[k]) / v[k], (1.0 - la[k]) / v[k]))
            lo, hi = max(lo, t0), min(hi, t1)
        return (lo, hi) if hi > lo else None


def optical_depth(a, b, boxes, sigma_0):
    """tau of the straight path a -> b."""
    length = float(np.linalg.norm(np.asarray(b, float) - np.asarray(a, float)))
    tau, inside = 0.0, 0.0
    for bx in boxes:
        c = bx.clip(a, b)
        if c is not None:
            ell = (c[1] - c[0]) * length
            tau += bx.sigma_t * ell
            inside += ell
    return tau + sigma_0 * max(length - inside, 0.0)


def inscatter_boxes(o, d, t_max, p, intensity, boxes, ambient=(0.0, 0.0, 0.0), rtol=1e-10, info=None):
    """L along the ray (o, d) over [0, t_max] (finite) from an isotropic point light of ``intensity`` at
    ``p``, through ``boxes`` (:class:`Box`) in the ambient (sigma_t, sigma_s, g)."""
    o, d, p = (np.asarray(v, float) for v in (o, d, p))
    d = d / np.linalg.norm(d)
    s0_t, s0_s, s0_g = ambient
    cuts = {0.0, float(t_max)}
    for bx in boxes:
        c = bx.clip(o, o + t_max * d)
        if c is not None:
            cuts |= {c[0] * t_max, c[1] * t_max}
    cuts = sorted(cuts)

    def medium(x):
        for bx in boxes:
            if bx.contains(x):
                return bx.sigma_s, bx.g
        return s0_s, s0_g

    def f(t):
        x = o + t * d
        to_light = p - x
        r2 = float(to_light @ to_light)
        mu = float(to_light @ d) / math.sqrt(r2)
        s_s, g = medium(x)
        rho = phase_hg(mu, g) if g else phase_isotropic()
        tau = optical_depth(o, x, boxes, s0_t) + optical_depth(x, p, boxes, s0_t)
        return s_s * rho * intensity * math.exp(-tau) / r2

    total, err = 0.0, 0.0
    for a, b in zip(cuts[:-1], cuts[1:]):
        if b <= a:
            continue
        mid = o + 0.5 * (a + b) * d
        if medium(mid)[0] == 0.0:
            continue
        val, e = integrate.quad(f, a, b, epsrel=rtol, epsabs=0.0, limit=400)
        total += val
        err += e
    if info is not None:
        info["relerr"] = err / total if total > 0 else 0.0
    return total
