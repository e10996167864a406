"""What the analytic model needs to know about a Mitsuba scene, shared by every integrator here.

:class:`SceneModel` inspects a loaded scene once (which lights, which media, which light sits in which
medium), validates it (clear :class:`SceneError` messages naming the plugin and parameter), and then,
at every render, reads the *current* parameter values from the plugins themselves, so ``mi.traverse`` +
``params.update()`` changes and gradients flow through.

Per-ray helpers used by all integrators: :func:`medium_coefficients` (σ_s, σ_t of a medium pointer),
:meth:`LightModel.spec` (one light as the core's :class:`~mitsuba_airlight.core.light.LightSpec`: phase
function × light intensity through Mitsuba's own ``eval_pdf`` and ``sample_direction``, the spot's cones,
the fit plan), :meth:`LightModel.light_params`, :func:`phase_fn` and :func:`transmittance` (along a
segment crossing null-BSDF medium boundaries, as many as the plugin's ``max_crossings``). Direct
lighting of surfaces (``surface_direct``) is in ``integrators.common``.
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from typing import List, Optional

import drjit as dr
import mitsuba as mi
import numpy as np

from mitsuba_airlight.core import angular
from mitsuba_airlight.model.lanes import Packed, stacked
from mitsuba_airlight.model.params import (host, host_matrix, kept_unchanged, one_render, parameter,
                                           fresh_traversals,
                                           per_render, slot, traverse)
from mitsuba_airlight.model.light_paths import LightPaths, media_boundaries
from mitsuba_airlight.model.shadows import Occluders
from mitsuba_airlight.core.geometry import Geometry
from mitsuba_airlight.core.light import Cone, FitPlan, LightSpec, lit_interval
from mitsuba_airlight.errors import SceneError

SUPPORTED_EMITTERS = ("PointLight", "SpotLight")
ISOTROPIC = "IsotropicPhaseFunction"
HG = "HGPhaseFunction"


def _name(obj) -> str:
    i = obj.id() if hasattr(obj, "id") else ""
    return f"'{i}' ({obj.class_name()})" if i else obj.class_name()


def _values(x) -> np.ndarray:
    """A parameter's values on the host, float64, flat, read-only (Dr.Jit arrays by
    :func:`params.host`: once per variable)."""
    try:
        if dr.is_jit_v(x) and not dr.is_tensor_v(x):
            return np.asarray(host(x), dtype=float)
        return np.atleast_1d(np.asarray(dr.detach(x).numpy() if hasattr(x, "numpy") else x, dtype=float)).ravel()
    except Exception:
        return np.atleast_1d(np.asarray(x, dtype=float)).ravel()


#: host values held for a frame (``SceneModel.hold_host_values``): (id(model object), name) -> value;
#: None when not held (every call reads the plugins' current parameters)
_HELD = None


def _held_key() -> tuple:
    """The values held now (:data:`_HELD`) as a hashable key."""
    return tuple(sorted((k, repr(v)) for k, v in _HELD.items()))


def _host_value(fn):
    """A model method that reads a parameter back to the host: while a frame holds the host values
    (:meth:`SceneModel.hold_host_values`) it returns the value read when the hold began. A frozen
    Dr.Jit recording (``dr.freeze``) may not read evaluated variables, and a held value is part of
    the recording's key (``AnalyticBase.prepare_frame``)."""
    def read(self):
        if _HELD is None:               # (once per render: reading is cheap, but asked for often)
            return per_render(self, ("host", fn.__name__), lambda: fn(self))
        key = (id(self), fn.__name__)
        if key not in _HELD:
            _HELD[key] = fn(self)
        return _HELD[key]
    read.__name__, read.__doc__ = fn.__name__, fn.__doc__
    return read


def _is_null_bsdf(bsdf) -> bool:
    # Mitsuba 3.9.1 names it "Null" (the check for "NullBSDF" alone never matched); a "mask" BSDF
    # also has a null lobe but is partly opaque: not a pure pass-through
    return bsdf is not None and mi.has_flag(bsdf.flags(), mi.BSDFFlags.Null) and \
        bsdf.class_name() in ("Null", "NullBSDF")


# ------------------------------------------------------------------------------------------------
# Media
# ------------------------------------------------------------------------------------------------

