"""Float64 reference for single scattering from a point or spot light along a ray (ground truth).

Pure numpy/scipy (no Dr.Jit, no Mitsuba), used by tests and benchmarks as ground truth. It integrates
numerically and deliberately does *not* use the exponential-integral closed form of the analytic method:
it is the independent check of it.

The integral (camera at ``t = 0``, ray ``x(t) = o + t d``, light at ``p``, homogeneous medium)::

    L = ∫_{t_min}^{t_max} e^{-σt t} σs ρ(μ(t)) I(ω(t)) e^{-σt r(t)} / r(t)² dt,   r(t) = |p - x(t)|

with ``μ = dot(direction to light, d)`` (Mitsuba's HG convention: ``g > 0`` brightens rays that look
toward the light) and ``ω(t) = (x(t) - p) / r`` the direction from the light to the scattering point.

Method
------
With the closest approach ``t_h = d·(p - o)``, ``h = |p - o - t_h d|``, the equiangular angle
``θ = atan((t - t_h)/h)`` gives ``dt / r² = dθ / h``: the integrand in ``θ`` is bounded and smooth however
close the light is to the ray. To keep full relative precision at both ends of the ray, each half is
integrated in its own angle, measured from the nearer end of the ray line:

* near half (``t ≤ t_h``): ``α = θ + π/2 = atan2(h, t_h - t) ∈ (0, π/2]``, ``μ = cos α``;
* far half (``t ≥ t_h``): ``β = π/2 - θ = atan2(h, t - t_h) ∈ (0, π/2]``, ``μ = -cos β``.

The path length camera → ``x(t)`` → light is ``t + r = t_h + h V`` with ``V = tan(α/2)`` (near) or
``V = cot(β/2)`` (far); differences of ``V`` are evaluated with ``tan a - tan b = sin(a - b)/(cos a cos b)``
(no cancellation), and every exponent is taken relative to ``c0 = t_min + r(t_min)``, the smallest path
length on the segment, and summed in log space: thick media (``σt·distance ~ 1e3``), lights behind the
camera (``t_h < 0``, where ``e^{-σt t_h}`` alone would overflow) and tiny results (``1e-300``) are fine.
HG is evaluated as ``(1-g²) / (4π ((1-g)² + 4g sin²(α/2))^{3/2})`` (near) and
``... ((1+g)² - 4g sin²(β/2))^{3/2}`` (far), accurate at the peak for ``|g| → 1``.

Each half is split (``scipy.integrate.quad`` per piece) at the closest point, at the spot-cone crossings
(``cos ψ = A sin θ + B cos θ`` is a sinusoid in the angle, so the crossings are closed-form), at the HG
peak scale (``α ≈ k (1-g)/√g``; ``β`` for ``g < 0``), and where the optical depth past the segment start
reaches 1/4, 1, 4, 16, 64, 256. Pieces outside a spot cone are skipped.

Light on the ray line (``h == 0``): the directions are ``±d``, ``μ = ±1``; ``∫ dt/(t - t_h)²`` is finite
if the light lies outside the closed segment (the near side is elementary, the far side is integrated in
``s = 1/(t - t_h)``), and diverges if ``t_min ≤ t_h ≤ t_max``: :func:`inscatter` then returns ``math.inf``
(or ``0.0`` when the integrand vanishes identically there: ``σs = 0``, zero intensity, or a spot that does not
shine along the ray). For ``h`` tiny but nonzero the result is finite, ``∝ 1/h``, continuous with the above.

Spot lights follow Mitsuba 3.9.1's ``spot`` emitter exactly (falloff linear in angle; checked against the
emitter itself, see :func:`spot_falloff`). Accuracy: about 1e-13 relative on the golden cases and ≤ 6e-12
against a plain-t brute force on ~2000 random rays (thick, thin, |g| up to 0.9999, narrow cones, h down to
1e-4, lights behind the camera). Cost: about 0.2–0.3 ms per ray and channel.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.integrate import quad

__all__ = [
    "phase_hg", "phase_isotropic", "phase_rayleigh", "spot_falloff",
    "inscatter", "inscatter_case", "inscatter_batch", "closest_approach",
]

_INV_4PI = 1.0 / (4.0 * math.pi)
_HALF_PI = 0.5 * math.pi
#: optical depths (past the segment start) where the θ range is split
_TAUS = (0.25, 1.0, 4.0, 16.0, 64.0, 256.0)
#: multiples of the HG peak width (1-|g|)/sqrt|g| where the θ range is split, for |g| > _HG_SPLIT_G
_HG_SCALES = (0.25, 1.0, 4.0, 16.0)
_HG_SPLIT_G = 0.2


# ----------------------------------------------------------------------------------------------
# phase functions and spot falloff
# ----------------------------------------------------------------------------------------------
def phase_hg(mu, g):
    """Henyey–Greenstein, Mitsuba's convention: ``mu = dot(direction to light, d)`` (``d`` the ray
    direction, pointing away from the camera), so ``g > 0`` brightens rays looking toward the light.

    ``(1 - g²) / (4π (1 + g² - 2 g mu)^{3/2})``; integrates to 1 over the sphere. Works on arrays.
    """
    mu = np.asarray(mu, dtype=float)
    g = float(g)
    out = (1.0 - g * g) * _INV_4PI / (1.0 + g * g - 2.0 * g * mu) ** 1.5
    return float(out) if out.ndim == 0 else out


def phase_isotropic(mu=None):
    """``1/(4π)`` (shape of ``mu`` if given)."""
    if mu is None or np.ndim(mu) == 0:
        return _INV_4PI
    return np.full(np.shape(mu), _INV_4PI)


def phase_rayleigh(mu):
    """Rayleigh, ``3/(16π) (1 + mu²)`` (symmetric, so the sign convention of ``mu`` does not matter)."""
    mu = np.asarray(mu, dtype=float)
    out = 3.0 / (16.0 * math.pi) * (1.0 + mu * mu)
    return float(out) if out.ndim == 0 else out


def spot_falloff(cos_angle, cutoff_deg, beam_deg):
    """Mitsuba 3.9.1's ``spot`` falloff for a direction at angle ``ψ = acos(cos_angle)`` from the axis.

    ``1`` for ``ψ ≤ beam_width``; ``(cutoff - ψ) / (cutoff - beam_width)`` for
    ``beam_width < ψ < cutoff`` (linear in the *angle*, not in its cosine, and not a smoothstep);
    ``0`` for ``ψ ≥ cutoff``. If ``beam_width ≥ cutoff`` it is a hard edge: ``1`` inside the cutoff.

    Verified against Mitsuba 3.9.1 itself (``mi.load_dict({'type': 'spot', ...})``, ``scalar_rgb`` and
    ``llvm_ad_rgb``): ``emitter.sample_direction(it, ·)`` returns ``intensity × falloff / r²``, and at
    ``cutoff = 30°, beam = 20°`` it gives 1 at 0–20°, 0.99 / 0.9 / 0.75 / 0.5 / 0.25 / 0.1 / 0.01 at
    20.1 / 21 / 22.5 / 25 / 27.5 / 29 / 29.9°, and 0 at and beyond 30° — exactly linear in angle to float32
    precision (a smoothstep would give 0.9997 / 0.972 / 0.84 / 0.5 / 0.16 / 0.028). The same holds for an
    arbitrary ``to_world`` (``look_at``) about its local +z axis; the default ``beam_width`` is
    ``3/4 · cutoff_angle``; ``beam_width ≥ cutoff_angle`` gives a hard edge at the cutoff. The on-axis value
    is the plain ``intensity`` (no normalization by the cone's solid angle). ``emitter.eval`` of a delta
    light returns 0 (it cannot be hit), so ``sample_direction`` is the query to use.
    """
    c = np.asarray(cos_angle, dtype=float)
    cut = math.radians(float(cutoff_deg))
    beam = math.radians(float(beam_deg))
    cos_cut, cos_beam = math.cos(cut), math.cos(beam)
    psi = np.arccos(np.clip(c, -1.0, 1.0))
    if beam < cut:
        trans = (cut - psi) / (cut - beam)
    else:
        trans = np.ones_like(psi)
    out = np.where(c > cos_cut, np.where(c >= cos_beam, 1.0, trans), 0.0)
    return float(out) if out.ndim == 0 else out


class _Spot:
    """Spot parameters, with the scalar falloff used inside the integrands."""
    __slots__ = ("axis", "cutoff", "beam", "cos_cut", "cos_beam", "inv_tw")

    def __init__(self, axis, cutoff_deg, beam_deg):
        a = np.asarray(axis, dtype=float).reshape(3)
        n = float(np.linalg.norm(a))
        if not n > 0:
            raise ValueError("spot axis must be a nonzero vector")
        self.axis = a / n
        self.cutoff = math.radians(float(cutoff_deg))
        self.beam = math.radians(float(beam_deg))
        self.cos_cut = math.cos(self.cutoff)
        self.cos_beam = math.cos(self.beam)
        self.inv_tw = 1.0 / (self.cutoff - self.beam) if self.beam < self.cutoff else math.inf

    def __call__(self, c):
        if c <= self.cos_cut:
            return 0.0
        if c >= self.cos_beam or self.inv_tw == math.inf:
            return 1.0
        return (self.cutoff - math.acos(min(c, 1.0))) * self.inv_tw

    def crossing_cosines(self):
        if self.beam < self.cutoff:
            return (self.cos_cut, self.cos_beam)
        return (self.cos_cut,)


def _as_spot(spot):
    if spot is None or isinstance(spot, _Spot):
        return spot
    if isinstance(spot, dict):
        beam = spot.get("beam", spot.get("beam_width"))
        cutoff = spot.get("cutoff", spot.get("cutoff_angle"))
        if beam is None:
            beam = 0.75 * float(cutoff)   # Mitsuba's default
        return _Spot(spot["axis"], cutoff, beam)
    axis, cutoff, beam = spot
    return _Spot(axis, cutoff, beam)


class _Phase:
    """kind: 'iso' | 'hg' | 'fn'. For 'hg' the integrands use the cancellation-free forms."""
    __slots__ = ("kind", "g", "fn")

    def __init__(self, kind, g=0.0, fn=None):
        self.kind, self.g, self.fn = kind, g, fn


def _as_phase(phase):
    if phase is None:
        return _Phase("iso")
    if isinstance(phase, _Phase):
        return phase
    if isinstance(phase, str):
        p = phase.lower()
        if p in ("isotropic", "iso"):
            return _Phase("iso")
        if p == "rayleigh":
            return _Phase("fn", fn=lambda mu: 3.0 / (16.0 * math.pi) * (1.0 + mu * mu))
        raise ValueError(f"unknown phase function {phase!r}")
    if isinstance(phase, (tuple, list)) and len(phase) == 2 and str(phase[0]).lower() == "hg":
        phase = float(phase[1])
    if isinstance(phase, (int, float, np.floating, np.integer)):
        g = float(phase)
        if not -1.0 < g < 1.0:
            raise ValueError(f"HG g must lie in (-1, 1), got {g}")
        return _Phase("iso") if g == 0.0 else _Phase("hg", g=g)
    if callable(phase):
        return _Phase("fn", fn=lambda mu, f=phase: float(f(mu)))
    raise TypeError(f"phase must be None, 'isotropic', 'rayleigh', an HG g (float), ('hg', g) or a "
                    f"callable of mu; got {phase!r}")


# ----------------------------------------------------------------------------------------------
# geometry
# ----------------------------------------------------------------------------------------------
def closest_approach(o, d, p):
    """``(t_h, h, n, d_unit)``: closest-approach parameter and distance of the light ``p`` to the ray
    line ``o + t d`` (``d`` normalized here), and the unit normal ``n`` from the line toward the light
    (``None`` when ``h == 0``). One re-orthogonalization step keeps ``n ⟂ d`` to rounding."""
    o = np.asarray(o, dtype=float).reshape(3)
    d = np.asarray(d, dtype=float).reshape(3)
    p = np.asarray(p, dtype=float).reshape(3)
    nd = float(np.linalg.norm(d))
    if not nd > 0:
        raise ValueError("ray direction must be nonzero")
    d = d / nd
    w = p - o
    t_h = float(w @ d)
    perp = w - t_h * d
    dt = float(perp @ d)
    t_h += dt
    perp = w - t_h * d
    h = float(np.linalg.norm(perp))
    n = perp / h if h > 0 else None
    return t_h, h, n, d


def _dv_near(a1, a2):
    """tan(a2/2) - tan(a1/2), without cancellation."""
    return math.sin(0.5 * (a2 - a1)) / (math.cos(0.5 * a1) * math.cos(0.5 * a2))


def _dv_far(b1, b2):
    """cot(b2/2) - cot(b1/2) (> 0 for b2 < b1), without cancellation; inf for b2 == 0."""
    s2 = math.sin(0.5 * b2)
    if s2 == 0.0:
        return math.inf
    return math.sin(0.5 * (b1 - b2)) / (math.sin(0.5 * b1) * s2)


def _cone_crossings(R, phi, cosines):
    """All x in (0, pi/2) with R cos(x - phi) = c, for c in ``cosines``."""
    out = []
    if R == 0.0:
        return out
    for c in cosines:
        q = c / R
        if q >= 1.0 or q <= -1.0:
            continue
        dlt = math.acos(q)
        for x in (phi + dlt, phi - dlt):
            for k in (-1, 0, 1):
                y = x + 2.0 * math.pi * k
                if 0.0 < y < _HALF_PI:
                    out.append(y)
    return out


#: quad refuses epsrel below max(50 eps, 5e-29) when epsabs == 0
_MIN_RTOL = 2e-14


def _quad(f, a, b, rtol, limit=200):
    """quad with warnings suppressed; returns (value, abserr, converged)."""
    res = quad(f, a, b, epsabs=0.0, epsrel=max(rtol, _MIN_RTOL), limit=limit, full_output=1)
    val, err = res[0], res[1]
    ok = len(res) == 3  # a 4th element (message) is appended only on a warning
    return val, err, ok


# ----------------------------------------------------------------------------------------------
# the integral
# ----------------------------------------------------------------------------------------------
def _inscatter1(geom, t_a, t_b, intensity, sigma_t, sigma_s, ph, spot, rtol, info):
    """One channel. Returns L (float). ``info`` (dict or None) receives ``npieces`` and ``relerr``."""
    t_h, h, n, d = geom["t_h"], geom["h"], geom["n"], geom["d"]
    if not (t_b > t_a):
        return 0.0
    if sigma_s == 0.0 or intensity == 0.0:
        return 0.0
    st = float(sigma_t)
    g = ph.g
    kind = ph.kind
    fn = ph.fn

    # direction-from-light components for the spot: cos ψ = A*(ω·d) + B*(ω·n)
    if spot is not None:
        A = float(spot.axis @ d)
        B = float(spot.axis @ n) if n is not None else 0.0
    else:
        A = B = 0.0

    c0 = t_a + geom["r_a"]  # smallest path length camera -> x -> light on the segment

    if h == 0.0:
        return _inscatter_on_line(t_h, t_a, t_b, c0, intensity, st, sigma_s, ph, spot, A, rtol, info)

    log_pref = math.log(sigma_s) + math.log(intensity) - math.log(h) - st * c0
    pieces = []   # (variable 'a'|'b', lo, hi, start, dV_from_segment_start)

    near = t_a < t_h
    far = t_b > t_h
    a0 = math.atan2(h, t_h - t_a) if near else None          # near half: alpha in [a0, a1]
    a1 = (math.atan2(h, t_h - t_b) if t_b < t_h else _HALF_PI) if near else None
    b0 = (math.atan2(h, t_a - t_h) if t_a > t_h else _HALF_PI) if far else None   # far: beta in [b1, b0]
    b1 = (math.atan2(h, t_b - t_h) if math.isfinite(t_b) else 0.0) if far else None
    br_a, br_b = [], []
    if st > 0.0:
        # optical depth past the segment start: st*h*(V - V_a), V = tan(alpha/2) | cot(beta/2)
        v_a = math.tan(0.5 * a0) if near else 1.0 / math.tan(0.5 * b0)
        for tau in _TAUS:
            vk = v_a + tau / (st * h)
            if vk < 1.0:
                br_a.append(2.0 * math.atan(vk))
            else:
                br_b.append(2.0 * math.atan2(1.0, vk))
    if kind == "hg" and g > _HG_SPLIT_G:      # forward peak at alpha = 0 (t -> -inf)
        wdt = (1.0 - g) / math.sqrt(g)
        br_a += [k * wdt for k in _HG_SCALES]
    if kind == "hg" and g < -_HG_SPLIT_G:     # backward peak at beta = 0 (t -> +inf)
        wdt = (1.0 + g) / math.sqrt(-g)
        br_b += [k * wdt for k in _HG_SCALES]
    if spot is not None:
        R = math.hypot(A, B)
        cs = spot.crossing_cosines()
        # near: cos psi = -A cos(alpha) - B sin(alpha) = R cos(alpha - phi), R cos phi = -A, R sin phi = -B
        br_a += _cone_crossings(R, math.atan2(-B, -A), cs)
        # far: cos psi = A cos(beta) - B sin(beta) = R cos(beta + phi'), R cos phi' = A, R sin phi' = B
        br_b += _cone_crossings(R, -math.atan2(B, A), cs)
    if near:
        edges = [a0] + sorted(x for x in set(br_a) if a0 < x < a1) + [a1]
        for lo, hi in zip(edges[:-1], edges[1:]):
            if hi > lo:
                pieces.append(("a", lo, hi, lo, _dv_near(a0, lo)))
    if far:
        dv_base = _dv_near(a0, _HALF_PI) if near else 0.0
        edges = [b0] + sorted((x for x in set(br_b) if b1 < x < b0), reverse=True) + [b1]
        for hi, lo in zip(edges[:-1], edges[1:]):
            if hi > lo:
                pieces.append(("b", lo, hi, hi, dv_base + _dv_far(b0, hi)))

    def make_integrand(var, start):
        if var == "a":
            def f(x):
                e = st * h * _dv_near(start, x) if st > 0.0 else 0.0
                if kind == "iso":
                    val = _INV_4PI
                elif kind == "hg":
                    s = math.sin(0.5 * x)
                    val = (1.0 - g * g) * _INV_4PI / ((1.0 - g) ** 2 + 4.0 * g * s * s) ** 1.5
                else:
                    val = fn(math.cos(x))
                if spot is not None:
                    val *= spot(-A * math.cos(x) - B * math.sin(x))
                return val * math.exp(-e)
        else:
            def f(x):
                e = st * h * _dv_far(start, x) if st > 0.0 else 0.0
                if kind == "iso":
                    val = _INV_4PI
                elif kind == "hg":
                    s = math.sin(0.5 * x)
                    val = (1.0 - g * g) * _INV_4PI / ((1.0 + g) ** 2 - 4.0 * g * s * s) ** 1.5
                else:
                    val = fn(-math.cos(x))
                if spot is not None:
                    val *= spot(A * math.cos(x) - B * math.sin(x))
                return val * math.exp(-e) if e < math.inf else 0.0
        return f

    # integrate each piece relative to its own start; scale log factor -st*h*dV. Pieces come in the order
    # of t, so their scales never increase; a piece whose rigorous bound (max ρ·I × width × scale) is
    # below 1e-18 of what has been summed so far is skipped (typically the tail past optical depth 256).
    if kind == "iso":
        log_rho_max = math.log(_INV_4PI)
    elif kind == "hg":
        log_rho_max = math.log((1.0 + abs(g)) * _INV_4PI) - 2.0 * math.log1p(-abs(g))
    else:
        log_rho_max = math.inf
    results = []
    log_sum = -math.inf
    for var, lo, hi, start, dv in pieces:
        logscale = -st * h * dv if st > 0.0 else 0.0
        if logscale + log_rho_max + math.log(hi - lo) < log_sum - 41.5:
            continue
        f = make_integrand(var, start)
        if spot is not None:
            mid = 0.5 * (lo + hi)
            if var == "a":
                cm = -A * math.cos(mid) - B * math.sin(mid)
            else:
                cm = A * math.cos(mid) - B * math.sin(mid)
            if cm <= spot.cos_cut:   # pieces end at every cutoff crossing: all of it is dark
                continue
        val, err, ok = _quad(f, lo, hi, rtol)
        results.append([logscale, val, err, ok, f, lo, hi])
        if val > 0.0:
            lv = logscale + math.log(val)
            log_sum = max(log_sum, lv) + math.log1p(math.exp(-abs(log_sum - lv)))

    if not results:
        return 0.0
    # a second pass with an absolute tolerance for pieces that did not converge in relative terms
    ref = max((r[0] + math.log(abs(r[1])) for r in results if r[1] != 0.0), default=-math.inf)
    if ref > -math.inf:
        for r in results:
            if not r[3]:
                epsabs = rtol * math.exp(min(ref - r[0], 700.0)) / len(results)
                res = quad(r[4], r[5], r[6], epsabs=epsabs, epsrel=max(rtol, _MIN_RTOL), limit=2000,
                           full_output=1)
                r[1], r[2] = res[0], res[1]
    terms = [(r[0] + math.log(r[1]), r[0] + math.log(r[2]) if r[2] > 0 else -math.inf)
             for r in results if r[1] > 0.0]
    if not terms:
        return 0.0
    m = max(t[0] for t in terms)
    s = sum(math.exp(t[0] - m) for t in terms)
    es = sum(math.exp(t[1] - m) for t in terms)
    logL = log_pref + m + math.log(s)
    if info is not None:
        info["npieces"] = info.get("npieces", 0) + len(results)
        info["relerr"] = max(info.get("relerr", 0.0), es / s)
    return math.exp(logL) if logL < 709.78 else math.inf


def _inscatter_on_line(t_h, t_a, t_b, c0, intensity, st, sigma_s, ph, spot, A, rtol, info):
    """h == 0: the light lies on the ray line."""
    def rho(mu):
        if ph.kind == "iso":
            return _INV_4PI
        if ph.kind == "hg":
            return (1.0 - ph.g ** 2) * _INV_4PI / (1.0 - ph.g * mu) ** 2 / abs(1.0 - ph.g * mu)
        return ph.fn(mu)

    # near side (t < t_h): x behind the light, ω = -d, μ = +1; far side: ω = +d, μ = -1
    f_near = rho(1.0) * (spot(-A) if spot is not None else 1.0)
    f_far = rho(-1.0) * (spot(A) if spot is not None else 1.0)
    if t_a <= t_h <= t_b:
        live = (t_a < t_h and f_near > 0.0) or (t_b > t_h and f_far > 0.0)
        return math.inf if live else 0.0
    pref = sigma_s * intensity
    if t_b < t_h:
        if f_near == 0.0:
            return 0.0
        # t + r = t_h: ∫ dt/(t_h - t)² = (t_b - t_a) / ((t_h - t_a)(t_h - t_b))
        logv = (math.log(pref * f_near) - st * t_h + math.log(t_b - t_a)
                - math.log(t_h - t_a) - math.log(t_h - t_b))
        return math.exp(logv) if logv < 709.78 else math.inf
    # t_a > t_h: x = t - t_h, t + r = 2t - t_h = c0 + 2 (x - x_a); s = 1/x, ds = -dx/x²
    if f_far == 0.0:
        return 0.0
    xa = t_a - t_h
    s_hi = 1.0 / xa
    s_lo = 1.0 / (t_b - t_h) if math.isfinite(t_b) else 0.0

    def f(s):
        if s <= 0.0:
            return 0.0 if st > 0.0 else 1.0
        return math.exp(-2.0 * st * (1.0 / s - xa)) if st > 0.0 else 1.0

    # split where 2 st (x - xa) = tau
    br = []
    if st > 0.0:
        for tau in _TAUS:
            s = 1.0 / (xa + tau / (2.0 * st))
            if s_lo < s < s_hi:
                br.append(s)
    edges = [s_lo] + sorted(br) + [s_hi]
    tot = 0.0
    for lo, hi in zip(edges[:-1], edges[1:]):
        tot += _quad(f, lo, hi, rtol)[0]
    if tot <= 0.0:
        return 0.0
    logv = math.log(pref * f_far) - st * c0 + math.log(tot)
    return math.exp(logv) if logv < 709.78 else math.inf


def inscatter(o, d, t_min, t_max, light_pos, intensity, sigma_t, sigma_s, phase=None, spot=None,
              rtol=1e-12, info=None):
    """Single-scattered radiance reaching ``o`` along ``d`` from a point (or spot) light, float64.

    ``L = ∫_{t_min}^{t_max} e^{-σt t} σs ρ(μ) I(ω) e^{-σt r} / r² dt`` (see the module docstring).

    Parameters
    ----------
    o, d : 3-vectors. Camera position and ray direction (``d`` is normalized here).
    t_min, t_max : the medium segment; ``t_max`` may be ``np.inf`` (or ``None``). ``t_min`` is finite.
    light_pos : 3-vector.
    intensity : light intensity (W/sr on the spot axis / in every direction for a point light).
    sigma_t, sigma_s : extinction and scattering coefficients (``sigma_t = 0`` is allowed).
        ``intensity``, ``sigma_t`` and ``sigma_s`` may be arrays (e.g. RGB): they are broadcast
        together and each channel is integrated separately; an array is returned then.
    phase : ``None`` / ``'isotropic'`` (default), a float ``g`` (Henyey–Greenstein, Mitsuba's sign
        convention), ``('hg', g)``, ``'rayleigh'``, or any callable ``rho(mu)``.
    spot : ``None`` (point light), or a dict ``{'axis', 'cutoff', 'beam'}`` (degrees, as in the golden
        cases; ``cutoff_angle`` / ``beam_width`` accepted too), or a tuple ``(axis, cutoff, beam)``.
    rtol : relative tolerance passed to ``scipy.integrate.quad`` per piece (default 1e-12; the achieved
        accuracy is about 1e-13 on the golden cases).
    info : optional dict that receives ``npieces`` and ``relerr`` (quad's own error estimate).

    Returns
    -------
    float (or ndarray per channel). ``math.inf`` when the light lies exactly on the closed segment
    (``h == 0`` and ``t_min ≤ t_h ≤ t_max``) and the integrand does not vanish there.
    """
    t_min = float(t_min)
    t_max = math.inf if t_max is None else float(t_max)
    if not math.isfinite(t_min):
        raise ValueError("t_min must be finite")
    if math.isnan(t_max):
        raise ValueError("t_max is NaN")
    t_h, h, n, du = closest_approach(o, d, light_pos)
    p = np.asarray(light_pos, dtype=float).reshape(3)
    oo = np.asarray(o, dtype=float).reshape(3)
    r_a = float(np.linalg.norm(p - (oo + t_min * du)))
    geom = {"t_h": t_h, "h": h, "n": n, "d": du, "r_a": r_a}
    ph = _as_phase(phase)
    sp = _as_spot(spot)

    st_arr, ss_arr, in_arr = np.broadcast_arrays(np.asarray(sigma_t, dtype=float),
                                                 np.asarray(sigma_s, dtype=float),
                                                 np.asarray(intensity, dtype=float))
    if np.any(st_arr < 0) or np.any(ss_arr < 0):
        raise ValueError("sigma_t and sigma_s must be >= 0")
    if st_arr.ndim == 0:
        return _inscatter1(geom, t_min, t_max, float(in_arr), float(st_arr), float(ss_arr), ph, sp,
                           rtol, info)
    out = np.empty(st_arr.shape)
    for idx in np.ndindex(st_arr.shape):
        out[idx] = _inscatter1(geom, t_min, t_max, float(in_arr[idx]), float(st_arr[idx]),
                               float(ss_arr[idx]), ph, sp, rtol, info)
    return out


def case_arguments(case: dict) -> dict:
    """Keyword arguments of :func:`inscatter` for one golden JSON case (``t_min`` defaults to 0)."""
    light = case["light"]
    spot = None
    if "axis" in light:
        spot = {"axis": light["axis"], "cutoff": light["cutoff"],
                "beam": light.get("beam", 0.75 * light["cutoff"])}
    t_max = case.get("t_max")
    return dict(o=case["o"], d=case["d"], t_min=case.get("t_min", 0.0),
                t_max=math.inf if t_max is None else t_max,
                light_pos=light["pos"], intensity=light["intensity"],
                sigma_t=case["sigma_t"], sigma_s=case["sigma_s"],
                phase=float(case.get("g", 0.0)), spot=spot)


def inscatter_case(case: dict, rtol: float = 1e-12, **kw):
    """:func:`inscatter` for one golden JSON case (fields ``o, d, t_max (None = ∞), sigma_t, sigma_s,
    g, light {pos, intensity[, axis, cutoff, beam]}``, optional ``t_min``)."""
    args = case_arguments(case)
    args.update(kw)
    return inscatter(rtol=rtol, **args)


def inscatter_batch(o, d, t_min, t_max, light_pos, intensity, sigma_t, sigma_s, phase=None, spot=None,
                    rtol=1e-12):
    """Loop of :func:`inscatter` over rays: ``o`` and ``d`` are ``(N, 3)`` (or one 3-vector, broadcast),
    ``t_min`` / ``t_max`` scalars or length-N arrays (``inf`` allowed). The light and medium are shared;
    ``intensity`` / ``sigma_t`` / ``sigma_s`` may be per-channel arrays of shape ``(C,)``.
    Returns ``(N,)`` or ``(N, C)``. About 0.1–0.5 ms per ray and channel on one core."""
    o = np.atleast_2d(np.asarray(o, dtype=float))
    d = np.atleast_2d(np.asarray(d, dtype=float))
    N = max(len(o), len(d))
    o = np.broadcast_to(o, (N, 3))
    d = np.broadcast_to(d, (N, 3))
    tmin = np.broadcast_to(np.asarray(t_min, dtype=float), (N,))
    tmax = np.broadcast_to(np.asarray(np.inf if t_max is None else t_max, dtype=float), (N,))
    ph = _as_phase(phase)
    sp = _as_spot(spot)
    vals = [inscatter(o[i], d[i], tmin[i], tmax[i], light_pos, intensity, sigma_t, sigma_s,
                      phase=ph, spot=sp, rtol=rtol) for i in range(N)]
    return np.asarray(vals, dtype=float)
