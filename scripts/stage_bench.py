#!/usr/bin/env python3
"""Kernel time of single stages of the core against what they replace (not a test).

    python scripts/stage_bench.py [--n 4194304] [--rounds 25]

A frame-level A/B of a stage worth a few per cent of hg_halo's kernels is lost in this shared
machine's run-to-run spread (``scripts/kernel_profile.py`` moved by ±1 ms between runs). Here each
stage runs alone on ``--n`` lanes, its inputs in image-like order (neighbouring lanes close, as
neighbouring pixels are), every variant once per round with the order rotated, and the kernel
execution time (Dr.Jit's kernel history, no tracing) is reported as median and minimum:

* the product weights at K = 6 in the series region (x in (0, 0.4), hg_halo's pieces: x <= 0.34):
  ``angular.product_weights`` with the degree-6 Chebyshev set (shipped), with the Taylor series
  truncated at 10 terms (``angular.taylor_set``, before), and by the Bessel moments;
* S(H(1+i)), the closest point's E1: ``special.e1_scaled_diagonal`` (shipped) against
  ``special.e1_scaled(H + iH)`` (before), for H in (0, 0.4) (region [A1]) and in (0.5, 4.5) ([B]);
* the real s(x) = e^x E1(x) (J_e's terms): its regions [A] and [B] under a symbolic ``if``
  (shipped, ``special.BRANCH_ON_REGION``) against both evaluated in every lane and selected (as
  before; the region [A] formula itself is the shipped one in both).
"""
from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=1 << 22)
    ap.add_argument("--rounds", type=int, default=25)
    a = ap.parse_args(argv)

    import drjit as dr
    from mitsuba_airlight.tools.render import ensure_variant
    ensure_variant("llvm_ad_rgb")
    from drjit.llvm.ad import Complex2f, Float
    from mitsuba_airlight.core import angular, special

    shipped = angular.series_coefficients

    def weights(coefficients):
        def run(x):
            angular.series_coefficients = coefficients
            try:
                return sum(angular.product_weights(x, 6))
            finally:
                angular.series_coefficients = shipped
        return run

    def moments(x):
        return sum(angular._weights(angular.scaled_sph_bessel_i(x, 6), 6))

    def diagonal(x):
        return special.e1_scaled_diagonal(x)

    def general(x):
        return special.e1_scaled(Complex2f(x, x), right_half=True)

    def real_s(branch):
        def run(x):
            saved, special.BRANCH_ON_REGION = special.BRANCH_ON_REGION, branch
            try:
                return special.e1_scaled(x, right_half=True)
            finally:
                special.BRANCH_ON_REGION = saved
        return run

    cases = [("weights, Chebyshev degree 6", weights(shipped), 0.0, 0.4),
             ("weights, Taylor 10 terms", weights(angular.taylor_set), 0.0, 0.4),
             ("weights, Bessel moments", moments, 0.0, 0.4),
             ("S(H(1+i)) diagonal, H < 0.4", diagonal, 0.0, 0.4),
             ("S(H(1+i)) e1_scaled, H < 0.4", general, 0.0, 0.4),
             ("S(H(1+i)) diagonal, H > 0.5", diagonal, 0.5, 4.5),
             ("S(H(1+i)) e1_scaled, H > 0.5", general, 0.5, 4.5),
             ("real s(x), region if, x < 0.4", real_s(True), 0.0, 0.4),
             ("real s(x), select, x < 0.4", real_s(False), 0.0, 0.4),
             ("real s(x), region if, x > 0.5", real_s(True), 0.5, 4.5),
             ("real s(x), select, x > 0.5", real_s(False), 0.5, 4.5)]
    times = {name: [] for name, *_ in cases}
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    for rnd in range(a.rounds + 1):
        shift = rnd % len(cases)
        for name, fn, lo, hi in cases[shift:] + cases[:shift]:
            x = (dr.arange(Float, a.n) + 0.5) * ((hi - lo) / a.n) + (lo + 1e-9 * rnd)
            dr.eval(x)
            dr.sync_thread()
            dr.kernel_history()
            dr.eval(fn(x))
            dr.sync_thread()
            ms = sum(k["execution_time"] for k in dr.kernel_history() if k.get("type") == dr.KernelType.JIT)
            if rnd:                       # the first round compiles
                times[name].append(ms)
    dr.set_flag(dr.JitFlag.KernelHistory, False)
    print(f"{a.n} lanes, kernel execution, {a.rounds} rotated rounds")
    for name, t in times.items():
        t = np.array(t)
        print(f"  {name:32s} median {np.median(t):6.2f} ms  min {t.min():6.2f} ms  "
              f"({1e6 * t.min() / a.n:.2f} ns per lane)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
