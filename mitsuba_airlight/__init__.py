"""mitsuba-airlight: analytic single scattering from point and spot lights in homogeneous media.

``import mitsuba_airlight`` registers the package's integrators (``airlight``, and the baselines
``equiangular``, ``raymarch``, ``floor``) for the active Mitsuba variant when one is set;
otherwise call :func:`register` after ``mi.set_variant(...)``.
"""
from __future__ import annotations

from ._env import AirlightEnvironmentError, check_llvm_version  # noqa: F401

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
    from ._env import check_variant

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


def _auto_register() -> None:
    try:
        import mitsuba as mi
        variant = mi.variant()
    except Exception:
        return
    if variant is not None:
        register(variant)


_auto_register()