@dataclass
class MediumModel:
    """One homogeneous medium: ``lights``, the lights that light it; ``through``, the ids of those whose
    light reaches it along a path that leaves it (another medium, vacuum, a nested medium: the path's
    transmittance G enters the integrand, :mod:`light_paths`)."""
    medium: object
    name: str
    lights: list = field(default_factory=list)
    through: set = field(default_factory=set)

    def lit_through(self, lm) -> bool:
        return id(lm) in self.through

    @property
    def phase(self):
        return self.medium.phase_function()

    @property
    @_host_value
    def isotropic(self) -> bool:
        """An isotropic phase function, or HG with g = 0 that is not being differentiated: both take
        the exact isotropic path (HG at g = 0 is 1/4pi; its degree-K residual fit would only add error)."""
        name = self.phase.class_name()
        if name == ISOTROPIC:
            return True
        if name == HG:
            g = traverse(self.phase)["g"]
            return not dr.grad_enabled(g) and float(_values(g)[0]) == 0.0
        return False

    @_host_value
    def hg_g(self) -> Optional[float]:
        """HG asymmetry as a Python float, None for other phases."""
        if self.phase.class_name() != HG:
            return None
        return float(_values(traverse(self.phase)["g"])[0])

    def hg_g_array(self):
        """HG asymmetry as the plugin's own (opaque) array, None for other phases."""
        if self.phase.class_name() != HG:
            return None
        return mi.Float(parameter(self.phase, "g"))

    def params(self):
        return traverse(self.medium)

    @_host_value
    def grey(self) -> bool:
        """σ_t equal in every channel (and not differentiated per channel): Ei terms once."""
        p = self.params()
        if dr.grad_enabled(p["sigma_t.value.value"]):
            return False
        return self.grey_valued()

    @_host_value
    def grey_valued(self) -> bool:
        """σ_t equal in every channel, differentiated or not (:meth:`grey` and not differentiated
        per channel; a differentiated grey σ_t integrates once too: ``dual.Medium.sigma_t_ad``)."""
        v = _values(self.params()["sigma_t.value.value"])
        return bool(np.all(v == v[0]))

    def validate(self) -> None:
        if _HELD is not None:       # validated when the frame's host values were read
            return
        m = self.medium
        if not m.is_homogeneous() or m.class_name() != "HomogeneousMedium":
            raise SceneError(
                f"airlight: medium {self.name} is not homogeneous; the analytic model supports only "
                f"'homogeneous' media (heterogeneous media need volpath)")
        p = self.params()
        if "sigma_t.value.value" not in p or "albedo.value.value" not in p:
            raise SceneError(f"airlight: medium {self.name}: 'sigma_t' and 'albedo' must be constant "
                             f"(uniform/rgb/spectrum values, not volume grids)")
        sc = float(_values(p["scale"])[0]) if "scale" in p else 1.0
        # validated again at every render (params.update() may have changed them; it may write a
        # new value into the same Dr.Jit variable, so the values are read, not the variables compared),
        # but checked only when the raw parameters changed: sampling the coefficients launches kernels
        raw = (tuple(_values(p["sigma_t.value.value"])), tuple(_values(p["albedo.value.value"])), sc, self.hg_g())
        if self.__dict__.get("_validated") == raw:
            return
        # the values the medium actually uses (in spectral variants the raw parameters of an rgb
        # spectrum are upsampling coefficients, not coefficients of the medium): sample them
        mei = dr.zeros(mi.MediumInteraction3f, 16)
        if not (mi.is_rgb or mi.is_monochromatic):
            mei.wavelengths = mi.Spectrum(*(mi.Float(np.linspace(360.0 + 7 * k, 830.0 - 7 * k, 16))
                                            for k in range(dr.size_v(mi.Spectrum))))
        s_s, _, s_t = self.medium.get_scattering_coefficients(mei)
        s_s, s_t = _values(dr.detach(s_s)), _values(dr.detach(s_t))
        st = s_t / sc if sc > 0 else s_t
        with np.errstate(divide="ignore", invalid="ignore"):
            al = np.where(s_t > 0, s_s / np.where(s_t > 0, s_t, 1.0), 0.0)
        if not np.isfinite(sc) or sc < 0:
            raise SceneError(f"airlight: medium {self.name}: scale must be finite and >= 0, got {sc:g}")
        if np.any(~np.isfinite(st)) or np.any(st < 0):
            raise SceneError(f"airlight: medium {self.name}: sigma_t must be finite and >= 0, "
                             f"got {_value_range(st)}")
        if np.any(~np.isfinite(al)) or np.any(al < 0) or np.any(al > 1):
            raise SceneError(f"airlight: medium {self.name}: albedo must lie in [0, 1], "
                             f"got {_value_range(al)}")
        g = self.hg_g()
        if g is not None and not (-1.0 < g < 1.0):
            raise SceneError(f"airlight: medium {self.name}: HG phase 'g' must satisfy |g| < 1, got {g}")
        self._validated = raw


def medium_coefficients(medium_ptr, p, wavelengths, active):
    """(σ_s, σ_t) spectra at point ``p`` of the medium behind each lane's pointer (a ``MediumPtr``: a
    virtual call) or of one medium (a ``Medium``: a direct call, cheaper)."""
    mei = dr.zeros(mi.MediumInteraction3f)
    mei.p = p
    mei.wavelengths = wavelengths
    sigma_s, _, sigma_t = medium_ptr.get_scattering_coefficients(mei, active)
    return sigma_s, sigma_t


# ------------------------------------------------------------------------------------------------
# Lights
# ------------------------------------------------------------------------------------------------

