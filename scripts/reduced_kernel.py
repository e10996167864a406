"""Reduced (3 complex E1) against original (4) where the exponential integral dominates: the line terms alone.

The seed paper's reduction saves one complex E1 per segment and extinction channel (the far half shares
the closest point's E1 with the near half). In a whole frame that is invisible (E1 is a few per cent of
the kernel: `airlight bench`'s hg_halo row), so this script times the stage that holds the E1:
``core.dual._endpoint_terms`` (the I0, I1, J0, J1 differences of both halves), on its own, for
2^20 random float32 rays (origins in a 20-unit box, lights in a 4-unit box, half the segments unbounded,
sigma_t 0.3), made in the kernel from the lane index and summed (so that memory traffic does not hide
the arithmetic: with the inputs read from memory the ratio was 1.02x). Medians of interleaved rounds after a
warm-up (compilation) call; the machine is shared, so compare the ratio, not the times.

    .venv/bin/python scripts/reduced_kernel.py [--rays 1048576] [--rounds 9]
"""
from __future__ import annotations

import argparse
import time

import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rays", type=int, default=1 << 20)
    ap.add_argument("--rounds", type=int, default=9)
    args = ap.parse_args(argv)
    import drjit as dr
    import mitsuba as mi
    mi.set_variant("llvm_ad_rgb")
    from mitsuba_airlight.core import dual
    from mitsuba_airlight.core.geometry import Geometry
    n = args.rays

    def run(reduced):
        # rays made in the kernel from their index, the terms summed: no memory traffic, so the
        # kernel's time is its arithmetic (inputs read from memory made it bandwidth-bound, 1.02x)
        rng = mi.PCG32(n, dr.arange(mi.UInt64, n))
        u = [rng.next_float32() for _ in range(10)]
        o = mi.Point3f(*(20.0 * x - 10.0 for x in u[0:3]))
        d = dr.normalize(mi.Vector3f(*(2.0 * x - 1.0 for x in u[3:6])))
        p = mi.Point3f(*(4.0 * x - 2.0 for x in u[6:9]))
        t_b = dr.select(u[9] < 0.5, dr.inf, 0.5 + 29.5 * u[9])
        geo = Geometry.of(o, d, p)
        hv = dual._halves(geo, dual._ends(geo, mi.Float(0.0), t_b))
        e = dual._endpoint_terms(geo, hv, mi.Float(0.3), 1.0 / geo.h, reduced)
        total = dr.sum(e.dI0 + e.dI1 + e.dJ0 + e.dJ1)
        dr.eval(total)
        dr.sync_thread()

    first = {}
    for reduced in (True, False):
        t = time.perf_counter()
        run(reduced)
        first[reduced] = time.perf_counter() - t
    times = {True: [], False: []}
    for _ in range(args.rounds):
        for reduced in (True, False):
            t = time.perf_counter()
            run(reduced)
            times[reduced].append(time.perf_counter() - t)
    med = {k: float(np.median(v)) for k, v in times.items()}
    print(f"line terms (core.dual._endpoint_terms), {n} rays")
    print(f"  reduced (3 complex E1): {med[True] * 1e3:.1f} ms (first call {first[True]:.2f} s)")
    print(f"  original (4 complex E1): {med[False] * 1e3:.1f} ms (first call {first[False]:.2f} s)")
    print(f"  original / reduced = {med[False] / med[True]:.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
