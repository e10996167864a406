"""The camera-ray walk shared by ``airlight`` and the baselines.

Every integrator of this package computes the same light transport — single scattering in
homogeneous media from point/spot lights, plus direct lighting of the first non-null surface — and
differs only in how it integrates the in-scattered radiance along one medium segment. This base class
walks the camera ray through null-BSDF medium boundaries (one segment per medium crossed), keeps the
camera-side transmittance, asks the subclass for each segment's radiance
(:meth:`AnalyticBase.segment_radiance`) and adds the surface term.
"""
from __future__ import annotations

import contextlib
import weakref
from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np

from mitsuba_airlight.model import shadows
from mitsuba_airlight.model.lanes import compacted, loop_sum
from mitsuba_airlight.model.scene import (SceneModel, SceneError, broadcast, medium_coefficients, transmittance,
                                          _is_null_bsdf, spectrum_from_channels, stack_lights, tracks_gradients)
from mitsuba_airlight.model.params import (Kept, collected, kept_unchanged, literals, no_collection, one_render,
                                           differentiable, parameter, provided, slot, standing_in, state,
                                           traverse, untraversed)

#: a scene without shapes passes its segments' end t = inf as a literal (see ``sample``), so that the
#: trace folds what only bounded segments need (``scripts/kernel_profile.py``, variant ``ends traced``)
FOLD_UNBOUNDED = True
#: ``render`` replays each medium segment's radiance from a ``dr.freeze`` recording where the frame
#: is traced without host reads (:meth:`AnalyticBase._segment`): its Python tracing (about 1 us per
#: operation, 3-13k operations a light kind) is then done once per configuration, not per frame
FREEZE_SEGMENTS = True
#: ``render`` replays the whole frame (camera rays, segments, surfaces, film) from a ``dr.freeze``
#: recording where it can (:meth:`AnalyticBase._render_replayed`), and else the medium segments alone
FREEZE_FRAMES = True
#: ``render_backward`` replays the reverse-mode pass (camera samples, the film's adjoint, the
#: radiance's adjoint) from a ``dr.freeze`` recording where it is traced without host reads
#: (:meth:`AnalyticBase._backward_replayed`)
FREEZE_BACKWARD = True
#: ``render_backward`` integrates the lights that ``airlight`` evaluates on compacted rays in passes of
#: their own after the main reverse-mode pass (:meth:`AnalyticBase._backward_lights`): the main pass
#: then compacts nothing and is replayed, and so is each light's pass, handed its compacted rays (Dr.Jit
#: records a recording that compacts beside an LLVM scatter-reduce, e.g. the film's, again at every call)
DEFER_LIGHTS = True
#: recordings kept per integrator (the least recently used dropped beyond): a configuration is the
#: frame key of :meth:`AnalyticBase.prepare_frame`, the medium and the ray count
FROZEN_LIMIT = 16
#: ``prepare_frame`` reuses the last frame's key and held host values where the scene's parameters
#: are the variables they were (``params.state``: their indices, gradient flags and literal values),
#: the scene model and the integrator's parameters too (:meth:`AnalyticBase._unchanged_since_prepared`)
REUSE_PREPARED = True
#: integrator id -> its last preparation's record (:meth:`AnalyticBase._prepare`), dropped when the
#: integrator is: kept apart from it, whose attributes a ``dr.freeze`` of a frame may traverse (a
#: record's arrays would join its inputs)
_PREPARED = {}
#: frames in a row that record their segments anew after which an integrator traces them from then
#: on (a parameter that keys the recording, e.g. HG g or a spot's angles, animated frame by frame)
RECORDING_STREAK = 3


def describe(plugin) -> str:
    """``to_string()`` of a Python integrator (Mitsuba asks every plugin for it: ``print(scene)``, a
    scene's ``repr``; a Python plugin without one made those raise): its class and the parameters
    named by its class attribute ``described``. (A method assigned in each class: a nanobind class
    takes one base, no mixin.)"""
    fields = ", ".join(f"{k} = {getattr(plugin, k)!r}" for k in plugin.described)
    return f"{type(plugin).__name__}[{fields}]"


class RecordingKey:
    """A ``dr.freeze`` recording's key passed as one value: Dr.Jit traverses a tuple (or a dataclass)
    passed to a frozen function element by element at every call, and compares an object it cannot
    traverse by its hash and equality (hashed once here)."""
    __slots__ = ("values", "_hash")

    def __init__(self, *values):
        self.values, self._hash = values, hash(tuple(_hashable(v) for v in values))

    def __hash__(self):
        return self._hash

    def __eq__(self, other):
        return isinstance(other, RecordingKey) and self._hash == other._hash and self.values == other.values


def _hashable(value):
    """``value``, or its identity where it has no hash (a dataclass such as the medium's model)."""
    try:
        hash(value)
        return value
    except TypeError:
        return ("id", id(value))


@dataclass
class DeferredLight:
    """A light whose radiance a reverse-mode pass integrates after its main pass, on the rays it
    lights (:meth:`AnalyticBase._backward_lights`). ``medium``, ``light``: indices in the scene model;
    ``pieces``: lit pieces per ray, stacked (lane ``j n + r`` is piece ``j`` of ray ``r``, ``n`` rays);
    ``mask``: the lanes lit; ``adjoint``: d loss / d (the light's radiance) per ray (while the main
    pass is traced: the stand-in it added in place of that radiance); the segment ``o``, ``d``,
    ``t_a``, ``t_b`` (None: unbounded, a literal in the trace) and the rays' ``wavelengths``. A
    dataclass, so that ``dr.freeze`` traverses it (the main pass's recording returns these)."""
    medium: int
    light: int
    pieces: int
    mask: object
    adjoint: object
    o: object
    d: object
    t_a: object
    t_b: object
    wavelengths: object

    def detached(self) -> "DeferredLight":
        """The record after the main pass's traversal: the stand-in's gradient as the adjoint, the
        arrays detached and evaluated."""
        arrays = [dr.detach(x) if x is not None and dr.is_diff_v(x) else x
                  for x in (self.mask, dr.grad(self.adjoint), self.o, self.d, self.t_a, self.t_b, self.wavelengths)]
        dr.eval([x for x in arrays if x is not None])
        return DeferredLight(self.medium, self.light, self.pieces, *arrays)


class Untraversed:
    """A value Dr.Jit's traversal of the integrator (an input of every recording, through the
    scene) does not enter: a plain object. For the occluders (:class:`shadows.Occluders`) and each
    light's share of them: each holds a scene of its own, and the street's 16 shares added 24 ms to
    every replay, twice (the scene's traversal and the integrator's own), more than its whole
    frame's kernels at 128 x 96. Their shapes are the scene's (inputs anyway), their geometry is
    read on the host (literals of the trace)."""
    __slots__ = ("value",)

    def __init__(self, value):
        self.value = value


class NotRecordable(RuntimeError):
    """Raised inside a recording that could not replay correctly (a pass that would read back from
    the host): :meth:`AnalyticBase._replay` refuses it, naming why."""


def _with_provided(body):
    """``body(config, *args)`` as a recorded function of ``(slots, values, config, *args)``: inside,
    each kept value of ``slots`` is read from its input in ``values`` (:func:`params.provided`)."""
    def recorded(slots, values, config, *args):
        with provided(slots, values):
            return body(config, *args)
    return recorded


