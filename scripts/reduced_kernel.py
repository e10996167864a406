"""Reduced (3 complex E1) against original (4) where the exponential integral dominates.

The seed paper's reduction saves one complex E1 per segment and extinction channel (the far half shares
the closest point's E1 with the near half). In a whole frame that is invisible (E1 is a few per cent of
the kernel: `airlight bench`'s hg_halo row), so this script times the stages that hold the E1, on
2^20 random float32 rays (origins in a 20-unit box, lights in a 4-unit box, half the segments unbounded,
sigma_t 0.3), made in the kernel from the lane index and summed (so that memory traffic does not hide
the arithmetic: with the inputs read from memory the ratio was 1.02x):

* ``rays``: the rays, their ``Geometry`` and halves (``dual._halves``) alone, summed: what every
  variant below also computes; subtracted from each, it leaves the stage's own time;
* ``line terms``: ``core.dual._endpoint_terms`` (the I0, I1, J0, J1 differences of both halves), reduced
  (3 complex E1, 2 on unbounded segments) and original (``reduced=False``: 4, 3 unbounded), both
  with the 2 real E1 (J_e), the exponentials and the 1/h scalings, which the reduction leaves alone;
* ``isotropic``: a constant f, as the dual formulation integrates it (I0 + J0 of the line terms,
  reduced and original) against the exact path ``dual._exact_isotropic`` (no split at the closest point:
  2 complex E1, 1 unbounded).

Medians of interleaved rounds after a warm-up (compilation) call; the machine is shared, so compare
the ratios, not the times. Each stage's kernel size (operations, Dr.Jit's kernel history) is printed
too: the original's extra E1 is not merged with the shared point's by value numbering.

    .venv/bin/python scripts/reduced_kernel.py [--rays 1048576] [--rounds 9]
"""
from __future__ import annotations

import argparse
import time

import numpy as np

STAGES = ("rays", "line terms, reduced", "line terms, original", "isotropic, reduced",
          "isotropic, original", "isotropic, exact path")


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
    sigma_t = 0.3

    def run(stage):
        # rays made in the kernel from their index, the terms summed: no memory traffic, so the
        # kernel's time is its arithmetic (inputs read from memory made it bandwidth-bound, 1.02x)
        rng = mi.PCG32(n, dr.arange(mi.UInt64, n))
        u = [rng.next_float32() for _ in range(10)]
        o = mi.Point3f(*(20.0 * x - 10.0 for x in u[0:3]))
        d = dr.normalize(mi.Vector3f(*(2.0 * x - 1.0 for x in u[3:6])))
        p = mi.Point3f(*(4.0 * x - 2.0 for x in u[6:9]))
        t_b = dr.select(u[9] < 0.5, dr.inf, 0.5 + 29.5 * u[9])
        geo = Geometry.of(o, d, p)
        ends = dual._ends(geo, mi.Float(0.0), t_b)
        hv = dual._halves(geo, ends)
        if stage == "rays":          # every input the stages read, nothing else
            total = dr.sum(hv.v_a + hv.v_e + hv.v_f + hv.v_n + hv.t_a + hv.t_n + hv.t_f + geo.h + geo.t_h
                           + dr.select(hv.has_near, 1.0, 0.0) + dr.select(hv.fin_b, 1.0, 0.0))
        elif stage == "isotropic, exact path":
            medium = dual.Medium([mi.Float(sigma_t)], [mi.Float(sigma_t)])
            total = dr.sum(dual._exact_isotropic(geo, ends, medium, [1.0])[0])
        else:
            e = dual._endpoint_terms(geo, hv, mi.Float(sigma_t), 1.0 / geo.h, stage.endswith("reduced"))
            total = dr.sum(e.dI0 + e.dJ0 if stage.startswith("isotropic") else e.dI0 + e.dI1 + e.dJ0 + e.dJ1)
        dr.eval(total)
        dr.sync_thread()

    first, ops = {}, {}
    for stage in STAGES:
        dr.set_flag(dr.JitFlag.KernelHistory, True)
        dr.kernel_history()
        t = time.perf_counter()
        run(stage)
        first[stage] = time.perf_counter() - t
        # the operations of the stage's kernel (after Dr.Jit's value numbering merged repeats)
        ops[stage] = max((k.get("operation_count") or 0) for k in dr.kernel_history()
                         if k.get("type") == dr.KernelType.JIT)
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    times = {s: [] for s in STAGES}
    for _ in range(args.rounds):
        for stage in STAGES:
            t = time.perf_counter()
            run(stage)
            times[stage].append(time.perf_counter() - t)
    med = {k: float(np.median(v)) for k, v in times.items()}
    own = {k: med[k] - med["rays"] for k in STAGES}
    print(f"{n} random rays, median of {args.rounds} interleaved rounds (kernel; the stage's own time = "
          f"kernel - rays)")
    for s in STAGES:
        extra = "" if s == "rays" else f", own {own[s] * 1e3:6.1f} ms"
        print(f"  {s:24s} {med[s] * 1e3:6.1f} ms{extra} (first call {first[s]:.2f} s, {ops[s]} operations)")

    def ratio(a, b):
        return f"{med[a] / med[b]:.2f}x kernel, {own[a] / own[b]:.2f}x own time"

    print(f"  line terms: original / reduced = {ratio('line terms, original', 'line terms, reduced')}")
    print(f"  isotropic: original / reduced = {ratio('isotropic, original', 'isotropic, reduced')}; "
          f"original / exact path = {ratio('isotropic, original', 'isotropic, exact path')}; "
          f"reduced / exact path = {ratio('isotropic, reduced', 'isotropic, exact path')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
