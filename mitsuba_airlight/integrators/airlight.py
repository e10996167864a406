from __future__ import annotations

import drjit as dr
import mitsuba as mi

from .. import dual
from ..scene import (SceneModel, SceneError, medium_coefficients, phase_fn, spectrum_channels,
                     spectrum_from_channels)
from .common import AnalyticBase


class AirlightIntegrator(AnalyticBase):
    r"""
    .. _integrator-airlight:

    Analytic single scattering (:monosp:`airlight`)
    -----------------------------------------------

    .. pluginparameters::

     * - degree
       - |int|
       - Degree :math:`K` of the angular residual fit (:math:`K+1` evaluations of phase function ×
         light intensity per piece). Any degree costs the same number of exponential-integral
         evaluations. Unused for isotropic media lit by point lights, which are exact.
         (Default: 6)

     * - reduced
       - |bool|
       - Use the reduced dual formulation: 3 complex :math:`E_1` per segment and extinction
         channel instead of the original 4. Both agree to float32 rounding. (Default: |true|)

     * - hide_emitters
       - |bool|
       - Hide directly visible emitters. Point and spot lights are never directly visible; kept for
         compatibility with ``volpath`` scenes. (Default: |false|)

     * - max_crossings
       - |int|
       - Most null-BSDF medium boundaries followed along a camera ray (e.g. 2 for a fog box seen
         from outside). Unused when the scene has none. (Default: 4)

     * - unsupported
       - |string|
       - What to do with emitters the analytic model cannot represent (area, environment,
         directional, textured lights): ``"error"`` raises a :class:`SceneError` at the first render
         naming the plugin; ``"ignore"`` renders without them. (Default: ``"error"``)

    Renders single scattering from ``point`` and ``spot`` lights in ``homogeneous`` media in closed
    form (the reduced dual formulation of Pegoraro et al.), plus direct lighting of the first
    non-null surface with a shadow ray and transmittance on both legs. This is what ``volpath`` with
    ``max_depth=2`` computes, without noise, **except volumetric shadows cast by scene geometry**:
    fog between a light and an occluder is lit as if the occluder were absent.

    The traced kernel is specialized on the scene: isotropic phase and point light take the exact
    path (no fit), grey :math:`\sigma_t` evaluates the :math:`E_1` terms once for all channels,
    spot cone edges become breakpoints of the residual fit, strongly peaked HG lobes
    (:math:`|g| > 0.5`) are split at their peak, and scenes without medium boundaries trace one
    segment per ray.

    .. tabs::

        .. code-tab:: xml

            <integrator type="airlight">
                <integer name="degree" value="6"/>
            </integrator>

        .. code-tab:: python

            import mitsuba as mi
            mi.set_variant('llvm_ad_rgb')
            import mitsuba_airlight  # registers 'airlight'
            img = mi.render(mi.load_file('scenes/point_fog.xml'))
    """

    def __init__(self, props):
        super().__init__(props)
        self.degree = int(props.get("degree", dual.DEFAULT_DEGREE))
        self.reduced = bool(props.get("reduced", True))
        if self.degree < 0 or self.degree > 32:
            raise SceneError(f"airlight: parameter 'degree' must lie in [0, 32], got {self.degree}")

    def segment_radiance(self, mm, o, d, t_a, t_b, wavelengths, active, sampler=None):
        """Single scattering from the lights of medium ``mm`` along [t_a, t_b] of ray (o, d)."""
        sigma_s, sigma_t = medium_coefficients(mi.MediumPtr(mm.medium), o, wavelengths, active)
        grey = mm.grey()
        st = spectrum_channels(sigma_t)
        med = dual.Medium([st[0]] if grey else st, spectrum_channels(sigma_s))
        total = mi.Spectrum(0.0)
        for lm in mm.lights:
            p = lm.position()
            if mm.isotropic and not lm.is_spot:
                I = lm.intensity_toward(p + mi.Vector3f(1, 0, 0), wavelengths, active)
                ch = dual.inscatter_isotropic(o, d, t_a, t_b, p, med, spectrum_channels(I))
            else:
                rho = phase_fn(mm.phase, d, wavelengths, active)
                intensity = lm.intensity_fn(wavelengths, active)

                def angular_fn(wl, mu, rho=rho, intensity=intensity):
                    return spectrum_channels(intensity(wl) * rho(-wl, mu))

                t_in, t_out = lm.lit_interval(o, d, t_a, t_b)
                ch = dual.inscatter(o, d, t_in, t_out, p, med, angular_fn, degree=self.degree,
                                    reduced=self.reduced,
                                    breakpoints=lambda geo, lm=lm: lm.breakpoints(o, d),
                                    peak_g=mm.hg_g_array())
            total += spectrum_from_channels(ch)
        return dr.select(active, total, 0.0)

