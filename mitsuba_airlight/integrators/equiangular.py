"""Monte Carlo baseline: equiangular distance sampling toward each light (Kulla & Fajardo 2012).

Also home of the per-light geometry shared with :mod:`.raymarch` (:func:`equiangular_frame`,
:func:`scatter_term`): the equiangular angle :math:`\\theta = \\arctan((t - t_h)/h)` turns
:math:`dt/r^2` into :math:`d\\theta/h`, which is both the sampling density here and the quadrature
variable of ``raymarch``'s Gauss rule.
"""
from __future__ import annotations

import drjit as dr
import mitsuba as mi

from mitsuba_airlight.core.geometry import Geometry
from mitsuba_airlight.model.scene import SceneError, medium_coefficients, phase_value
from mitsuba_airlight.integrators.common import AnalyticBase

#: the light's distance to the ray is clamped to this fraction of its distance to the ray origin (and
#: to :data:`ANGLE_H_ABS` absolutely) *for the angles only*: the sampling density (and the Gauss rule's
#: change of variable) stays exact, so a light on the ray line gives large finite values, never NaN.
#: Not the core's floor ``core.geometry.H_EPS`` (1e-9, on h itself, where L ~ 1/h): here a coarser clamp
#: only widens the sampled angle, which the estimator's r2_c / r2 factor compensates exactly, and it
#: is what the baselines' numbers were measured with
ANGLE_H_EPS = 1e-6
ANGLE_H_ABS = 1e-12


class LightFrame:
    """Equiangular geometry of one light seen from one ray (per-lane Dr.Jit values).

    ``t_h``: ray parameter of the closest approach; ``hv``: the vector from that point to the light;
    ``h``: its length; ``h_c = max(h, ...)``: the clamped length used for the angles;
    ``dtheta``: the equiangular angle spanned by the segment, ``theta_b - theta_a`` with
    ``theta = atan((t - t_h)/h_c)`` (``theta_b = pi/2`` for ``t_b = inf``).

    Angles are measured from the segment start, ``phi = theta - theta_a`` in ``[0, dtheta]``, and
    both ``dtheta`` and ``t(phi)`` are computed from angle-difference formulas, never from absolute
    angles: near ``theta = +-pi/2`` (a light close to the ray line, or far from the segment) float32
    absolute angles would lose all the digits of ``dtheta``.
    """

    def __init__(self, o, d, p, t_a, t_b):
        # the closest approach is the core's (t_h and h formed in double precision; h floored at
        # core.geometry.H_EPS x distance, far below the angles' own clamp ANGLE_H_EPS)
        geo = Geometry.of(o, d, p)
        self.p = p
        self.t_h = geo.t_h
        self.hv = geo.h * geo.n
        self.h = geo.h
        self.h_c = dr.maximum(self.h, dr.maximum(ANGLE_H_EPS * dr.norm(p - o), ANGLE_H_ABS))
        self.t_a, self.t_b = t_a, t_b
        self.s_a = t_a - self.t_h                      # signed offsets from the closest approach
        self.r2a_c = dr.fma(self.s_a, self.s_a, dr.square(self.h_c))
        fin = dr.isfinite(t_b)
        s_b = dr.select(fin, t_b - self.t_h, 0.0)
        # tan(theta_b - theta_a) = h_c (t_b - t_a) / (h_c^2 + s_a s_b); for t_b = inf: atan2(h_c, s_a)
        self.dtheta = dr.select(
            fin, dr.atan2(self.h_c * dr.select(fin, t_b - t_a, 0.0), dr.fma(self.s_a, s_b, dr.square(self.h_c))),
            dr.atan2(self.h_c, self.s_a))
        self.dtheta = dr.select(t_b > t_a, self.dtheta, 0.0)

    def t_of(self, phi):
        """Ray parameter at angle ``phi`` past the segment start (``0 <= phi <= dtheta``):
        ``t - t_a = r_a^2 sin(phi) / (h_c cos(phi) - s_a sin(phi))``, clamped into the segment."""
        sn, cs = dr.sincos(phi)
        den = dr.fma(self.h_c, cs, -self.s_a * sn)
        dt = dr.select(den > 0, self.r2a_c * sn / den, dr.inf)
        return dr.minimum(self.t_a + dr.maximum(dt, 0.0), self.t_b)


def equiangular_frame(o, d, p, t_a, t_b) -> LightFrame:
    return LightFrame(o, d, p, t_a, t_b)


def scatter_term(mm, lm, fr: LightFrame, d, t, sigma_s, sigma_t, wavelengths, active):
    """The integrand of single scattering at ray parameter ``t``, split for the callers' measures.

    Returns ``(f, r2, r2_c)``: ``f = e^{-σt (t + r)} σs ρ(μ) I(ω)`` (Spectrum), ``r2 = r²`` (the true
    squared distance to the light, ``h² + (t - t_h)²``) and ``r2_c = h_c² + (t - t_h)²`` (its clamped
    counterpart, for which ``dt / r2_c = dθ / h_c`` exactly). The integrand is ``f / r2``.
    The phase function and the light's intensity (falloff included) are Mitsuba's own plugins,
    evaluated at a point at unit distance from the light (the medium is homogeneous).
    """
    s = t - fr.t_h
    r2 = dr.fma(s, s, dr.square(fr.h))
    r2_c = dr.fma(s, s, dr.square(fr.h_c))
    r = dr.sqrt(r2)
    # unit, x(t) -> light (x(t) exactly at the light: any unit vector keeps f finite)
    to_light = dr.select(r > 0, (fr.hv - s * d) / dr.maximum(r, 1e-30), d)
    x1 = fr.p - to_light                                  # a point at unit distance from the light
    ph = phase_value(mm.phase, d, x1, to_light, wavelengths, active)
    I = lm.intensity_toward(x1, wavelengths, active)
    f = mi.Spectrum(dr.exp(-sigma_t * (t + r)) * sigma_s * ph * I)
    return f, r2, r2_c