@dataclass
class LightModel:
    emitter: object
    name: str
    medium: Optional[object] = None     # the medium the light sits in (None: vacuum)

    @property
    def is_spot(self) -> bool:
        return self.emitter.class_name() == "SpotLight"

    def params(self):
        return traverse(self.emitter)

    def position(self):
        p = self.params()
        if self.is_spot:
            return p["to_world"].translation()
        return mi.Point3f(p["position"])

    def spot_axis(self):
        return dr.normalize(self.params()["to_world"] @ mi.Vector3f(0, 0, 1))

    @_host_value
    def spot_angles(self):
        """(cutoff, beam) in radians, as Python floats."""
        p = self.params()
        return (math.radians(float(_values(p["cutoff_angle"])[0])),
                math.radians(float(_values(p["beam_width"])[0])))

    def host_cone(self):
        """(position, axis, cutoff in radians) as host floats; axis and cutoff None for a point light."""
        return host_cones([self])[0]

    def validate(self) -> None:
        if _HELD is not None:
            return
        if self.is_spot:
            cutoff, beam = self.spot_angles()
            if beam > cutoff:
                raise SceneError(
                    f"airlight: spot light {self.name}: beam_width ({math.degrees(beam):g} deg) "
                    f"must not exceed cutoff_angle ({math.degrees(cutoff):g} deg)")
            if cutoff > math.pi / 2 + 1e-6:
                raise SceneError(f"airlight: spot light {self.name}: cutoff_angle > 90 deg is not supported")
            extra = [k for k in self.params().keys() if k.startswith("texture.") and k != "texture.value"]
            if extra:
                raise SceneError(f"airlight: spot light {self.name} is textured ({extra[0]}); only "
                                 f"untextured spot lights are supported analytically")

    def light_params(self, wavelengths, width: int = 1) -> "LightParams":
        """The light's current parameters for a batch of ``width`` rays (:class:`LightParams`): the
        intensity spectrum from Mitsuba's own ``sample_direction`` (on the axis), queried once (width
        1, unmasked) and widened once (:func:`broadcast`). Made once per render (the volume and the
        surface light loops both stack every light: 16 emitter queries each on the street)."""
        if dr.size_v(wavelengths) != 0:        # (spectral: per-lane wavelengths)
            return self._light_params(wavelengths, width)
        if width > 1:
            # made in each render, not kept: widened in the kernel it costs nothing, and kept
            # (evaluated when made, in the middle of a derivative pass's trace, with whatever that
            # trace had scheduled) the first pass after a parameter change traced another kernel
            # than the passes after it (spot_floor, reverse mode: a kernel compiled at the 2nd call)
            return per_render(self, ("light_params", width), lambda: self._light_params(wavelengths, width))
        return per_render(self, ("light_params", 1), lambda: kept_unchanged(
            slot(self, "light_params"), [self.emitter], lambda: self._light_params(wavelengths, 1),
            settle=_evaluated))

    def _light_params(self, wavelengths, width: int):
        p = self.position()
        if not self.is_spot:
            I = self.intensity_toward(p + mi.Vector3f(1, 0, 0), wavelengths, True, False)
            return LightParams(broadcast(p, width), broadcast(I, width))
        axis = broadcast(self.spot_axis(), width)
        # queried at the width-1 axis: at the widened one Mitsuba's emitter broadcast the intensity per
        # channel, and a spot's reverse-mode adjoint split into four kernels
        I0 = broadcast(self.intensity_toward(p + self.spot_axis(), wavelengths, True, False), width)
        cutoff, beam = self.spot_angles_opaque()
        return LightParams(broadcast(p, width), I0, axis, cutoff, beam)

    def intensity_toward(self, x, wavelengths, active=True, pose_grad: bool = True):
        """Radiant intensity (W/sr) of the light toward point x (falloff included).

        ``pose_grad=False``: no derivative with respect to the light's position/orientation, for
        queries whose result does not depend on them (the intensity on the spot axis, or of a point
        light): Mitsuba's emitter reads its width-1 pose, and in reverse mode each coordinate's
        adjoint would cost a full re-evaluation of the radiance (one reduction kernel per
        coordinate) for a derivative that is zero."""
        it = dr.zeros(mi.Interaction3f)
        it.p = x if pose_grad else dr.detach(x)
        it.wavelengths = wavelengths
        pose = [] if pose_grad else [v for k, v in self.params().items() if k in ("position", "to_world")]
        with dr.suspend_grad(*pose, when=bool(pose)):
            ds, spec = self.emitter.sample_direction(it, mi.Point2f(0.5), active)
            return spec * dr.square(ds.dist)

    def spot_angles_opaque(self):
        """(cutoff, beam) in radians as opaque arrays: every spot light then traces the same
        kernel (one compilation for all lights of a kind, see AirlightIntegrator)."""
        angles = self.spot_angles()
        if _HELD is not None:       # (a frozen recording may not use arrays made before it)
            return tuple(dr.opaque(mi.Float, a) for a in angles)
        cached = self.__dict__.get("_opaque_angles")
        if cached is None or cached[0] != angles:   # (creating them launches a kernel each)
            cached = self.__dict__["_opaque_angles"] = (angles, tuple(dr.opaque(mi.Float, a) for a in angles))
        return cached[1]

    @property
    def has_beam_edge(self) -> bool:
        if not self.is_spot:
            return False
        cutoff, beam = self.spot_angles()
        return beam < cutoff - 1e-7

    def cones(self):
        """The spot's (cutoff, beam) :class:`~mitsuba_airlight.core.light.Cone`: the lit cone and the
        beam cone where the falloff has kinks (None where the spot has no beam edge); (None, None) for a
        point light. Opaque angles: every spot light traces the same kernel."""
        if not self.is_spot:
            return None, None
        cutoff, beam = self.spot_angles_opaque()
        return spot_cones(self.spot_axis(), dr.cos(cutoff), dr.cos(beam), self.has_beam_edge)

    def geometry(self, o, d, p):
        """The core's closest-approach :class:`~mitsuba_airlight.core.geometry.Geometry` of the rays
        and this light: built once per ray batch, for :meth:`lit_interval` and the light bound.
        ``p``: the light's position for the batch (:meth:`wide_position`)."""
        return Geometry.of(o, d, p)

    def wide_position(self, width: int):
        """The light's position for ``width`` rays: widened once by :func:`broadcast` where it is
        differentiated (each use of the width-1 value in the rays' geometry, cone interval and shadow
        intervals was a reduction kernel of its own in reverse mode: 84 kernels and 240 ms of the
        lighthouse's 414 ms reverse pass at 256², its ship lamp's position), else as it is."""
        p = self.position()
        return broadcast(p, width) if dr.grad_enabled(p) else p

    def wide_cone(self, width: int):
        """The spot's lit cone (:meth:`cones`' first; None for a point light) for ``width`` rays, its
        axis widened once where the pose is differentiated, as :meth:`wide_position` (spot_floor's
        ``to_world``: 10 reductions over the rays in dr.backward, 4 widened, 3 with the albedo alone)."""
        cone = self.cones()[0]
        if cone is None or not dr.grad_enabled(cone.axis):
            return cone
        return Cone(broadcast(cone.axis, width), cone.cos_angle)

    def lit_interval(self, geo, t_a, t_b, p, cone):
        """The part of [t_a, t_b] the light reaches: a spot's cutoff cone (one interval, the cone
        being convex); the whole segment for a point light. Solved by the core relative to the light's
        closest point (``geo``: :meth:`geometry`), so it stays accurate far from the origin and for rays
        grazing the apex; a spot's ends come back in double precision (a float32 t ~ |p - o| is off by
        ulp(t)/h in u = (t - t_h)/h, a large error at a hard edge near the apex). ``p``, ``cone``: the
        light's position and lit cone for the batch (:meth:`wide_position`, :meth:`wide_cone`)."""
        return lit_interval(geo, p, cone, t_a, t_b)

    def spec(self, mm: "MediumModel", d, wavelengths, active=True, width: int = 1,
             degree: Optional[int] = None, reduced: bool = True, transmit=None, crossings=None) -> LightSpec:
        """This light in medium ``mm`` as the core's :class:`~mitsuba_airlight.core.light.LightSpec`
        for a batch of ``width`` rays of direction ``d`` (:func:`light_spec` of its
        :meth:`light_params`)."""
        return light_spec(self.light_params(wavelengths, width), self.has_beam_edge, mm, d,
                          wavelengths, active, degree, reduced, transmit, crossings)