class AnalyticBase(mi.SamplingIntegrator):
    described = ("hide_emitters", "max_crossings", "unsupported", "shadows", "shadow_samples",
                 "shadow_refine", "shadow_exact")
    to_string = describe

    def __init__(self, props):
        super().__init__(props)
        self.hide_emitters = bool(props.get("hide_emitters", False))
        self.max_crossings = int(props.get("max_crossings", 4))
        self.unsupported = str(props.get("unsupported", "error"))
        if self.unsupported not in ("error", "ignore"):
            raise SceneError(f"{self.class_name_short()}: parameter 'unsupported' must be 'error' or "
                             f"'ignore', got '{self.unsupported}'")
        self._check_depth(props)
        self.shadows = bool(props.get("shadows", True))
        self.shadow_samples = int(props.get("shadow_samples", shadows.DEFAULT_SAMPLES))
        self.shadow_refine = int(props.get("shadow_refine", shadows.DEFAULT_REFINE))
        self.shadow_exact = bool(props.get("shadow_exact", True))
        if not 1 <= self.shadow_samples <= 64:
            raise SceneError(f"{self.class_name_short()}: parameter 'shadow_samples' must lie in [1, 64], "
                             f"got {self.shadow_samples}")
        if not 0 <= self.shadow_refine <= 30:
            raise SceneError(f"{self.class_name_short()}: parameter 'shadow_refine' must lie in [0, 30], "
                             f"got {self.shadow_refine}")
        self._model = None
        self._occluders = None

    @property
    def _occluders(self):
        """The scene's occluders (:class:`shadows.Occluders`; None before the first render), held
        :class:`Untraversed`."""
        return self._occluders_held.value

    @_occluders.setter
    def _occluders(self, occ):
        self._occluders_held = Untraversed(occ)

    def _check_depth(self, props) -> None:
        """Path-tracer parameters of ``volpath`` scenes (Mitsuba's own put ``max_depth`` and
        ``rr_depth`` into their ``$integrator`` block): what this integrator computes is what
        ``volpath`` does with ``max_depth = 2``. That value, or none, is accepted; a deeper path
        (``-1``, > 2: multiple scattering) is an unsupported feature (``unsupported="ignore"``
        renders single scattering anyway), a shallower one is an error. ``rr_depth`` has no effect
        (no random walk)."""
        props.get("rr_depth", 5)
        depth = int(props.get("max_depth", 2))
        name = self.class_name_short()
        if depth in (0, 1) or depth < -1:
            raise SceneError(f"{name}: parameter 'max_depth' = {depth}: this integrator computes single "
                             f"scattering and direct surface light, what volpath computes with max_depth=2; "
                             f"it cannot leave them out (use volpath)")
        if depth != 2 and self.unsupported != "ignore":
            raise SceneError(f"{name}: parameter 'max_depth' = {depth} asks for multiple scattering, which "
                             f"this integrator does not compute (it is volpath with max_depth=2): set "
                             f"max_depth=2, or the integrator parameter unsupported=\"ignore\" to render "
                             f"single scattering anyway")

    @classmethod
    def class_name_short(cls) -> str:
        return cls.__name__.replace("Integrator", "").lower()

    # -- scene model (validated once per scene; parameters are re-read at every render) --
    def model(self, scene) -> SceneModel:
        # (the model's scene, not an attribute of this integrator: the scene holds the integrator
        # when it is the scene's own, and dr.freeze, tools.frames, traverses a plugin's attributes,
        # which recursed scene -> integrator -> scene without end)
        if self._model is None or self._model.scene is not scene:
            self._model = SceneModel(scene, unsupported=self.unsupported)
            if self.shadows:
                # built here, before any trace: building the occluders' scene inside the first
                # sample() trace changed that trace, so the second render compiled its kernels again
                self._occluders = self._model.occluders(self.shadow_exact)
        return self._model

    def _refresh_occluders(self):
        """Read the convex occluders' geometry again (before tracing: ``params.update()`` may have
        moved them, and a host read inside a trace would change it), unless the occluders and the
        lights have the parameters they had at the last refresh (``params.kept_unchanged``)."""
        self._fresh = True
        if self._occluders is not None and self._occluders.any:
            occ = self._occluders
            plugins = list(dict.fromkeys([c.shape for c in occ.convex] + list(occ.rest or []))) + \
                [lm.emitter for lm in self._model.lights]
            self._occluders, self._light_occluders = kept_unchanged(
                slot(self._model, "occluders"), plugins, lambda: self._occluders_now(occ))

    def _occluders_now(self, occ):
        """(``occ`` refreshed, each light's share of it): :meth:`_refresh_occluders`' work."""
        occ = occ.refreshed()
        now = occ.rest_now()
        # each light's share, again only where the light or an occluder moved (the street's 16
        # lamps took 27 ms of host work per frame): keyed on the host geometry it is made of
        # (the kept value holds the occluders: their id is not reused while it is kept)
        shapes = np.concatenate([np.ravel(a) for balls, _ in now for a in balls]).tobytes() if now else b""
        kept = self.__dict__.setdefault("_for_light_kept", Kept())
        shares = {id(lm): kept.get(lm, (id(occ), _cone_key(cone), shapes),
                                   lambda cone=cone: (occ, occ.for_light(*cone, rest_now=now)))[1]
                  for lm, cone in zip(self._model.lights, self._model.host_cones())}
        return occ, Untraversed(shares)

    def prepare_frame(self, scene, derivative: bool = False):
        """A context for one frame traced without reading anything back to the host (``dr.freeze``
        records such a frame once and replays it, :mod:`mitsuba_airlight.tools.frames`): the scene
        model validated and its host values held (:meth:`SceneModel.hold_host_values`), the occluders
        and each light's share of them read. Yields the key of everything the traced frame depends on
        beyond the Dr.Jit values of the scene (a new key means a new recording), or None when this
        frame cannot be traced without host reads (:meth:`traces_without_host_reads`). ``derivative``:
        for a derivative pass (prepared in full, and not kept for the next frame)."""
        import contextlib

        @contextlib.contextmanager
        def frame():
            model = self.model(scene)
            last, now = (None, None) if derivative else self._unchanged_since_prepared(scene, model)
            with contextlib.ExitStack() as holding:
                if last is not None:
                    holding.enter_context(model.hold_host_values(last["held"]))
                    key, self._prepared = last["key"], last["prepared"]
                else:
                    key = self._prepare(scene, model, holding, now, derivative)
                try:
                    yield key if self._prepared else None
                finally:
                    self._prepared = False
        return frame()

    def _prepare(self, scene, model, holding, now, derivative=False):
        """:meth:`prepare_frame`'s work: the host values held (until ``holding`` ends), the occluders
        refreshed, the key made; kept with the scene's parameter state ``now`` for the next frame."""
        # each plugin traversed once while the host values are read (the street's 16 spots were
        # traversed 4 times a frame); the scope ends before the frame is traced, so nothing made in it
        # is kept, while the held values stay held until the frame ends
        with one_render():
            held = holding.enter_context(model.hold_host_values())
            self._gradients = tracks_gradients(traverse(scene))
            self._refresh_occluders()
            # (the model's serial: what it decided when built; the scene's parameters that are not
            # Dr.Jit variables: literals in the trace)
            key = (model.serial, held, tuple(self._occluder_key(lm) for lm in model.lights), literals(scene))
            self._prepared = self.traces_without_host_reads(model, derivative)
        if id(self) not in _PREPARED:
            # (the record holds the scene's parameter arrays: dropped with its integrator)
            weakref.finalize(self, _PREPARED.pop, id(self), None)
        _PREPARED[id(self)] = None if now is None else dict(
            serial=model.serial, state=now, described=self._described(), key=key,
            held=model.held_host_values(), prepared=self._prepared)
        return key

    def _unchanged_since_prepared(self, scene, model):
        """(the last :meth:`_prepare`'s record or None, the scene's parameter state now): the record
        where the scene's model (its serial: a model is built per scene), the scene's parameters
        (``params.state``: the same variables, gradient flags and literal values; a value set
        through ``params.update()`` is a new variable) and this integrator's parameters are what
        they were when it was made, so its key and held host values hold; the record keeps the
        state's arrays, whose indices are then not reused. Not where a parameter is an AD variable,
        also while ``mi.render``'s primal pass suspends its gradients: a differentiated render's
        passes prepare in full, as they did (its derivative pass kept the primal's values and traced
        other kernels than the next pass:
        ``tests/test_integrator.py::test_derivative_pass_after_a_change_of_parameters_*``)."""
        now = state([scene], fresh=True) if REUSE_PREPARED else None
        last = _PREPARED.get(id(self))
        if now is None or last is None or last["serial"] != model.serial or last["state"][0] != now[0] \
                or last["described"] != self._described() or differentiable(now):
            return None, now
        return last, now

    def _described(self) -> tuple:
        return tuple(getattr(self, k) for k in self.described)

    def _occluder_key(self, lm):
        """What the traced frame takes of light ``lm``'s occluders: their kinds and geometry (literals
        in the kernel) and whether sampled visibility is left."""
        if not self.shadowed(lm):
            return ()
        occ = self.occluders_of(lm)
        return (tuple((c.kind, c.faces, c.sphere, c.tube) for c in occ.convex), occ.sampled is not None)

    def traces_without_host_reads(self, model, derivative: bool = False) -> bool:
        """Whether a prepared frame of this scene (``derivative``: its derivative pass) is traced
        without host reads (the subclass knows its paths; by default: no)."""
        return False

    def occluders_of(self, lm):
        """The occluders that can shadow light ``lm`` (:meth:`shadows.Occluders.for_light`: a spot
        only meets those in its cone), for its pose at the last ``render()`` (read again at each:
        a light moved by ``params.update()`` gets its occluders again)."""
        cache = self.__dict__.setdefault("_light_occluders", Untraversed({})).value
        if id(lm) in cache:
            return cache[id(lm)]
        if dr.flag(dr.JitFlag.SymbolicScope):
            return self._occluders        # (no host read inside a symbolic loop: all of them, exact)
        cache[id(lm)] = self._occluders.for_light(*lm.host_cone())
        return cache[id(lm)]

    def shadowed(self, lm=None) -> bool:
        """Whether the current scene's geometry can shadow its fog (and shadows are on), for light
        ``lm`` (None: for any light): decided in Python, so scenes (and lights) without occluders
        trace no visibility work at all."""
        if not self.shadows or self._occluders is None:
            return False
        if lm is None:
            return self._occluders.any
        return self.occluders_of(lm).any

    def loops_lights(self, wavelengths) -> bool:
        """Whether the lights may be integrated in a symbolic loop over them (one traced kernel for
        all, their parameters stacked): no gradient tracked in the scene (Dr.Jit differentiates a
        symbolic loop in reverse mode only by storing every iteration's state), and an RGB or
        monochromatic variant (in a spectral one the intensity depends on each ray's wavelengths)."""
        return dr.size_v(wavelengths) == 0 and not getattr(self, "_gradients", True)

    def light_reaches(self, mm, lm, o, d, t, value, wavelengths, active):
        """``value`` (an integrand at the point ``o + t d`` of medium ``mm`` with the transmittance
        e^{-sigma_t r} of a path inside ``mm``) as light ``lm`` reaches it: times the light path's G
        where the path leaves ``mm`` (:meth:`MediumModel.lit_through`), and 0 where the scene's
        occluders hide the light (:meth:`unless_shadowed`). The baselines' light path, per quadrature
        node or Monte Carlo sample."""
        if mm.lit_through(lm):
            ok = mi.Bool(active) & dr.isfinite(t)
            x = o + d * dr.select(ok, t, 0.0)
            value = value * spectrum_from_channels(self._model.path_factor(lm, mm, wavelengths)(x))
        return self.unless_shadowed(lm, o, d, t, value, active)

    def unless_shadowed(self, lm, o, d, t, value, active):
        """``value`` where light ``lm`` sees the point ``o + t d`` past the scene's occluders, else 0:
        one any-hit query per lane (:meth:`shadows.Occluders.visible`, from the light; lanes with a
        non-finite ``t`` are not queried). The baselines' visibility, per quadrature node or Monte
        Carlo sample (shadow-mapped ray marching). ``value`` itself, and nothing traced, where
        :meth:`shadowed` is false. Detached: visibility is a step function of the pose."""
        if not self.shadowed(lm):
            return value
        with dr.suspend_grad():
            ok = mi.Bool(active) & dr.isfinite(t)
            x = dr.detach(o) + dr.detach(d) * dr.select(ok, dr.detach(t), 0.0)
            vis = self.occluders_of(lm).visible(x, dr.detach(lm.position()), ok)
        return dr.select(vis, value, 0.0)

    def lit_pieces(self, lm, o, d, t_in, t_out, mask, sampler, p):
        """The parts of [t_in, t_out] (the light's cone interval) that light ``lm`` reaches past the
        scene's occluders, as ``[(mask, t_in, t_out), ...]`` over the whole batch: one piece without
        occluders; else the lit intervals of :func:`shadows.lit_intervals`: closed form for convex
        occluders, differentiable in the light's pose (the moving shadow edges are part of the
        derivative); sampled visibility, jittered by one sampler dimension, for the rest (detached:
        the motion of those edges is not differentiated). ``p``: the light's position for the batch
        (``LightModel.wide_position``)."""
        if not self.shadowed(lm):
            return [(mask, t_in, t_out)]
        F = type(o.x)
        occ = self.occluders_of(lm)
        sampled = occ.sampled is not None
        xi = sampler.next_1d(mask) if sampler is not None and sampled else F(0.5)
        iv = shadows.lit_intervals(occ, dr.detach(o), dr.detach(d), t_in, t_out,
                                   p, xi, self.shadow_samples, self.shadow_refine, mask)
        dr.eval(iv.t_in, iv.t_out, iv.lit)
        return [(mask & lit, a, b) for a, b, lit in zip(iv.t_in, iv.t_out, iv.lit)]

    def render(self, scene, sensor=0, seed=0, spp=0, develop=True, evaluate=True):
        if not getattr(self, "_in_render", False):
            img = self._render_replayed(scene, sensor, seed, spp, develop, evaluate)
            if img is not None:
                return img
        n = self.segment_recordings()
        img = self._render_once(scene, sensor, seed, spp, develop, evaluate)
        if getattr(self, "_in_render", False):
            return img
        if self.segment_recordings() == n:
            self._recording_streak = 0
            return img
        self._recording_streak = getattr(self, "_recording_streak", 0) + 1
        if self._recording_streak >= RECORDING_STREAK:
            # (a recording frame costs about two traced frames: a parameter that keys the recording,
            # changed at every frame, made every frame one)
            self.unfrozen_because = (f"the medium segments recorded again in {RECORDING_STREAK} frames in a "
                                     f"row (a value the trace decides in Python changes at every frame)")
            self._frozen_segments.clear()
            return img
        # the frame that recorded its segments traced its other kernels (the film's) around the
        # recording, and they differ from the next frames': those compiled at the second frame
        # (tests/test_long_runs.py). Rendered again, replayed, the next frames' kernels are compiled now
        del img
        return self._render_once(scene, sensor, seed, spp, develop, evaluate)

    #: why this integrator's frames are no longer replayed whole (:meth:`_render_replayed`), if so
    frames_unfrozen_because = None

    def _render_replayed(self, scene, sensor, seed, spp, develop, evaluate):
        """The frame replayed whole from a ``dr.freeze`` recording of :meth:`_render_once` (camera
        rays, medium segments, surfaces, film), or None where it is not: then :meth:`render` traces it
        (and replays its medium segments, :meth:`_segment`). Keyed by :meth:`prepare_frame`'s key
        (which holds the scene's literal parameters: clip distances, film size and crop), the
        sensor, the sample count and the integrator's parameters; the scene, the sensor and the seed
        are its inputs. Not replayed: frames with host reads (the key is None), inside another
        recording (:class:`~mitsuba_airlight.tools.frames.FrozenFrames`), under Dr.Jit's kernel history
        (a recording that meets its host callback aborts the process), an undeveloped film, and
        after a streak of recording frames (:meth:`_count_recording`). (``mi.render`` asks for
        an unevaluated image: a replay's is evaluated.)"""
        if not FREEZE_FRAMES or not develop:
            return None
        return self._replayed_pass("frames", self._frame_body, lambda: self.frame_inputs(self.model(scene)),
                                   scene, sensor, seed, spp, (evaluate,))[1]

    def _replayed_pass(self, kind, body, ask, scene, sensor, seed, spp, extra, *inputs, derivative=False, then=None):
        """(replayed, result) of a pass of ``kind`` ("frames": :meth:`_render_replayed`, "backward":
        :meth:`_backward_replayed`) replayed from the recording ``_frozen_<kind>`` of ``body(config,
        scene, sensor, seed, *inputs)`` (:meth:`_replay`, handed the kept values ``ask()`` asks for).
        Keyed by :meth:`prepare_frame`'s key (``derivative``: a derivative pass's), the sample count,
        the sensor, the variant, the integrator's parameters and ``extra`` (read back by ``body``
        from ``config.values[5:]``). (False, None) where it is not replayed: the pass has host reads
        (the key is None), runs inside another recording or under Dr.Jit's kernel history (a
        recording that meets its host callback aborts the process), Dr.Jit refused to record
        (``<kind>_unfrozen_because`` says why), or after a streak of recordings
        (:meth:`_count_recording`). ``then(result, config)``: run after the replay, while the
        frame's host values are still held."""
        if getattr(self, f"{kind}_unfrozen_because") or dr.flag(dr.JitFlag.FreezingScope) or \
                dr.flag(dr.JitFlag.KernelHistory):
            return False, None
        if isinstance(sensor, int):
            sensor = scene.sensors()[sensor]
        with self.prepare_frame(scene, derivative) as key:
            if key is None:
                return False, None
            spp = spp if spp else sensor.sampler().sample_count()
            config = RecordingKey(key, spp, self._sensor_key(sensor), mi.variant(), self._described(), *extra)
            n = self._recordings(f"_frozen_{kind}")
            seed = mi.UInt32(seed)      # (Mitsuba's own passes call with a UInt32 seed)
            dr.make_opaque(seed)
            result, refused = self._replay(f"_frozen_{kind}", body, ask, config, scene, sensor, seed, *inputs)
            if refused:
                setattr(self, f"{kind}_unfrozen_because", refused)
                return False, None
            if then is not None:
                then(result, config)
        self._count_recording(kind, config, self._recordings(f"_frozen_{kind}") > n)
        return True, result

    def _replay(self, name, body, ask, config, *args, limit=FROZEN_LIMIT):
        """``(result, None)`` of ``body(config, *args)`` replayed from the ``dr.freeze`` recording kept
        as attribute ``name`` (made on first use, ``limit`` configurations), handed the kept values
        that ``ask()`` asks for (:func:`params.collected`, read inside through
        :func:`params.provided`), with Python's collector paused (:func:`params.no_collection`); or
        ``(None, reason)`` where Dr.Jit refuses to record (it raises, or the body raised
        :class:`NotRecordable`)."""
        frozen = self.__dict__.get(name)
        if frozen is None:
            frozen = self.__dict__[name] = dr.freeze(_with_provided(body), limit=limit, warn_after=4 * limit)
        with collected() as slots:
            ask()
        try:
            with no_collection():
                return frozen(slots, [s.value for s in slots], config, *args), None
        except RuntimeError as e:
            if isinstance(e.__cause__, NotRecordable):
                return None, str(e.__cause__)
            if "record" not in str(e):
                raise
            return None, str(e).splitlines()[0]

    def _recordings(self, name) -> int:
        """How many times the recording kept as attribute ``name`` (:meth:`_replay`) was recorded."""
        frozen = self.__dict__.get(name)
        return 0 if frozen is None else frozen.n_recordings

    def _count_recording(self, kind: str, config, recorded: bool):
        """Stops the replays of ``kind`` ("frames": :meth:`_render_replayed`, "backward":
        :meth:`_backward_replayed`) after :data:`RECORDING_STREAK` calls in a row that recorded a key
        not seen lately (one of the last :data:`FROZEN_LIMIT`): a value the trace decides in Python
        changing at every call (HG g in an optimization; a recording costs about two traced passes).
        Recordings of keys seen before do not count: Dr.Jit records a key's second call again where
        a literal input of its first changed, so sensors rendered in turn would have counted."""
        seen = self.__dict__.setdefault(f"_{kind}_keys", {})
        new = seen.pop(config, None) is None
        seen[config] = True
        if len(seen) > FROZEN_LIMIT:
            del seen[next(iter(seen))]
        streak = self.__dict__.get(f"_{kind}_streak", 0) + 1 if recorded and new else 0
        self.__dict__[f"_{kind}_streak"] = streak
        if streak >= RECORDING_STREAK:
            what = "the frame" if kind == "frames" else "the reverse-mode pass"
            setattr(self, f"{kind}_unfrozen_because", f"{what} recorded again in {RECORDING_STREAK} calls in a row "
                                                       f"(a value the trace decides in Python changes at every call)")
            self.__dict__[f"_frozen_{kind}"].clear()

    @staticmethod
    def _sensor_key(sensor) -> tuple:
        """What a frame's trace takes of ``sensor`` as literals (it may not be one of the scene's):
        its parameters that are not Dr.Jit variables (clip distances, film size and crop), and the
        kinds of its film, reconstruction filter and sampler."""
        film = sensor.film()
        return (literals(sensor), sensor.class_name(), film.class_name(), film.rfilter().class_name(),
                film.rfilter().radius(), sensor.sampler().class_name())

    def _frame_body(self, config, scene, sensor, seed):
        """What :meth:`_render_replayed` records: one frame, its medium segments traced in it."""
        return self._render_once(scene, sensor, seed, config.values[1], True, config.values[5])

    def frame_inputs(self, model):
        """Ask for the kept values (:class:`params.Slot`) a frame reads, so that its recording is
        handed them as inputs (:meth:`_render_replayed`) rather than making them anew at every replay
        (a kernel each): every medium's :meth:`segment_inputs`, and the surfaces' light stack."""
        wavelengths = mi.Color0f()
        for mm in model.media:
            if mm.lights:
                self.segment_inputs(mm, wavelengths)
        if model.has_surfaces() and len(model.lights) > 1 and self.loops_lights(wavelengths):
            stack_lights(model.lights, wavelengths, as_spots=True)

    def frame_recordings(self) -> int:
        """How many times this integrator recorded a whole frame (:meth:`_render_replayed`)."""
        return self._recordings("_frozen_frames")

    def _render_once(self, scene, sensor, seed, spp, develop, evaluate):
        # Build and validate the scene model before tracing: doing it inside the first sample()
        # call changed that trace (host reads mid-trace), so render 2 compiled a second kernel.
        # (Mitsuba's render(scene, index) calls render(scene, sensor) back: prepare once; a frame
        # prepared by prepare_frame() reads nothing back here)
        with one_render():            # no parameter changes within: each plugin traversed once
            if getattr(self, "_in_render", False):
                return super().render(scene, sensor, seed, spp, develop, evaluate)
            with (contextlib.nullcontext() if getattr(self, "_prepared", False) else self._render_frame(scene)) as key:
                self._in_render, self._segment_key = True, key
                try:
                    return super().render(scene, sensor, seed, spp, develop, evaluate)
                finally:
                    self._in_render, self._segment_key = False, None

    def segment_recordings(self) -> int:
        """How many times this integrator recorded its medium segments (:meth:`_segment`)."""
        return self._recordings("_frozen_segments")

    def _render_frame(self, scene):
        """The scope of one ``render`` call not prepared by the caller: :meth:`prepare_frame` (whose
        key lets the medium segments replay a recording, :meth:`_segment`), or with
        :data:`FREEZE_SEGMENTS` off the model built and the occluders read (yields None)."""
        if FREEZE_SEGMENTS:
            return self.prepare_frame(scene)

        @contextlib.contextmanager
        def plain():
            self.model(scene)
            self._refresh_occluders()
            yield None
        return plain()

    # -- derivatives (mi.render(scene, params) routes dr.forward / dr.backward here) --
    #
    # Mitsuba's default for a SamplingIntegrator re-renders the image with AD and differentiates
    # the film: that evaluates the radiance once more (the film splat needs its value) before the
    # adjoint kernel. Neither mode needs the radiance itself: reverse mode only needs d loss / d L
    # per camera sample, the adjoint of splat + develop, which is linear and independent of L (so it
    # is obtained by differentiating the splat of a zero stand-in), and forward mode only needs the
    # tangent of L, splatted like a radiance. Measured in docs/gradients.md.
    def _camera_samples(self, scene, sensor, seed, spp):
        """(sensor, sampler, spp, rays, ray weights, film positions) as Mitsuba's AD integrators
        generate them (same sampler dimensions). Call with gradients suspended."""
        from mitsuba.ad.integrators.common import ADIntegrator
        if isinstance(sensor, int):
            sensor = scene.sensors()[sensor]
        self.model(scene)
        if not getattr(self, "_prepared", False):     # (prepare_frame read them for this pass)
            self._refresh_occluders()
        sampler, spp = ADIntegrator.prepare(self, sensor, seed, spp, [])
        ray, weight, pos = ADIntegrator.sample_rays(self, scene, sensor, sampler)
        return sensor, sampler, spp, ray, weight, pos

    @staticmethod
    def _splat(film, spp, pos, value, alpha, wavelengths):
        from mitsuba.ad.integrators.common import ADIntegrator
        block = film.create_block()
        block.set_coalesce(block.coalesce() and spp >= 4)
        ADIntegrator._splat_to_block(block, film, pos, value=value, weight=1.0, alpha=alpha, aovs=[],
                                     wavelengths=wavelengths)
        film.put_block(block)
        return film.develop()

    def _host_values_read(self, scene):
        """A derivative pass's host reads done first (:meth:`SceneModel.hold_host_values`): read in
        the middle of the trace, the first one waited for the camera-sample kernels launched before
        it (hg_halo's reverse pass over all parameters: 4.51x -> 4.25x the primal at 256^2,
        ``scripts/gradients.py``)."""
        return self.model(scene).hold_host_values()

    def render_forward(self, scene, params, sensor=0, seed=0, spp=0):
        with self._host_values_read(scene), dr.suspend_grad():
            sensor, sampler, spp, ray, weight, pos = self._camera_samples(scene, sensor, seed, spp)
            with dr.resume_grad(), self._derivatives_only():
                L, _, _ = self.sample(scene, sampler, ray, sensor.get_medium())
                dr.forward_to(L)
                dL = dr.grad(L)
                # evaluated before the splat: on a shadowed scene (lights through _add_light's
                # scatter_reduce) the splat kernel met the tangent of d image / d albedo unevaluated
                # ("jit_assemble(): dirty variable", a fatal abort; tests/test_volumetric_shadows.py)
                dr.eval(dL)
            return self._splat(sensor.film(), spp, pos, dL * weight, mi.Float(0.0), ray.wavelengths)

    def render_backward(self, scene, params, grad_in, sensor=0, seed=0, spp=0):
        if self._backward_replayed(scene, sensor, seed, spp, grad_in):
            return
        with self._host_values_read(scene):
            self._backward_pass(scene, sensor, seed, spp, grad_in)

    #: why this integrator's reverse-mode passes are no longer replayed (:meth:`_backward_replayed`)
    backward_unfrozen_because = None

    def _backward_replayed(self, scene, sensor, seed, spp, grad_in) -> bool:
        """Whether the reverse-mode pass was replayed from a ``dr.freeze`` recording of
        :meth:`_backward_pass` (and its deferred lights from theirs, :meth:`_backward_lights`), whose
        Python tracing is then done once per configuration. Keyed as a frame
        (:meth:`_render_replayed`); its inputs are the scene, the sensor, the seed, the image's
        adjoint and the parameters that Dr.Jit's traversal of the scene misses
        (:func:`params.untraversed`); Dr.Jit propagates the derivatives to the inputs' variables from
        inside the recording. Not replayed: a pass with host reads (:meth:`traces_without_host_reads`
        of a derivative pass: lights on compacted rays that cannot be deferred), inside another
        recording, under the kernel history, and after a refusal (:attr:`backward_unfrozen_because`)."""
        if not FREEZE_BACKWARD:
            return False
        pairs = untraversed([mm.phase for mm in self.model(scene).media])
        values = [parameter(plugin, name) for plugin, name in pairs]
        return self._replayed_pass("backward", self._backward_body, lambda: None, scene, sensor, seed, spp, (pairs,),
                                   grad_in, values, derivative=True,
                                   then=lambda lights, config: self._backward_lights(scene, lights, config, values))[0]

    def backward_recordings(self) -> int:
        """How many times this integrator recorded a reverse-mode pass (:meth:`_backward_replayed`)."""
        return self._recordings("_frozen_backward")

    def _backward_body(self, config, scene, sensor, seed, grad_in, values):
        """What :meth:`_backward_replayed` records: the pass, the untraversed parameters read from
        their inputs; returns its deferred lights (only a recorded pass defers: a traced one would
        only trace its lights apart)."""
        self._deferred = []
        try:
            with standing_in(config.values[-1], values):
                return self._backward_pass(scene, sensor, seed, config.values[1], grad_in)
        finally:
            self._deferred = None

    def _backward_pass(self, scene, sensor, seed, spp, grad_in):
        """The reverse-mode pass: the adjoint of the film (d loss / d L per camera sample), then of
        the radiance (:meth:`_backward_radiance`). Returns the lights it deferred, where it is
        recorded (:class:`DeferredLight`: integrated by :meth:`_backward_lights`)."""
        with dr.suspend_grad():
            sensor, sampler, spp, ray, weight, pos = self._camera_samples(scene, sensor, seed, spp)
            with dr.resume_grad():
                stand_in = dr.zeros(mi.Spectrum, dr.width(pos))
                dr.enable_grad(stand_in)
                image = self._splat(sensor.film(), spp, pos, stand_in, mi.Float(1.0), ray.wavelengths)
                dr.set_grad(image, grad_in)
                dr.enqueue(dr.ADMode.Backward, image)
                dr.traverse(dr.ADMode.Backward)
                adjoint = dr.grad(stand_in) * weight
                dr.eval(adjoint)
                self._backward_radiance(scene, sampler, ray, sensor.get_medium(), adjoint)
                lights = [x.detached() for x in self._deferred or ()]
            del ray, weight, pos, sampler
            dr.eval()
        return lights

    def _backward_radiance(self, scene, sampler, ray, medium, adjoint):
        """Propagate ``adjoint`` (d loss / d L per camera sample) to the scene parameters through
        the radiance (:meth:`_propagate`)."""
        self._propagate(lambda: self.sample(scene, sampler, ray, medium)[0], adjoint)

    def _propagate(self, trace, adjoint):
        """Propagate ``adjoint`` to the scene parameters through the radiance ``trace()`` traces (in
        :meth:`_derivatives_only`), in one adjoint kernel. The width-1 values that :func:`broadcast`
        widens are cut from the wide graph while it is traced (each gather reads a fresh leaf, see
        ``broadcast.deferred``); the main traversal then ends at those leaves without evaluating
        anything mid-way, and a second traversal hands their gradients on to the values they stand
        for (width-1 work). Edges are kept through the first traversal: a value that the wide graph
        also reaches directly is passed again by the second."""
        broadcast.deferred = deferred = []
        try:
            with self._derivatives_only():
                L = trace()
        finally:
            broadcast.deferred = None
        dr.set_grad(L, adjoint)
        dr.enqueue(dr.ADMode.Backward, L)
        dr.traverse(dr.ADMode.Backward, dr.ADFlag.ClearVertices if deferred else dr.ADFlag.Default)
        del L
        if deferred:
            for x, leaf in deferred:
                dr.accum_grad(x, dr.grad(leaf))
            for x, _ in deferred:
                dr.enqueue(dr.ADMode.Backward, x)
            dr.traverse(dr.ADMode.Backward)

    # -- lights deferred from the reverse-mode pass: integrated on their compacted rays after it --
    #: the lights the reverse-mode pass being recorded deferred (None outside a recording of it,
    #: :meth:`_backward_body`)
    _deferred = None

    def defers(self, lm) -> bool:
        """Whether the reverse-mode pass being recorded leaves light ``lm`` to a pass of its own
        (:meth:`deferred_stand_in`): one whose value nothing reads (:attr:`values_read`) and whose
        lit pieces its own pass finds again (no sampled visibility: its jitter is drawn from the
        pass's sampler)."""
        return self._deferred is not None and not self.values_read and self.deferrable(lm)

    def deferrable(self, lm) -> bool:
        """Whether light ``lm`` may be deferred (:meth:`defers`) in a pass whose value is not read."""
        return DEFER_LIGHTS and not (self.shadowed(lm) and self.occluders_of(lm).sampled is not None)

    def deferred_stand_in(self, mm, lm, mask, pieces, o, d, t_a, t_b, wavelengths):
        """A stand-in for light ``lm``'s radiance on the lanes of ``mask`` (``pieces`` lit pieces per
        ray, stacked) along the segment [t_a, t_b] of medium ``mm``: zero, with a gradient that the
        pass's traversal fills with the light's adjoint (:class:`DeferredLight`)."""
        S = dr.zeros(mi.Spectrum, dr.width(o))
        dr.enable_grad(S)
        model = self._model
        # (a literal end, the unbounded segment of a scene without shapes, stays one in the light's
        # pass, so that its trace folds the bounded ends there too)
        unbounded = t_b.state == dr.VarState.Literal and not (dr.width(t_b) and dr.slice(t_b, 0) < dr.inf)
        # (copies: the camera walk updates its ray in place at the next boundary)
        o, d, t_a, t_b, mask = type(o)(o), type(d)(d), type(t_a)(t_a), type(t_b)(t_b), type(mask)(mask)
        self._deferred.append(DeferredLight(model.media.index(mm), mm.lights.index(lm), pieces, mask, S, o, d, t_a,
                                            None if unbounded else t_b, wavelengths))
        return S

    def _backward_lights(self, scene, lights, config, values):
        """The deferred ``lights`` (:class:`DeferredLight`) of a reverse-mode pass, each on the lanes
        it lights: compacted here (the count read back), then the light's radiance and its adjoint
        (:meth:`_light_body`), replayed from a recording of its own (``config``: the pass's key;
        ``values``: its untraversed parameters; the scene an input, for its parameters), traced
        where Dr.Jit refuses it. A light that lights no ray has no derivative; one lit lane is padded to
        :data:`lanes.MIN_LANES` (its copies' adjoint zero)."""
        for light in lights:
            idx, keep, n = compacted(light.mask)
            if not n:
                continue
            if not self.backward_unfrozen_because:
                key = RecordingKey(config, light.medium, light.light, light.pieces)
                _, refused = self._replay("_frozen_lights", self._light_body, lambda: None, key, scene, light, idx,
                                          keep, values, limit=4 * FROZEN_LIMIT)
                if not refused:
                    continue
                # (not seen: the main pass's recording refuses first) traced, this pass and the next
                self.backward_unfrozen_because = f"a deferred light's reverse-mode pass: {refused}"
            self._light_body(None, scene, light, idx, keep, ())

    def _light_body(self, config, scene, light, idx, keep, values):
        """One deferred light's reverse-mode pass on its compacted lanes ``idx`` (``keep``: the real
        ones): its radiance (:meth:`deferred_radiance`), the adjoint read back per ray."""
        with standing_in(config.values[0].values[-1] if config is not None else (), values):
            n = dr.width(light.o)
            ray = idx % n if light.pieces > 1 else idx
            adjoint = dr.select(keep, dr.gather(mi.Spectrum, light.adjoint, ray), 0.0)
            self._propagate(lambda: self.deferred_radiance(light, idx, ray), adjoint)

    def deferred_radiance(self, light, idx, ray):  # pragma: no cover
        """A deferred light's radiance (:class:`DeferredLight`) on lanes ``idx`` of its stacked
        pieces (``ray``: their rays): the subclass that defers lights integrates them."""
        raise NotImplementedError

    def segment_radiance(self, mm, o, d, t_a, t_b, wavelengths, active, sampler):  # pragma: no cover
        raise NotImplementedError

    #: the radiance's value is read (False only while a derivative pass traces a segment whose
    #: radiance nothing multiplies by a differentiated factor, see :meth:`_derivatives_only`)
    values_read = True
    #: inside :meth:`_derivatives_only`
    _value_free = False

    @contextlib.contextmanager
    def _derivatives_only(self):
        """The scope of render_forward's and render_backward's trace of :meth:`sample`: there only
        the radiance's derivatives are used (the tangent splatted, the adjoint propagated), never its
        value, except where it is multiplied by a factor that has derivatives of its own (the camera
        transmittance of an earlier stretch through a differentiated medium): inside, a segment's
        :attr:`values_read` is False unless its T_cam tracks a gradient. Lights that scatter their
        compacted lanes' radiance (``airlight._add_light``) then scatter a zero value with the
        radiance's derivatives, so no kernel computes the radiance only to scatter it (spot_floor's
        reverse pass at 256^2, 16 spp: 18k operations over the lit rays, 75 ms of about 600)."""
        self._value_free = True
        try:
            yield
        finally:
            self._value_free = False
            self.values_read = True

    def sample(self, scene, sampler, ray, medium=None, active=True):
        """Radiance along camera rays (Mitsuba's ``SamplingIntegrator.sample``; returns ``(L, True, [])``).

        What ``volpath`` computes with ``max_depth=2``, segment by segment: the ray is followed through
        null-BSDF medium boundaries; on every stretch between two boundaries the subclass integrates the
        single-scattered radiance of the medium it lies in (:meth:`segment_radiance`), seen through the
        transmittance from the camera; the first non-null surface gets direct lighting
        (:func:`surface_direct`), seen through the same transmittance. ``sampler`` is passed on to
        ``segment_radiance`` (only the Monte Carlo baseline ``equiangular`` draws from it).

        State, one lane per camera ray:

        * ``ray``: the current ray (the camera ray, spawned again past each null boundary crossed);
        * ``medium``: the medium the current ray starts in (null: none, nothing scatters);
        * ``active``: lanes whose walk goes on (the previous stretch ended on a null boundary);
        * ``L``: the radiance gathered so far; ``T_cam``: the transmittance from the camera to the
          current ray's origin;
        * ``surface_si``, ``surface_medium``, ``at_surface``: the first non-null surface hit, the medium
          in front of it, and whether there is one (lit once, after the walk);
        * ``n_iter``: stretches followed, 1 + ``max_crossings`` where the scene has null-BSDF or
          medium-transition shapes, else 1 (the loop is unrolled in Python: one kernel).

        Each stretch: segment in each medium -> camera transmittance -> boundary crossing; after the
        walk: surface direct lighting.
        """
        model = self.model(scene)
        if not getattr(self, "_fresh", False) and not getattr(self, "_prepared", False):
            self._refresh_occluders()              # called directly, not through render()
        self._fresh = False
        if not getattr(self, "_prepared", False):  # (prepare_frame read it for this frame)
            self._gradients = tracks_gradients(traverse(scene))
        # re-validate parameters that params.update() may have changed
        for obj in model.media + model.lights:
            obj.validate()
        ray = mi.Ray3f(ray)
        active = mi.Bool(active)
        medium = mi.MediumPtr(medium) if medium is not None else dr.zeros(mi.MediumPtr)
        L = mi.Spectrum(0.0)
        T_cam = mi.Spectrum(1.0)
        if FOLD_UNBOUNDED and not scene.shapes():
            # a scene without shapes: nothing to intersect, cross or light, the camera stretch is all
            # there is, and it runs to infinity, a literal the trace folds (the bounded segments' end
            # terms, cancellation test and fallback rule are not traced at all)
            self._add_segment_radiance(model, ray, dr.full(mi.Float, dr.inf, dr.width(ray.o)), medium, active,
                                       T_cam, L, sampler)
            return L, mi.Bool(True), []
        boundaries = any(sh.is_medium_transition() or _is_null_bsdf(sh.bsdf())
                         for sh in scene.shapes())
        n_iter = 1 + (self.max_crossings if boundaries else 0)
        surface_si = dr.zeros(mi.SurfaceInteraction3f)
        surface_medium = dr.zeros(mi.MediumPtr)
        at_surface = mi.Bool(False)
        for _ in range(n_iter):
            si, t_end = self._intersect(scene, model, ray, medium, active)
            # -- segment in each medium: [0, t_end) of the current ray, in the medium it starts in
            self._add_segment_radiance(model, ray, t_end, medium, active, T_cam, L, sampler)
            # -- camera transmittance: T_cam *= e^{-sigma_t t_end} (0 past a segment to infinity)
            has_m = active & (medium != None)
            _, st = medium_coefficients(medium, ray.o, ray.wavelengths, has_m)
            T_cam[has_m] *= dr.select(dr.isfinite(t_end), dr.exp(-st * dr.select(dr.isfinite(t_end), t_end, 0.0)), 0.0)
            # -- boundary crossing: record a non-null surface, or pass a null one (into its medium)
            active = self._cross_boundary(si, ray, medium, active, surface_si, surface_medium, at_surface)
        # -- surface direct lighting of the first non-null surface, through the camera transmittance
        L += T_cam * surface_direct(scene, model, surface_si, surface_medium, at_surface,
                                    self.max_crossings if boundaries else 0, self.loops_lights(ray.wavelengths))
        return L, mi.Bool(True), []

    def _add_segment_radiance(self, model, ray, t_end, medium, active, T_cam, L, sampler):
        """``L += T_cam * segment_radiance`` (in place) on the lanes whose current ray starts in a
        medium that has lights."""
        for mm in model.media:
            if not mm.lights:
                continue
            in_m = active & (medium == mi.MediumPtr(mm.medium))
            self.values_read = not self._value_free or dr.grad_enabled(T_cam)
            Ls = self._segment(mm, ray.o, ray.d, mi.Float(0.0), t_end, ray.wavelengths, in_m, sampler)
            L[in_m] += T_cam * mi.Spectrum(Ls)

    #: the key of the frame being rendered (:meth:`prepare_frame`), None where its segments are traced
    _segment_key = None

    def _intersect(self, scene, model, ray, medium, active):
        """(surface interaction, end t) of a stretch of the camera walk. Where a segment is replayed
        (:meth:`_replayed`), its inputs are evaluated first: the preliminary intersection is
        evaluated with them in the same kernel, and the surface's interaction formed from it, as
        ``scene.ray_intersect`` forms it, instead of intersecting the rays again in the surface
        kernel (the street's 16 poles and lamps: 21 ms of a 512^2 frame)."""
        if not any(self._replayed(mm) for mm in model.media if mm.lights):
            si = scene.ray_intersect(ray, active)
            return si, dr.select(si.is_valid(), si.t, dr.inf)
        pi = scene.ray_intersect_preliminary(ray, active=active)
        t_end = dr.select(pi.is_valid(), pi.t, dr.inf)
        dr.eval(pi, ray, t_end, active, medium)
        return pi.compute_surface_interaction(ray, mi.RayFlags.All, active), t_end

    def _segment(self, mm, o, d, t_a, t_b, wavelengths, active, sampler):
        """:meth:`segment_radiance`, replayed from a ``dr.freeze`` recording where the frame allows
        it (:meth:`_replayed`). The recording is keyed by everything the trace decides in Python:
        the frame key (host values, occluders), the medium, the ray count (a traced width is a literal), the integrator's
        parameters; its inputs are the rays and the plugins whose parameters the trace reads (the
        medium, its phase function, its lights), read afresh at each replay. A configuration Dr.Jit
        cannot record (it raises) is traced plainly from then on (:attr:`unfrozen_because`)."""
        if not self._replayed(mm):
            return self.segment_radiance(mm, o, d, t_a, t_b, wavelengths, active, sampler)
        plugins = [mm.medium, mm.phase] + [lm.emitter for lm in mm.lights]
        config = RecordingKey(mm, self._segment_key, dr.width(o), mi.variant(),
                              tuple(getattr(self, k) for k in self.described))
        L, refused = self._replay("_frozen_segments", self._segment_body,
                                  lambda: self.segment_inputs(mm, wavelengths), config, plugins, mi.Point3f(o),
                                  mi.Vector3f(d), mi.Float(t_a), mi.Float(t_b), wavelengths, mi.Bool(active))
        if not refused:
            return L
        self.unfrozen_because = refused
        return self.segment_radiance(mm, o, d, t_a, t_b, wavelengths, active, sampler)

    def _replayed(self, mm) -> bool:
        """Whether this frame replays the segments of medium ``mm`` (:meth:`_segment`): a ``render``
        of a frame traced without host reads (:meth:`prepare_frame`'s key is set), not inside another
        recording (e.g. :class:`~mitsuba_airlight.tools.frames.FrozenFrames`), replays not stopped
        (:attr:`unfrozen_because`) and worth it for ``mm`` (:meth:`replays`)."""
        return self._segment_key is not None and not dr.flag(dr.JitFlag.FreezingScope) and \
            not getattr(self, "unfrozen_because", None) and self.replays(mm)

    def _segment_body(self, config, plugins, o, d, t_a, t_b, wavelengths, active):
        """What :meth:`_segment` records: the segment's radiance (the medium is the key's first
        entry; no sampler: a frame with sampled visibility is not replayed)."""
        return mi.Spectrum(self.segment_radiance(config.values[0], o, d, t_a, t_b, wavelengths, active, None))

    def replays(self, mm) -> bool:
        """Whether the segments of medium ``mm`` are worth replaying (:meth:`_segment`): a replay saves
        their tracing but evaluates their inputs and radiance apart from the camera's and the film's
        kernels. Yes by default."""
        return True

    def segment_inputs(self, mm, wavelengths):
        """Ask for the kept values (:class:`params.Slot`) that :meth:`segment_radiance` of medium
        ``mm`` reads, so that its recording is handed them as inputs (:meth:`_segment`) rather than
        making them anew at every replay (a kernel each). None by default."""

    @staticmethod
    def _cross_boundary(si, ray, medium, active, surface_si, surface_medium, at_surface):
        """At the end of a stretch (in place): a non-null surface hit is recorded in ``surface_si``,
        ``surface_medium``, ``at_surface``; through a null-BSDF surface the ray is spawned again, in
        the target medium where the surface is a medium transition. Returns the lanes that go on
        (those that passed a null surface)."""
        valid = active & si.is_valid()
        bsdf = si.bsdf(ray)
        passthrough = valid & mi.has_flag(bsdf.flags(), mi.BSDFFlags.Null)
        hit_surface = valid & ~passthrough
        surface_si[hit_surface] = si
        surface_medium[hit_surface] = medium
        at_surface |= hit_surface
        transition = passthrough & si.is_medium_transition()
        medium[transition] = si.target_medium(ray.d)
        ray[passthrough] = si.spawn_ray(ray.d)
        return passthrough


