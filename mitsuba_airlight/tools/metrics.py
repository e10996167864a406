"""Image comparison metrics between a test image ``a`` (e.g. ``airlight``) and a reference ``b``
(e.g. ``volpath``); all take (H, W, C) or (H, W) float arrays in linear radiance.

* :func:`rmse`, :func:`relative_mse` (mean of ``(a-b)² / (b² + ε)``), :func:`relative_rmse`
* :func:`delta_e2000_map` / :func:`delta_e2000_stats`: CIEDE2000 between the two images after the
  same exposure, converted with colour-science: linear sRGB -> XYZ (D65) -> CIE Lab
  (no tone curve: an exposed value of 1 is Lab L = 100; brighter values exceed 100)
* :func:`agreement_rate`: fraction of pixels where ``|a - b| ≤ k σ`` in every channel, with ``σ``
  the per-pixel standard error of the (Monte Carlo) reference, default ``k = 4``
* :func:`signed_relative_error`: ``(Y_a - Y_b) / (Y_b + ε)`` on luminance (or per channel)
"""
from __future__ import annotations

import numpy as np

from mitsuba_airlight.tools.io import auto_exposure, luminance, to_rgb3


def _pair(a, b):
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.shape != b.shape:
        raise ValueError(f"image shapes differ: {a.shape} vs {b.shape}")
    return a, b


def rmse(a, b) -> float:
    """Root mean squared error over all pixels and channels."""
    a, b = _pair(a, b)
    return float(np.sqrt(np.mean((a - b) ** 2)))


def relative_mse(a, b, eps: float = 1e-2) -> float:
    """Mean of ``(a - b)² / (b² + eps)`` over pixels and channels (``b`` = the reference; ``eps`` in
    radiance², keeps black pixels finite)."""
    a, b = _pair(a, b)
    return float(np.mean((a - b) ** 2 / (b * b + eps)))


def relative_rmse(a, b, eps: float = 1e-2) -> float:
    """``sqrt(relative_mse(a, b, eps))``."""
    return float(np.sqrt(relative_mse(a, b, eps)))


def srgb_to_lab(rgb, exposure: float = 1.0) -> np.ndarray:
    """Linear sRGB (times ``exposure``, negatives clipped) -> CIE Lab (D65), via colour-science."""
    import colour

    x = np.maximum(to_rgb3(rgb).astype(np.float64) * exposure, 0.0)
    xyz = colour.RGB_to_XYZ(x, colour.RGB_COLOURSPACES["sRGB"], apply_cctf_decoding=False)
    d65 = colour.CCS_ILLUMINANTS["CIE 1931 2 Degree Standard Observer"]["D65"]
    return np.asarray(colour.XYZ_to_Lab(xyz, d65))


def delta_e2000_map(a, b, exposure: float | None = None) -> np.ndarray:
    """Per-pixel CIEDE2000 between ``a`` and ``b`` after the same exposure (default: the exposure
    that maps the reference ``b``'s 99.5th luminance percentile to 1, as the PNG previews do)."""
    a, b = _pair(a, b)
    if exposure is None:
        exposure = auto_exposure(b)
    import colour

    return np.asarray(colour.delta_E(srgb_to_lab(a, exposure), srgb_to_lab(b, exposure),
                                     method="CIE 2000"), dtype=np.float64)


def delta_e2000_stats(a, b, exposure: float | None = None) -> dict:
    """``{"mean": ..., "p95": ..., "max": ...}`` of :func:`delta_e2000_map`."""
    d = delta_e2000_map(a, b, exposure)
    return {"mean": float(d.mean()), "p95": float(np.percentile(d, 95)), "max": float(d.max())}


def agreement_rate(a, b, stderr, k: float = 4.0, atol: float | None = None) -> float:
    """Fraction of pixels where ``|a - b| ≤ k·stderr + atol`` in every channel.

    ``stderr``: per-pixel standard error of ``b`` (e.g. from :func:`mitsuba_airlight.tools.render.render`
    with ≥ 4 passes). ``atol`` (default ``1e-6 · max|b|``) lets pixels with zero estimated error (black
    background) agree when both images are (numerically) equal.
    """
    a, b = _pair(a, b)
    s = np.asarray(stderr, dtype=np.float64)
    if s.shape != b.shape:
        raise ValueError(f"stderr shape {s.shape} differs from image shape {b.shape}")
    if atol is None:
        atol = 1e-6 * float(np.max(np.abs(b))) if b.size else 0.0
    ok = np.abs(a - b) <= k * s + atol
    if ok.ndim == 3:
        ok = ok.all(axis=2)
    return float(ok.mean())


def signed_relative_error(a, b, eps: float | None = None, per_channel: bool = False) -> np.ndarray:
    """Signed relative error map ``(a - b) / (b + eps)`` of the luminance (H, W), or of every channel
    (H, W, C) with ``per_channel``. ``eps`` defaults to ``1e-3 ×`` the reference's 99.5th-percentile
    luminance, so black background pixels read 0 instead of 0/0."""
    a, b = _pair(a, b)
    if not per_channel:
        a, b = luminance(a), luminance(b)
    if eps is None:
        eps = 1e-3 / auto_exposure(b) if np.any(b > 0) else 1e-12
    return (a - b) / (np.abs(b) + eps)


def compare_images(a, b, stderr=None, exposure: float | None = None, rel_eps: float = 1e-2) -> dict:
    """All scalar metrics in one dict (the ``metrics`` part of ``metrics.json``). ``exposure`` (default:
    :func:`~mitsuba_airlight.tools.io.auto_exposure` of ``b``) is applied before ΔE2000 and before the relative
    MSE (so ``rel_eps`` is in display units: 1 = the reference's 99.5th-percentile luminance); RMSE and
    its noise floor are in scene radiance units."""
    a, b = _pair(a, b)
    if exposure is None:
        exposure = auto_exposure(b)
    de = delta_e2000_stats(a, b, exposure)
    out = {
        "rmse": rmse(a, b),
        # relative errors on the exposed images, so that eps is in display units whatever the radiance scale
        "relative_mse": relative_mse(a * exposure, b * exposure, rel_eps),
        "relative_rmse": relative_rmse(a * exposure, b * exposure, rel_eps),
        "relative_mse_eps": rel_eps,
        "exposure": float(exposure),
        "deltaE2000_mean": de["mean"],
        "deltaE2000_p95": de["p95"],
        "deltaE2000_max": de["max"],
        "mean_luminance_test": float(luminance(a).mean()),
        "mean_luminance_reference": float(luminance(b).mean()),
    }
    if stderr is not None:
        s = np.asarray(stderr, dtype=np.float64)
        out["agreement_4sigma"] = agreement_rate(a, b, s, k=4.0)
        # the RMSE the reference's own noise alone would give: compare rmse with it
        out["rmse_noise_floor"] = float(np.sqrt(np.mean(s * s)))
    return out
