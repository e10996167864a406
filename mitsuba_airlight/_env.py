"""Checks on the Dr.Jit / Mitsuba environment that must pass before any kernel is traced.

Dr.Jit's LLVM backend JIT-compiles every kernel with the system libLLVM. With libLLVM 14 or 15 on AVX-512
CPUs, Dr.Jit 1.5 kernels (Mitsuba's own ``volpath`` included) abort the whole process with
``LLVM ERROR: Cannot select ... fminimum``. We refuse to run there and say how to fix it.
"""
from __future__ import annotations

MIN_LLVM = (18, 0, 0)
SUPPORTED_VARIANTS = ("llvm_ad_rgb", "llvm_ad_mono", "llvm_ad_spectral",
                      "cuda_ad_rgb", "cuda_ad_mono", "cuda_ad_spectral")
LLVM_FIX = ("install Debian's libllvm19 ('apt-get update && apt-get install libllvm19', or run "
            "'make setup'), or point DRJIT_LIBLLVM_PATH at a libLLVM >= 18")


class AirlightEnvironmentError(RuntimeError):
    """The environment cannot run mitsuba-airlight (old libLLVM, unsupported variant)."""


def check_llvm_version(version) -> None:
    """Raise :class:`AirlightEnvironmentError` if ``version`` (a tuple, as returned by
    ``drjit.detail.llvm_version()``) is older than :data:`MIN_LLVM`, or missing."""
    if version is None or tuple(version[:1]) == (0,):
        raise AirlightEnvironmentError(
            "mitsuba-airlight: Dr.Jit found no libLLVM, so the LLVM backend is unavailable; " + LLVM_FIX)
    if tuple(version) < MIN_LLVM:
        v = ".".join(str(x) for x in version)
        raise AirlightEnvironmentError(
            f"mitsuba-airlight: Dr.Jit loaded libLLVM {v}, but Dr.Jit 1.5 kernels abort the process "
            f"with libLLVM < {MIN_LLVM[0]} on this kind of CPU ('LLVM ERROR: Cannot select ... "
            f"fminimum'); {LLVM_FIX}")


def loaded_llvm_version():
    import drjit as dr
    try:
        if not dr.has_backend(dr.JitBackend.LLVM):
            return None
        return tuple(dr.detail.llvm_version())
    except Exception:  # pragma: no cover - very old/odd Dr.Jit builds
        return None


def check_variant(variant: str | None) -> None:
    if variant is None:
        raise AirlightEnvironmentError(
            "mitsuba-airlight: no Mitsuba variant is set; call mi.set_variant('llvm_ad_rgb') first")
    if variant not in SUPPORTED_VARIANTS:
        raise AirlightEnvironmentError(
            f"mitsuba-airlight: variant '{variant}' is not supported (the analytic kernels are "
            f"Dr.Jit JIT kernels, and polarized variants are not modelled); use one of: "
            f"{', '.join(SUPPORTED_VARIANTS[:3])} (cuda_ad_* are built the same way but untested)")
    if variant.startswith("llvm"):
        check_llvm_version(loaded_llvm_version())