def _cone_key(cone) -> tuple:
    """A light's host cone (position, axis, cutoff; None for a point light's) as a hashable key."""
    p, axis, cutoff = cone
    return (tuple(np.ravel(p)), None if axis is None else tuple(np.ravel(axis)), cutoff)


def surface_direct(scene, model, si, medium, active, crossings, loop: bool = False):
    """Direct lighting of a surface from every point/spot light: BSDF × intensity / r² × the
    transmittance of the light -> surface leg (shadow ray through null boundaries). ``loop``: one
    symbolic loop over the lights, stacked (:func:`scene.stack_lights`; see
    :meth:`AnalyticBase.loops_lights`), else one traced copy per light."""
    if not model.lights or not model.has_surfaces():
        return mi.Spectrum(0.0)
    ctx = mi.BSDFContext()
    bsdf = si.bsdf()
    width = dr.width(si.p)
    if loop and len(model.lights) > 1:
        stack = stack_lights(model.lights, si.wavelengths, as_spots=True)
        return loop_sum(len(model.lights), width,
                        lambda i: _surface_light(scene, stack.gather(i), si, bsdf, ctx, medium, active, crossings,
                                                 branch=True), "airlight surface lights")
    total = mi.Spectrum(0.0)
    for lm in model.lights:
        total += _surface_light(scene, lm.light_params(si.wavelengths, width), si, bsdf, ctx, medium,
                                active, crossings)
    return total


