"""The cost floor: a camera-ray intersection and nothing else."""
from __future__ import annotations

import drjit as dr
import mitsuba as mi

from mitsuba_airlight.integrators.common import describe
from mitsuba_airlight.model.scene import SceneError


class FloorIntegrator(mi.SamplingIntegrator):
    r"""
    .. _integrator-floor:

    Intersection floor (:monosp:`floor`)
    ------------------------------------

    .. pluginparameters::

     * - hit
       - |float|
       - Radiance written where the camera ray hits a surface (any shape, null-BSDF boundaries
         included). (Default: 1.0)

     * - miss
       - |float|
       - Radiance written where it escapes the scene. (Default: 0.5)

    Traces each camera ray against the scene (``scene.ray_intersect``, the same full intersection
    query the other integrators of this package start with) and writes a constant: no medium, light,
    BSDF or random number is touched. Its frame time is Mitsuba's own per-frame cost (ray
    generation, one intersection, film splatting, kernel launch), the floor every integrator pays;
    the benchmark divides the other integrators' frame times by it.

    .. tabs::

        .. code-tab:: xml

            <integrator type="floor"/>

        .. code-tab:: python

            import mitsuba as mi
            mi.set_variant('llvm_ad_rgb')
            import mitsuba_airlight  # registers 'floor'
            scene = mi.load_file('scenes/point_fog.xml')
            img = mi.render(scene, integrator=mi.load_dict({'type': 'floor'}), spp=1)
    """

    described = ("hit", "miss")
    to_string = describe

    def __init__(self, props):
        super().__init__(props)
        self.hit = float(props.get("hit", 1.0))
        self.miss = float(props.get("miss", 0.5))
        for k in ("hit", "miss"):
            v = getattr(self, k)
            if not (v == v and abs(v) != float("inf")):
                raise SceneError(f"floor: parameter '{k}' must be finite, got {v}")

    def prepare_frame(self, scene, derivative: bool = False):
        """The frame reads nothing back to the host and depends on nothing beyond the scene's Dr.Jit
        values: :class:`~mitsuba_airlight.tools.frames.FrozenFrames` records it once (key ``()``),
        so frozen frames of ``airlight`` are compared with frozen frames of the floor."""
        import contextlib
        return contextlib.nullcontext(())

    def sample(self, scene, sampler, ray, medium=None, active=True):
        si = scene.ray_intersect(mi.Ray3f(ray), mi.Bool(active))
        L = mi.Spectrum(dr.select(si.is_valid(), self.hit, self.miss))
        return L, mi.Bool(True), []
