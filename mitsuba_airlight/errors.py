"""The package's one public error type (imports nothing, so every layer can raise it).

:class:`SceneError` is raised for everything a user can get wrong: a scene the analytic model cannot
represent (an area light, a heterogeneous medium), invalid parameters (albedo > 1, negative σ_t,
|g| >= 1), a scene file that does not load, impossible render settings. ``str(e)`` is one line that
names the plugin and the parameter. It derives from ``ValueError``: bad input, not a failure of ours.
"""
from __future__ import annotations


class SceneError(ValueError):
    """A scene, its parameters or the requested settings cannot be rendered as asked; ``str(e)`` is a
    one-line message naming the plugin and the parameter."""


def scene_error_in(exc: BaseException | None) -> SceneError | None:
    """The :class:`SceneError` that ``exc`` is or was raised from (``mi.render`` runs the integrator
    inside Dr.Jit's custom operation, which re-raises every exception as a ``RuntimeError`` whose
    ``__cause__`` is the original), or None."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, SceneError):
            return exc
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return None