@dataclass
class LightParams:
    """A point or spot light's parameters as arrays: what the kernel needs of one light, or of several
    stacked (one light per entry, read back per ray by :meth:`gather`: the light loop of ``airlight``).

    ``p``: position; ``I0``: the intensity spectrum (a spot's on its axis); a spot's ``axis`` (unit)
    and its ``cutoff`` and ``beam`` half-angles in radians (None for a point light); ``cos``: a spot's
    (cos cutoff, cos beam) once formed (:meth:`cosines`); ``packed``: stacked parameters' packet
    buffer (:func:`stack_lights`). Fields all, so that ``dr.freeze`` traverses a kept stack whole."""
    p: object
    I0: object
    axis: object = None
    cutoff: object = None
    beam: object = None
    cos: object = None
    packed: object = None

    @property
    def is_spot(self) -> bool:
        return self.axis is not None

    def fields(self) -> list:
        return [x for x in (self.p, self.I0, self.axis, self.cutoff, self.beam) if x is not None]

    def gather(self, idx) -> "LightParams":
        """The entries ``idx`` (per lane) of stacked parameters, a spot's cosines with them (formed
        on the stack, once per light: per lane, the light loop paid two ``cos`` per light and ray)."""
        if self.packed is None:
            raise ValueError("LightParams.gather: parameters not stacked by stack_lights")
        # packet gathers (a gather per value where stack_lights could not pack them)
        p, I0, axis, cutoff, beam, cosines = self.packed.gather(idx)
        return LightParams(p, I0, axis, cutoff, beam, cosines if self.is_spot else None)

    def intensity(self, wl):
        """The radiant intensity toward the unit direction ``wl`` (light -> x): the spot's falloff in
        closed form (1 inside ``beam``, linear in angle to 0 at ``cutoff``: Mitsuba's, verified in
        tests/test_reference.py), so the fit nodes do not each pay a full emitter query."""
        return self.I0 if not self.is_spot else self.I0 * self.falloff(wl)

    def falloff(self, wl):
        """The intensity toward ``wl`` relative to ``I0``: a spot's falloff, 1 for a point light."""
        if not self.is_spot:
            return mi.Float(1.0)
        return angular.spot_falloff(dr.dot(wl, self.axis), self.cutoff, self.beam, self.cosines())

    def may_reach(self, o, d, t_a, t_b):
        """Whether the light may reach the segments [t_a, t_b] of the rays (o, d): a spot's cone
        (conservative, float32: :func:`~mitsuba_airlight.core.angular.cone_may_meet`); True for a point
        light."""
        if not self.is_spot:
            return dr.full(mi.Bool, True, dr.width(o))
        return angular.cone_may_meet(o, d, t_a, t_b, self.p, self.axis, self.cosines()[0])

    def cosines(self):
        """(cos cutoff, cos beam) of a spot, formed once per parameter set (f is evaluated at every
        fit node: once, they are traced once)."""
        if self.cos is None:
            self.cos = (dr.cos(self.cutoff), dr.cos(self.beam))
        return self.cos

    def cones(self, beam_edge: bool):
        """The spot's (cutoff, beam) :class:`~mitsuba_airlight.core.light.Cone` (beam None without a
        beam edge, both None for a point light)."""
        if not self.is_spot:
            return None, None
        return spot_cones(self.axis, *self.cosines(), beam_edge)