def _finite(x, active):
    return mi.Spectrum(dr.select(active & dr.isfinite(x), x, 0.0))


class EquiangularIntegrator(AnalyticBase):
    r"""
    .. _integrator-equiangular:

    Equiangular sampling (:monosp:`equiangular`)
    --------------------------------------------

    .. pluginparameters::

     * - samples
       - |int|
       - Distance samples per light, per medium segment, per camera ray (each consumes one
         ``sampler.next_1d()``). The loop is unrolled in Python, so the traced kernel grows
         linearly with it; raise the pixel sample count for more instead. (Default: 1)

     * - shadows
       - |bool|
       - Volumetric shadows, as in :ref:`airlight <integrator-airlight>` (the shared parameter): fog
         that scene geometry hides from a light gets no light from it. Visibility is one any-hit
         query per distance sample and light (``scene.ray_test`` from the light toward the point, on
         a scene of the occluders alone: null-BSDF boundaries never shadow), the Monte Carlo
         counterpart of real-time engines' shadow-mapped ray marching. Scenes without shapes that
         can shadow trace no query (the kernel is the unshadowed one). ``shadow_exact``,
         ``shadow_samples`` and ``shadow_refine`` are ``airlight``'s and unused here. (Default: |true|)

     * - hide_emitters
       - |bool|
       - Hide directly visible emitters. Point and spot lights are never directly visible; kept for
         compatibility with ``volpath`` scenes. (Default: |false|)

     * - max_crossings
       - |int|
       - Most null-BSDF medium boundaries followed along a camera ray. Unused when the scene has
         none. (Default: 4)

     * - unsupported
       - |string|
       - ``"error"`` (raise a :class:`SceneError` for area, environment, directional or textured
         lights) or ``"ignore"`` (render without them). (Default: ``"error"``)

    The Monte Carlo baseline of :ref:`airlight <integrator-airlight>`: the same light transport
    (single scattering from ``point`` and ``spot`` lights in ``homogeneous`` media plus direct
    lighting of the first non-null surface, through the shared camera-ray walk) but the in-scattered
    radiance of each medium segment :math:`[t_a, t_b]` is estimated by *equiangular sampling*
    (Kulla & Fajardo 2012): for each light, :math:`t` is drawn with density proportional to
    :math:`1/r(t)^2` by sampling the angle :math:`\theta = \arctan((t - t_h)/h)` uniformly between
    the angles of the segment ends (:math:`t_h`: closest approach, :math:`h`: distance of the light
    to the ray; :math:`t_b = \infty` gives :math:`\theta_b = \pi/2`). The estimator

    .. math::

        \langle L \rangle = e^{-\sigma_t (t + r)}\,\sigma_s\,\rho(\mu)\,I(\omega)\,
                            \frac{\theta_b - \theta_a}{h}

    is unbiased and cancels the :math:`1/r^2` singularity near the light; the phase function and the
    light's intensity (spot falloff included) are evaluated through Mitsuba's own plugins. Its noise
    comes from the transmittance, the phase lobe, the spot cone and the shadows (all of which the
    sampling ignores): with ``shadows``, each sample's estimate is multiplied by its visibility
    (one shadow ray per sample and light), which keeps it unbiased.

    The angles are computed from angle-difference formulas relative to the segment start (float32
    keeps their digits for a light close to the ray line or far from the segment). A light on the
    ray line (:math:`h = 0`) is handled with :math:`h` clamped to :math:`10^{-6}` of the light's
    distance in the sampling density only: the estimator stays unbiased, the output finite.

    .. tabs::

        .. code-tab:: xml

            <integrator type="equiangular">
                <integer name="samples" value="1"/>
            </integrator>

        .. code-tab:: python

            import mitsuba as mi
            mi.set_variant('llvm_ad_rgb')
            import mitsuba_airlight  # registers 'equiangular'
            scene = mi.load_file('scenes/point_fog.xml')
            img = mi.render(scene, integrator=mi.load_dict({'type': 'equiangular'}), spp=256)
    """

    described = AnalyticBase.described + ("samples",)

    def __init__(self, props):
        super().__init__(props)
        self.samples = int(props.get("samples", 1))
        if self.samples < 1 or self.samples > 256:
            raise SceneError(f"equiangular: parameter 'samples' must lie in [1, 256], got {self.samples}")

    def segment_radiance(self, mm, o, d, t_a, t_b, wavelengths, active, sampler):
        """Equiangular estimate of single scattering from the lights of ``mm`` along [t_a, t_b]."""
        sigma_s, sigma_t = medium_coefficients(mm.medium, o, wavelengths, active)  # a direct call, no vcall
        live = active & (t_b > t_a)
        total = mi.Spectrum(0.0)
        frames = [(lm, equiangular_frame(o, d, lm.position(), t_a, t_b)) for lm in mm.lights]
        inv_n = 1.0 / self.samples
        for _ in range(self.samples):
            for lm, fr in frames:
                xi = sampler.next_1d(live)
                dtheta = fr.dtheta
                t = fr.t_of(xi * dtheta)
                f, r2, r2_c = scatter_term(mm, lm, fr, d, t, sigma_s, sigma_t, wavelengths, live)
                f = self.light_reaches(mm, lm, o, d, t, f, wavelengths, live)
                # f / r2 over the density h_c / (dtheta r2_c)
                est = f * (r2_c / dr.maximum(r2, 1e-30)) * (dtheta / fr.h_c)
                total += _finite(est, live) * inv_n
        return total
