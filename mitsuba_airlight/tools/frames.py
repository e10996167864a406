"""Frames without Python tracing: one scene rendered again and again (an animation, a parameter sweep,
an interactive view) through Dr.Jit's ``dr.freeze``.

Dr.Jit caches compiled kernels, but every ``mi.render`` runs the integrator's Python again to trace
them: at 256² that is about half of an ``airlight`` frame (``scripts/frozen_frames.py``). A frozen
function records the kernel launches of its first call and replays them while its inputs stay
compatible. What the traced frame depends on beyond the scene's Dr.Jit values (light positions and
intensities, medium coefficients: read afresh at every replay) is computed on the host first, outside
the recording, and passed as the recording's key (``AnalyticBase.prepare_frame``): the model's host
values (HG g, grey or not, spot angles), each light's occluders and their geometry. A change there
records the frame again; everything else replays.

Frames the integrator cannot trace without reading back to the host (per-light kernels with ray
compaction: sampled visibility, light paths through other media; gradients tracked; spectral
variants) are rendered by plain ``mi.render``, and so are those Dr.Jit fails to record (a virtual
call whose instances it does not find among the inputs: :attr:`FrozenFrames.unfrozen_because`);
:attr:`FrozenFrames.frozen` says which way the last frame went.

``airlight``'s own ``render`` replays its frames whole in the same way
(``AnalyticBase._render_replayed``); inside a ``FrozenFrames`` recording it traces them, so this
freezes any integrator with a ``prepare_frame`` (the benchmark's ``floor``) alike.

    >>> frames = FrozenFrames(scene)           # scene rendered by airlight
    >>> img = frames(seed=0)                   # records
    >>> params['light.intensity.value'] = ...; params.update()
    >>> img = frames(seed=1)                   # replays with the new intensity
"""
from __future__ import annotations

import drjit as dr
import mitsuba as mi

from mitsuba_airlight.model.params import no_collection as _no_collection


class FrozenFrames:
    """``frames(seed)`` renders ``scene`` with ``integrator`` (default: the scene's) at ``spp``
    samples per pixel, as ``mi.render`` does, replaying a ``dr.freeze`` recording where it can."""

    def __init__(self, scene, integrator=None, spp: int = 1):
        self.scene = scene
        self.integrator = integrator if integrator is not None else scene.integrator()
        self.spp = int(spp)
        self.frozen = False
        #: why frames of this scene are not frozen, where Dr.Jit failed to record one (its message)
        self.unfrozen_because = None
        self._fn = dr.freeze(self._frame, warn_after=16)

    def _frame(self, scene, seed, key):
        return mi.render(scene, integrator=self.integrator, spp=self.spp, seed=seed)

    @property
    def recordings(self) -> int:
        return self._fn.n_recordings

    def __call__(self, seed: int = 0):
        prepare = getattr(self.integrator, "prepare_frame", None)
        if prepare is None:
            self.frozen = False
            return mi.render(self.scene, integrator=self.integrator, spp=self.spp, seed=seed)
        with prepare(self.scene) as key:
            self.frozen = key is not None and self.unfrozen_because is None
            if self.frozen:
                try:
                    # (Dr.Jit 1.5 aborts the process when a recording meets the kernel history's
                    # host callback; a literal seed would record every frame anew)
                    with dr.scoped_set_flag(dr.JitFlag.KernelHistory, False), _no_collection():
                        return self._fn(self.scene, dr.opaque(mi.UInt32, seed), key)
                except RuntimeError as e:        # Dr.Jit could not record this scene's frame
                    if "record" not in str(e):
                        raise
                    self.unfrozen_because = str(e).splitlines()[0]
                    self.frozen = False
        return mi.render(self.scene, integrator=self.integrator, spp=self.spp, seed=seed)