def _evaluated(prm: LightParams) -> LightParams:
    """``prm`` with its arrays evaluated (one kernel), as a light's parameters are kept across renders
    (:meth:`LightModel.light_params`): kept lazy, a frame that made some lights' parameters anew and
    kept others traced other kernels than the frames around it (the lighthouse animation compiled a
    kernel again at its second frame: ``tests/test_long_runs.py``)."""
    dr.eval(prm.fields())
    return prm


def spot_cones(axis, cos_cutoff, cos_beam, beam_edge: bool):
    """A spot's cutoff :class:`~mitsuba_airlight.core.light.Cone` and its beam cone (None without a beam
    edge) from its axis and the cosines of its half-angles."""
    return Cone(axis, cos_cutoff), (Cone(axis, cos_beam) if beam_edge else None)


def stack_lights(lights, wavelengths, as_spots: bool = False) -> LightParams:
    """The :class:`LightParams` of several lights of one kind stacked (one entry per light, evaluated
    in one kernel; read back per ray with :meth:`LightParams.gather`). ``as_spots``: point lights
    enter as spots whose cone and beam are the whole sphere (falloff 1): a stack of any lights. Kept
    across renders (on the first light) while the lights keep their parameters, whose
    :meth:`LightModel.light_params` are then kept too (the lighthouse's three lights were stacked
    three times a frame: 1.4 ms of its 21 ms of Python)."""
    prms = [lm.light_params(wavelengths) for lm in lights]
    # (the key names the light parameters it was stacked from, held with it)
    return slot(lights[0], f"stack_{as_spots}_{len(lights)}").get(
        tuple(id(q) for q in prms), lambda: _stacked_params(prms, as_spots), prms)


def _stacked_params(prms, as_spots: bool) -> LightParams:
    if as_spots:
        whole = dr.opaque(mi.Float, math.pi)
        prms = [q if q.is_spot else LightParams(q.p, q.I0, mi.Vector3f(0, 0, 1), whole, whole) for q in prms]
    elif len({q.is_spot for q in prms}) > 1:
        raise ValueError("stack_lights: point and spot lights mixed (as_spots=False)")
    names = ("p", "I0", "axis", "cutoff", "beam")
    vals = {k: [getattr(q, k) for q in prms] for k in names}
    out = LightParams(*(None if vals[k][0] is None else stacked(vals[k]) for k in names))
    tree = lambda q: [q.p, q.I0, q.axis, q.cutoff, q.beam, q.cosines() if q.is_spot else None]  # noqa: E731
    packed = out.packed = Packed.of_entries([tree(q) for q in prms], tree(out))
    # one kernel: the buffer where it is packed (the stacked fields, of another width, would be a
    # kernel of their own; read through the buffer, they stay lazy), else the fields
    dr.eval(packed.flat if packed.flat is not None else (out.fields(), out.cosines() if out.is_spot else ()))
    return out


def light_spec(prm: LightParams, beam_edge: bool, mm: "MediumModel", d, wavelengths, active=True,
               degree: Optional[int] = None, reduced: bool = True, transmit=None, crossings=None) -> LightSpec:
    """A light of parameters ``prm`` in medium ``mm`` as the core's :class:`LightSpec` for rays of
    direction ``d``: f = phase x intensity (:meth:`LightParams.intensity`, the medium's phase through
    :func:`phase_fn`), the spot's cones (``beam_edge``: its falloff has a beam edge), and the fit plan
    decided here from the scene: the exact closed form for an isotropic medium lit by a point light
    along paths inside the medium, else ``degree``, ``reduced`` and the HG peak split for the medium's
    g. ``transmit``/``crossings``: the light path's G and its kinks where the light reaches ``mm``
    through other media (:meth:`MediumModel.lit_through`)."""
    tint = spectrum_channels(prm.I0)
    if mm.isotropic and not prm.is_spot:
        f = lambda wl, cos: [mi.Float(angular.INV_FOURPI)]  # noqa: E731
        plan = FitPlan(exact=True) if transmit is None else FitPlan.of(None, degree, reduced)
        return LightSpec(prm.p, f, plan, transmit=transmit, crossings=crossings, tint=tint)
    rho = phase_fn(mm.phase, d, wavelengths, active)
    cutoff, beam = prm.cones(beam_edge)
    # the shape: the phase function (one channel for HG and isotropic phase), times a spot's falloff
    shape = ((lambda wl, cos: rho(-wl, cos)) if not prm.is_spot else
             (lambda wl, cos: prm.falloff(wl) * rho(-wl, cos)))
    return LightSpec(prm.p, lambda wl, cos: spectrum_channels(shape(wl, cos)),
                     FitPlan.of(mm.hg_g(), degree, reduced), g=mm.hg_g_array(), cutoff=cutoff, beam=beam,
                     transmit=transmit, crossings=crossings, tint=tint)


def phase_fn(phase, d, wavelengths, active=True):
    """``(to_light, cos) -> value`` of a phase function for light arriving from ``to_light`` and
    leaving toward ``-d`` (``cos``: the core's :class:`angular.Cosine` of ``mu = dot(to_light, d)``,
    with ``1 - mu`` and ``1 + mu`` formed without cancellation). HG (through ``cos``'s complements:
    accurate at the peak of a narrow lobe) and isotropic in closed form with the plugin's own
    (differentiable) parameter; any other phase function through its ``eval_pdf`` (of the
    directions)."""
    name = phase.class_name()
    if name == ISOTROPIC:
        return lambda to_light, cos: mi.Float(angular.INV_FOURPI)
    if name == HG:
        g = broadcast(mi.Float(parameter(phase, "g")), dr.width(d))
        return lambda to_light, cos: angular.hg(cos, g)
    return lambda to_light, cos: phase_value(phase, d, d + to_light, to_light, wavelengths, active)


