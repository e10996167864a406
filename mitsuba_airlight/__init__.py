"""mitsuba-airlight: analytic single scattering from point and spot lights in homogeneous media.

``import mitsuba_airlight`` registers the package's integrators (``airlight``, and the baselines
``equiangular``, ``raymarch``, ``floor``) for the active Mitsuba variant when one is set;
otherwise call :func:`register` after ``mi.set_variant(...)``.

Bad input (a scene the model cannot represent, invalid parameters, impossible settings) raises
:class:`SceneError`. ``mi.render`` runs the integrator inside Dr.Jit's custom operation, which
re-raises every exception as a ``RuntimeError`` with the original as its ``__cause__``, and Mitsuba
calls no code of an integrator before that operation: call :func:`validate` first to get the
:class:`SceneError` itself (``airlight render`` and ``mitsuba_airlight.tools.render`` unwrap it).
"""
from __future__ import annotations

from mitsuba_airlight._env import AirlightEnvironmentError, check_llvm_version  # noqa: F401
from mitsuba_airlight.errors import SceneError  # noqa: F401

__version__ = "0.1.0"

#: plugin name -> (module inside mitsuba_airlight.integrators, class name)
PLUGINS = {
    "airlight": ("airlight", "AirlightIntegrator"),
    "equiangular": ("equiangular", "EquiangularIntegrator"),
    "raymarch": ("raymarch", "RaymarchIntegrator"),
    "floor": ("floor", "FloorIntegrator"),
}

_registered: set = set()


def register(variant: str | None = None) -> str:
    """Register every plugin of the package for ``variant`` (default: the active one).

    Idempotent per variant. Raises :class:`AirlightEnvironmentError` for an unsupported variant
    or a libLLVM that would crash Dr.Jit. Returns the variant registered for.
    """
    import importlib
    import mitsuba as mi
    from mitsuba_airlight._env import check_variant

    if variant is not None and variant != mi.variant():
        check_variant(variant)  # refuse before switching the global variant
        mi.set_variant(variant)
    variant = mi.variant()
    check_variant(variant)
    if variant in _registered:
        return variant
    # The integrator classes derive from the *current* variant's mi.SamplingIntegrator: modules
    # first imported under another variant are re-executed (shared base first).
    import sys
    reload = bool(_registered)
    base = importlib.import_module(f"{__name__}.integrators.common")
    if reload:
        importlib.reload(base)
    for name, (module, cls) in PLUGINS.items():
        full = f"{__name__}.integrators.{module}"
        mod = importlib.import_module(full)
        if reload and full in sys.modules:
            mod = importlib.reload(mod)
        klass = getattr(mod, cls)
        mi.register_integrator(name, (lambda k: (lambda props: k(props)))(klass))
    _registered.add(variant)
    return variant


def validate(scene, integrator=None) -> None:
    """Check that ``scene`` is one the analytic model represents, with valid parameters, as the
    first render would (the same checks, the same messages); raise :class:`SceneError` otherwise.

    ``integrator``: the one that will render (default: the scene's). Its ``unsupported`` setting is
    honoured (``"ignore"`` accepts emitters the model cannot represent); a scene rendered by an
    integrator of another package is checked as ``airlight`` would see it."""
    from mitsuba_airlight.model.scene import SceneModel
    integrator = scene.integrator() if integrator is None else integrator
    model = SceneModel(scene, unsupported=getattr(integrator, "unsupported", "error"))
    for obj in model.media + model.lights:
        obj.validate()


def _auto_register() -> None:
    try:
        import mitsuba as mi
        variant = mi.variant()
    except Exception:
        return
    if variant is not None:
        register(variant)


_auto_register()
