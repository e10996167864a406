from __future__ import annotations

import math

import drjit as dr
import mitsuba as mi

from mitsuba_airlight.core import dual
from mitsuba_airlight.core.light import LitLight
from mitsuba_airlight.model import shadows
from mitsuba_airlight.model.scene import (SceneError, broadcast, light_spec, medium_coefficients,
                                          spectrum_channels, spectrum_from_channels, stack_lights)
from mitsuba_airlight.integrators.common import AnalyticBase, NotRecordable
from mitsuba_airlight.model.lanes import Packed, compacted as _compacted, loop_sum
from mitsuba_airlight.model.params import slot


def _stacked(pieces, n):
    """The lit pieces ``[(mask, t_in, t_out), ...]`` of a batch of ``n`` rays as one batch of
    ``len(pieces) * n`` lanes: ``(mask, t_in, t_out, ray_of)``, ``ray_of`` the ray of each lane (None
    for a single piece: the lanes are the rays). Evaluated in one launch instead of one per piece
    (each launch traces the whole dual formulation again in Python: ~25 ms a piece)."""
    if len(pieces) == 1:
        mask, t_in, t_out = pieces[0]
        return mask, t_in, t_out, None
    k = len(pieces)
    lane = dr.arange(mi.UInt32, k * n)
    piece, ray_of = lane // n, lane % n
    stack = []
    for j in range(3):
        parts = [pc[j] for pc in pieces]
        out = dr.gather(type(parts[0]), parts[0], ray_of)
        for i in range(1, k):
            out = dr.select(piece == i, dr.gather(type(parts[i]), parts[i], ray_of), out)
        stack.append(out)
    return stack[0], stack[1], stack[2], ray_of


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

     * - light_cutoff
       - |float|
       - Light culling for scenes with many lamps: a light is skipped on every ray where the bound
         :math:`\sigma_s I \rho_{max} \pi / h\; e^{-\sigma_t |p - o|}` of its contribution (over the
         whole ray line) is below this radiance. 0 disables culling; rays outside a spot's cone are
         always skipped (exactly). (Default: 0)

     * - shadows
       - |bool|
       - Volumetric shadows: fog that scene geometry hides from a light gets no light from it (each
         light's lit intervals along a segment, see ``mitsuba_airlight.model.shadows``). Scenes
         without shapes that can shadow (null-BSDF boundaries never do) trace no visibility work.
         (Default: |true|)

     * - shadow_exact
       - |bool|
       - Shadows of convex occluders in closed form, exact to float32 with no visibility query: closed
         convex meshes (boxes, also those Mitsuba merges into one mesh), convex planar meshes
         (rectangles), spheres, and cylinders (open tubes) for lights beside them, up to 16 per light
         (``mitsuba_airlight.model.shadow_volumes``). Other shapes (disks, non-convex meshes, tubes a
         light looks into), and all shapes when false, are found by sampled visibility
         (``shadow_samples``, ``shadow_refine``). Each spot only meets the occluders in its cone.
         (Default: |true|)

     * - shadow_samples
       - |int|
       - Sampled visibility: points N per segment and light, stratified in the equiangular angle and
         jittered per sample: a shadow wider than the spacing (the angle an occluder subtends *at the light*,
         against :math:`\pi/N` for an unbounded ray) is exact to the refinement tolerance; a thinner
         one is estimated without bias over the jitter. (Default: 8)

     * - shadow_refine
       - |int|
       - Bisection steps placing each change of visibility (tolerance: the spacing over
         :math:`2^{\text{refine}}`). (Default: 10)

     * - hide_emitters
       - |bool|
       - Hide directly visible emitters. Point and spot lights are never directly visible; kept for
         compatibility with ``volpath`` scenes. (Default: |false|)

     * - max_depth, rr_depth
       - |int|
       - Accepted for ``volpath`` scenes: ``max_depth`` 2 (the default) is what this integrator
         computes; -1 or above 2 (multiple scattering) raises a :class:`SceneError` unless
         ``unsupported="ignore"`` (then single scattering is rendered), 0 and 1 always do.
         ``rr_depth`` has no effect (no random walk).

     * - max_crossings
       - |int|
       - Most null-BSDF medium boundaries followed along a camera ray (e.g. 2 for a fog box seen
         from outside). Unused when the scene has none. (Default: 4)

     * - unsupported
       - |string|
       - What to do with emitters the analytic model cannot represent (area, environment,
         directional, textured lights) and with a ``max_depth`` above 2: ``"error"`` raises a
         :class:`SceneError` naming the plugin or parameter (emitters at the first render);
         ``"ignore"`` renders without them, single scattering only. (Default: ``"error"``)

    Renders single scattering from ``point`` and ``spot`` lights in ``homogeneous`` media in closed
    form (the reduced dual formulation of Pegoraro et al.), plus direct lighting of the first
    non-null surface with a shadow ray and transmittance on both legs, and volumetric shadows: fog
    hidden from a light by scene geometry is dark. This is what ``volpath`` with ``max_depth=2``
    computes, without noise (except the jitter of shadows thinner than the visibility spacing).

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

    described = AnalyticBase.described + ("degree", "reduced", "light_cutoff")

    def __init__(self, props):
        super().__init__(props)
        self.degree = int(props.get("degree", dual.DEFAULT_DEGREE))
        self.reduced = bool(props.get("reduced", True))
        self.light_cutoff = float(props.get("light_cutoff", 0.0))
        if not self.light_cutoff >= 0:
            raise SceneError(f"airlight: parameter 'light_cutoff' must be >= 0, got {self.light_cutoff}")
        if self.degree < 0 or self.degree > 32:
            raise SceneError(f"airlight: parameter 'degree' must lie in [0, 32], got {self.degree}")

    def segment_radiance(self, mm, o, d, t_a, t_b, wavelengths, active, sampler=None):
        """Single scattering from the lights of medium ``mm`` along [t_a, t_b] of ray (o, d)."""
        med = self._medium(mm, o, wavelengths, active)
        if self._single_point(mm):
            lm = mm.lights[0]
            return dr.select(active, self.light_radiance(mm, lm, o, d, [(t_a, t_b)], wavelengths,
                                                         active, med), 0.0)
        n = dr.width(o)
        total = dr.zeros(mi.Spectrum, n)
        loops, singles = self._light_loops(mm, wavelengths)
        if singles:     # (their compaction reads the rays from memory)
            dr.eval(o, d, t_a, t_b, wavelengths, active, med.sigma_t, med.sigma_s)
        for group in loops:
            total += self._loop_radiance(mm, group, o, d, t_a, t_b, wavelengths, active, med)
        # The others (a light path through other media, sampled visibility, gradients tracked): one
        # kernel per light, on the compacted set of rays the light reaches (its cone interval is
        # not empty, and its bound is above light_cutoff). The light's parameters are opaque, so
        # lights of one kind share one compiled kernel, and gather/scatter keep AD recording.
        for lm in singles:
            p, geo, t_in, t_out = self._cone_interval(lm, o, d, t_a, t_b)  # (geo also for the bound)
            mask = active & (t_out > t_in)
            if self.light_cutoff > 0 and not mm.lit_through(lm):   # (the bound assumes a path in mm)
                prm = lm.light_params(wavelengths)
                mask &= self.light_bound(mm, prm, geo, o, med) >= self.light_cutoff
            pieces = self.lit_pieces(lm, o, d, t_in, t_out, mask, sampler, p)
            if self.defers(lm):
                total += self.deferred_stand_in(mm, lm, _stacked(pieces, n)[0], len(pieces), o, d, t_a, t_b,
                                                wavelengths)
                continue
            if self._deferred is not None:
                # (its compaction's count, read back, would be a literal of the recording)
                raise NotRecordable("a light on compacted rays whose radiance's value the reverse-mode pass "
                                    "reads (a camera transmittance with derivatives multiplies it)")
            self._add_light(total, mm, lm, *_stacked(pieces, n), o, d, wavelengths, med)
        return dr.select(active, total, 0.0)

    @staticmethod
    def _medium(mm, o, wavelengths, active):
        """The :class:`dual.Medium` of ``mm`` at the rays' width: grey σ_t integrated once, and
        differentiated per channel where it is grey only in value."""
        sigma_s, sigma_t = medium_coefficients(mm.medium, o, wavelengths, active)  # a direct call, no vcall
        # widened once (the direct call returns the width-1 parameters): in reverse mode each use of a
        # width-1 value is a reduction kernel of its own (~90 per pass on hg_halo; spot scenes aborted)
        sigma_s, sigma_t = broadcast(sigma_s, dr.width(o)), broadcast(sigma_t, dr.width(o))
        st, ss = spectrum_channels(sigma_t), spectrum_channels(sigma_s)
        if mm.grey():
            return dual.Medium([st[0]], ss)
        if len(st) > 1 and mm.grey_valued():     # a grey σ_t differentiated per channel
            return dual.Medium([dr.detach(st[0])], ss, sigma_t_ad=st)
        return dual.Medium(st, ss)

    @staticmethod
    def _cone_interval(lm, o, d, t_a, t_b):
        """(position, closest-approach geometry, t_in, t_out) of light ``lm`` on the rays (o, d):
        [t_a, t_b] clipped to its cone. The same trace in a segment and in its deferred pass
        (:meth:`deferred_radiance`), so that both find the same lanes lit."""
        n = dr.width(o)
        p = lm.wide_position(n)
        geo = lm.geometry(o, d, p)
        return (p, geo) + tuple(lm.lit_interval(geo, t_a, t_b, p, lm.wide_cone(n)))

    def deferred_radiance(self, light, idx, ray):
        """A light deferred from the reverse-mode pass (:meth:`AnalyticBase.deferred_stand_in`) on its
        compacted lanes ``idx`` (``ray``: their rays): what :meth:`segment_radiance` integrates for it
        there, its lit interval and pieces found again on those rays (so that their derivatives in
        the light's pose are kept)."""
        mm = self._model.media[light.medium]
        lm = mm.lights[light.light]
        at = lambda x: x if dr.width(x) == 1 else dr.gather(type(x), x, ray)  # noqa: E731  (t_a: a literal)
        o, d, t_a = at(light.o), at(light.d), at(light.t_a)
        t_b = dr.full(mi.Float, dr.inf, dr.width(idx)) if light.t_b is None else at(light.t_b)
        wl = at(light.wavelengths) if dr.size_v(light.wavelengths) != 0 else light.wavelengths
        p, _, t_in, t_out = self._cone_interval(lm, o, d, t_a, t_b)
        pieces = self.lit_pieces(lm, o, d, t_in, t_out, mi.Bool(True), None, p)
        assert len(pieces) == light.pieces, "a deferred light's pieces differ from the pass's"
        a, b = pieces[0][1:]
        if len(pieces) > 1:
            piece = idx // dr.width(light.o)
            for j, (_, a_j, b_j) in enumerate(pieces[1:], 1):
                a, b = dr.select(piece == j, a_j, a), dr.select(piece == j, b_j, b)
        return mi.Spectrum(self.light_radiance(mm, lm, o, d, [(a, b)], wl, mi.Bool(True),
                                               self._medium(mm, o, wl, True)))

    def replays(self, mm) -> bool:
        """Not the exact path of one point light in an isotropic medium (no fit, no loop): its trace
        (point_fog: 513 operations against hg_halo's 2778) costs less than evaluating its segments
        apart (``scripts/kernel_profile.py scenes/point_fog.xml``, variant ``segments traced``: 14.7
        ms a frame traced, 15.2 ms replayed, against hg_halo's 25.6 and 22.6 ms; 512^2, one run)."""
        return not (self._single_point(mm) and mm.isotropic)

    def segment_inputs(self, mm, wavelengths):
        """The kept values :meth:`segment_radiance` reads: each light loop's stack and occluder
        setups (a single point light's parameters are made at the rays' width, in the kernel)."""
        if not self._single_point(mm):
            for group in self._light_loops(mm, wavelengths)[0]:
                _group_stack(group, wavelengths)

    def traces_without_host_reads(self, model, derivative: bool = False) -> bool:
        """Every light of every medium goes through a light loop or the single point light's direct
        kernel: the per-light kernels compact their rays (the count is read back). A derivative pass
        loops over no lights (:meth:`_light_loops`): only the direct kernel, and lights that its
        reverse mode defers to passes of their own (:meth:`AnalyticBase.deferrable`)."""
        if not model.lights or mi.is_spectral:
            return False
        if derivative:
            return all(not mm.lights or self._single_point(mm) or all(self.deferrable(lm) for lm in mm.lights)
                       for mm in model.media)
        if getattr(self, "_gradients", True):
            return False
        return all(not mm.lights or self._single_point(mm) or not self._light_groups(mm)[1] for mm in model.media)

    def _single_point(self, mm) -> bool:
        """One point light, no culling, no occluder, a path inside the medium: its own direct kernel."""
        lm = mm.lights[0]
        return len(mm.lights) == 1 and not lm.is_spot and self.light_cutoff <= 0 and not self.shadowed(lm) \
            and not mm.lit_through(lm)

    # -- the light loop: one traced kernel for all lights of a kind --
    def _light_loops(self, mm, wavelengths):
        """The lights of ``mm`` split into groups that one symbolic loop serves (lights of one kind:
        point / spot / spot with a beam edge, with the same closed-form occluders) and the rest,
        integrated one kernel per light: a light path through other media (G is built per light),
        sampled visibility (compaction per visibility change), a spectral variant (the intensity
        depends on each ray's wavelengths), or a tracked gradient (Dr.Jit differentiates symbolic
        loops in reverse mode only by storing every iteration's state)."""
        if not self.loops_lights(wavelengths):
            return [], list(mm.lights)
        return self._light_groups(mm)

    def _light_groups(self, mm):
        """:meth:`_light_loops` where loops are allowed: (groups, singles)."""
        groups, singles = {}, []
        for lm in mm.lights:
            occ = self.occluders_of(lm) if self.shadowed(lm) else None
            if mm.lit_through(lm) or (occ is not None and occ.sampled is not None):
                singles.append(lm)
                continue
            key = (lm.is_spot, lm.has_beam_edge, tuple(id(c) for c in occ.convex) if occ else ())
            groups.setdefault(key, (occ, []))[1].append(lm)
        return list(groups.values()), singles

    def _loop_radiance(self, mm, group, o, d, t_a, t_b, wavelengths, active, med):
        """Single scattering from a group of lights (:meth:`_light_loops`) in one symbolic loop over
        them: their parameters stacked (one entry per light, read back per ray), and per light the
        cone interval, ``light_cutoff`` and the closed-form shadows' lit gaps decided per ray inside
        the kernel, where the work is skipped for SIMD packets that the light does not reach."""
        occ, lights = group
        beam_edge = lights[0].has_beam_edge
        stack, convex, setups = _group_stack(group, wavelengths)

        def light(i):
            prm = stack.gather(i)
            if not prm.is_spot:
                return lit_light(i, prm)
            # packets the spot's cone cannot reach skip its double-precision geometry (the street's
            # 16 lamps: 72 of its 173 ms of kernels at 512^2)
            near = active & prm.may_reach(o, d, t_a, t_b)
            return dr.if_stmt((i, near), near, lambda i, near: lit_light(i, prm),
                              lambda i, near: dr.zeros(mi.Spectrum, dr.width(near)))

        def lit_light(i, prm):
            spec = light_spec(prm, beam_edge, mm, d, wavelengths, True, self.degree, self.reduced)
            geo = spec.geometry(o, d)
            t_in, t_out = spec.lit_interval(geo, t_a, t_b)
            reach = active & (t_out > t_in)
            if self.light_cutoff > 0:
                reach &= self.light_bound(mm, prm, geo, o, med) >= self.light_cutoff
            lit = LitLight(spec, geo, [], spec.kinks(geo))
            if convex:
                here = setups.gather(i)
                ivs = [c.interval(s, o, d, t_in, t_out) for c, s in zip(convex, here)]
                T = type(t_in)
                pieces = list(zip(*shadows._gaps([T(lo) for lo, _ in ivs], [T(hi) for _, hi in ivs],
                                                 t_in, t_out)))
            else:
                pieces = [(t_in, t_out, mi.Bool(True))]
            return _sum_pieces(pieces, reach, lambda a, b: self._piece(med, lit, a, b))

        return loop_sum(len(lights), dr.width(o), light, "airlight lights")

    @staticmethod
    def _piece(med, lit, a, b):
        return mi.Spectrum(spectrum_from_channels(dual.radiance(
            med, LitLight(lit.spec, lit.geo, [(a, b)], lit.kinks))))

    def _add_light(self, total, mm, lm, mask, t_in, t_out, ray_of, o, d, wavelengths, med):
        """``total += `` the light's radiance on the lit pieces (lanes of ``mask``: piece [t_in,
        t_out] of ray ``ray_of``), evaluated on the compacted lanes: one traced kernel for every
        light of a kind, whatever the number of pieces."""
        idx, keep, n_lit = _compacted(mask)
        ray = dr.gather(mi.UInt32, ray_of, idx) if ray_of is not None else idx
        gather = lambda x: dr.gather(type(x), x, ray)  # noqa: E731
        wl = gather(wavelengths) if dr.size_v(wavelengths) != 0 else wavelengths
        # a light that lights no ray is traced on stand-in lanes (lane 0, outside its reach):
        # without derivatives, which could be non-finite there even with a zero adjoint
        with dr.suspend_grad(when=n_lit == 0):
            sub = dual.Medium([gather(x) for x in med.sigma_t], [gather(x) for x in med.sigma_s],
                              None if med.sigma_t_ad is None else [gather(x) for x in med.sigma_t_ad])
            t0, t1 = (dr.gather(type(t), t, idx) for t in (t_in, t_out))
            L = mi.Spectrum(self.light_radiance(mm, lm, gather(o), gather(d), [(t0, t1)], wl, mi.Bool(True), sub))
        if not self.values_read and dr.grad_enabled(L):
            # (a derivative pass that reads only the derivatives: the adjoint or tangent kernel
            # computes the radiance where it needs it, so the scatter carries none)
            L = dr.replace_grad(dr.zeros(mi.Spectrum, dr.width(L)), L)
        dr.scatter_reduce(dr.ReduceOp.Add, total, L if n_lit else dr.detach(L), ray, keep)
        if not dr.grad_enabled(L):
            dr.eval(total)

    def light_bound(self, mm, prm, geo, o, med):
        """Upper bound of one light's single scattering along the whole ray line:
        σ_s I ρ_max π/h e^{-σ_t |p - o|} (t + r >= |p - o|, and ∫ dt/r² = π/h); ``prm``: the light's
        :class:`LightParams` (``I0``: its largest intensity), ``geo``: the rays' closest approach."""
        g = mm.hg_g()
        rho_max = dual.angular.INV_FOURPI * ((1 + abs(g)) / (1 - abs(g)) ** 2 if g else 1.0)
        I_max = dr.max(prm.I0) if dr.size_v(prm.I0) > 1 else prm.I0
        ss_max = med.sigma_s[0]
        for x in med.sigma_s[1:]:
            ss_max = dr.maximum(ss_max, x)
        return ss_max * I_max * rho_max * math.pi / geo.h * dr.exp(-med.sigma_t_min() * dr.norm(prm.p - o))

    def light_radiance(self, mm, lm, o, d, intervals, wavelengths, active, med):
        """Single scattering from one light along its lit ``intervals`` (a list of (t_in, t_out), for
        a spot light already clipped to its cone: ``LightModel.lit_interval``) as a Spectrum: the
        model describes the light once (``LightModel.spec``), the core integrates it."""
        through = mm.lit_through(lm)
        spec = lm.spec(mm, d, wavelengths, active, width=dr.width(o), degree=self.degree, reduced=self.reduced,
                       transmit=self._model.path_factor(lm, mm, wavelengths) if through else None,
                       crossings=self._model.path_kinks(lm) if through else None)
        return spectrum_from_channels(dual.radiance(med, spec.lit(o, d, intervals)))


def _group_stack(group, wavelengths):
    """(stack, convex occluders, their setups) of a light loop's ``group`` (:meth:`_light_loops`)."""
    occ, lights = group
    stack = stack_lights(lights, wavelengths)
    convex = occ.convex if occ is not None else []
    return stack, convex, _occluder_setups(lights, stack, convex)


def _occluder_setups(lights, stack, convex):
    """The closed-form occluders' per-light setups (``ConvexShape.setup``) for the stack of
    ``lights``, packed and evaluated in one kernel; kept (on the first light, as the stack) while the
    stack (itself kept while its lights keep their parameters: ``scene.stack_lights``) and the
    occluders are the same."""
    def make():
        setups = Packed.of([c.setup(stack.p) for c in convex])
        dr.eval(setups.flat)
        return setups
    return slot(lights[0], f"occluder_setups_{len(lights)}").get(
        (id(stack),) + tuple(id(c) for c in convex), make, [stack] + list(convex))


def _sum_pieces(pieces, reach, integrate):
    """Σ over the lit pieces ``[(t_in, t_out, ok), ...]`` of ``integrate(t_in, t_out)`` on the lanes of
    ``reach & ok``, traced once: a symbolic loop over the piece slots (each read by a select chain), the
    integration under a symbolic ``if`` so that SIMD packets without a lit piece in the slot skip it."""
    def one(a, b, ok):
        run = reach & ok
        L = dr.if_stmt((a, b), run, lambda a, b: integrate(a, b), lambda a, b: dr.zeros(mi.Spectrum, dr.width(run)))
        return dr.select(run, L, 0.0)
    if len(pieces) == 1:
        return one(*pieces[0])

    def pick(j, k):
        out = pieces[0][k]
        for s, pc in enumerate(pieces[1:], 1):
            out = dr.select(j == s, pc[k], out)
        return out

    return loop_sum(len(pieces), dr.width(reach), lambda j: one(pick(j, 0), pick(j, 1), pick(j, 2)),
                    "airlight lit pieces")