def host_cones(lights) -> list:
    """:meth:`LightModel.host_cone` of each of ``lights``: from the parameters read on the host
    (:func:`params.host`, once per variable: nothing is read back while the lights keep their
    variables), in float64 (a spot: its ``to_world``'s translation, and its z axis normalized)."""
    out = []
    for lm in lights:
        p = lm.params()
        if not lm.is_spot:
            out.append((np.asarray(host(p["position"]), dtype=float), None, None))
            continue
        m = host_matrix(p["to_world"].matrix)
        out.append((m[:3, 3].copy(), m[:3, 2] / np.linalg.norm(m[:3, 2]), lm.spot_angles()[0]))
    return out


def tracks_gradients(params) -> bool:
    """Whether any parameter of ``params`` (``mi.traverse`` of a plugin or scene) has gradients enabled:
    false inside the primal pass of ``mi.render`` (which suspends them). Transforms (a spot's, a
    sensor's ``to_world``: ``mi.AffineTransform4f``, not a Dr.Jit array) by their matrix: missed,
    a differentiated spot pose took the light loop, whose reverse pass Dr.Jit refuses."""
    def tracked(v):
        if dr.is_array_v(v):
            return dr.grad_enabled(v)
        m = getattr(v, "matrix", None)
        return m is not None and dr.is_array_v(m) and dr.grad_enabled(m)
    return any(tracked(v) for _, v in params.items())


def _value_range(a) -> str:
    """'values in [lo, hi]' of an array for an error message ('nan' when all are NaN)."""
    a = np.asarray(a, dtype=float).ravel()
    fin = a[~np.isnan(a)]
    if not fin.size:
        return "nan"
    return f"values in [{fin.min():g}, {fin.max():g}]" + (" and nan" if fin.size < a.size else "")


def broadcast(x, width: int):
    """``x`` widened to ``width`` lanes once. A width-1 value (a scene parameter) used at many
    quadrature nodes is broadcast at each use; in reverse mode Dr.Jit turns every such broadcast
    into its own reduction kernels (measured: ~700 kernels and 10x the time of one backward pass
    on hg_halo, docs/gradients.md).

    Inside a reverse-mode derivative pass (``broadcast.deferred`` is a list, set by
    ``AnalyticBase.render_backward``) the gather reads a fresh AD leaf holding ``x``'s value and
    ``(x, leaf)`` is recorded: the pass hands ``leaf``'s gradient on to ``x`` after the main
    traversal. Otherwise the traversal would reach ``x`` (a width-1 value derived from a parameter,
    e.g. a spot's position from its ``to_world``) while wide adjoints were still pending, read the
    scatter-add's result there, and split the adjoint into several kernels, each recomputing the
    radiance (measured: two kernels of 27k and 40k operations instead of one on hg_halo)."""
    if width <= 1 or dr.width(x) == width:
        return x
    if dr.grad_enabled(x):
        # a gather's adjoint is a scatter-add: queued with the other side effects, so the
        # components of a Color3f/Point3f parameter share one adjoint kernel; an arithmetic
        # broadcast's adjoint is a reduction evaluated on the spot, one kernel (and one
        # re-computation of the whole radiance) per component
        if broadcast.deferred is not None:
            leaf = type(x)(dr.detach(x))
            dr.enable_grad(leaf)
            broadcast.deferred.append((x, leaf))
            x = leaf
        return dr.gather(type(x), x, dr.zeros(mi.UInt32, width))
    return x + dr.zeros(type(x), width)


broadcast.deferred = None


def phase_value(phase, d, x, to_light, wavelengths, active=True):
    """Phase function value for light arriving from ``to_light`` and leaving toward ``-d``."""
    mei = dr.zeros(mi.MediumInteraction3f)
    mei.p = x
    mei.wi = -d
    mei.sh_frame = mi.Frame3f(mei.wi)
    mei.wavelengths = wavelengths
    ctx = mi.PhaseFunctionContext(None)
    val, _ = phase.eval_pdf(ctx, mei, to_light, active)
    return val


def spectrum_channels(s) -> list:
    """Channels of a Mitsuba Spectrum as a list of Float (1 for mono, 3 rgb, 4 spectral)."""
    if isinstance(s, (mi.Float,)):
        return [s]
    return [s[i] for i in range(len(s))] if dr.size_v(s) != dr.Dynamic else [s]


def spectrum_from_channels(ch):
    S = mi.Spectrum
    if dr.size_v(S) == 1 and len(ch) == 1:
        return S(ch[0])
    return S(*ch)


# ------------------------------------------------------------------------------------------------
# The scene model
# ------------------------------------------------------------------------------------------------

#: serial numbers of scene models (:attr:`SceneModel.serial`)
_MODEL_SERIALS = itertools.count()