def _surface_light(scene, prm, si, bsdf, ctx, medium, active, crossings, branch: bool = False):
    """One light's direct lighting of the surface at ``si`` (``prm``: its :class:`LightParams`, per
    lane). The light's geometry comes from the model (as Mitsuba's sample_direction computes it), not
    the emitter query: a width-1 pose broadcast once keeps reverse mode to one adjoint kernel.
    ``branch``: the BSDF and the shadow ray under ``dr.if_stmt`` on the light reaching the point (a
    spot's cone): SIMD packets outside it skip them."""
    to_light = prm.p - si.p
    dist = dr.norm(to_light)
    ok = active & (dist > 0)
    wo = to_light / dr.select(ok, dist, 1.0)
    spec = prm.intensity(-wo) / dr.select(ok, dr.square(dist), 1.0)

    def shade(ok):
        f = bsdf.eval(ctx, si, si.to_local(wo), ok)
        shadow = si.spawn_ray(wo)
        m0 = dr.select(si.is_medium_transition(), si.target_medium(wo), medium)
        tr = transmittance(scene, shadow, m0, dist * (1.0 - 1e-4), ok, crossings)
        return dr.select(ok, f * spec * tr, 0.0)

    if not branch:
        return shade(ok)
    ok &= (dr.max(spec) if dr.size_v(spec) > 1 else spec) > 0
    return dr.if_stmt((ok,), ok, shade, lambda ok: dr.zeros(mi.Spectrum, dr.width(ok)))
