"""Deterministic baseline: fixed-step ray marching (midpoint in t, or Gauss–Legendre in the
equiangular angle), the real-time engines' method."""
from __future__ import annotations

import functools
import math

import drjit as dr
import mitsuba as mi

from mitsuba_airlight.core.angular import gauss_legendre
from mitsuba_airlight.model.scene import SceneError, medium_coefficients
from mitsuba_airlight.integrators.common import AnalyticBase
from mitsuba_airlight.integrators.equiangular import equiangular_frame, scatter_term

#: an infinite segment is marched (rule "midpoint") up to where e^{-σt t} falls below this
TRUNCATION = 1e-4
RULES = ("midpoint", "gauss")


@functools.lru_cache(maxsize=None)
def _gauss_rule(n: int):
    """The n-point Gauss–Legendre rule: the core's (NumPy's ``leggauss``, an O(n^3) eigen-solve) up to
    128 nodes, SciPy's ``roots_legendre`` beyond (NumPy took ~7 min at 16384 nodes, the bench's
    reference, SciPy 6.8 s; the two agree to 1.1e-16 in the nodes and 2.2e-14 in the weights at 1024)."""
    if n <= 128:
        return gauss_legendre(n)
    from scipy.special import roots_legendre
    return roots_legendre(n)


class RaymarchIntegrator(AnalyticBase):
    r"""
    .. _integrator-raymarch:

    Ray marching (:monosp:`raymarch`)
    ---------------------------------

    .. pluginparameters::

     * - steps
       - |int|
       - Number :math:`N` of integrand evaluations per light and medium segment (the march's
         steps, or the nodes of the Gauss rule). (Default: 64)

     * - rule
       - |string|
       - ``"midpoint"``: :math:`N` equal steps in :math:`t`, the integrand (exact transmittance,
         phase function, light intensity, :math:`1/r^2`) evaluated at each step's midpoint times the
         step length; the steps are shared by all the lights of the medium. ``"gauss"``: an
         :math:`N`-point Gauss–Legendre rule per light in the equiangular angle
         :math:`\theta = \arctan((t - t_h)/h)`, where :math:`dt/r^2 = d\theta/h` removes the peak of
         :math:`1/r^2` near the light. (Default: ``"midpoint"``)

     * - max_distance
       - |float|
       - Rule ``"midpoint"`` marches an infinite segment up to where the camera transmittance
         :math:`e^{-\sigma_t t}` of the least extinguished channel falls below :math:`10^{-4}`
         (:math:`t = \ln(10^4)/\min \sigma_t`), but at most this far (also where
         :math:`\sigma_t = 0`). Finite segments are marched whole. Unused by ``"gauss"``, which
         maps :math:`t_b = \infty` to :math:`\theta_b = \pi/2`. (Default: 1000)

     * - shadows
       - |bool|
       - Volumetric shadows, as in :ref:`airlight <integrator-airlight>` (the shared parameter): fog
         that scene geometry hides from a light gets no light from it. Visibility is one any-hit
         query per node (step midpoint or Gauss node) and light (``scene.ray_test`` from the light
         toward the point, on a scene of the occluders alone: null-BSDF boundaries never shadow),
         the shadow-mapped ray marching of real-time engines. Scenes without shapes that can shadow
         trace no query (the kernel is the unshadowed one). ``shadow_exact``, ``shadow_samples``
         and ``shadow_refine`` are ``airlight``'s and unused here. (Default: |true|)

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

    The deterministic quadrature baseline of :ref:`airlight <integrator-airlight>`: the same light
    transport through the shared camera-ray walk (single scattering from ``point`` and ``spot``
    lights in ``homogeneous`` media plus direct lighting of the first non-null surface), with each
    medium segment's in-scattered radiance

    .. math::

        L = \int_{t_a}^{t_b} e^{-\sigma_t (t + r)}\,\sigma_s\,\rho(\mu)\,I(\omega)\,\frac{dt}{r^2}

    integrated by a fixed rule with :math:`N` evaluations. It uses no random numbers: the image is
    the same at every sample count (1 spp suffices; more only antialiases). ``"midpoint"`` is the
    classic fixed-step march and resolves a light close to the ray only with many steps (and it
    truncates infinite segments, see ``max_distance``); ``"gauss"`` is the strongest cheap
    quadrature competitor: in :math:`\theta` the integrand of an isotropic point light is constant
    up to the transmittance, so thin and moderate media converge spectrally (16 nodes reach float32
    rounding in the tests), but it does not resolve the kinks at a spot light's cone edges or a thick
    medium's transmittance on long angular intervals. With shadows, the integrand is multiplied by the
    visibility of each node, a step function along the ray: both rules converge only like
    :math:`1/N` on rays that cross a shadow's edge (the analytic integrator finds the edges
    instead). The step loop is a symbolic Dr.Jit loop (one
    kernel whatever :math:`N`; the Gauss nodes are gathered from a table), differentiable in both AD
    modes.

    .. tabs::

        .. code-tab:: xml

            <integrator type="raymarch">
                <integer name="steps" value="64"/>
                <string name="rule" value="gauss"/>
            </integrator>

        .. code-tab:: python

            import mitsuba as mi
            mi.set_variant('llvm_ad_rgb')
            import mitsuba_airlight  # registers 'raymarch'
            scene = mi.load_file('scenes/point_fog.xml')
            img = mi.render(scene, integrator=mi.load_dict({'type': 'raymarch', 'rule': 'gauss'}), spp=1)
    """

    described = AnalyticBase.described + ("steps", "rule", "max_distance")

    def __init__(self, props):
        super().__init__(props)
        self.steps = int(props.get("steps", 64))
        self.rule = str(props.get("rule", "midpoint"))
        self.max_distance = float(props.get("max_distance", 1000.0))
        if self.steps < 1:
            raise SceneError(f"raymarch: parameter 'steps' must be >= 1, got {self.steps}")
        if self.rule not in RULES:
            raise SceneError(f"raymarch: parameter 'rule' must be 'midpoint' or 'gauss', got '{self.rule}'")
        if not (self.max_distance > 0 and math.isfinite(self.max_distance)):
            raise SceneError(f"raymarch: parameter 'max_distance' must be finite and > 0, "
                             f"got {self.max_distance}")
        if self.rule == "gauss":
            x, w = _gauss_rule(self.steps)
            self._nodes = [float(v) for v in x]
            self._weights = [float(v) for v in w]

    def segment_radiance(self, mm, o, d, t_a, t_b, wavelengths, active, sampler=None):
        """Fixed-rule quadrature of single scattering from the lights of ``mm`` along [t_a, t_b]."""
        sigma_s, sigma_t = medium_coefficients(mm.medium, o, wavelengths, active)  # a direct call, no vcall
        live = active & (t_b > t_a)
        frames = [(lm, equiangular_frame(o, d, lm.position(), t_a, t_b)) for lm in mm.lights]
        N = self.steps
        if self.rule == "midpoint":
            st_min = dr.detach(dr.min(sigma_t))  # least extinguished channel (a step choice, not differentiated)
            t_trunc = dr.minimum(math.log(1.0 / TRUNCATION) / dr.maximum(st_min, 1e-30), self.max_distance)
            t_end = dr.select(dr.isfinite(t_b), t_b, dr.maximum(t_a, t_trunc))
            dt = (t_end - t_a) / N

            def body(i, L):
                t = dr.fma(mi.Float(i) + 0.5, dt, t_a)
                for lm, fr in frames:
                    f, r2, _ = scatter_term(mm, lm, fr, d, t, sigma_s, sigma_t, wavelengths, live)
                    f = self.light_reaches(mm, lm, o, d, t, f, wavelengths, live)
                    L += f * (dt / dr.maximum(r2, 1e-30))
                return i + 1, L
        else:
            nodes = mi.Float(self._nodes)
            weights = mi.Float(self._weights)

            def body(i, L):
                idx = mi.UInt32(i)
                x = dr.gather(mi.Float, nodes, idx)
                w = dr.gather(mi.Float, weights, idx)
                for lm, fr in frames:
                    half = 0.5 * fr.dtheta
                    t = fr.t_of(dr.fma(half, x, half))
                    f, r2, r2_c = scatter_term(mm, lm, fr, d, t, sigma_s, sigma_t, wavelengths, live)
                    f = self.light_reaches(mm, lm, o, d, t, f, wavelengths, live)
                    # dt / r2_c = dtheta / h_c. A node that float32 puts at theta = pi/2 (many
                    # nodes, t_b = inf) lands at t = inf, where the integrand's limit is 0 (e^{-σt t},
                    # and σs = 0 wherever σt = 0) but r2_c / r2 = inf / inf: it would turn the whole
                    # pixel into NaN and then 0
                    term = f * (r2_c / dr.maximum(r2, 1e-30)) * (w * half / fr.h_c)
                    L += dr.select(dr.isfinite(t), term, 0.0)
                return i + 1, L

        _, L = dr.while_loop((mi.UInt32(0), mi.Spectrum(0.0)), lambda i, L: i < N, body,
                             labels=("i", "L"), label="raymarch", max_iterations=-1)
        return mi.Spectrum(dr.select(live & dr.isfinite(L), L, 0.0))