class SceneModel:
    def __init__(self, scene, unsupported: str = "error"):
        with fresh_traversals():
            self._build(scene, unsupported)

    def _build(self, scene, unsupported: str):
        self.scene = scene
        #: unique for the process's lifetime (an id may be reused once a model is freed): recordings
        #: of a frame are keyed by it, since what the model decided on construction (which lights
        #: light which medium, the surfaces, the boundaries) is not otherwise in their keys
        self.serial = next(_MODEL_SERIALS)
        self.unsupported = unsupported
        self.lights: List[LightModel] = []
        self.ignored: List[str] = []
        for e in scene.emitters():
            if e.class_name() not in SUPPORTED_EMITTERS:
                msg = (f"airlight: emitter {_name(e)} is not supported: the analytic model handles "
                       f"'point' and 'spot' lights only (area lights, environment maps, directional "
                       f"and textured lights need volpath); set the integrator parameter "
                       f"unsupported=\"ignore\" to render without it")
                if unsupported == "ignore":
                    self.ignored.append(_name(e))
                    continue
                raise SceneError(msg)
            lm = LightModel(e, _name(e))
            lm.validate()
            self.lights.append(lm)
        # media: the sensor's and every shape's interior/exterior
        media = []
        for sensor in scene.sensors():
            m = sensor.get_medium()
            if m is not None:
                media.append(m)
        for sh in scene.shapes():
            for m in (sh.interior_medium(), sh.exterior_medium()):
                if m is not None:
                    media.append(m)
        self.media: List[MediumModel] = []
        for m in media:
            if self.medium_model(m) is None:
                mm = MediumModel(m, _name(m))
                mm.validate()
                self.media.append(mm)
        self.camera_medium = scene.sensors()[0].get_medium() if scene.sensors() else None
        self._check_boundaries(unsupported)
        self._assign_lights()

    def _check_boundaries(self, unsupported: str) -> None:
        """A medium bounded by a shape whose BSDF transmits but is not null (a dielectric with an
        ``interior`` medium): volpath refracts camera and light rays there; the model follows rays through null
        boundaries only and would stop at it (the medium behind it black). Refused by name, or with
        ``unsupported="ignore"`` rendered as the model can (that boundary opaque)."""
        for sh in self.scene.shapes():
            bsdf = sh.bsdf()
            # an opaque shape in fog (exterior medium, diffuse) is fine: nothing crosses it
            if not (sh.interior_medium() or sh.exterior_medium()) or bsdf is None or _is_null_bsdf(bsdf) \
                    or not mi.has_flag(bsdf.flags(), mi.BSDFFlags.Transmission):
                continue
            name, bsdf = _name(sh), bsdf.class_name()
            if unsupported == "ignore":
                self.ignored.append(f"{name}: medium boundary with {bsdf} (rendered opaque)")
                continue
            raise SceneError(
                f"airlight: shape {name} bounds a participating medium with a non-null BSDF ({bsdf}); "
                f"the analytic model follows rays through null-BSDF medium boundaries only (volpath "
                f"refracts them here), so the medium behind it would render black; use a 'null' BSDF "
                f"for the boundary, or set the integrator parameter unsupported=\"ignore\" to render it "
                f"as an opaque surface")

    def medium_model(self, m) -> Optional[MediumModel]:
        for mm in getattr(self, "media", []):
            if mm.medium is m or (hasattr(m, "ptr") and mm.medium.ptr == m.ptr):
                return mm
        return None

    def _assign_lights(self) -> None:
        """Find the medium each light sits in by casting rays from it to the nearest boundary."""
        dirs = [(0.0, 0.0, 1.0), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0),
                (0.0, 0.0, -1.0), (-1.0, 0.0, 0.0), (0.0, -1.0, 0.0), (0.577, 0.577, 0.577)]
        for lm in self.lights:
            p = lm.position()
            found, medium = False, None
            for dv in dirs:
                ray = mi.Ray3f(p, mi.Vector3f(*dv))
                si = self.scene.ray_intersect(ray)
                if not bool(dr.all(si.is_valid())):
                    continue
                if bool(dr.all(si.is_medium_transition())):
                    target = si.target_medium(-ray.d)  # the side the ray came from
                    ms = [mm for mm in self.media
                          if bool(dr.all(target == mi.MediumPtr(mm.medium)))]
                    medium = ms[0].medium if ms else None
                    found = True
                    break
            if not found:
                medium = self.camera_medium
            lm.medium = medium
        self._couple_lights()

    def _couple_lights(self) -> None:
        """Which lights light which media (``MediumModel.lights``) and which of those pairs need the
        light path's transmittance (``MediumModel.through``). Without medium boundaries every light sits
        in the one medium and lights it directly. With boundaries a light lights every medium (its
        rays reach any of them through null boundaries: from another medium, from vacuum, across a
        nested medium), through the light path's transmittance, except its own medium where all the
        boundaries are convex shapes bounding that medium with the light inside (a fog box with its
        lamp): a path between two points inside a convex region stays inside, so G = 1 there."""
        transitions = media_boundaries(self.scene)
        self.light_paths = LightPaths.of(self.scene, _name)
        for mm in self.media:
            mm.lights, mm.through = [], set()
        for lm in self.lights:
            for mm in self.media:
                own = lm.medium is not None and self.medium_model(lm.medium) is mm
                if not transitions:
                    if own:
                        mm.lights.append(lm)
                    continue
                if own and _inside_convex_bounds(lm, mm, transitions):
                    mm.lights.append(lm)
                    continue
                if self.light_paths.reason:
                    if self.unsupported == "ignore":
                        if own:
                            mm.lights.append(lm)
                        self.ignored.append(f"light {lm.name} -> medium {mm.name}: {self.light_paths.reason}")
                        continue
                    raise SceneError(
                        f"airlight: light {lm.name} reaches medium {mm.name} along paths through other media, "
                        f"which the model follows only through closed convex null-BSDF boundaries in one "
                        f"outside medium: {self.light_paths.reason}; set the integrator parameter "
                        f"unsupported=\"ignore\" to render only each light's own medium, without them")
                mm.lights.append(lm)
                mm.through.add(id(lm))

    def path_factor(self, lm, mm: MediumModel, wavelengths):
        """``x -> G(x)`` (channels) of light ``lm``'s path to points of ``mm`` (:mod:`light_paths`)."""
        G = self.light_paths.transmit(lm.position(), mm.medium, wavelengths,
                                      lambda m, x, wl: medium_coefficients(m, x, wl, True)[1])
        return lambda x: spectrum_channels(G(x))

    def path_kinks(self, lm):
        """``geo -> [t, ...]``: the kinks of light ``lm``'s G along the rays (:mod:`light_paths`)."""
        return self.light_paths.crossings(dr.detach(lm.position()))

    def occluders(self, exact: bool = True):
        """The shapes that can shadow the fog (:class:`shadows.Occluders`; ``exact``: convex ones in
        closed form), found once per scene."""
        cache = self.__dict__.setdefault("_occluders", {})
        if exact not in cache:
            cache[exact] = Occluders.of(self.scene, exact)
        return cache[exact]

    def hold_host_values(self, held: Optional[dict] = None):
        """A context in which every host read of the model (:func:`_host_value`) returns the value read
        on entry, after validating every medium and light: a frame traced inside reads nothing back
        (what ``dr.freeze`` requires). Yields the held values' key (hashable). ``held``: values an
        earlier hold read (:meth:`held_host_values`) of parameters known unchanged since, held again
        without reading or validating."""
        import contextlib

        @contextlib.contextmanager
        def hold():
            global _HELD
            if _HELD is not None:       # (nested: a derivative pass of a prepared frame) held already
                yield _held_key()
                return
            try:
                if held is not None:
                    _HELD = dict(held)
                else:
                    # each plugin traversed once for all of these (a medium was traversed 3 times and
                    # its phase function 3 times a frame); the scope ends before the frame is traced
                    with one_render():
                        for obj in self.media + self.lights:
                            obj.validate()
                        _HELD = {}
                        for mm in self.media:
                            mm.grey(), mm.grey_valued(), mm.isotropic, mm.hg_g()
                        for lm in self.lights:
                            if lm.is_spot:
                                lm.spot_angles()
                yield _held_key()
            finally:
                _HELD = None
        return hold()

    @staticmethod
    def held_host_values() -> dict:
        """The values held now (inside :meth:`hold_host_values`), to be held again."""
        return dict(_HELD or {})

    def host_cones(self) -> list:
        """:meth:`LightModel.host_cone` of every light (:func:`host_cones`)."""
        return host_cones(self.lights)

    def has_surfaces(self) -> bool:
        return any(not _is_null_bsdf(sh.bsdf()) for sh in self.scene.shapes())


# ------------------------------------------------------------------------------------------------
# Transport helpers shared by the integrators
# ------------------------------------------------------------------------------------------------

def _inside_convex_bounds(lm, mm, shapes) -> bool:
    """Every shape is a closed convex boundary of ``mm`` (its interior) with the light inside."""
    from mitsuba_airlight.model import shadow_volumes
    p = np.asarray(_values(lm.position()), dtype=float)
    for sh in shapes:
        inner = sh.interior_medium()
        if inner is None or not (inner is mm.medium or inner.ptr == mm.medium.ptr):
            return False
        pieces = shadow_volumes.convex_of(sh)
        if not pieces or any(c.kind != "closed" for c in pieces):
            return False
        if not any(all(np.dot(f.normal, p) - f.offset < 0 for f in c.faces) for c in pieces):
            return False
    return True


def transmittance(scene, ray, medium, t_max, active, crossings: int):
    """Transmittance (Spectrum) along ``ray`` (unit direction) up to distance ``t_max``, starting
    in ``medium`` and passing through at most ``crossings`` null-BSDF medium boundaries; 0 where a
    non-null surface blocks the way. Unrolled in Python (not a symbolic loop) so that both AD
    modes differentiate through it."""
    tr = mi.Spectrum(1.0)
    ray = mi.Ray3f(ray)
    remaining = mi.Float(t_max)
    medium = mi.MediumPtr(medium)
    active = mi.Bool(active)
    if crossings == 0:
        # nothing to pass through (the scene has no null-BSDF shape): a hit blocks, and the any-hit
        # query is cheaper than the full intersection
        shadow = mi.Ray3f(ray.o, ray.d, remaining, ray.time, ray.wavelengths)
        active &= ~scene.ray_test(shadow, active)
        tr[~active] = 0.0
    for _ in range(1 + crossings if crossings else 0):
        si = scene.ray_intersect(ray, active)
        hit = active & si.is_valid() & (si.t < remaining)
        seg = dr.select(hit, si.t, remaining)
        has_m = active & (medium != None)
        _, st = medium_coefficients(medium, ray.o, ray.wavelengths, has_m)
        tr[has_m] *= dr.exp(-st * seg)
        through = hit & mi.has_flag(si.bsdf(ray).flags(), mi.BSDFFlags.Null)
        tr[hit & ~through] = 0.0
        medium[through & si.is_medium_transition()] = si.target_medium(ray.d)
        remaining[through] = remaining - si.t
        ray[through] = si.spawn_ray(ray.d)
        active &= through
    # past the last allowed crossing: the rest of the way in the current medium, unchecked
    has_m = active & (medium != None)
    _, st = medium_coefficients(medium, ray.o, ray.wavelengths, has_m)
    tr[has_m] *= dr.exp(-st * remaining)
    return tr
